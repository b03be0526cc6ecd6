"""The pinhole projection of an X-ray geometry, written once, with its analytic Jacobian.

An [`XrayGeometry`][diffpose.XrayGeometry] is a pinhole camera: with `frame` the `(3, 3)` matrix
whose rows are the detector's `u`, `v` and normal, `source` the focal spot, `pp` the principal
point and `f = SID / spacing` the focal lengths in pixels, a world point `p` has camera
coordinates `c = frame (p - source)` and lands on the pixel

$$ (u, v) = pp + f \\odot (c_x, c_y) / c_z . $$

Points with `c_z ≤ min_depth` (on or behind the source plane) have no projection: they come back
flagged, with finite placeholder values and gradients, so that solvers can use the kernel inside
`jit`.

Two forms of the same maths, like `diffpose.geometry.so3`:

- **component form** (`camera_entries`, `pinhole_entries`, `pinhole_gradient_entries`): tuples
  of arrays of any one shape, no stacking and no small reductions, what the solvers' unrolled
  per-frame kernel uses (XLA's CPU backend runs small contractions and reductions 5–20× slower
  than the same sums written elementwise; see `diffpose.estimate`);
- **array form** (`project_points`): `(…, 3)` points to `(…, 2)` pixels, built from the
  component form; [`project`][diffpose.project], [`project_with_depth`][diffpose.project_with_depth]
  and the calibration refinement use it.

Pixel `(0, 0)` is the centre of the top-left pixel; lengths in mm.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["camera_entries", "pinhole_entries", "pinhole_gradient_entries", "project_points"]


def camera_entries(frame, source, px, py, pz):
    """Camera coordinates `c = frame (p - source)` of points given by their world components
    `px, py, pz` (arrays of one shape): the tuple `(c_x, c_y, c_z)`."""
    d = (px - source[0], py - source[1], pz - source[2])
    return tuple(frame[k, 0] * d[0] + frame[k, 1] * d[1] + frame[k, 2] * d[2]
                 for k in range(3))


def pinhole_entries(c, pp, f, min_depth):
    """The pinhole map of camera coordinates `c = (c_x, c_y, c_z)`.

    Returns `(u, v, front, x, y, inv_z)`: the pixel coordinates, `front = c_z > min_depth`, the
    normalised coordinates `x = c_x / c_z`, `y = c_y / c_z` and `1 / c_z`. Where `front` is
    false `c_z` is replaced by 1 (finite values and gradients; the caller masks them)."""
    front = c[2] > min_depth
    inv_z = 1.0 / jnp.where(front, c[2], 1.0)
    x, y = c[0] * inv_z, c[1] * inv_z
    return pp[0] + f[0] * x, pp[1] + f[1] * y, front, x, y, inv_z


def pinhole_gradient_entries(frame, f, x, y, inv_z, scale=1.0):
    """Gradients of `u` and `v` with respect to the world point: `(du/dp, dv/dp)`, each a tuple
    of 3 arrays, `du/dp = f_u / c_z (F_0 - x F_2)`, `dv/dp = f_v / c_z (F_1 - y F_2)` with `F_k`
    the rows of `frame` (from `pinhole_entries`' `x, y, inv_z`), times `scale` (e.g. the
    residuals' weights, folded in here at no extra cost)."""
    su, sv = f[0] * inv_z * scale, f[1] * inv_z * scale
    gu = tuple(su * (frame[0, k] - x * frame[2, k]) for k in range(3))
    gv = tuple(sv * (frame[1, k] - y * frame[2, k]) for k in range(3))
    return gu, gv


def project_points(frame, source, pp, f, points, min_depth=1e-6):
    """Array form: `points (…, 3)` world mm → `(pixels (…, 2), depth (…,), valid (…,))`, the
    depth being `c_z` (along the detector normal) and `valid = depth > min_depth`; invalid
    points get finite placeholder pixels (see the module docstring)."""
    points = jnp.asarray(points)
    c = camera_entries(frame, source, points[..., 0], points[..., 1], points[..., 2])
    u, v, front, _, _, _ = pinhole_entries(c, pp, f, min_depth)
    return jnp.stack([u, v], axis=-1), c[2], front
