"""compare_poses, error_statistics, check_lag, their plots and `diffpose compare`."""

import argparse
import csv
import os

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_frames
from scipy import stats

import diffpose as dp
from diffpose._cli_compare import add_compare_parser, run_compare
from diffpose.analysis import check_lag, compare_poses, error_statistics, pose_dofs
from diffpose.plots import plot_comparison, plot_kinematics, plot_pose_uncertainty


def _readonly(a):
    a = np.array(a)
    a.setflags(write=False)
    return a


def _motion(T, rate=250.0, lag_frames=0.0, depth=700.0):
    """A chewing-like reference motion: several Hz, world-from-body rotvec and translation."""
    t = (np.arange(T) - lag_frames) / rate
    rv = np.stack([0.25 * np.sin(2 * np.pi * 3.0 * t), 0.08 * np.cos(2 * np.pi * 2.1 * t),
                   0.12 * np.sin(2 * np.pi * 4.3 * t + 0.4)], axis=1)
    tr = np.stack([8 * np.sin(2 * np.pi * 3.0 * t + 0.3), 5 * np.cos(2 * np.pi * 2.5 * t),
                   depth + 4 * np.sin(2 * np.pi * 1.7 * t)], axis=1)
    return rv, tr


_COV_SCALE = (2e-3, 2e-3, 1e-3, 0.05, 0.05, 0.8)


def _random_cov(rng, T, scale=_COV_SCALE):
    scale = np.asarray(scale)
    a = rng.normal(size=(T, 6, 6)) * 0.3 + np.eye(6)
    c = np.einsum("tij,tkj->tik", a, a)
    return c * np.outer(scale, scale)


# --- error_statistics: hand-computed values ----------------------------------------------------
def test_error_statistics_against_numpy():
    rng = np.random.default_rng(1)
    e = rng.normal([0.01, -0.3], [0.1, 2.0], size=(60, 2))
    e[5, 1] = np.nan  # skipped in that column only
    s = error_statistics(e, names=("a", "b"))
    for j in range(2):
        x = e[:, j][np.isfinite(e[:, j])]
        n = x.size
        m, sd = x.mean(), x.std(ddof=1)
        t = stats.t.ppf(0.975, n - 1)
        assert s.n[j] == n
        np.testing.assert_allclose(s.bias[j], m, rtol=1e-12)
        np.testing.assert_allclose(s.sd[j], sd, rtol=1e-12)
        np.testing.assert_allclose(s.rms[j], np.sqrt(np.mean(x**2)), rtol=1e-12)
        np.testing.assert_allclose(s.mae[j], np.mean(np.abs(x)), rtol=1e-12)
        np.testing.assert_allclose(s.pi_half_width[j], t * sd, rtol=1e-12)
        np.testing.assert_allclose(s.pi_low[j], m - t * sd * np.sqrt(1 + 1 / n), rtol=1e-12)
        np.testing.assert_allclose(s.pi_high[j], m + t * sd * np.sqrt(1 + 1 / n), rtol=1e-12)
        np.testing.assert_allclose(s.loa_low[j], m - 1.959963984540054 * sd, rtol=1e-12)
        np.testing.assert_allclose(s.loa_high[j], m + 1.959963984540054 * sd, rtol=1e-12)
        np.testing.assert_allclose(s.bias_high[j] - s.bias_low[j], 2 * t * sd / np.sqrt(n),
                                   rtol=1e-12)
        np.testing.assert_allclose(s.bias_p[j], stats.ttest_1samp(x, 0.0).pvalue, rtol=1e-10)
    assert s.row("b")["n"] == 59


def test_thesis_t_constants():
    # Table 3-1: 60 relative motions, "95% PI (2.001 SD)"; Table 3-2: > 1000 DOF, 1.96 SD.
    rng = np.random.default_rng(0)
    s60 = error_statistics(rng.normal(size=60))
    assert round(float(s60.t_quantile[0]), 3) == 2.001
    s1200 = error_statistics(rng.normal(size=1201))
    assert round(float(s1200.t_quantile[0]), 2) == 1.96
    # Table 3-1's t_z column: SD 224.5 µm → PI 449.1 µm (2.001 × SD, to the table's rounding).
    x = rng.normal(size=60)
    x = (x - x.mean()) / x.std(ddof=1) * 224.5 - 13.2
    s = error_statistics(x)
    assert abs(s.pi_half_width[0] - 449.1) < 0.2
    np.testing.assert_allclose([s.bias[0], s.sd[0]], [-13.2, 224.5], rtol=1e-12)


def test_normality_test_tells_normal_from_skewed():
    rng = np.random.default_rng(3)
    normal = error_statistics(rng.normal(size=(500, 4)))
    assert np.all(normal.normality_p > 0.01)
    skewed = error_statistics(rng.exponential(size=(500, 2)))
    assert np.all(skewed.normality_p < 0.01)
    const = error_statistics(np.zeros((10, 1)))
    assert np.isnan(const.normality_p[0]) and const.sd[0] == 0 and const.bias_p[0] == 1.0


