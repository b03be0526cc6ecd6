"""Calibration uncertainty into poses and joint kinematics: linearised budgets against Monte
Carlo, the gauge cancellation in relative kinematics, consistency with the CRLB, bad input."""

import numpy as np
import pytest

import diffpose as dp
from diffpose.analysis import (
    CalibrationBudget,
    budget_from_monte_carlo,
    draw_geometries,
    monte_carlo_calibration,
    propagate_calibration,
    propagate_relative,
)
from diffpose.analysis._propagation import JOINT_DOF_NAMES

SIGMA = 0.1
K = 300  # draws: SE of an SD ≈ 1/sqrt(2K) = 4%


@pytest.fixture(scope="module")
def knee():
    seq = dp.simulate.knee_flexion_sequence(fps=10.0, cycles=1, sigma_px=SIGMA, seed=3)
    cal = dp.GeometryPrior.from_sd(seq.geometry, source_mm=1.0, rotation_rad=np.radians(0.2),
                                   principal_point_px=2.0, sid_mm=3.0)
    return seq, cal


@pytest.fixture(scope="module")
def monte_carlo(knee):
    seq, cal = knee
    # noise-free centroids: the spread over drawn geometries is the calibration's part alone
    return monte_carlo_calibration(seq.tibia, seq.tibia_px_true, seq.geometry, cal,
                                   sigma_px=SIGMA, num_draws=K, seed=1, moving_body=seq.femur,
                                   moving_pixels=seq.femur_px_true)


def test_noise_part_is_the_crlb(knee):
    seq, cal = knee
    b = propagate_calibration(seq.tibia, seq.tibia_pose, seq.geometry, cal, sigma_px=SIGMA,
                              pixels=seq.tibia_px_true)
    bound = np.asarray(dp.to_detector_frame(dp.crlb(seq.tibia, seq.tibia_pose, seq.geometry,
                                                    SIGMA), seq.geometry))
    np.testing.assert_allclose(b.noise_covariance, bound, rtol=1e-6, atol=1e-14)
    assert b.noise_covariance.shape == (seq.num_frames, 6, 6)
    frac = b.calibration_fraction()
    # the share by hand from the scaling laws of the two parts: the noise part is σ² (JᵀJ)⁻¹,
    # the calibration part is linear in the prior's covariance. At σ × 20 and every prior SD
    # × 2 the ratio calibration/noise is divided by 100: share' = (r/100) / (1 + r/100)
    wide = dp.GeometryPrior.from_sd(seq.geometry, source_mm=2.0, rotation_rad=np.radians(0.4),
                                    principal_point_px=4.0, sid_mm=6.0)
    other = propagate_calibration(seq.tibia, seq.tibia_pose, seq.geometry, wide,
                                  sigma_px=20 * SIGMA, pixels=seq.tibia_px_true)
    ratio = frac / (1 - frac) / 100
    np.testing.assert_allclose(other.calibration_fraction(), ratio / (1 + ratio), rtol=1e-6)
    # the check covers shares far from 0 and 1: calibration-dominated in-plane translation,
    # noise-dominated out-of-plane translation
    share = np.median(other.calibration_fraction(), axis=0)
    assert share[3] > 0.9 and share[5] < 0.5
    np.testing.assert_allclose(b.total_covariance, b.noise_covariance + b.calibration_covariance)


@pytest.mark.slow
def test_world_pose_linearised_matches_monte_carlo(knee, monte_carlo):
    seq, cal = knee
    lin = propagate_calibration(seq.tibia, seq.tibia_pose, seq.geometry, cal, sigma_px=SIGMA,
                                pixels=seq.tibia_px_true)
    e = monte_carlo["pose_errors"]
    assert e.shape == (K, seq.num_frames, 6) and np.all(np.isfinite(e))
    sd_mc = np.std(e, axis=0)
    sd_lin = lin.std()["calibration"]
    np.testing.assert_allclose(sd_mc, sd_lin, rtol=0.2)
    # a rigid camera error moves the world pose by millimetres in-plane
    assert np.median(sd_lin[:, 3]) > 0.5


@pytest.mark.slow
def test_relative_kinematics(knee, monte_carlo):
    seq, cal = knee
    kw = dict(sigma_px=SIGMA, reference_pixels=seq.tibia_px_true,
              moving_pixels=seq.femur_px_true)
    rel = propagate_relative(seq.tibia, seq.tibia_pose, seq.femur, seq.femur_pose,
                             seq.geometry, cal, **kw)
    assert rel.dof_names == JOINT_DOF_NAMES
    sd_mc = np.std(monte_carlo["joint_errors"], axis=0)
    np.testing.assert_allclose(sd_mc, rel.std()["calibration"], rtol=0.2)
    # the gauge (source, detector rotation: a rigid motion of the camera) moves both bones
    # together and cancels from the joint kinematics, though not from either world pose
    gauge = propagate_relative(seq.tibia, seq.tibia_pose, seq.femur, seq.femur_pose,
                               seq.geometry, cal, free=("source", "rotation"), **kw)
    world = propagate_calibration(seq.femur, seq.femur_pose, seq.geometry, cal, sigma_px=SIGMA,
                                  pixels=seq.femur_px_true, free=("source", "rotation"))
    assert np.max(gauge.std()["calibration"][:, 3:]) < 1e-6 * np.min(
        world.std()["calibration"][:, 3:])
    # the joint's calibration error is far below either bone's world-frame one
    assert np.median(rel.std()["calibration"][:, 5]) < 0.2 * np.median(
        world.std()["calibration"][:, 3])


