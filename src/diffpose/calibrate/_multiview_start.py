"""Starting values for `refine_calibration`: Zhang's closed form from planar views (OpenCV's
`calibrateCamera` on the undistorted points) and per-view PnP poses for a known camera."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..geometry import BrownConrady
from ._zhang import (
    extrinsics_from_homography,
    intrinsics_from_homographies,
    plane_homographies,
    radial_from_views,
)


# --- initialisation -----------------------------------------------------------------------------
def _plane(points):
    """`(centroid, axes (3,3) rows e1 e2 n, right-handed, thickness ratio)` of points `(k,3)`."""
    c = points.mean(axis=0)
    _, sv, vt = np.linalg.svd(points - c, full_matrices=False)
    axes = vt.copy()
    if np.linalg.det(axes) < 0:
        axes[2] = -axes[2]
    ratio = sv[2] / sv[0] if sv[0] > 0 else 0.0
    return c, axes, ratio


def _undistorted(px, vis, k, dist):
    """Pixels with the starting distortion removed (ideal pinhole pixels)."""
    if dist is None:
        return px
    f, pp = np.array([k[0, 0], k[1, 1]]), np.array([k[0, 2], k[1, 2]])
    out = np.asarray(dist.undistort_pixels(jnp.asarray(px), f, pp), np.float64)
    return np.where(np.isfinite(out), out, px)


def _zhang_start(pts, px, vis, shape, distortion, fit_radial):
    """Camera matrix, camera-from-target poses and the distortion start for planar views."""
    planes, uvs, frames = [], [], []
    for i in range(len(pts)):
        p = pts[i][vis[i]]
        c, axes, _ = _plane(p)
        planes.append((p - c) @ axes[:2].T)
        uvs.append(px[i][vis[i]])
        frames.append((c, axes))
    hs, conds = plane_homographies(planes, uvs)
    for i, c in enumerate(conds):
        if c < 1e-10 or not np.all(np.isfinite(hs[i])):
            raise ValueError(f"refine_calibration: the seen points of view {i} do not determine a "
                             "homography (collinear points); drop the view or mark more points.")
    k = intrinsics_from_homographies(hs, shape)
    centred = False
    if k is None:
        k = intrinsics_from_homographies(hs, shape, fixed_principal_point=True)
        centred = True
    if k is None or not np.all(np.isfinite(k)):
        raise ValueError("refine_calibration: the planar views do not determine the focal length "
                         "(the target planes are all parallel to the image, or the homographies "
                         "are inconsistent); add views with the target tilted by 10-45 degrees.")
    cam_poses = []
    for (c, axes), h in zip(frames, hs, strict=True):
        rp, tp = extrinsics_from_homography(k, h)
        r = rp @ axes
        cam_poses.append((r, tp - r @ c, rp, tp))
    dist = distortion
    if fit_radial and isinstance(distortion, BrownConrady):
        k12 = radial_from_views(k, planes, uvs, [(rp, tp) for *_, rp, tp in cam_poses])
        dist = distortion.with_vector(distortion.to_vector().at[0].set(k12[0]).at[1].set(k12[1]))
    return k, [(r, t) for r, t, *_ in cam_poses], dist, centred


def _pnp_start(pts, px, vis, k, distortion):
    import cv2

    und = _undistorted(px, vis, k, distortion)
    poses = []
    for i in range(len(pts)):
        obj = np.ascontiguousarray(pts[i][vis[i]], np.float64)
        img = np.ascontiguousarray(und[i][vis[i]], np.float64)
        ok, rvec, tvec = cv2.solvePnP(obj, img, k, None, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            raise ValueError(f"refine_calibration: no starting pose found for view {i}.")
        ok, rvec, tvec = cv2.solvePnP(obj, img, k, None, rvec, tvec, useExtrinsicGuess=True,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
        r, _ = cv2.Rodrigues(rvec)
        poses.append((r, tvec.ravel()))
    return poses