@pytest.mark.slow
def test_normality_test_size_monte_carlo():
    # Under normality the p-value is uniform: P(p < 0.05) ≈ 0.05. 400 samples: SE 0.011.
    rng = np.random.default_rng(11)
    p = error_statistics(rng.normal(size=(80, 400))).normality_p
    assert abs(np.mean(p < 0.05) - 0.05) < 0.035


# --- compare_poses: known errors -----------------------------------------------------------------
def test_known_errors_on_detector_and_body_axes(tilted_geometry):
    g = tilted_geometry
    rng = np.random.default_rng(5)
    T = 200
    rv, tr = _motion(T)
    ref = dp.Pose.from_rotvec(rv, tr)
    delta = rng.normal(size=(T, 6)) * np.array([1e-3, 2e-3, 3e-3, 0.1, 0.2, 1.0]) + 0.01
    est = ref.retract(delta)
    c = compare_poses(est, ref, g)
    f = np.asarray(g.detector_frame())
    det = np.concatenate([delta[:, :3] @ f.T, delta[:, 3:] @ f.T], axis=1)
    np.testing.assert_allclose(c.errors["detector"], det, atol=1e-12)
    r = np.asarray(ref.rotation_matrix())
    body = np.concatenate([np.einsum("tji,tj->ti", r, delta[:, :3]),
                           np.einsum("tji,tj->ti", r, delta[:, 3:])], axis=1)
    np.testing.assert_allclose(c.errors["body"], body, atol=1e-12)
    # The body-axis errors are those of the relative pose ref⁻¹ ∘ est.
    rel = ref.inverse().compose(est)
    np.testing.assert_allclose(c.errors["body"][:, 3:], np.asarray(rel.translation_mm),
                               atol=1e-12)
    np.testing.assert_allclose(c.errors["body"][:, :3], np.asarray(rel.rotvec), atol=1e-12)
    st = c.statistics["detector"]
    np.testing.assert_allclose(st.bias, det.mean(0), atol=1e-14)
    np.testing.assert_allclose(st.sd, det.std(0, ddof=1), rtol=1e-10)
    np.testing.assert_allclose(st.rms, np.sqrt((det**2).mean(0)), rtol=1e-10)
    assert c.frames == ("detector", "body")
    assert c.num_used == T and c.coverage["detector"] is None and c.coverage_6d is None
    # Without a geometry: world axes.
    w = compare_poses(est, ref, None)
    assert w.frames == ("world", "body")
    np.testing.assert_allclose(w.errors["world"], delta, atol=1e-12)


def test_nan_frames_and_statuses_are_skipped_and_counted(geometry, body):
    truth, pixels, _ = random_frames(body, geometry, 40, 0.1, seed=2)
    pixels = np.array(pixels)
    pixels[3, :5] = np.nan  # 3 visible markers: TOO_FEW_MARKERS
    fit = dp.solve_sequence(body, pixels, geometry, sigma_px=0.1)
    q = np.array(truth.quaternion_wxyz)
    t = np.array(truth.translation_mm)
    q[[7, 8]] = np.nan
    t[[7, 8]] = np.nan
    ref = dp.Pose(q, t)
    c = compare_poses(fit, ref, geometry)
    n_bad = int(np.sum(~np.asarray(fit.ok)))
    assert c.num_reference_missing == 2
    assert c.num_estimate_missing == n_bad >= 1
    assert c.estimate_status_counts.get("TOO_FEW_MARKERS") == 1
    assert c.num_used == int(np.sum(np.asarray(fit.ok) & np.isfinite(t[:, 0])))
    assert not c.used[3] and not c.used[7]
    assert np.all(np.isnan(c.errors["detector"][~c.used]))
    assert np.all(np.isfinite(c.errors["detector"][c.used]))
    text = c.report()
    assert "reference missing in 2" in text and "TOO_FEW_MARKERS 1" in text
    valid = np.ones(40, bool)
    valid[10:20] = False
    assert compare_poses(fit, ref, geometry, valid=valid).num_used == c.num_used - int(
        np.sum(c.used[10:20]))


# --- invariance to the world frame ----------------------------------------------------------------
def _move_geometry(g, m):
    r = np.asarray(m.rotation_matrix())
    tt = np.asarray(m.translation_mm)
    return dp.XrayGeometry(r @ np.asarray(g.source_mm) + tt,
                           r @ np.asarray(g.detector_origin_mm) + tt, r @ np.asarray(g.detector_u),
                           r @ np.asarray(g.detector_v), np.asarray(g.pixel_spacing_mm), g.shape)