def test_relative_noise_part_matches_monte_carlo(knee):
    """Centroid noise into the joint DOFs: 200 noisy copies of the sequence solved in one call."""
    seq, cal = knee
    rng = np.random.default_rng(5)
    n = 200
    t_px = seq.tibia_px_true[None] + rng.normal(0, SIGMA, (n,) + seq.tibia_px_true.shape)
    f_px = seq.femur_px_true[None] + rng.normal(0, SIGMA, (n,) + seq.femur_px_true.shape)
    nt = seq.num_frames
    ft = dp.solve_sequence(seq.tibia, t_px.reshape(n * nt, -1, 2), seq.geometry, sigma_px=SIGMA)
    ff = dp.solve_sequence(seq.femur, f_px.reshape(n * nt, -1, 2), seq.geometry, sigma_px=SIGMA)
    rel_est = dp.relative_pose(ft.pose, ff.pose)
    dofs = np.concatenate([np.asarray(dp.cardan_angles(rel_est, "xyz")),
                           np.asarray(rel_est.translation_mm)], -1).reshape(n, nt, 6)
    err = dofs - seq.true_dofs[None]
    lin = propagate_relative(seq.tibia, seq.tibia_pose, seq.femur, seq.femur_pose,
                             seq.geometry, cal, sigma_px=SIGMA,
                             reference_pixels=seq.tibia_px_true, moving_pixels=seq.femur_px_true)
    mc = budget_from_monte_carlo(err, np.zeros_like(err), JOINT_DOF_NAMES)
    np.testing.assert_allclose(mc.std()["noise"], lin.std()["noise"], rtol=0.25)
    # pooled over frames the agreement is tighter (SE ≈ 1.5%)
    ratio = np.sqrt(np.mean(mc.std()["noise"] ** 2, 0) / np.mean(lin.std()["noise"] ** 2, 0))
    np.testing.assert_allclose(ratio, 1.0, atol=0.08)


def test_report(knee):
    seq, cal = knee
    b = propagate_relative(seq.tibia, seq.tibia_pose, seq.femur, seq.femur_pose, seq.geometry,
                           cal, sigma_px=SIGMA)
    text = b.report()
    assert "linearised" in text and "t_z" in text and "calib. share" in text
    assert isinstance(b, CalibrationBudget)


def test_draw_geometries(knee):
    seq, cal = knee
    gs = draw_geometries(seq.geometry, cal, 400, seed=0, free="sid")
    sid = np.array([float(g.sid_mm) for g in gs])
    assert np.std(sid) == pytest.approx(3.0, rel=0.15)
    np.testing.assert_allclose([np.asarray(g.source_mm) for g in gs[:3]],
                               np.tile(np.asarray(seq.geometry.source_mm), (3, 1)), atol=1e-9)


def test_bad_input(knee):
    seq, cal = knee
    args = (seq.tibia, seq.tibia_pose, seq.geometry, cal)
    with pytest.raises(ValueError, match="sigma_px must be positive"):
        propagate_calibration(*args, sigma_px=0.0)
    with pytest.raises(TypeError, match="calibration must be"):
        propagate_calibration(seq.tibia, seq.tibia_pose, seq.geometry, "cage", sigma_px=SIGMA)
    with pytest.raises(ValueError, match="unknown calibration group"):
        propagate_calibration(*args, sigma_px=SIGMA, free=("focus",))
    with pytest.raises(ValueError, match="pixels must have shape"):
        propagate_calibration(*args, sigma_px=SIGMA, pixels=seq.tibia_px_true[:3])
    nan_pose = dp.Pose(np.full((2, 4), np.nan), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="contains NaN"):
        propagate_calibration(seq.tibia, nan_pose, seq.geometry, cal, sigma_px=SIGMA)
    with pytest.raises(ValueError, match="num_draws must be an integer >= 2"):
        draw_geometries(seq.geometry, cal, 1)
    with pytest.raises(ValueError, match="same frames"):
        propagate_relative(seq.tibia, seq.tibia_pose, seq.femur, seq.femur_pose[:3],
                           seq.geometry, cal, sigma_px=SIGMA)
