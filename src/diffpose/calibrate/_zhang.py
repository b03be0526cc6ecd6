"""Closed-form start for planar multi-view calibration (Zhang 1998/2000), host-side NumPy.

Z. Zhang, "A flexible new technique for camera calibration", MSR-TR-98-71 (2000 in IEEE
PAMI 22(11)): each view of a planar target gives a plane-to-image homography `H ~ K [r1 r2 t]`;
the orthonormality of `r1, r2` gives two linear equations per view in the image of the
absolute conic `B = K^{-T} K^{-1}`, from which `K` follows; then `[r1 r2 t] = λ K^{-1} H` per
view, and Zhang's linear least squares for the radial coefficients `k1, k2`.

Here the skew is zero (`B12 = 0` is imposed as an extra equation), so two views at different
orientations determine `fx, fy, cx, cy`. With one view, or views whose planes are all parallel,
the principal point is taken at the image centre (as OpenCV's `initIntrinsicParams2D` always
does) and only `fx, fy` are solved for.
"""

from __future__ import annotations

import numpy as np

from ._linear import apply_homography, homography


def _v(h, i, j):
    return np.array([h[0, i] * h[0, j], h[0, i] * h[1, j] + h[1, i] * h[0, j], h[1, i] * h[1, j],
                     h[2, i] * h[0, j] + h[0, i] * h[2, j], h[2, i] * h[1, j] + h[1, i] * h[2, j],
                     h[2, i] * h[2, j]])


def _intrinsics_from_b(b):
    b11, b12, b22, b13, b23, b33 = b
    if b11 < 0:
        b11, b12, b22, b13, b23, b33 = -b
    den = b11 * b22 - b12 * b12
    if not (b11 > 0 and b22 > 0 and den > 0):
        return None
    v0 = (b12 * b13 - b11 * b23) / den
    lam = b33 - (b13 * b13 + v0 * (b12 * b13 - b11 * b23)) / b11
    if not lam / b11 > 0:
        return None
    fx = np.sqrt(lam / b11)
    fy = np.sqrt(lam * b11 / den)
    u0 = -b13 * fx * fx / lam
    return np.array([[fx, 0.0, u0], [0.0, fy, v0], [0.0, 0.0, 1.0]])


def _normalised(hs, centre, scale):
    t = np.array([[1.0 / scale, 0, -centre[0] / scale], [0, 1.0 / scale, -centre[1] / scale],
                  [0, 0, 1.0]])
    return [t @ h for h in hs], t


def intrinsics_from_homographies(hs, shape, fixed_principal_point=False):
    """Zero-skew `K (3,3)` from plane-to-image homographies, or None if they do not fix one.

    The homographies are first expressed in pixel coordinates centred on the image and scaled
    by its size, which keeps the 6-unknown system well conditioned. With
    `fixed_principal_point` (or fewer than 2 views) the principal point is the image centre.
    """
    rows, cols = shape
    centre = np.array([(cols - 1) / 2.0, (rows - 1) / 2.0])
    scale = float(max(rows, cols))
    hn, t = _normalised(hs, centre, scale)
    if fixed_principal_point or len(hs) < 2:
        # B = diag(1/fx², 1/fy², 1) in centred coordinates: two unknowns, linear in (b11, b22).
        a, rhs = [], []
        for h in hn:
            # h1ᵀ B h2 = 0 and h1ᵀ B h1 = h2ᵀ B h2 with B = diag(b11, b22, 1).
            a.append([h[0, 0] * h[0, 1], h[1, 0] * h[1, 1]])
            rhs.append(-h[2, 0] * h[2, 1])
            a.append([h[0, 0] ** 2 - h[0, 1] ** 2, h[1, 0] ** 2 - h[1, 1] ** 2])
            rhs.append(-(h[2, 0] ** 2 - h[2, 1] ** 2))
        x, *_ = np.linalg.lstsq(np.asarray(a), np.asarray(rhs), rcond=None)
        if not np.all(x > 0):
            return None
        kn = np.diag([1.0 / np.sqrt(x[0]), 1.0 / np.sqrt(x[1]), 1.0])
    else:
        rows_ = []
        for h in hn:
            rows_.append(_v(h, 0, 1))
            rows_.append(_v(h, 0, 0) - _v(h, 1, 1))
        a = np.asarray(rows_)
        a = a / np.linalg.norm(a, axis=1, keepdims=True)
        # Zero skew, B12 = 0, weighted as a (near-)hard constraint.
        a = np.vstack([a, 1e3 * np.array([[0.0, 1.0, 0, 0, 0, 0]])])
        _, sv, vt = np.linalg.svd(a)
        # The null space must be one-dimensional: parallel planes leave it larger.
        if sv[-2] < 1e-6 * sv[0]:
            return None
        kn = _intrinsics_from_b(vt[-1])
        if kn is None:
            return None
    k = np.linalg.solve(t, kn)
    k = k / k[2, 2]
    k[0, 1] = 0.0
    return k


def extrinsics_from_homography(k, h):
    """Camera-from-target `(R (3,3), t (3,))` of a planar view: `[r1 r2 t] = λ K⁻¹ H`, the
    rotation made orthonormal by SVD and the target put in front of the camera."""
    m = np.linalg.solve(k, h)
    lam = 2.0 / (np.linalg.norm(m[:, 0]) + np.linalg.norm(m[:, 1]))
    if m[2, 2] * lam < 0:  # t_z > 0: target in front of the camera
        lam = -lam
    r1, r2, t = lam * m[:, 0], lam * m[:, 1], lam * m[:, 2]
    r = np.column_stack([r1, r2, np.cross(r1, r2)])
    u, _, vt = np.linalg.svd(r)
    r = u @ vt
    if np.linalg.det(r) < 0:
        r = u @ np.diag([1, 1, -1]) @ vt
    return r, t


def radial_from_views(k, points_plane, pixels, poses):
    """Zhang's linear least squares for `(k1, k2)` given `K` and camera-from-target poses.

    `points_plane`: list of `(n_i, 2)` in-plane target coordinates, `pixels`: list of
    `(n_i, 2)`, `poses`: list of `(R, t)`.
    """
    a, b = [], []
    fx, fy, u0, v0 = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    for xy, uv, (r, t) in zip(points_plane, pixels, poses, strict=True):
        c = np.column_stack([xy, np.zeros(len(xy))]) @ r.T + t
        x, y = c[:, 0] / c[:, 2], c[:, 1] / c[:, 2]
        r2 = x * x + y * y
        u, v = fx * x + u0, fy * y + v0
        a.append(np.column_stack([(u - u0) * r2, (u - u0) * r2 * r2]))
        a.append(np.column_stack([(v - v0) * r2, (v - v0) * r2 * r2]))
        b.append(uv[:, 0] - u)
        b.append(uv[:, 1] - v)
    a, b = np.concatenate(a), np.concatenate(b)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    return sol if np.all(np.isfinite(sol)) else np.zeros(2)


def plane_homographies(points_plane, pixels):
    """Per-view `(H, conditioning)` from in-plane target coordinates to pixels."""
    out = [homography(xy, uv) for xy, uv in zip(points_plane, pixels, strict=True)]
    return [h for h, _ in out], [c for _, c in out]


__all__ = ["apply_homography", "extrinsics_from_homography", "intrinsics_from_homographies",
           "plane_homographies", "radial_from_views"]
