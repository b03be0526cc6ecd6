"""Seed-fixed Monte Carlo checks of efficiency and covariance calibration."""

import numpy as np
import pytest
from conftest import random_frames

import diffpose as dp
from diffpose.estimate import check_linearisation

N = 4000  # SE of a variance ratio ≈ sqrt(2/N) = 0.022; SE of a 95% coverage ≈ 0.0034
COVERAGE_RANGE = (0.935, 0.965)  # the target: ±0.015 = 4.4 SE


def _scene(body, geometry):
    return random_frames(body, geometry, N, 0.2, seed=20)


def _noisy_pixels(body, geometry):
    return _scene(body, geometry)[1]


@pytest.fixture(scope="module")
def mc():
    rng = np.random.default_rng(42)
    body = dp.RigidBody(rng.uniform(-25, 25, (8, 3)))
    geometry = dp.XrayGeometry.from_sid(1000.0, 0.2, (1000, 1000))
    truth, noisy, _ = _scene(body, geometry)
    fit = dp.solve_sequence(body, noisy, geometry)  # noise level estimated by the library
    bound = np.asarray(dp.crlb(body, truth, geometry, 0.2))
    err = np.asarray(truth.local(fit.pose))
    return body, geometry, truth, fit, bound, err


def test_noise_level_estimate(mc):
    _, _, _, fit, _, _ = mc
    # pooled over 4000 × 10 residual dof: SE of σ̂ ≈ 0.2 / sqrt(2 · 40000) ≈ 0.0007
    assert float(fit.sigma_px) == pytest.approx(0.2, abs=0.004)


def test_efficiency_against_crlb(mc):
    _, _, _, fit, bound, err = mc
    ok = np.asarray(fit.ok)
    assert ok.mean() > 0.999
    ratio = np.mean(err[ok] ** 2, 0) / np.mean(np.diagonal(bound[ok], axis1=1, axis2=2), 0)
    # 4 SE either side of 1
    assert np.all(np.abs(ratio - 1.0) < 0.1), ratio


def _coverage(e, cov, geometry):
    """95% coverage of the 6-DOF, translation and out-of-plane regions of errors `e (T,6)`."""
    m6 = np.einsum("ti,tij,tj->t", e, np.linalg.inv(cov), e)
    et, ct = e[:, 3:], cov[:, 3:, 3:]
    m3 = np.einsum("ti,tij,tj->t", et, np.linalg.inv(ct), et)
    cd = np.asarray(dp.to_detector_frame(cov, geometry))
    e_out = e[:, 3:] @ np.asarray(geometry.detector_frame())[2]
    z = e_out / np.sqrt(cd[:, 5, 5])
    # chi-square 95% quantiles: 6 dof 12.5916, 3 dof 7.8147; normal 1.959964
    return {"six_dof": np.mean(m6 < 12.5916), "translation": np.mean(m3 < 7.8147),
            "out_of_plane": np.mean(np.abs(z) < 1.959964)}


@pytest.mark.slow
def test_covariance_coverage(mc):
    """≥ 4000 frames, noise level estimated by the library: every 95% region in [0.935, 0.965]
    (world axes for 6 DOF and translation, the detector normal for out-of-plane)."""
    _, geometry, _, fit, _, err = mc
    ok = np.asarray(fit.ok)
    assert ok.sum() >= 4000 * 0.999
    cover = _coverage(err[ok], np.asarray(fit.covariance)[ok], geometry)
    for name, c in cover.items():
        assert COVERAGE_RANGE[0] <= c <= COVERAGE_RANGE[1], (name, c)


