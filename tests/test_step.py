"""The tracking loop's per-frame registration step (`images/_step.py`): all bodies of a
synthetic frame refined in one call, against the truth and the public residuals (the
optimum of the least-squares cost), with padded bodies, unweighted (even NaN) pixels and too
few markers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_frames

import diffpose as dp
from diffpose.images._step import FrameSolver


@pytest.fixture
def scene(body, tilted_geometry):
    """Two bodies (8 and 5 beads) in one frame, their true poses and pixels."""
    rng = np.random.default_rng(9)
    small = dp.RigidBody(rng.uniform(-15, 15, (5, 3)), 0.5, name="small")
    truth_a, _, px_a = random_frames(body, tilted_geometry, 1, 0.0, seed=2)
    truth_b, _, px_b = random_frames(small, tilted_geometry, 1, 0.0, seed=3, depth=650.0)
    return small, (truth_a[0], truth_b[0]), (px_a[0], px_b[0])


def _pack(poses, pixels, nmax, weights=None):
    b = len(poses)
    quat = np.stack([np.asarray(p.quaternion_wxyz) for p in poses])
    trans = np.stack([np.asarray(p.translation_mm) for p in poses])
    px = np.zeros((b, nmax, 2))
    w = np.zeros((b, nmax))
    for i, p in enumerate(pixels):
        px[i, : len(p)] = p
        w[i, : len(p)] = 1.0
    return quat, trans, px, (w if weights is None else weights)


def _start(truth, seed):
    delta = np.random.default_rng(seed).normal(0, 1, 6) * np.array([0.03] * 3 + [2.0] * 3)
    return truth.retract(jnp.asarray(delta))


def test_recovers_both_bodies_from_a_warm_start(body, scene, tilted_geometry):
    small, truth, pixels = scene
    solver = FrameSolver([body.markers_mm, small.markers_mm], tilted_geometry, steps=8)
    assert solver.shape == (2, 8) and solver.num_markers == [8, 5]
    start = [_start(t, i) for i, t in enumerate(truth)]
    quat, trans, rot, world, cost, res = solver.solve(*_pack(start, pixels, 8))
    assert quat.shape == (2, 4) and trans.shape == (2, 3) and rot.shape == (2, 3, 3)
    assert world.shape == (2, 8, 3) and cost.shape == (2,) and res.shape == (2, 8)
    for i, (b, t) in enumerate(zip((body, small), truth)):
        fit = dp.Pose(quat[i], trans[i])
        err = np.asarray(t.local(fit))
        assert np.abs(err[:3]).max() < 1e-8 and np.abs(err[3:]).max() < 1e-6
        np.testing.assert_allclose(np.linalg.norm(quat[i]), 1.0, atol=1e-12)
        np.testing.assert_allclose(rot[i], fit.rotation_matrix(), atol=1e-12)
        np.testing.assert_allclose(rot[i] @ rot[i].T, np.eye(3), atol=1e-12)
        n = b.num_markers
        np.testing.assert_allclose(world[i, :n], fit.apply(b.markers_mm), atol=1e-9)
        assert cost[i] < 1e-12 and np.all(res[i, :n] < 1e-6)


def test_noisy_frame_is_the_least_squares_optimum(body, scene, tilted_geometry):
    small, truth, pixels = scene
    rng = np.random.default_rng(1)
    noisy = [p + rng.normal(0, 0.5, p.shape) for p in pixels]
    solver = FrameSolver([body.markers_mm, small.markers_mm], tilted_geometry, steps=10)
    start = [_start(t, 10 + i) for i, t in enumerate(truth)]
    quat, trans, _, _, cost, res = solver.solve(*_pack(start, noisy, 8))
    for i, b in enumerate((body, small)):
        fit = dp.Pose(quat[i], trans[i])
        # the least-squares optimum: the cost's gradient in the pose tangent vanishes
        fn = jax.jit(lambda d, b=b, i=i: dp.reprojection_residuals(
            fit.retract(d), b, noisy[i], tilted_geometry).reshape(-1))  # noqa: B023 (called in this iteration)
        jac = np.asarray(jax.jacfwd(fn)(jnp.zeros(6)))
        r = np.asarray(fn(jnp.zeros(6)))
        assert np.abs(jac.T @ r).max() < 1e-7 * np.abs(jac).max() * np.linalg.norm(r)
        r = r.reshape(-1, 2)
        np.testing.assert_allclose(cost[i], np.sum(r**2), rtol=1e-8)
        np.testing.assert_allclose(res[i, : b.num_markers], np.linalg.norm(r, axis=1),
                                   rtol=1e-8, atol=1e-12)
        assert cost[i] > 0


def test_unweighted_pixels_are_ignored_and_few_markers_give_inf(body, scene,
                                                                tilted_geometry):
    small, truth, pixels = scene
    solver = FrameSolver([body.markers_mm, small.markers_mm], tilted_geometry)
    start = [_start(t, 20 + i) for i, t in enumerate(truth)]
    quat, trans, px, w = _pack(start, pixels, 8)
    base = solver.solve(quat, trans, px, w)
    # an unweighted marker's pixel, even NaN or far off, changes nothing
    px2 = px.copy()
    px2[0, 2] = np.nan
    px2[1, 6] = 1e6  # in the padding of the small body
    w2 = w.copy()
    w2[0, 2] = 0.0
    dropped = solver.solve(quat, trans, px2, w2)
    assert all(np.all(np.isfinite(a)) for a in dropped[:5])
    px3 = px.copy()
    px3[0, 2] = -500.0
    np.testing.assert_allclose(solver.solve(quat, trans, px3, w2)[0], dropped[0], rtol=1e-12)
    # still exact on seven beads; the small body is untouched by the big one's change
    np.testing.assert_allclose(dropped[0][0], base[0][0], atol=1e-8)
    np.testing.assert_allclose(dropped[0][1], base[0][1], rtol=1e-12)
    # three weighted beads: no pose, cost inf; the other body is unaffected
    w4 = w.copy()
    w4[1, 3:] = 0.0
    few = solver.solve(quat, trans, px, w4)
    assert np.isinf(few[4][1]) and np.isfinite(few[4][0])
    np.testing.assert_allclose(few[0][0], base[0][0], rtol=1e-12)


def test_host_projection_matches_project(body, scene, tilted_geometry):
    small, truth, _ = scene
    solver = FrameSolver([body.markers_mm, small.markers_mm], tilted_geometry)
    points = np.asarray(truth[0].apply(body.markers_mm))
    px, depth = solver.project(points)
    np.testing.assert_allclose(px, dp.project(tilted_geometry, points), rtol=1e-12)
    source = np.asarray(tilted_geometry.source_mm)
    np.testing.assert_allclose(depth, (points - source) @ np.asarray(
        tilted_geometry.detector_normal), rtol=1e-12)
    # behind the focal spot: no projection
    behind = source - 100.0 * np.asarray(tilted_geometry.detector_normal)
    px_b, depth_b = solver.project(behind[None])
    assert np.all(np.isnan(px_b)) and depth_b[0] < 0
