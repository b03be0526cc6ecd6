"""`track`'s argument checks (bodies, initial positions, frame times), reading one frame of any
supported frame source, and the host-side rotation helpers of the loop's per-frame
decisions."""

from __future__ import annotations

import math
import warnings
from typing import Mapping

import numpy as np

from ..geometry import RigidBody
from ._track_result import InitialPositionWarning

# --------------------------------------------------------------------------------------------


def _check_bodies(bodies) -> dict:
    if isinstance(bodies, RigidBody):
        bodies = [bodies]
    if isinstance(bodies, Mapping):
        items = list(bodies.items())
    else:
        items = [(b.name, b) for b in bodies]
    if not items:
        raise ValueError("track: no bodies given.")
    out = {}
    for name, b in items:
        if not isinstance(b, RigidBody):
            raise TypeError(f"track: bodies must be RigidBody objects; got {type(b).__name__}.")
        if not name:
            raise ValueError("track: every body needs a name (RigidBody(..., name='femur') or "
                             "a dict {name: body}).")
        if name in out:
            raise ValueError(f"track: two bodies are named {name!r}.")
        out[name] = b
    return out


def _check_initial(initial_px, bodies: dict) -> dict:
    if not isinstance(initial_px, Mapping):
        if len(bodies) == 1:
            initial_px = {next(iter(bodies)): initial_px}
        else:
            raise TypeError("track: initial_px must map each body name to its (n, 2) first-"
                            "frame bead positions.")
    out = {}
    for name, body in bodies.items():
        if name not in initial_px:
            raise ValueError(f"track: no initial bead positions for body {name!r} (have: "
                             f"{sorted(initial_px)}).")
        px = np.asarray(initial_px[name], dtype=np.float64)
        n = body.markers_mm.shape[0]
        if px.ndim != 2 or px.shape[1] != 2:
            raise ValueError(f"track: initial_px[{name!r}] must have shape ({n}, 2); got "
                             f"{px.shape}.")
        if px.shape[0] != n:
            raise ValueError(f"track: body {name!r} has {n} markers but {px.shape[0]} initial "
                             f"positions were given; give one row per marker in the body's "
                             f"order, NaN for a bead not visible in the first frame.")
        if np.count_nonzero(np.all(np.isfinite(px), axis=1)) < 4:
            raise ValueError(f"track: body {name!r}: at least 4 initial bead positions are "
                             f"needed; got {np.count_nonzero(np.all(np.isfinite(px), axis=1))}.")
        out[name] = px
    extra = set(initial_px) - set(bodies)
    if extra:
        raise ValueError(f"track: initial_px names unknown bodies: {sorted(extra)}.")
    return out


def _check_clicks_in_image(initial: dict, shape) -> tuple[dict, dict]:
    """Initial positions against the first frame: a position outside the image (or only
    half given, or infinite) is a typo, not a bead. Such positions are ignored with an
    `InitialPositionWarning` naming the body and bead (the bead is then searched for where
    the other beads' pose puts it); fewer than 4 usable ones is an error naming them.
    Returns the cleaned positions and, per body, the beads to search for."""
    rows, cols = shape
    out, wanted = {}, {}
    for name, px in initial.items():
        px = px.copy()
        given = ~np.all(np.isnan(px), axis=1)
        bad = []
        for i in np.nonzero(given)[0]:
            u, v = px[i]
            if not (np.isfinite(u) and np.isfinite(v)):
                bad.append((i, "not finite"))
            elif not (-0.5 <= u <= cols - 0.5 and -0.5 <= v <= rows - 0.5):
                bad.append((i, f"outside the {cols} × {rows} (columns × rows) image"))
        for i, why in bad:
            warnings.warn(f"track: body {name!r}: the initial position of bead {i} "
                          f"({px[i, 0]:.6g}, {px[i, 1]:.6g}) is {why}; it is ignored and the "
                          f"bead is searched for where the other beads' pose puts it.",
                          InitialPositionWarning, stacklevel=3)
            px[i] = np.nan
        usable = int(np.count_nonzero(np.all(np.isfinite(px), axis=1)))
        if usable < 4:
            named = ", ".join(f"bead {i} ({why})" for i, why in bad)
            raise ValueError(f"track: body {name!r}: at least 4 initial bead positions inside "
                             f"the first frame are needed; got {usable}"
                             f"{' (unusable: ' + named + ')' if named else ''}.")
        out[name] = px
        wanted[name] = given
    return out, wanted


def _frame_times(times_s, fps, num):
    if times_s is not None and fps is not None:
        raise ValueError("track: give times_s or fps, not both.")
    if fps is not None:
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"track: fps must be positive; got {fps!r}.")
        return np.arange(num) / float(fps)
    if times_s is None:
        return None
    t = np.asarray(times_s, dtype=np.float64)
    if t.shape != (num,):
        raise ValueError(f"track: times_s must have shape ({num},); got {t.shape}.")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise ValueError("track: times_s must be finite and strictly increasing.")
    return t


def _read_frame(frames, i, shape):
    """Frame `i` as a 2D numeric array, or None with the reason it is unusable."""
    try:
        img = np.asarray(frames[i])
    except Exception as exc:  # a lazy reader's decode error: report it, keep going
        return None, f"unreadable: {exc}"
    if img.ndim != 2:
        return None, f"shape {img.shape} is not 2D"
    if shape is not None and img.shape != shape:
        return None, f"shape {img.shape} differs from the first frame's {shape}"
    if img.dtype == bool or not (np.issubdtype(img.dtype, np.integer)
                                 or np.issubdtype(img.dtype, np.floating)):
        return None, f"dtype {img.dtype} is not numeric"
    lo, hi = img.min(), img.max()
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return None, "contains NaN or inf"
    if lo == hi:
        return None, "blank or saturated (constant)"
    return img, ""


# Host-side rotation helpers for the per-frame decisions of the tracking loop (one 3 × 3 at a
# time in Python): the same maths as `geometry.so3`, in NumPy because an eager JAX call costs
# tens of microseconds of dispatch per operation, more than the arithmetic itself.
def _quat_from_matrix(r):
    """Unit quaternion (w, x, y, z) of a rotation matrix (NumPy, Shepperd's method)."""
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 1e-300))
        q = [0.0] * 4
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def _matrix_from_quat(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _rotation_about(axis, angle):
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def _angle_deg(r1, r0):
    c = (np.trace(r1 @ r0.T) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))