def test_detector_and_body_results_invariant_to_world_frame(tilted_geometry):
    g = tilted_geometry
    rng = np.random.default_rng(8)
    T = 300
    rv, tr = _motion(T)
    tr = tr + np.asarray(g.source_mm)
    ref = dp.Pose.from_rotvec(rv, tr)
    cov = _random_cov(rng, T)
    delta = np.einsum("tij,tj->ti", np.linalg.cholesky(cov), rng.normal(size=(T, 6)))
    est = ref.retract(delta)
    m = dp.Pose.from_rotvec(np.array([0.7, -1.2, 2.0]), np.array([150.0, -40.0, 900.0]))
    rm = np.asarray(m.rotation_matrix())
    big = np.kron(np.eye(2), rm)
    cov_m = np.einsum("ij,tjk,lk->til", big, cov, big)
    a = compare_poses(est, ref, g, reference_covariance=cov, frame_rate_hz=250)
    b = compare_poses(m.compose(est), m.compose(ref), _move_geometry(g, m),
                      reference_covariance=cov_m, frame_rate_hz=250)
    for frame in ("detector", "body"):
        np.testing.assert_allclose(b.errors[frame], a.errors[frame], atol=1e-9)
        np.testing.assert_allclose(b.values[frame][0], a.values[frame][0], atol=1e-8)
        np.testing.assert_allclose(b.sd[frame], a.sd[frame], rtol=1e-9)
        np.testing.assert_allclose(b.coverage[frame], a.coverage[frame])
        for name in ("bias", "sd", "rms", "loa_low", "pi_high"):
            np.testing.assert_allclose(getattr(b.statistics[frame], name),
                                       getattr(a.statistics[frame], name), atol=1e-9)
    assert b.coverage_6d == a.coverage_6d and b.coverage_translation_3d == a.coverage_translation_3d
    np.testing.assert_allclose(b.lag.lag_frames, a.lag.lag_frames, atol=1e-6)


def test_body_frame_change(tilted_geometry):
    # Moving the body frame (both series re-expressed with the same body-from-body' transform)
    # leaves rotation errors unchanged; translation errors become those of the new origin,
    # t_est + R_est b - (t_ref + R_ref b).
    g = tilted_geometry
    rng = np.random.default_rng(21)
    T = 100
    rv, tr = _motion(T)
    ref = dp.Pose.from_rotvec(rv, tr)
    est = ref.retract(rng.normal(size=(T, 6)) * np.array([2e-3, 2e-3, 1e-3, 0.05, 0.05, 0.5]))
    b = dp.Pose.from_rotvec(np.array([0.3, -0.2, 0.9]), np.array([10.0, -25.0, 40.0]))
    a = compare_poses(est, ref, g)
    m = compare_poses(est.compose(b), ref.compose(b), g)
    np.testing.assert_allclose(m.errors["detector"][:, :3], a.errors["detector"][:, :3],
                               atol=1e-12)
    bt = np.asarray(b.translation_mm)
    moved = (np.asarray(est.rotation_matrix()) - np.asarray(ref.rotation_matrix())) @ bt
    f = np.asarray(g.detector_frame())
    np.testing.assert_allclose(m.errors["detector"][:, 3:],
                               a.errors["detector"][:, 3:] + moved @ f.T, atol=1e-9)


# --- coverage -------------------------------------------------------------------------------------
def test_coverage_with_calibrated_covariances_monte_carlo(geometry):
    # Errors drawn from the reported (correlated) covariances: every region holds ≈ 95%.
    # n = 4000 frames: binomial SE = 0.0034; tolerance 0.015 ≈ 4.4 SE.
    rng = np.random.default_rng(2026)
    T = 4000
    rv, tr = _motion(T)
    ref = dp.Pose.from_rotvec(rv, tr)
    cov = _random_cov(rng, T)
    delta = np.einsum("tij,tj->ti", np.linalg.cholesky(cov), rng.normal(size=(T, 6)))
    c = compare_poses(ref.retract(delta), ref, geometry, reference_covariance=cov)
    assert abs(c.coverage_6d - 0.95) < 0.015
    assert abs(c.coverage_translation_3d - 0.95) < 0.015
    for frame in c.frames:
        assert np.all(np.abs(c.coverage[frame] - 0.95) < 0.015), c.coverage[frame]
        assert np.all(c.coverage_n[frame] == T)
    # Covariances reported 4x too small (SDs halved) cover far less.
    c2 = compare_poses(ref.retract(delta), ref, geometry, reference_covariance=cov / 4)
    assert c2.coverage_6d < 0.6 and np.all(c2.coverage["detector"] < 0.75)


@pytest.mark.slow
def test_coverage_of_solver_covariances_monte_carlo(geometry, body):
    # solve_sequence's covariances at the true noise level are calibrated: ≈ 95% inside.
    # 2000 frames: SE 0.0049; tolerance 0.02 ≈ 4 SE (plus the linearisation's small share).
    truth, pixels, _ = random_frames(body, geometry, 2000, 0.15, seed=7)
    fit = dp.solve_sequence(body, pixels, geometry, sigma_px=0.15)
    c = compare_poses(fit, truth, geometry)
    assert c.num_used >= 1950
    assert abs(c.coverage_6d - 0.95) < 0.02
    assert abs(c.coverage_translation_3d - 0.95) < 0.02
    assert np.all(np.abs(c.coverage["detector"] - 0.95) < 0.025)


