"""Pose series as six DOFs: `pose_dofs` and the host-side NumPy quaternion algebra under it.

The DOFs are on the detector axes (in-plane u, in-plane v, out-of-plane) with a geometry, or on
the world axes without one; `compare_poses` uses the same maths for its errors and values.
"""

from __future__ import annotations

import numpy as np

from ..geometry import Pose, XrayGeometry

__all__ = ["pose_dofs"]


def _pose_arrays(pose, name: str, fn: str):
    """(quaternion (T,4), translation (T,3)) float64 NumPy copies of a `(T,)` Pose."""
    if not isinstance(pose, Pose):
        raise TypeError(f"{fn}: {name} must be a diffpose Pose or PoseFit with one pose per "
                        f"frame; got {type(pose).__name__}.")
    if len(pose.batch_shape) != 1:
        raise ValueError(f"{fn}: {name} must be a batch of poses of shape (T,), one per frame; "
                         f"got batch shape {pose.batch_shape}.")
    q = np.array(pose.quaternion_wxyz, dtype=np.float64)
    t = np.array(pose.translation_mm, dtype=np.float64)
    return q, t


# Host-side quaternion algebra in NumPy (scalar-first, as `Pose.quaternion_wxyz`): the same
# maths as `geometry.so3`, kept here so that a comparison costs no JAX compilation per
# sequence length (the statistics are host-side anyway; tests check it against `Pose`).
def _qmul(a, b):
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def _qconj(q):
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _qrotvec(q):
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., :1] < 0, -q, q)
    w, xyz = q[..., 0], q[..., 1:]
    n = np.linalg.norm(xyz, axis=-1)
    small = n < 1e-8
    n_safe = np.where(small, 1.0, n)
    w_safe = np.where(small, w, 1.0)
    factor = np.where(small, 2.0 / w_safe - (2.0 / 3.0) * n**2 / w_safe**3,
                      2.0 * np.arctan2(n_safe, w) / n_safe)
    return factor[..., None] * xyz


def _rotmat(q) -> np.ndarray:
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _rotvec_between(q_a, q_b) -> np.ndarray:
    """World-frame rotation vectors `log(R_a R_bᵀ)` (the `Pose.retract` increment from b
    to a)."""
    return _qrotvec(_qmul(q_a, _qconj(q_b)))


def pose_dofs(pose: Pose, geometry: XrayGeometry | None = None, *, origin: Pose | None = None
              ) -> np.ndarray:
    """Six DOFs `(T, 6)` of a pose series, for plotting and for comparing series.

    Order `(rotation about a, b, c, translation along a, b, c)` with the axes `a, b, c`:

    - with a `geometry`: the detector axes (in-plane u, in-plane v, out-of-plane = the
      detector normal). Translations are the body origin's position relative to the focal
      spot (so the out-of-plane value is its depth), mm; rotations are the world-frame
      rotation vector of `R R₀ᵀ` (the rotation since `origin`) on those axes, radians.
    - `geometry=None`: the world axes, with the translation itself.

    `origin` is the pose the rotations are measured from (default: the first frame whose pose
    is finite). Values depend only on the geometry and the poses, not on the choice of world
    frame. NaN poses give NaN rows.
    """
    fn = "pose_dofs"
    q, t = _pose_arrays(pose, "pose", fn)
    ok = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(t), axis=1)
    if origin is None:
        if not np.any(ok):
            return np.full((q.shape[0], 6), np.nan)
        q0 = q[np.argmax(ok)]
    else:
        if not isinstance(origin, Pose) or origin.batch_shape != ():
            raise TypeError(f"{fn}: origin must be a single (unbatched) Pose.")
        q0 = np.array(origin.quaternion_wxyz, dtype=np.float64)
    return _dofs(q, t, ok, q0, geometry)


def _dofs(q, t, ok, q0, geometry):
    qs = np.where(ok[:, None], q, np.array([1.0, 0, 0, 0]))
    rot = _rotvec_between(qs, np.broadcast_to(q0, qs.shape))
    if geometry is None:
        out = np.concatenate([rot, t], axis=1)
    else:
        f = np.asarray(geometry.detector_frame(), dtype=np.float64)
        src = np.asarray(geometry.source_mm, dtype=np.float64)
        out = np.concatenate([rot @ f.T, (t - src) @ f.T], axis=1)
    out[~ok] = np.nan
    return out
