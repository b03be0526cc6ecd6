"""Nonlinear refinement of a single-view geometry on the reprojection of known 3D targets.

Used by `calibrate_cage` (one radiograph of the cage) and, for its parameter vector, by the
joint refinement (`_joint.py`); the multi-view refinement with distortion,
`refine_calibration`, is `_multiview.py`.

Parameters (thesis §1.3.3: perspective centre, principal point, principal distance, plus the
detector's orientation), as increments about a reference geometry:

| index | name | meaning |
| --- | --- | --- |
| 0–2 | `source_{x,y,z}_mm` | focal spot, world frame, mm |
| 3–5 | `rotation_{x,y,z}_rad` | detector axes turned about the focal spot (below) |
| 6–7 | `principal_point_{u,v}_px` | foot of the perpendicular from the source, pixels |
| 8 | `sid_mm` | source-to-image distance, mm |
| 9 | `pixel_spacing_v_mm` | only with `free=("aspect",)`: `dv`, with `du` held fixed |

The rotation is a world-frame rotation vector `δω` applied to the detector axes:
`[û v̂ n̂] ← exp(δω) [û v̂ n̂]`, with the source, principal point and SID held, so the detector
plane turns about the focal spot.

This is a zero-skew pinhole with 9 parameters (10 with the aspect): every one is identified by
a non-coplanar target, and the gauge that remains (SID and both pixel spacings scaled
together leave every projection unchanged) is removed by holding `du` fixed.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ..geometry import XrayGeometry
from ..geometry.projection import project_points
from ..geometry.so3 import matrix_from_rotvec

BASE_NAMES = ("source_x_mm", "source_y_mm", "source_z_mm", "rotation_x_rad", "rotation_y_rad",
              "rotation_z_rad", "principal_point_u_px", "principal_point_v_px", "sid_mm")
ASPECT_NAME = "pixel_spacing_v_mm"
FREE_OPTIONS = ("aspect",)


def parameter_names(free_aspect: bool) -> tuple[str, ...]:
    return BASE_NAMES + ((ASPECT_NAME,) if free_aspect else ())


class Reference(eqx.Module):
    """The geometry increments are taken about: source, world-from-detector rotation (columns
    û, v̂, n̂), principal point, SID, pixel spacing."""

    source: jnp.ndarray
    rotation: jnp.ndarray
    principal_point: jnp.ndarray
    sid: jnp.ndarray
    spacing: jnp.ndarray

    @classmethod
    def from_geometry(cls, g: XrayGeometry, dtype) -> Reference:
        rot = jnp.stack([g.detector_u, g.detector_v, g.detector_normal], axis=1)
        return cls(*(jnp.asarray(a, dtype) for a in (g.source_mm, rot, g.principal_point_px,
                                                     g.sid_mm, g.pixel_spacing_mm)))


def unpack(theta, ref: Reference, free_aspect: bool):
    source = ref.source + theta[0:3]
    rotation = matrix_from_rotvec(theta[3:6]) @ ref.rotation
    pp = ref.principal_point + theta[6:8]
    sid = ref.sid + theta[8]
    spacing = ref.spacing
    if free_aspect:
        spacing = jnp.stack([spacing[0], spacing[1] + theta[9]])
    return source, rotation, pp, sid, spacing


def project_theta(theta, ref: Reference, points, free_aspect: bool):
    """Pixels `(N,2)` of `points (N,3)` and their validity (in front of the source)."""
    source, rotation, pp, sid, spacing = unpack(theta, ref, free_aspect)
    # the rotation's columns are the detector axes: the projection's frame is its transpose
    uv, _, valid = project_points(rotation.T, source, pp, sid / spacing, points, 1e-6)
    return uv, valid


def _residuals(y, args):
    ref, points, pixels, weights, scale, free_aspect = args
    uv, _ = project_theta(y * scale, ref, points, free_aspect)
    return ((uv - pixels) * weights[:, None]).reshape(-1)


def _jacobian(ref, points, pixels, weights, free_aspect):
    p = len(parameter_names(free_aspect))
    args = (ref, points, pixels, weights, jnp.ones(p, points.dtype), free_aspect)
    y0 = jnp.zeros(p, points.dtype)
    return _residuals(y0, args), jax.jacfwd(_residuals)(y0, args)


@eqx.filter_jit
def _solve(ref, points, pixels, weights, free_aspect, solver, max_steps):
    _, jac = _jacobian(ref, points, pixels, weights, free_aspect)
    # Jacobi scaling: each scaled parameter moves the residual vector by about 1 px, so that
    # the solver's identity damping and its y-tolerance treat mm, radians and pixels alike.
    norms = jnp.sqrt(jnp.sum(jac**2, axis=0))
    scale = jnp.where(norms > 0, 1.0 / norms, 1.0)
    y0 = jnp.zeros(scale.shape, points.dtype)
    sol = optx.least_squares(_residuals, solver, y0,
                             args=(ref, points, pixels, weights, scale, free_aspect),
                             max_steps=max_steps, throw=False)
    theta = sol.value * scale
    _, valid = project_theta(theta, ref, points, free_aspect)
    ok = sol.result == optx.RESULTS.successful
    return theta, ok, sol.stats["num_steps"], jnp.all(valid | (weights == 0))


@eqx.filter_jit
def _linearise(ref, points, pixels, weights, free_aspect):
    res, jac = _jacobian(ref, points, pixels, weights, free_aspect)
    uv, valid = project_theta(jnp.zeros(jac.shape[1], points.dtype), ref, points, free_aspect)
    return res, jac, uv, valid


def default_solver(dtype) -> optx.LevenbergMarquardt:
    tol = 1e-12 if dtype == jnp.float64 else 1e-6
    return optx.LevenbergMarquardt(rtol=tol, atol=tol)


def geometry_from_theta(theta, ref: Reference, free_aspect: bool, shape) -> XrayGeometry:
    source, rotation, pp, sid, spacing = (np.asarray(a, np.float64) for a in
                                          unpack(jnp.asarray(theta), ref, free_aspect))
    u, v, n = rotation.T
    origin = source + sid * n - pp[0] * spacing[0] * u - pp[1] * spacing[1] * v
    dtype = ref.source.dtype
    return XrayGeometry(*(jnp.asarray(a, dtype) for a in (source, origin, u, v, spacing)),
                        shape=shape)


class RefineResult(eqx.Module):
    geometry: XrayGeometry
    predicted_px: np.ndarray
    residuals_px: np.ndarray
    jacobian: np.ndarray
    converged: bool
    num_steps: int
    in_front: bool


def refine(geometry: XrayGeometry, points, pixels, weights, *, free_aspect: bool, solver=None,
           max_steps: int = 256) -> RefineResult:
    """Refine `geometry` on the reprojection of `points (N,3)` observed at `pixels (N,2)`.

    `weights (N,)` are 1 for markers used and 0 for the others (their pixels must still be
    finite). One jitted optimistix least-squares solve, then a linearisation about the result
    (so the Jacobian, and the covariance built from it, is in the tangent at the estimate).
    """
    dtype = jnp.result_type(float)
    ref = Reference.from_geometry(geometry, dtype)
    pts = jnp.asarray(points, dtype)
    px = jnp.asarray(pixels, dtype)
    w = jnp.asarray(weights, dtype)
    solver = default_solver(dtype) if solver is None else solver
    theta, ok, steps, in_front = _solve(ref, pts, px, w, free_aspect, solver, max_steps)
    refined = geometry_from_theta(theta, ref, free_aspect, geometry.shape)
    ref2 = Reference.from_geometry(refined, dtype)
    res, jac, uv, valid = _linearise(ref2, pts, px, w, free_aspect)
    return RefineResult(refined, np.asarray(uv, np.float64),
                        np.asarray(res, np.float64).reshape(-1, 2), np.asarray(jac, np.float64),
                        bool(ok), int(steps), bool(in_front) and bool(np.all(
                            np.asarray(valid) | (np.asarray(weights) == 0))))