def test_estimate_sd_detector_gives_per_dof_coverage(geometry):
    rng = np.random.default_rng(4)
    T = 3000
    rv, tr = _motion(T)
    ref = dp.Pose.from_rotvec(rv, tr)
    sd = np.array([np.nan, np.nan, np.nan, 0.05, 0.07, 0.9])
    delta = np.zeros((T, 6))
    delta[:, 3:] = rng.normal(size=(T, 3)) * sd[3:]
    sds = np.tile(sd, (T, 1))
    c = compare_poses(ref.retract(delta), ref, geometry, estimate_sd_detector=sds)
    cov = c.coverage["detector"]
    assert np.all(np.isnan(cov[:3])) and np.all(np.abs(cov[3:] - 0.95) < 0.017)
    assert c.coverage_6d is None and abs(c.coverage_translation_3d - 0.95) < 0.017
    assert "n/a" in c.report()


# --- lag ------------------------------------------------------------------------------------------
def test_known_integer_lag_recovered(geometry):
    rng = np.random.default_rng(6)
    T = 1000
    rv, tr = _motion(T + 3)
    ref = dp.Pose.from_rotvec(rv[3:], tr[3:])
    est = dp.Pose.from_rotvec(rv[:-3], tr[:-3]).retract(
        rng.normal(size=(T, 6)) * np.array([1e-3, 1e-3, 5e-4, 0.03, 0.03, 0.5]))
    c = compare_poses(est, ref, geometry, frame_rate_hz=250.0)
    assert c.lag.assessed and c.lag.integer_lag == 3
    assert abs(c.lag.lag_frames - 3.0) < max(4 * c.lag.se_frames, 0.05)
    np.testing.assert_allclose(c.lag.lag_s, c.lag.lag_frames / 250.0)
    assert c.lag.significant and c.lag.p_value < 1e-6
    assert "significant" in c.report()
    # Frame rate: the lag in frames does not depend on it, the lag in seconds scales.
    c100 = compare_poses(est, ref, geometry, times_s=np.arange(T) / 100.0)
    assert c100.lag.lag_frames == pytest.approx(c.lag.lag_frames, abs=1e-9)
    assert c100.lag.lag_s == pytest.approx(c.lag.lag_s * 2.5, rel=1e-9)


def test_sub_frame_lag_and_no_lag():
    rng = np.random.default_rng(9)
    T = 2000
    sd = np.array([1e-3, 1e-3, 5e-4, 0.03, 0.03, 0.5])
    ref = np.concatenate(_motion(T), axis=1)
    lagged = np.concatenate(_motion(T, lag_frames=0.4), axis=1)
    est = lagged + rng.normal(size=(T, 6)) * sd
    lc = check_lag(est, ref, frame_interval_s=0.004)
    assert lc.significant and abs(lc.lag_frames - 0.4) < 4 * lc.se_frames
    assert abs(lc.lag_frames - 0.4) < 0.02
    none = check_lag(ref + rng.normal(size=(T, 6)) * sd, ref)
    assert abs(none.lag_frames) < 4 * none.se_frames and none.lag_s is None


@pytest.mark.slow
def test_lag_false_positive_rate_monte_carlo():
    # With no lag, "significant" at level 0.95 happens ≈ 5% of the time. 150 trials: SE 0.018.
    rng = np.random.default_rng(10)
    T = 400
    ref = np.concatenate(_motion(T), axis=1)
    sd = np.array([2e-3, 2e-3, 1e-3, 0.05, 0.05, 0.8])
    hits = [check_lag(ref + rng.normal(size=(T, 6)) * sd, ref, max_lag_frames=10).significant
            for _ in range(150)]
    assert np.mean(hits) < 0.05 + 3 * 0.018


def test_lag_not_assessed_for_a_static_reference(geometry):
    T = 50
    ref = dp.Pose.from_rotvec(np.zeros((T, 3)), np.tile([0.0, 0.0, 700.0], (T, 1)))
    rng = np.random.default_rng(0)
    est = ref.retract(rng.normal(size=(T, 6)) * 1e-3)
    c = compare_poses(est, ref, geometry)
    assert not c.lag.assessed and "does not move" in c.lag.reason
    assert "not assessed" in c.report()


# --- array kinds ----------------------------------------------------------------------------------
def test_numpy_jax_and_readonly_inputs_agree(geometry):
    rng = np.random.default_rng(12)
    T = 120
    rv, tr = _motion(T)
    cov = _random_cov(rng, T)
    delta = rng.normal(size=(T, 6)) * 1e-2
    sds = np.tile([1e-3, 1e-3, 1e-3, 0.05, 0.05, 0.8], (T, 1))
    valid = np.ones(T, bool)
    valid[::7] = False
    times = np.arange(T) / 100.0
    results = []
    for conv in (np.asarray, jnp.asarray, _readonly):
        ref = dp.Pose.from_rotvec(conv(rv), conv(tr))
        est = ref.retract(conv(delta))
        a = compare_poses(est, ref, geometry, reference_covariance=conv(cov),
                          valid=conv(valid), times_s=conv(times))
        b = compare_poses(est, ref, geometry, estimate_sd_detector=conv(sds))
        results.append((a, b))
    for a, b in results[1:]:
        for x, y in ((a, results[0][0]), (b, results[0][1])):
            np.testing.assert_allclose(x.errors["detector"], y.errors["detector"], atol=1e-12)
            np.testing.assert_allclose(x.coverage["detector"], y.coverage["detector"])
            np.testing.assert_allclose(x.lag.lag_frames, y.lag.lag_frames, atol=1e-9)
    s1 = error_statistics(jnp.asarray(delta))
    s2 = error_statistics(_readonly(delta))
    np.testing.assert_allclose(s1.sd, s2.sd)
    l1 = check_lag(jnp.asarray(rv), _readonly(rv))
    assert l1.integer_lag == 0