def test_coverage_in_detector_frame(mc):
    """The same regions built from `covariance_detector` on detector-frame errors (in-plane u, v
    and out-of-plane): rotating both changes no Mahalanobis distance."""
    _, geometry, _, fit, _, err = mc
    ok = np.asarray(fit.ok)
    f = np.asarray(geometry.detector_frame())
    e_det = np.concatenate([err[ok, :3] @ f.T, err[ok, 3:] @ f.T], axis=1)
    cd = np.asarray(fit.covariance_detector(geometry))[ok]
    ed, ct = e_det[:, 3:], cd[:, 3:, 3:]
    m3 = np.einsum("ti,tij,tj->t", ed, np.linalg.inv(ct), ed)
    assert COVERAGE_RANGE[0] <= np.mean(m3 < 7.8147) <= COVERAGE_RANGE[1]
    for k in (3, 4, 5):  # in-plane u, in-plane v, out-of-plane separately
        z = ed[:, k - 3] / np.sqrt(cd[:, k, k])
        assert COVERAGE_RANGE[0] <= np.mean(np.abs(z) < 1.959964) <= COVERAGE_RANGE[1], k


def test_linearisation_check_passes_well_conditioned_frames(mc):
    body, geometry, _, fit, _, _ = mc
    noisy = _noisy_pixels(body, geometry)
    checked = check_linearisation(fit, body, noisy, geometry)
    m = np.asarray(checked.nonlinearity)
    assert m.shape == (N,)
    # 8 beads spread over 50 mm at 0.2 px: the cost is quadratic to a fraction of a percent
    assert np.nanmax(m[np.asarray(fit.ok)]) < 0.02
    np.testing.assert_array_equal(np.asarray(checked.status), np.asarray(fit.status))
    # a single frame (solve_pose) works too and agrees with the batch
    one = dp.solve_pose(body, noisy[0], geometry, sigma_px=float(fit.sigma_px))
    c1 = check_linearisation(one, body, noisy[0], geometry)
    assert c1.nonlinearity.shape == ()
    assert float(c1.nonlinearity) == pytest.approx(float(m[0]), rel=1e-3, abs=1e-4)
    with pytest.raises(ValueError, match="pixels must have shape"):
        check_linearisation(fit, body, noisy[:10], geometry)
    with pytest.raises(ValueError, match="threshold must be positive"):
        check_linearisation(fit, body, noisy, geometry, threshold=0.0)
    with pytest.raises(TypeError, match="fit must be a PoseFit"):
        check_linearisation(fit.pose, body, noisy, geometry)


def test_linearisation_check_flags_few_beads_and_large_noise(geometry):
    """4 beads within ±6 mm at 2 px: the Laplace regions under-cover (6-DOF coverage 0.90 over
    1928 frames) and the check flags most frames (69%) as NONLINEAR."""
    rng = np.random.default_rng(3)
    body = dp.RigidBody(rng.uniform(-6, 6, (4, 3)))
    truth, noisy, _ = random_frames(body, geometry, 2000, 2.0, seed=20)
    fit = dp.solve_sequence(body, noisy, geometry, sigma_px=2.0)
    checked = check_linearisation(fit, body, noisy, geometry)
    ok = np.asarray(fit.ok)
    flagged = np.asarray(checked.status) == dp.Status.NONLINEAR
    # solve_sequence flags some frames NONLINEAR itself (a nearby pose it cannot exclude);
    # check_linearisation changes only OK frames and leaves every other status alone
    changed = np.asarray(checked.status) != np.asarray(fit.status)
    assert np.all(np.asarray(fit.status)[changed] == dp.Status.OK)
    assert np.all(flagged[changed])
    assert flagged[ok].mean() > 0.4
    err = np.asarray(truth.local(fit.pose))
    cov = np.asarray(fit.covariance)
    cover = _coverage(err[ok], cov[ok], geometry)
    assert cover["six_dof"] < COVERAGE_RANGE[0]  # the regime is really nonlinear
    assert "linearisation is poor" in checked.messages()[np.argmax(flagged)]


def test_out_of_plane_is_the_weak_direction(mc):
    _, geometry, _, fit, _, _ = mc
    sd = fit.std_detector(geometry)
    ratio = np.nanmedian(sd["t_out"] / np.sqrt(0.5 * (sd["t_u"] ** 2 + sd["t_v"] ** 2)))
    assert 10 < ratio < 60
