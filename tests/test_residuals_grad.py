"""Derivatives of `ray_residuals` and `reprojection_residuals` against central finite
differences (float64), with respect to the pose tangent, the markers, the measured pixels and
every array of the geometry; forward and reverse mode agree; masked and missing markers have
zero rows and zero gradients."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_frames

import diffpose as dp

GEOMETRY_FIELDS = ("source_mm", "detector_origin_mm", "detector_u", "detector_v",
                   "pixel_spacing_mm")


def _problem(body, geometry):
    truth, noisy, _ = random_frames(body, geometry, 1, 2.0, seed=4)
    px = np.array(noisy[0])
    px[6] = np.nan  # a marker not seen
    mask = np.ones(body.num_markers, bool)
    mask[1] = False  # a marker masked out
    # away from the truth, so that every residual and its derivatives are non-trivial
    pose = truth[0].retract(jnp.array([0.02, -0.01, 0.03, 1.5, -2.0, 4.0]))
    params = {"delta": jnp.zeros(6), "markers_mm": body.markers_mm,
              "pixels": jnp.asarray(px)}
    params.update({f: getattr(geometry, f) for f in GEOMETRY_FIELDS})
    return pose, params, mask


def _residual_fn(which, pose, body, geometry, mask):
    residual = {"ray": dp.ray_residuals, "reprojection": dp.reprojection_residuals}[which]

    def fn(p):
        geom = eqx.tree_at(lambda g: tuple(getattr(g, f) for f in GEOMETRY_FIELDS), geometry,
                           tuple(p[f] for f in GEOMETRY_FIELDS))
        b = eqx.tree_at(lambda b: b.markers_mm, body, p["markers_mm"])
        return residual(pose.retract(p["delta"]), b, p["pixels"], geom, mask=mask)

    return fn


def _central_difference(fn, params, name, eps):
    x = np.asarray(params[name], np.float64)
    out = np.zeros(np.shape(fn(params)) + x.shape)
    for idx in np.ndindex(x.shape):
        if not np.isfinite(x[idx]):
            out[(...,) + idx] = np.nan
            continue
        step = np.zeros_like(x)
        step[idx] = eps
        plus = fn({**params, name: jnp.asarray(x + step)})
        minus = fn({**params, name: jnp.asarray(x - step)})
        out[(...,) + idx] = (np.asarray(plus) - np.asarray(minus)) / (2 * eps)
    return out


# steps: relative to each argument's size (mm ~ 10³, pixels ~ 10², unit vectors ~ 1)
STEPS = {"delta": 1e-6, "markers_mm": 1e-5, "pixels": 1e-5, "source_mm": 1e-4,
         "detector_origin_mm": 1e-4, "detector_u": 1e-7, "detector_v": 1e-7,
         "pixel_spacing_mm": 1e-8}


@pytest.mark.parametrize("which", ["ray", "reprojection"])
def test_jacobians_match_central_differences(which, body, tilted_geometry):
    pose, params, mask = _problem(body, tilted_geometry)
    fn = jax.jit(_residual_fn(which, pose, body, tilted_geometry, mask))
    value = np.asarray(fn(params))
    hidden = [1, 6]
    assert np.all(value[hidden] == 0)
    assert np.all(np.isfinite(value)) and np.abs(value).min(axis=-1)[[0, 2, 3]].min() > 1e-3
    fwd = jax.jit(jax.jacfwd(fn))(params)
    rev = jax.jit(jax.jacrev(fn))(params)
    for name, eps in STEPS.items():
        jf, jr = np.asarray(fwd[name]), np.asarray(rev[name])
        assert np.all(np.isfinite(jf)), name  # NaN pixels never reach the arithmetic
        np.testing.assert_allclose(jf, jr, rtol=1e-10, atol=1e-12, err_msg=name)
        fd = _central_difference(fn, params, name, eps)
        ok = np.isfinite(fd)
        scale = np.abs(jf).max()
        assert scale > 0, name
        np.testing.assert_allclose(jf[ok], fd[ok], rtol=1e-5, atol=1e-7 * scale, err_msg=name)
        # rows of hidden markers do not depend on anything
        assert np.all(jf[hidden] == 0), name
    # a marker's residual depends on its own pixel and marker position only
    jp = np.asarray(fwd["pixels"])  # (n, k, n, 2)
    jm = np.asarray(fwd["markers_mm"])  # (n, k, n, 3)
    n = body.num_markers
    other = ~np.eye(n, dtype=bool)
    assert np.all(np.moveaxis(jp, 2, 1)[other] == 0)
    assert np.all(np.moveaxis(jm, 2, 1)[other] == 0)


def test_ray_residual_pose_derivative_by_hand(body, geometry):
    """An independent check of one direction: moving the body by `δt` along the projection
    line of a marker leaves that marker's ray residual unchanged; moving it across the line
    changes the residual by the perpendicular part of `δt`."""
    pose, params, _ = _problem(body, geometry)
    fn = _residual_fn("ray", pose, body, geometry, None)
    jac = np.asarray(jax.jit(jax.jacfwd(fn))(params)["delta"])  # (n, 3, 6)
    origin, direction = dp.backproject(geometry, params["pixels"])
    lines = np.asarray(direction)
    for i in (0, 3):
        along = np.concatenate([np.zeros(3), lines[i]])
        np.testing.assert_allclose(jac[i] @ along, 0.0, atol=1e-10)
        across = np.concatenate([np.zeros(3), np.cross(lines[i], [0.0, 0.0, 1.0])])
        proj = across[3:] - np.dot(across[3:], lines[i]) * lines[i]
        np.testing.assert_allclose(jac[i] @ across, proj, rtol=1e-10, atol=1e-12)