def test_float32_poses_work(geometry):
    T = 60
    rv, tr = _motion(T)
    ref = dp.Pose.from_rotvec(rv.astype(np.float32), tr.astype(np.float32))
    est = dp.Pose.from_rotvec(rv.astype(np.float32) + 1e-3, tr.astype(np.float32) + 0.1)
    c = compare_poses(est, ref, geometry)
    assert c.errors["detector"].dtype == np.float64
    assert abs(c.statistics["detector"].bias[3] - 0.1) < 1e-4


# --- bad input ------------------------------------------------------------------------------------
def test_bad_input_messages(geometry):
    T = 20
    rv, tr = _motion(T)
    ref = dp.Pose.from_rotvec(rv, tr)
    with pytest.raises(ValueError, match="same number of frames; got 19 and 20"):
        compare_poses(ref[:19] if hasattr(ref, "__getitem__") else None, ref, geometry)
    with pytest.raises(TypeError, match="estimate must be a PoseFit or a Pose"):
        compare_poses(np.zeros((T, 6)), ref, geometry)
    with pytest.raises(TypeError, match="reference must be a diffpose Pose"):
        compare_poses(ref, np.zeros((T, 6)), geometry)
    with pytest.raises(TypeError, match="geometry must be an XrayGeometry or None"):
        compare_poses(ref, ref, "cal.json")
    with pytest.raises(ValueError, match=r"batch of poses of shape \(T,\)"):
        compare_poses(ref[0], ref[0], geometry)
    nan = dp.Pose(np.full((T, 4), np.nan), np.full((T, 3), np.nan))
    with pytest.raises(ValueError, match="reference has no finite pose in any of its 20"):
        compare_poses(ref, nan, geometry)
    with pytest.raises(ValueError, match="only 0 frame"):
        compare_poses(nan, ref, geometry)
    with pytest.raises(ValueError, match=r"reference_covariance must have shape \(20, 6, 6\)"):
        compare_poses(ref, ref, geometry, reference_covariance=np.zeros((20, 6)))
    with pytest.raises(ValueError, match=r"estimate_sd_detector must have shape \(20, 6\)"):
        compare_poses(ref, ref, geometry, estimate_sd_detector=np.zeros((20, 3)))
    with pytest.raises(ValueError, match="needs the geometry"):
        compare_poses(ref, ref, None, estimate_sd_detector=np.zeros((20, 6)))
    with pytest.raises(TypeError, match="valid must be a bool array"):
        compare_poses(ref, ref, geometry, valid=np.ones(T))
    with pytest.raises(ValueError, match=r"valid must have shape \(20,\)"):
        compare_poses(ref, ref, geometry, valid=np.ones(5, bool))
    with pytest.raises(ValueError, match="strictly increasing"):
        compare_poses(ref, ref, geometry, times_s=np.zeros(T))
    with pytest.raises(ValueError, match="not both"):
        compare_poses(ref, ref, geometry, times_s=np.arange(T), frame_rate_hz=30)
    with pytest.raises(ValueError, match="level must be"):
        compare_poses(ref, ref, geometry, level=95)
    with pytest.raises(ValueError, match="has 2 finite error.s.; at least 3"):
        error_statistics([1.0, np.nan, 2.0])
    with pytest.raises(TypeError, match="errors must be an array of numbers"):
        error_statistics("abc")
    with pytest.raises(ValueError, match="same shape"):
        check_lag(np.zeros(10), np.zeros(11))
    with pytest.raises(TypeError, match="max_lag_frames must be an integer"):
        check_lag(np.zeros(30), np.zeros(30), max_lag_frames=2.5)


def test_posefit_with_sd_detector_is_an_error(geometry, body):
    truth, pixels, _ = random_frames(body, geometry, 40, 0.1, seed=1)
    fit = dp.solve_sequence(body, pixels, geometry, sigma_px=0.1)
    with pytest.raises(ValueError, match="PoseFit carries its own covariance"):
        compare_poses(fit, truth, geometry, estimate_sd_detector=np.zeros((40, 6)))


