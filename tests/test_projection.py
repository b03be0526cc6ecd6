"""`diffpose.geometry.projection`, the one pinhole kernel: its component and array forms agree
with each other, with `project` and with finite differences; the package's other projections
(the solvers' kernel, the calibration refinement, the renderer's NumPy twin, the tracker's
host-side projection) use it or are checked against it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffpose as dp
from diffpose.estimate import Camera, linearise
from diffpose.estimate._camera import retracted_residuals
from diffpose.geometry.projection import (
    camera_entries,
    pinhole_entries,
    pinhole_gradient_entries,
    project_points,
)


def _points(g, n=40, seed=0):
    rng = np.random.default_rng(seed)
    return (np.asarray(g.source_mm) + rng.uniform(-60, 60, (n, 3))
            + rng.uniform(300, 900, (n, 1)) * np.asarray(g.detector_normal))


def _parts(g):
    return g.detector_frame(), g.source_mm, g.principal_point_px, g.focal_length_px()


def test_array_form_is_project_and_the_pinhole_formula(tilted_geometry):
    g = tilted_geometry
    p = _points(g)
    uv, depth, valid = project_points(*_parts(g), p)
    assert uv.shape == (40, 2) and depth.shape == (40,) and bool(jnp.all(valid))
    np.testing.assert_allclose(uv, dp.project(g, p), rtol=0, atol=1e-10)
    np.testing.assert_allclose(depth, dp.depth_mm(g, p), rtol=1e-12)
    # the formula written out with the detector axes
    d = p - np.asarray(g.source_mm)
    fr = np.asarray(g.detector_frame())
    c = d @ fr.T
    want = np.asarray(g.principal_point_px) + np.asarray(g.focal_length_px()) * c[:, :2] / c[:, 2:]
    np.testing.assert_allclose(uv, want, atol=1e-9)
    # any batch shape; NumPy, JAX and read-only inputs alike
    ro = p.reshape(4, 10, 3).copy()
    ro.setflags(write=False)
    for arr in (ro, jnp.asarray(ro)):
        np.testing.assert_allclose(project_points(*_parts(g), arr)[0], uv.reshape(4, 10, 2),
                                   atol=1e-12)


def test_behind_the_source_is_flagged_with_finite_values_and_gradients(geometry):
    p = jnp.array([[0.0, 0.0, -10.0], [0.0, 0.0, 0.0], [1.0, 2.0, 600.0]])
    uv, depth, valid = project_points(*_parts(geometry), p)
    assert valid.tolist() == [False, False, True]
    assert bool(jnp.all(jnp.isfinite(uv)))
    grad = jax.grad(lambda q: jnp.sum(project_points(*_parts(geometry), q)[0]))(p)
    assert bool(jnp.all(jnp.isfinite(grad)))


def test_gradient_entries_match_autodiff(tilted_geometry):
    g = tilted_geometry
    p = jnp.asarray(_points(g, 12, seed=3))
    fr, s, pp, f = _parts(g)
    c = camera_entries(fr, s, p[:, 0], p[:, 1], p[:, 2])
    _, _, _, x, y, iz = pinhole_entries(c, pp, f, 1e-6)
    w = jnp.linspace(0.5, 2.0, 12)
    gu, gv = pinhole_gradient_entries(fr, f, x, y, iz, w)
    jac = jax.vmap(jax.jacfwd(lambda q: project_points(fr, s, pp, f, q)[0]))(p)  # (n, 2, 3)
    np.testing.assert_allclose(jnp.stack(gu, -1), w[:, None] * jac[:, 0], rtol=1e-10)
    np.testing.assert_allclose(jnp.stack(gv, -1), w[:, None] * jac[:, 1], rtol=1e-10)


def test_solver_kernel_is_the_projection(tilted_geometry):
    """`linearise`'s residuals are `project - pixels` (weighted) and its Jacobian rows are the
    derivatives along `Pose.retract`."""
    g = tilted_geometry
    body = dp.RigidBody(np.random.default_rng(1).uniform(-30, 30, (6, 3)))
    pose = dp.Pose.from_rotvec(jnp.array([0.2, -0.1, 0.3]),
                               jnp.asarray(g.source_mm) + 700.0 * g.detector_normal)
    pixels = jnp.asarray(np.random.default_rng(2).uniform(0, 700, (6, 2)))
    w = jnp.linspace(0.5, 1.5, 6)
    lin = linearise(pose, body.markers_mm, pixels, w, Camera.from_geometry(g))
    want = (dp.project(g, pose.apply(body.markers_mm)) - pixels) * w[:, None]
    np.testing.assert_allclose(lin.residuals(), want, atol=1e-9)

    def res(delta):
        return (dp.project(g, pose.retract(delta).apply(body.markers_mm)) - pixels) * w[:, None]

    jac = jax.jacfwd(res)(jnp.zeros(6))  # (6, 2, 6)
    np.testing.assert_allclose(jnp.stack(lin.ju, -1), jac[:, 0], rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(jnp.stack(lin.jv, -1), jac[:, 1], rtol=1e-7, atol=1e-9)


def test_retracted_residuals_derivatives_are_autodiffs(tilted_geometry):
    """`retracted_residuals` (both solvers' residual) has a hand-written JVP: along `y` it is
    the analytic Jacobian through the left Jacobian of the rotation increment, along its
    arguments (pixels, markers, geometry) ordinary autodiff. Both, and the second derivatives
    that implicit differentiation uses, equal autodiff of the plain formula, at an increment
    far from zero."""
    g = tilted_geometry
    rng = np.random.default_rng(4)
    markers = jnp.asarray(rng.uniform(-30, 30, (6, 3)))
    start = dp.Pose.from_rotvec(jnp.array([0.2, -0.1, 0.3]),
                                jnp.asarray(g.source_mm) + 700.0 * g.detector_normal)
    pixels = jnp.asarray(rng.uniform(0, 700, (6, 2)))
    w = jnp.linspace(0.5, 1.5, 6)
    cam = Camera.from_geometry(g)
    y = jnp.array([0.3, -0.2, 0.25, 2.0, -1.0, 3.0])

    def plain(y, px, mk):
        return (dp.project(g, start.retract(y).apply(mk)) - px) * w[:, None]

    def custom(y, px, mk):
        return retracted_residuals(y, (start, mk, px, w, cam))

    # every derivative of both functions in one compiled call (eagerly, op by op, this test
    # took ~30 s)
    def cost(fn):
        return lambda y, px: 0.5 * jnp.sum(fn(y, px, markers) ** 2)

    @jax.jit
    def derivatives(y, px, mk):
        out = []
        for fn in (custom, plain):
            out.append([fn(y, px, mk)]
                       + [jax.jacfwd(fn, arg)(y, px, mk) for arg in range(3)]
                       + [jax.jacrev(fn, arg)(y, px, mk) for arg in range(3)]
                       + [jax.hessian(cost(fn))(y, px), jax.jacfwd(jax.grad(cost(fn)), 1)(y, px)])
        return out

    got, want = derivatives(y, pixels, markers)
    np.testing.assert_allclose(got[0], want[0], atol=1e-9)
    for g_, w_ in zip(got[1:7], want[1:7], strict=True):  # first derivatives
        np.testing.assert_allclose(g_, w_, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(got[7], want[7], rtol=1e-6, atol=1e-6)  # Hessian along y
    np.testing.assert_allclose(got[8], want[8], rtol=1e-7, atol=1e-9)  # d(gradient)/d(pixels)


@pytest.mark.parametrize("shape", [(7, 3), (2, 5, 3)])
def test_renderer_numpy_twin_is_the_projection(tilted_geometry, shape):
    from diffpose.simulate._anatomy import project_np
    from diffpose.simulate._scene import _geometry_np

    g = tilted_geometry
    p = _points(g, int(np.prod(shape[:-1])), seed=5).reshape(shape)
    uv, z = project_np(_geometry_np(g), p)
    ref_uv, ref_z, _ = project_points(*_parts(g), p)
    np.testing.assert_allclose(uv, ref_uv, atol=1e-9)
    np.testing.assert_allclose(z, ref_z, rtol=1e-12)


def test_tracker_host_projection_is_the_projection(tilted_geometry):
    from diffpose.images._step import FrameSolver

    g = tilted_geometry
    p = _points(g, 9, seed=6)
    p[0] = np.asarray(g.source_mm) - 5.0 * np.asarray(g.detector_normal)  # behind the source
    solver = FrameSolver([np.random.default_rng(0).normal(size=(4, 3))], g)
    px, z = solver.project(p)
    ref_uv, ref_z, valid = project_points(*_parts(g), p)
    assert np.all(np.isnan(px[0])) and not bool(valid[0])
    np.testing.assert_allclose(px[1:], ref_uv[1:], atol=1e-9)
    np.testing.assert_allclose(z, ref_z, rtol=1e-12)
