"""Error budgets: the detector-axis Cramér–Rao SDs, their sweeps and the Monte Carlo check."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffpose as dp
from diffpose.analysis import (
    DOF_NAMES,
    ErrorBudget,
    at_depth,
    bead_subsets,
    detector_sd,
    error_budget,
    monte_carlo_sd,
    out_of_plane_sd,
    rotate_view,
)
from diffpose.plots import plot_error_budget


@pytest.fixture(scope="module")
def knee():
    seq = dp.simulate.knee_flexion_sequence(cycles=1, sigma_px=0.1)
    idx = np.linspace(0, seq.num_frames // 2, 6).astype(int)
    return seq.femur, seq.femur_pose[idx], seq.geometry


def _crlb_sd(body, poses, geometry, sigma):
    cov = dp.to_detector_frame(dp.crlb(body, poses, geometry, sigma), geometry)
    return np.sqrt(np.diagonal(np.asarray(cov), axis1=-2, axis2=-1))


def test_matches_crlb_on_detector_axes(knee, tilted_geometry, body):
    femur, poses, g = knee
    np.testing.assert_allclose(detector_sd(femur, poses, g, 0.1), _crlb_sd(femur, poses, g, 0.1),
                               rtol=1e-7)
    # A tilted detector with an off-axis source: the detector axes are not the world axes.
    centre = np.asarray(tilted_geometry.source_mm) + 700 * np.asarray(
        tilted_geometry.detector_normal)
    p = dp.Pose.from_rotvec(np.array([[0.3, -0.2, 0.1], [1.0, 0.5, -2.0]]),
                            centre + np.array([[5.0, -3.0, 10.0], [-8.0, 2.0, -15.0]]))
    np.testing.assert_allclose(detector_sd(body, p, tilted_geometry, 0.2),
                               _crlb_sd(body, p, tilted_geometry, 0.2), rtol=1e-7)
    assert DOF_NAMES[-1] == "t_out"
    np.testing.assert_allclose(out_of_plane_sd(body, p, tilted_geometry, 0.2),
                               detector_sd(body, p, tilted_geometry, 0.2)[:, 5])


def test_shapes_jit_vmap_and_linear_in_sigma(knee):
    femur, poses, g = knee
    sd = detector_sd(femur, poses, g, 0.1)
    assert sd.shape == (6, 6)
    assert detector_sd(femur, poses[0], g, 0.1).shape == (6,)
    batched = dp.Pose(poses.quaternion_wxyz.reshape(2, 3, 4), poses.translation_mm.reshape(2, 3, 3))
    np.testing.assert_allclose(detector_sd(femur.markers_mm, batched, g, 0.1).reshape(6, 6), sd)
    jitted = jax.jit(lambda m, p, s: detector_sd(m, p, g, s))(femur.markers_mm, poses, 0.1)
    np.testing.assert_allclose(jitted, sd, rtol=1e-12)
    looped = np.stack([detector_sd(femur, poses[i], g, 0.1) for i in range(6)])
    vmapped = jax.vmap(lambda p: detector_sd(femur, p, g, 0.1))(poses)
    np.testing.assert_allclose(vmapped, looped, rtol=1e-12)
    np.testing.assert_allclose(detector_sd(femur, poses, g, 0.3), 3 * sd, rtol=1e-12)


def test_float32_works(knee):
    femur, poses, g = knee
    p32 = dp.Pose(poses.quaternion_wxyz.astype(jnp.float32), poses.translation_mm.astype(
        jnp.float32))
    sd32 = detector_sd(femur.markers_mm.astype(jnp.float32), p32, g, 0.1)
    assert sd32.dtype == jnp.float32
    np.testing.assert_allclose(sd32, detector_sd(femur, poses, g, 0.1), rtol=2e-3)


def test_reference_point_equals_moving_the_body_origin(knee):
    # The translation SD of body point p equals the origin SD of the same body re-expressed
    # with its origin at p (markers - p, translation t + R p).
    femur, poses, g = knee
    ref = np.array([12.0, -30.0, 25.0])
    r = np.asarray(poses.rotation_matrix())
    moved = dp.Pose(poses.quaternion_wxyz, poses.translation_mm + r @ ref)
    a = detector_sd(femur, poses, g, 0.1, reference_mm=ref)
    b = detector_sd(femur.markers_mm - ref, moved, g, 0.1)
    np.testing.assert_allclose(a, b, rtol=1e-8)
    assert not np.allclose(a[:, 3:], detector_sd(femur, poses, g, 0.1)[:, 3:], rtol=1e-3)


def test_gradient_wrt_markers_matches_finite_differences(knee):
    femur, poses, g = knee
    f = lambda m: jnp.mean(out_of_plane_sd(m, poses, g, 0.1))  # noqa: E731
    x = np.asarray(femur.markers_mm)
    grad = np.asarray(jax.grad(f)(jnp.asarray(x)))
    assert np.all(np.isfinite(grad))
    h = 1e-4
    fd = np.zeros_like(x)
    for i in range(x.shape[0]):
        for j in range(3):
            e = np.zeros_like(x)
            e[i, j] = h
            fd[i, j] = (float(f(jnp.asarray(x + e))) - float(f(jnp.asarray(x - e)))) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9 * np.abs(fd).max())


def test_degenerate_layout_is_huge_not_nan(knee):
    _, poses, g = knee
    line = np.zeros((5, 3))
    line[:, 1] = np.arange(5) * 6.0
    sd = np.asarray(detector_sd(line, poses, g, 0.1))
    assert not np.any(np.isnan(sd))
    # The rotation about the line is not determined (the origin is on the line, so its
    # translation still is).
    assert np.all(np.max(sd[:, :3], axis=1) > 1e3)
    grad = jax.grad(lambda m: jnp.sum(out_of_plane_sd(m, poses, g, 0.1)))(jnp.asarray(line))
    assert not np.any(np.isnan(np.asarray(grad)))


@pytest.mark.parametrize("bad, match", [
    (dict(sigma_px=0.0), "sigma_px must be positive"),
    (dict(sigma_px=-1.0), "sigma_px must be positive"),
    (dict(sigma_px=None), "sigma_px is required"),
    (dict(markers=np.zeros((3, 3))), "at least 4 markers"),
    (dict(markers=np.zeros((5, 2))), r"shape \(n, 3\)"),
    (dict(reference_mm=np.zeros(2)), r"reference_mm must have shape \(3,\)"),
])
def test_bad_input(knee, bad, match):
    femur, poses, g = knee
    kw = dict(markers=femur, sigma_px=0.1, reference_mm=None)
    kw.update(bad)
    with pytest.raises(ValueError, match=match):
        detector_sd(kw["markers"], poses, g, kw["sigma_px"], reference_mm=kw["reference_mm"])


def test_bad_types(knee):
    femur, poses, g = knee
    with pytest.raises(TypeError, match="poses must be a diffpose.Pose"):
        detector_sd(femur, np.zeros((3, 7)), g, 0.1)
    with pytest.raises(TypeError, match="geometry must be a diffpose.XrayGeometry"):
        detector_sd(femur, poses, None, 0.1)
    with pytest.raises(TypeError, match="body must be a diffpose.RigidBody"):
        error_budget(femur.markers_mm, poses, g, 0.1)


def test_pose_helpers(knee):
    femur, poses, g = knee
    deep = at_depth(poses, g, 900.0)
    np.testing.assert_allclose(dp.depth_mm(g, deep.translation_mm), 900.0)
    np.testing.assert_allclose(deep.quaternion_wxyz, poses.quaternion_wxyz)
    turned = rotate_view(poses, g, np.pi / 2, "v")
    np.testing.assert_allclose(turned.translation_mm, poses.translation_mm)
    rel = np.asarray(turned.rotation_matrix() @ np.swapaxes(poses.rotation_matrix(), -1, -2))
    np.testing.assert_allclose(rel @ np.asarray(g.detector_v), np.broadcast_to(
        np.asarray(g.detector_v), (6, 3)), atol=1e-12)
    np.testing.assert_allclose(np.trace(rel, axis1=-2, axis2=-1), 1.0, atol=1e-12)  # 90°
    with pytest.raises(ValueError, match="view_axis"):
        rotate_view(poses, g, 0.1, "w")


def test_bead_subsets():
    all4 = bead_subsets(6, 4, 100)
    assert all4.shape == (15, 4)
    drawn = bead_subsets(8, 4, 10, seed=3)
    assert drawn.shape == (10, 4)
    assert len({tuple(r) for r in drawn}) == 10
    assert np.array_equal(drawn, bead_subsets(8, 4, 10, seed=3))


def test_error_budget_levers_and_the_eight_to_four_bead_finding(knee):
    femur, poses, g = knee
    b = error_budget(femur, poses, g, 0.1, bead_counts=[4, 6, 8], spreads=[0.5, 1.0, 2.0],
                     depths_mm=[600.0, 750.0, 900.0], view_angles_rad=[0.0, 0.5],
                     sigmas_px=[0.05, 0.1], subsets=10)
    assert isinstance(b, ErrorBudget) and b.num_markers == 8
    np.testing.assert_allclose(b.baseline, np.asarray(detector_sd(femur, poses, g, 0.1)).mean(0))
    counts = b["bead_count"]
    np.testing.assert_allclose(counts.sd[-1], b.baseline)  # all 8 beads: the body itself
    np.testing.assert_allclose(counts.sd_spread[-1], 0.0, atol=1e-15)
    # Thesis §3.3.3: 8 -> 4 beads costs out-of-plane translation the most.
    loss = counts.sd[0] - counts.sd[-1]
    assert loss[5] > 10 * max(loss[3], loss[4])
    assert np.all(counts.sd[0] > counts.sd[1]) and np.all(counts.sd[1] > counts.sd[2])
    assert np.all(np.diff(b["spread"].sd[:, 5]) < 0)  # wider layouts: better depth
    assert np.all(np.diff(b["depth_mm"].sd[:, 5]) > 0)  # farther from the source: worse
    np.testing.assert_allclose(b["depth_mm"].sd[1], b.baseline, rtol=1e-6)  # poses at ~750 mm
    np.testing.assert_allclose(b["spread"].sd[1], b.baseline, rtol=1e-12)
    np.testing.assert_allclose(b["view_rad"].sd[0], b.baseline, rtol=1e-12)
    np.testing.assert_allclose(b["sigma_px"].sd[0], b.baseline / 2, rtol=1e-12)
    np.testing.assert_allclose(counts.ratio()[-1], 1.0)
    table = counts.table()
    assert table.count("\n") == 4 and "t_out (µm)" in table


@pytest.mark.parametrize("kw, match", [
    (dict(bead_counts=[3]), r"integer in \[4, 8\]"),
    (dict(bead_counts=[9]), r"integer in \[4, 8\]"),
    (dict(bead_counts=[4.5]), r"integer in \[4, 8\]"),
    (dict(spreads=[0.0]), "spreads must be positive"),
    (dict(depths_mm=[]), "depths_mm must be a non-empty"),
    (dict(view_angles_rad=[np.nan]), "view_angles_rad must be finite"),
    (dict(subsets=0), "subsets must be a positive integer"),
    (dict(sigma_px=0.0), "sigma_px must be positive"),
])
def test_error_budget_bad_input(knee, kw, match):
    femur, poses, g = knee
    args = dict(sigma_px=0.1)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        error_budget(femur, poses, g, **args)


def test_error_budget_rejects_markers_behind_the_source(knee):
    femur, poses, g = knee
    with pytest.raises(ValueError, match="behind the source plane"):
        error_budget(femur, at_depth(poses, g, -100.0), g, 0.1)


@pytest.mark.slow
def test_monte_carlo_agrees_with_the_bound(knee):
    # 6 poses x 150 trials: the SE of the pooled RMSE is ~2.4%; allow 4 SE.
    femur, poses, g = knee
    mc = monte_carlo_sd(femur, poses, g, 0.1, trials=150, seed=7)
    assert mc.num_failed == 0 and mc.num_trials == 150
    bound = mc.bound.mean(0)
    np.testing.assert_allclose(bound, np.asarray(detector_sd(femur, poses, g, 0.1)).mean(0))
    assert np.all(np.abs(mc.rmse - bound) < 4 * mc.standard_error), (mc.rmse, bound)
    assert np.all(mc.standard_error < 0.04 * bound)
    # A point far from the origin: the reference-point errors follow their own bound.
    ref = np.array([0.0, 40.0, 60.0])
    mc_ref = monte_carlo_sd(femur, poses, g, 0.1, trials=150, seed=7, reference_mm=ref)
    b_ref = mc_ref.bound.mean(0)
    assert not np.allclose(b_ref[3:], bound[3:], rtol=0.05)
    assert np.all(np.abs(mc_ref.rmse - b_ref) < 4 * mc_ref.standard_error)


def test_monte_carlo_bad_input(knee):
    femur, poses, g = knee
    with pytest.raises(ValueError, match="trials must be an integer >= 2"):
        monte_carlo_sd(femur, poses, g, 0.1, trials=1)
    with pytest.raises(ValueError, match="sigma_px must be positive"):
        monte_carlo_sd(femur, poses, g, -0.1)


def test_plot_error_budget(knee, tmp_path):
    import matplotlib.pyplot as plt

    femur, poses, g = knee
    b = error_budget(femur, poses, g, 0.1, bead_counts=[4, 8], sigmas_px=[0.1, 0.2])
    path = tmp_path / "budget.png"
    fig = plot_error_budget(b, monte_carlo={"bead_count": ([8], b["bead_count"].sd[-1:])},
                            path=path)
    assert path.stat().st_size > 1000
    assert len(fig.axes) == 4  # two levers x (translations, rotations)
    plt.close(fig)
    with pytest.raises(ValueError, match="no sweeps"):
        plot_error_budget(error_budget(femur, poses, g, 0.1))
    with pytest.raises(TypeError, match="ErrorBudget"):
        plot_error_budget({})