# --- report, CSV and plots ------------------------------------------------------------------------
def test_report_and_csv(tmp_path, geometry):
    rng = np.random.default_rng(13)
    T = 300
    rv, tr = _motion(T)
    ref = dp.Pose.from_rotvec(rv, tr)
    cov = _random_cov(rng, T)
    c = compare_poses(ref.retract(np.einsum("tij,tj->ti", np.linalg.cholesky(cov),
                                            rng.normal(size=(T, 6)))), ref, geometry,
                      reference_covariance=cov, frame_rate_hz=250)
    text = c.report()
    assert "detector axes" in text and "body axes" in text
    assert "out-of-plane translation" in text and "in-plane translation" in text
    assert text.index("t_out (out-of-plane)") > text.index("t_v (in-plane v)")
    assert "6-D pose region" in text and "time lag" in text
    thesis = c.thesis_table().splitlines()
    assert thesis[0].split() == ["t_u", "t_v", "t_out", "rot_u", "rot_v", "rot_out"]
    assert thesis[3].startswith("Precision (SD)")
    i = c.dof_names["detector"].index("t_out")
    assert float(thesis[3].split()[4]) == pytest.approx(c.statistics["detector"].sd[i] * 1e3,
                                                        abs=0.051)
    assert "1.968 SD" in thesis[4]  # t quantile for n = 300
    path = c.to_csv(tmp_path / "out" / "comparison.csv")
    assert sorted(os.listdir(tmp_path / "out")) == ["comparison.csv"]
    with open(path) as f:
        lines = f.read().splitlines()
    notes = [x for x in lines if x.startswith("#")]
    assert any("coverage_6d" in x for x in notes)
    rows = list(csv.DictReader([x for x in lines if not x.startswith("#")]))
    assert len(rows) == 12
    t_out = next(r for r in rows if r["axes"] == "detector" and r["dof"] == "t_out")
    i = c.dof_names["detector"].index("t_out")
    np.testing.assert_allclose(float(t_out["sd"]), c.statistics["detector"].sd[i], rtol=1e-8)
    np.testing.assert_allclose(float(t_out["coverage"]), c.coverage["detector"][i])
    e_path = c.errors_to_csv(tmp_path / "out" / "errors.csv")
    with open(e_path) as f:
        er = list(csv.DictReader(f))
    assert len(er) == T
    np.testing.assert_allclose(float(er[4]["detector_t_u"]), c.errors["detector"][4, 3],
                               rtol=1e-8)
    with pytest.raises(ValueError, match="unknown axes set 'world'"):
        c.table("world")


def test_plots_write_pngs(tmp_path, geometry, body):
    T = 40  # the same frame count as the other solver tests: one compiled executable
    truth, pixels, _ = random_frames(body, geometry, T, 0.1, seed=3)
    fit = dp.solve_sequence(body, pixels, geometry, sigma_px=0.1)
    c = compare_poses(fit, truth, geometry, frame_rate_hz=30)
    for p in (plot_comparison(c, tmp_path / "a" / "cmp.png"),
              plot_comparison(c, tmp_path / "b.png", axes="body", abscissa="mean"),
              c.plot(tmp_path / "c.png"),
              plot_pose_uncertainty(np.arange(T) / 30, fit, geometry, tmp_path / "u.png",
                                    truth=truth),
              plot_pose_uncertainty(_readonly(np.arange(T) / 30), fit.pose, geometry,
                                    tmp_path / "v.png", sd_detector=jnp.ones((T, 6)))):
        with open(p, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    assert not [n for n in os.listdir(tmp_path) if n.startswith(".tmp")]
    with pytest.raises(ValueError, match="axes must be one of"):
        plot_comparison(c, tmp_path / "x.png", axes="world")
    with pytest.raises(ValueError, match="abscissa must be 'reference' or 'mean'"):
        plot_comparison(c, tmp_path / "x.png", abscissa="x")
    with pytest.raises(TypeError, match="comparison must be a Comparison"):
        plot_comparison(fit, tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"fit must hold 29 poses"):
        plot_pose_uncertainty(np.arange(29), fit, geometry, tmp_path / "x.png")
    # plot_kinematics keeps working
    d = np.zeros((T, 6))
    assert os.path.exists(plot_kinematics(np.arange(T), d, path=tmp_path / "k.png"))


def test_pose_dofs_values(tilted_geometry):
    g = tilted_geometry
    rv, tr = _motion(10)
    pose = dp.Pose.from_rotvec(rv, tr)
    d = pose_dofs(pose, g)
    f = np.asarray(g.detector_frame())
    np.testing.assert_allclose(d[:, 3:], (tr - np.asarray(g.source_mm)) @ f.T, atol=1e-12)
    np.testing.assert_allclose(d[0, :3], 0.0, atol=1e-12)
    # the out-of-plane value is the depth of the body origin
    np.testing.assert_allclose(d[:, 5], np.asarray(dp.depth_mm(g, tr)), atol=1e-9)


# --- command --------------------------------------------------------------------------------------
def _write_pose_csv(path, pose, *, sd=None, body="jaw", drop=(), status=None, times=None):
    q = np.asarray(pose.quaternion_wxyz)
    rv = np.asarray(pose.rotvec)
    t = np.asarray(pose.translation_mm)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frame", "time_s", "body", "track_status", "fit_status", "rx_rad", "ry_rad",
                    "rz_rad", "tx_mm", "ty_mm", "tz_mm", "qw", "qx", "qy", "qz", "sd_t_u_mm",
                    "sd_t_v_mm", "sd_t_out_mm", "rms_px", "num_beads"])
        for i in range(len(t)):
            st = "OK" if status is None else status[i]
            tm = "" if times is None else f"{times[i]:.6f}"
            if i in drop:
                w.writerow([i, tm, body, "LOST", "", *[""] * 13, "", 0])
                continue
            s = ["", "", ""] if sd is None else [f"{x:.6f}" for x in sd[i]]
            w.writerow([i, tm, body, "OK", st, *(f"{x:.12f}" for x in rv[i]),
                        *(f"{x:.9f}" for x in t[i]), *(f"{x:.12f}" for x in q[i]), *s,
                        "0.1", 6])


