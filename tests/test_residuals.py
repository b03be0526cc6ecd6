import jax
import jax.numpy as jnp
import numpy as np
from conftest import random_frames

import diffpose as dp


def test_residuals_zero_at_truth_and_masks(body, tilted_geometry):
    truth, _, clean = random_frames(body, tilted_geometry, 3, 0.0)
    for i in range(3):
        r = dp.reprojection_residuals(truth[i], body, clean[i], tilted_geometry)
        d = dp.ray_residuals(truth[i], body, clean[i], tilted_geometry)
        assert r.shape == (8, 2) and d.shape == (8, 3)
        np.testing.assert_allclose(r, 0.0, atol=1e-8)
        np.testing.assert_allclose(d, 0.0, atol=1e-8)
    px = clean[0].copy()
    px[2] = np.nan
    mask = np.ones(8, bool)
    mask[5] = False
    moved = truth[0].retract(jnp.array([0, 0, 0, 1.0, 0, 0]))
    r = dp.reprojection_residuals(moved, body, px, tilted_geometry, mask=mask)
    d = dp.ray_residuals(moved, body, px, tilted_geometry, mask=mask)
    r, d = np.asarray(r), np.asarray(d)
    assert np.all(r[[2, 5]] == 0) and np.all(d[[2, 5]] == 0)
    assert np.all(np.isfinite(r)) and np.all(np.isfinite(d))


def test_ray_residual_is_perpendicular_distance(body, geometry):
    truth, _, clean = random_frames(body, geometry, 1, 0.0)
    shift = np.array([0.0, 0.0, 0.0, 0.7, -0.4, 5.0])
    moved = truth[0].retract(shift)
    d = np.asarray(dp.ray_residuals(moved, body, clean[0], geometry))
    origin, direction = dp.backproject(geometry, clean[0])
    p = np.asarray(moved.apply(body.markers_mm)) - np.asarray(origin)
    proj = np.sum(p * np.asarray(direction), -1, keepdims=True) * np.asarray(direction)
    np.testing.assert_allclose(d, p - proj, atol=1e-10)
    # thesis eq. 11: d_i = |P_i - (P_i)_p| is orthogonal to the line
    np.testing.assert_allclose(np.sum(d * np.asarray(direction), -1), 0.0, atol=1e-9)


def test_residuals_jit_vmap_grad(body, geometry):
    truth, noisy, _ = random_frames(body, geometry, 4, 0.3, seed=1)
    noisy[1, 3] = np.nan
    f = lambda p, px: dp.reprojection_residuals(p, body, px, geometry)  # noqa: E731
    np.testing.assert_allclose(jax.jit(f)(truth[0], noisy[0]), f(truth[0], noisy[0]))
    batched = jax.vmap(f)(truth, noisy)
    np.testing.assert_allclose(batched, np.stack([f(truth[i], noisy[i]) for i in range(4)]))
    g = jax.grad(lambda px: jnp.sum(f(truth[1], px) ** 2))(jnp.asarray(noisy[1]))
    assert np.all(np.isfinite(g)) and np.all(g[3] == 0)


def test_behind_source_residual_is_nan(body, geometry):
    pose = dp.Pose.from_rotvec(np.zeros(3), np.array([0.0, 0.0, -100.0]))
    px = np.full((8, 2), 500.0)
    r = dp.reprojection_residuals(pose, body, px, geometry)
    assert np.all(np.isnan(r))