def _parse(argv):
    parser = argparse.ArgumentParser(prog="diffpose")
    sub = parser.add_subparsers(dest="command")
    add_compare_parser(sub)
    return parser.parse_args(argv)


def test_compare_command(tmp_path, geometry, capsys):
    rng = np.random.default_rng(14)
    T = 200
    rv, tr = _motion(T)
    ref = dp.Pose.from_rotvec(rv, tr)
    sd = np.tile([0.05, 0.05, 0.8], (T, 1))
    delta = np.zeros((T, 6))
    delta[:, 3:] = rng.normal(size=(T, 3)) * sd
    est = ref.retract(delta)
    _write_pose_csv(tmp_path / "est.csv", est, sd=sd, drop=(5, 6),
                    status=["HIGH_RESIDUAL" if i == 9 else "OK" for i in range(T)],
                    times=np.arange(T) / 250)
    _write_pose_csv(tmp_path / "ref.csv", ref, drop=(50,))
    dp.save_calibration(tmp_path / "cal.json", geometry)
    args = _parse(["compare", str(tmp_path / "est.csv"), str(tmp_path / "ref.csv"),
                   "--calibration", str(tmp_path / "cal.json"), "--out", str(tmp_path / "o")])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "196 compared" in out and "reference missing in 1" in out
    assert sorted(os.listdir(tmp_path / "o")) == ["comparison.csv", "comparison.png",
                                                  "errors.csv", "report.txt"]
    with open(tmp_path / "o" / "comparison.csv") as f:
        rows = list(csv.DictReader([x for x in f if not x.startswith("#")]))
    t_out = next(r for r in rows if r["axes"] == "detector" and r["dof"] == "t_out")
    keep = np.ones(T, bool)
    keep[[5, 6, 9, 50]] = False
    np.testing.assert_allclose(float(t_out["sd"]), delta[keep, 5].std(ddof=1), rtol=1e-6)
    assert abs(float(t_out["coverage"]) - 0.95) < 0.06
    assert "time lag" in out and "ms" in out
    # without a calibration: world axes
    args = _parse(["compare", str(tmp_path / "est.csv"), str(tmp_path / "ref.csv"),
                   "--out", str(tmp_path / "w")])
    assert run_compare(args) == 0
    assert "world axes" in capsys.readouterr().out


def test_compare_command_solve_csv_xmalab_and_tra(tmp_path, geometry, capsys):
    rng = np.random.default_rng(15)
    T = 120
    rv, tr = _motion(T)
    ref = dp.Pose.from_rotvec(rv, tr)
    est = ref.retract(rng.normal(size=(T, 6)) * np.array([1e-3, 1e-3, 1e-3, 0.05, 0.05, 0.5]))
    expected = compare_poses(est, ref, geometry, frame_rate_hz=250)
    # `diffpose solve`'s <body>_poses.csv layout: a status column, rotation SDs in degrees.
    q, t = np.asarray(est.quaternion_wxyz), np.asarray(est.translation_mm)
    lines = ["# markers: a b c d; world-from-body, mm and rad",
             "frame,time_s,status,rx_rad,ry_rad,rz_rad,tx_mm,ty_mm,tz_mm,qw,qx,qy,qz,"
             "sd_rot_u_deg,sd_rot_v_deg,sd_rot_out_deg,sd_t_u_mm,sd_t_v_mm,sd_t_out_mm,rms_px,"
             "num_markers"]
    rvs = np.asarray(est.rotvec)
    for i in range(T):
        cells = [f"{x:.12f}" for x in (*rvs[i], *t[i], *q[i])]
        sds = [f"{np.degrees(x):.9f}" for x in (1e-3, 1e-3, 1e-3)] + ["0.05", "0.05", "0.5"]
        lines.append(",".join([str(i), f"{i / 250:.6f}", "OK", *cells, *sds, "0.1", "4"]))
    (tmp_path / "jaw_poses.csv").write_text("\n".join(lines) + "\n")
    dp.io.write_xmalab_transforms(tmp_path / "ref_cm.csv", {"jaw": ref}, units="cm")
    dp.io.write_tra(tmp_path / "est_cm.tra", {"jaw": est}, units="cm")
    dp.save_calibration(tmp_path / "cal.json", geometry)
    args = _parse(["compare", str(tmp_path / "jaw_poses.csv"), str(tmp_path / "ref_cm.csv"),
                   "--ref-format", "xmalab", "--units", "cm", "--calibration",
                   str(tmp_path / "cal.json"), "--out", str(tmp_path / "a")])
    with pytest.raises(ValueError, match="a diffpose calibration is in mm"):
        run_compare(args)
    args = _parse(["compare", str(tmp_path / "jaw_poses.csv"), str(tmp_path / "ref_cm.csv"),
                   "--units", "cm", "--out", str(tmp_path / "a")])
    assert run_compare(args) == 0
    args = _parse(["compare", str(tmp_path / "est_cm.tra"), str(tmp_path / "ref_cm.csv"),
                   "--units", "cm", "--calibration", str(tmp_path / "cal.json"), "--out",
                   str(tmp_path / "b")])
    with pytest.raises(ValueError, match="a diffpose calibration is in mm"):
        run_compare(args)
    dp.io.write_tra(tmp_path / "est.tra", {"jaw": est})
    dp.io.write_xmalab_transforms(tmp_path / "ref.csv", {"jaw": ref})
    for est_file, out in (("est.tra", "b"), ("jaw_poses.csv", "c")):
        args = _parse(["compare", str(tmp_path / est_file), str(tmp_path / "ref.csv"),
                       "--calibration", str(tmp_path / "cal.json"), "--fps", "250",
                       "--out", str(tmp_path / out)])
        assert run_compare(args) == 0
        with open(tmp_path / out / "comparison.csv") as f:
            rows = list(csv.DictReader([x for x in f if not x.startswith("#")]))
        got = np.array([float(r["sd"]) for r in rows if r["axes"] == "detector"])
        np.testing.assert_allclose(got, expected.statistics["detector"].sd, rtol=1e-5)
        cov = [r["coverage"] for r in rows if r["axes"] == "detector"]
        assert (all(c for c in cov) if est_file == "jaw_poses.csv" else not any(cov))
    capsys.readouterr()


def test_compare_command_bad_files(tmp_path, geometry):
    rv, tr = _motion(20)
    ref = dp.Pose.from_rotvec(rv, tr)
    _write_pose_csv(tmp_path / "ref.csv", ref)
    with open(tmp_path / "ref.csv") as f:
        lines = f.read().splitlines()
    cells = lines[3].split(",")
    cells[8] = "abc"  # tx_mm
    lines[3] = ",".join(cells)
    (tmp_path / "bad.csv").write_text("\n".join(lines) + "\n")
    args = _parse(["compare", str(tmp_path / "bad.csv"), str(tmp_path / "ref.csv"), "--out",
                   str(tmp_path / "o")])
    with pytest.raises(ValueError, match=r"bad.csv: line 4: column tx_mm \(column 9\) = 'abc'"):
        run_compare(args)
    _write_pose_csv(tmp_path / "two.csv", ref)
    with open(tmp_path / "two.csv", "a") as f:
        f.write(",".join(["0", "", "skull", "OK", "OK"] + ["0"] * 3 + ["1"] * 3 +
                         ["1", "0", "0", "0", "", "", "", "0.1", "5"]) + "\n")
    args = _parse(["compare", str(tmp_path / "two.csv"), str(tmp_path / "ref.csv"), "--out",
                   str(tmp_path / "o")])
    with pytest.raises(ValueError, match="several bodies .*--body"):
        run_compare(args)
    args = _parse(["compare", str(tmp_path / "two.csv"), str(tmp_path / "ref.csv"), "--body",
                   "femur", "--out", str(tmp_path / "o")])
    with pytest.raises(ValueError, match="no body 'femur'"):
        run_compare(args)
    (tmp_path / "hdr.csv").write_text("a,b,c\n1,2,3\n")
    args = _parse(["compare", str(tmp_path / "hdr.csv"), str(tmp_path / "ref.csv"),
                   "--format", "diffpose", "--out", str(tmp_path / "o")])
    with pytest.raises(ValueError, match="hdr.csv: line 1: a diffpose pose CSV needs"):
        run_compare(args)
    args = _parse(["compare", str(tmp_path / "none.csv"), str(tmp_path / "ref.csv"),
                   "--out", str(tmp_path / "o")])
    with pytest.raises(ValueError, match="none.csv: no such file"):
        run_compare(args)
    assert not os.path.exists(tmp_path / "o")


def test_compare_is_a_diffpose_subcommand(tmp_path, geometry):
    from diffpose.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    if "compare" not in sub.choices:
        pytest.skip("diffpose.cli does not register compare yet")
    from diffpose.cli import main

    rv, tr = _motion(30)
    ref = dp.Pose.from_rotvec(rv, tr)
    _write_pose_csv(tmp_path / "ref.csv", ref)
    assert main(["compare", str(tmp_path / "ref.csv"), str(tmp_path / "ref.csv"), "--out",
                 str(tmp_path / "o")]) == 0
    assert main(["compare", str(tmp_path / "missing.csv"), str(tmp_path / "ref.csv"), "--out",
                 str(tmp_path / "o")]) == 1
