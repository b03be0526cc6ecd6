"""sample_posterior: emcee posteriors of one frame's pose against the Laplace covariance and the
Cramér–Rao bound, diagnostics, priors, calibration parameters and bad input."""

import warnings

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import diffpose as dp  # noqa: E402
from diffpose.analysis import (  # noqa: E402
    PosePrior,
    Posterior,
    ShortChainWarning,
    check_laplace,
    sample_posterior,
)
from diffpose.plots import DETECTOR_LABELS, corner_plot  # noqa: E402

SIGMA = 0.05


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(7)
    body = dp.RigidBody(rng.uniform(-25, 25, (8, 3)))
    geometry = dp.XrayGeometry.from_sid(1000.0, 0.2, (1000, 1000))
    truth = dp.Pose.from_rotvec(np.array([0.4, -0.3, 1.1]), np.array([6.0, -4.0, 700.0]))
    clean = np.asarray(dp.project(geometry, truth.apply(body.markers_mm)))
    pixels = clean + rng.normal(0, SIGMA, clean.shape)
    return body, geometry, truth, pixels


@pytest.fixture(scope="module")
def post(scene):
    body, geometry, _, pixels = scene
    return sample_posterior(body, pixels, geometry, sigma_px=SIGMA, seed=1)


def test_posterior_sd_matches_the_bound_at_small_noise(scene, post):
    body, geometry, truth, _ = scene
    assert isinstance(post, Posterior)
    assert post.samples.shape[1] == 6 and post.samples.shape[0] > 5000
    assert post.reliable and post.num_walkers == 32 and post.num_steps == 2000
    bound = np.asarray(dp.to_detector_frame(dp.crlb(body, truth, geometry, SIGMA), geometry))
    sd = post.std_detector(geometry)
    # the target: out-of-plane SD within 15% of the bound (Monte Carlo SE of an SD here ≈ 1%)
    assert sd["t_out"] == pytest.approx(np.sqrt(bound[5, 5]), rel=0.15)
    ratio = np.sqrt(np.diag(post.covariance_detector(geometry)) / np.diag(bound))
    assert np.all(np.abs(ratio - 1.0) < 0.15), ratio
    # and the Laplace covariance it started from agrees with the samples
    lap = np.sqrt(np.diag(post.laplace_covariance))
    assert np.all(np.abs(post.std / lap - 1.0) < 0.1)
    # flat prior, near-Gaussian likelihood: the mean is the fitted pose (tangent 0)
    assert np.all(np.abs(post.mean) < 0.1 * post.std)


def test_diagnostics(post):
    assert post.autocorr_time.shape == (6,)
    assert np.all(post.autocorr_time >= 1.0) and np.all(post.autocorr_time < 40.0)
    assert post.acceptance_fraction.shape == (32,)
    assert 0.2 < float(np.mean(post.acceptance_fraction)) < 1.0
    assert 1 <= post.thin and 0 <= post.burn <= 1000
    assert post.log_prob.shape == (post.samples.shape[0],)
    assert np.all(np.isfinite(post.log_prob))
    assert np.isfinite(post.setup_s) and np.isfinite(post.sampling_s)


def test_summaries_and_detector_frame(scene, post):
    _, geometry, _, _ = scene
    ci = post.credible_interval(0.9)
    assert ci.shape == (2, 6) and np.all(ci[0] < ci[1])
    inside = np.mean((post.samples >= ci[0]) & (post.samples <= ci[1]), axis=0)
    np.testing.assert_allclose(inside, 0.9, atol=0.005)
    det = post.samples_detector(geometry)
    np.testing.assert_allclose(np.cov(det, rowvar=False), post.covariance_detector(geometry),
                               rtol=1e-8, atol=1e-14)
    cid = post.credible_interval_detector(geometry, 0.95)
    assert cid.shape == (2, 6)
    # out-of-plane is the weak direction
    sd = post.std_detector(geometry)
    assert sd["t_out"] > 10 * max(sd["t_u"], sd["t_v"])
    poses = post.poses()
    assert poses.batch_shape == (post.samples.shape[0],)
    np.testing.assert_allclose(np.asarray(post.reference.local(poses[:5])), post.samples[:5],
                               atol=1e-9)
    assert post.mean_pose.batch_shape == ()
    with pytest.raises(ValueError, match="q must be a probability"):
        post.credible_interval(1.5)


def test_stretch_move_alone_agrees(scene, post):
    body, geometry, _, pixels = scene
    with pytest.warns(ShortChainWarning, match="shorter than 50"):
        stretch = sample_posterior(body, pixels, geometry, sigma_px=SIGMA, seed=2,
                                   moves="stretch", nsteps=1500)
    assert not stretch.reliable
    # emcee's default move mixes slower (tau ~ 60 steps in 6-D) but targets the same posterior
    assert np.max(stretch.autocorr_time) > 3 * np.max(post.autocorr_time)
    np.testing.assert_allclose(stretch.std, post.std, rtol=0.2)


def test_seed_reproducible(scene):
    body, geometry, _, pixels = scene
    kw = dict(sigma_px=SIGMA, nsteps=300, seed=5, burn=50, thin=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ShortChainWarning)  # short on purpose
        a = sample_posterior(body, pixels, geometry, **kw)
        b = sample_posterior(body, pixels, geometry, **kw)
    np.testing.assert_array_equal(a.samples, b.samples)
    assert a.samples.shape == (250 * 32, 6) and a.burn == 50 and a.thin == 1


def test_gaussian_pose_prior_halves_the_variance(scene, post):
    """A Gaussian prior equal to the likelihood's own Laplace approximation: the posterior
    covariance is half of it (product of two equal Gaussians)."""
    body, geometry, _, pixels = scene
    fit = dp.solve_pose(body, pixels, geometry, sigma_px=SIGMA)
    prior = PosePrior.from_fit(fit)
    p2 = sample_posterior(body, pixels, geometry, sigma_px=SIGMA, prior=prior, seed=3)
    np.testing.assert_allclose(p2.std, post.std / np.sqrt(2.0), rtol=0.1)
    np.testing.assert_allclose(np.sqrt(np.diag(p2.laplace_covariance)),
                               np.sqrt(np.diag(np.asarray(fit.covariance)) / 2.0), rtol=1e-6)


def test_calibration_parameters(scene, post):
    body, geometry, _, pixels = scene
    cal = dp.GeometryPrior.from_sd(geometry, source_mm=1.0, rotation_rad=np.radians(0.2),
                                   principal_point_px=1.0, sid_mm=2.0)
    p = sample_posterior(body, pixels, geometry, sigma_px=SIGMA, calibration=cal, seed=4)
    assert p.calibration_samples.shape == (p.samples.shape[0], 9)
    assert p.calibration_names[0] == "source_x_mm" and p.calibration_names[-1] == "sid_mm"
    # the gauge parameters (source, detector rotation) keep their prior: the data cannot
    # see them
    sd_theta = np.std(p.calibration_samples, axis=0)
    np.testing.assert_allclose(sd_theta[:3], 1.0, rtol=0.15)
    np.testing.assert_allclose(sd_theta[3:6], np.radians(0.2), rtol=0.15)
    # and the world pose inherits them: in-plane SDs grow from microns to about a millimetre
    sd = p.std_detector(geometry)
    assert 0.5 < sd["t_u"] < 5.0
    assert sd["t_u"] > 20 * post.std_detector(geometry)["t_u"]
    # the samples agree with the Laplace approximation carried through the camera motion
    np.testing.assert_allclose(p.std, np.sqrt(np.diag(p.laplace_covariance)), rtol=0.15)


def test_bad_input(scene):
    body, geometry, _, pixels = scene
    for bad in (0.0, -0.1, np.nan):
        with pytest.raises(ValueError, match="sigma_px must be positive"):
            sample_posterior(body, pixels, geometry, sigma_px=bad)
    with pytest.raises(ValueError, match="sigma_px is required"):
        sample_posterior(body, pixels, geometry, sigma_px=None)
    with pytest.raises(ValueError, match=r"at least 2 x dim = 12"):
        sample_posterior(body, pixels, geometry, sigma_px=SIGMA, nwalkers=10)
    cal = dp.GeometryPrior.from_sd(geometry)
    with pytest.raises(ValueError, match=r"at least 2 x dim = 30"):
        sample_posterior(body, pixels, geometry, sigma_px=SIGMA, nwalkers=28, calibration=cal)
    with pytest.raises(ValueError, match=r"pixels must have shape \(8, 2\)"):
        sample_posterior(body, pixels[:5], geometry, sigma_px=SIGMA)
    few = pixels.copy()
    few[3:] = np.nan
    with pytest.raises(ValueError, match="TOO_FEW_MARKERS.*degenerate start"):
        sample_posterior(body, few, geometry, sigma_px=SIGMA)
    same = np.tile(np.full(6, 1e-4), (32, 1))
    with pytest.raises(ValueError, match="not linearly independent"):
        sample_posterior(body, pixels, geometry, sigma_px=SIGMA, initial_state=same)
    far = np.random.default_rng(0).normal(size=(32, 6)) * np.array([0, 0, 0, 0, 0, 1e4])
    far[:, :5] = 1e-6 * np.random.default_rng(1).normal(size=(32, 5))
    with pytest.raises(ValueError, match="posterior density is zero"):
        sample_posterior(body, pixels, geometry, sigma_px=SIGMA, initial_state=far)
    with pytest.raises(ValueError, match="burn = 10 leaves no samples"):
        sample_posterior(body, pixels, geometry, sigma_px=SIGMA, nsteps=10, burn=10)
    with pytest.raises(ValueError, match="unknown calibration group"):
        sample_posterior(body, pixels, geometry, sigma_px=SIGMA, calibration=cal,
                         calibration_free=("focus",))
    with pytest.raises(TypeError, match="prior must be"):
        sample_posterior(body, pixels, geometry, sigma_px=SIGMA, prior="gaussian")


def test_corner_plot(scene, post):
    _, geometry, _, _ = scene
    fig = corner_plot(post.samples_detector(geometry), labels=DETECTOR_LABELS,
                      degrees_columns=(0, 1, 2), truths=np.zeros(6),
                      gaussian=(np.zeros(6), post.covariance_detector(geometry)))
    assert len(fig.axes) == 36
    fig2 = corner_plot(post.samples[:, 3:], labels=("x", "y", "z"))
    assert len(fig2.axes) == 9
    import matplotlib.pyplot as plt

    plt.close(fig)
    plt.close(fig2)
    with pytest.raises(ValueError, match="samples must be"):
        corner_plot(np.zeros(5))
    with pytest.raises(ValueError, match="labels"):
        corner_plot(post.samples, labels=("a",))


def test_check_laplace_on_chosen_frames(scene):
    body, geometry, truth, _ = scene
    rng = np.random.default_rng(11)
    clean = np.asarray(dp.project(geometry, truth.apply(body.markers_mm)))
    pixels = clean[None] + rng.normal(0, SIGMA, (3,) + clean.shape)
    fit = dp.solve_sequence(body, pixels, geometry, sigma_px=SIGMA)
    ratios = check_laplace(fit, body, pixels, geometry, [0, 2], nsteps=1000)
    assert ratios.shape == (2, 6)
    np.testing.assert_allclose(ratios, 1.0, atol=0.15)
    with pytest.raises(ValueError, match="frames must be indices"):
        check_laplace(fit, body, pixels, geometry, [5])


class _CompileCounter:
    """Counts XLA backend compilations (every jit, eager op or AOT compile) while active."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.count = 0

    def _listener(self, event, duration, **kwargs):
        if event == self.EVENT:
            self.count += 1

    def __enter__(self):
        import jax

        jax.monitoring.register_event_duration_secs_listener(self._listener)
        return self

    def __exit__(self, *exc):
        from jax._src import monitoring

        monitoring.unregister_event_duration_listener(self._listener)


def test_second_frame_of_the_same_shape_compiles_nothing(scene):
    """Pixels, geometry and priors are traced arguments: after one call, another frame with the
    same beads and walkers (new pixels, another geometry, another prior and calibration of the
    same kind) runs without a single compilation, and uses its own data."""
    from diffpose.analysis import _logprob

    body, geometry, truth, pixels = scene
    rng = np.random.default_rng(21)
    clean = np.asarray(dp.project(geometry, truth.apply(body.markers_mm)))
    other = clean + rng.normal(0, SIGMA, clean.shape)
    g2 = dp.XrayGeometry.from_sid(990.0, 0.2, (1000, 1000))
    other_g2 = np.asarray(dp.project(g2, truth.apply(body.markers_mm))) + rng.normal(
        0, SIGMA, clean.shape)
    fit1 = dp.solve_pose(body, pixels, geometry, sigma_px=SIGMA)
    fit2 = dp.solve_pose(body, other_g2, g2, sigma_px=SIGMA)
    cal1 = dp.GeometryPrior.from_sd(geometry, source_mm=1.0, sid_mm=2.0)
    cal2 = dp.GeometryPrior.from_sd(g2, source_mm=2.0, sid_mm=1.0)
    kw = dict(sigma_px=SIGMA, nsteps=200, burn=20, thin=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ShortChainWarning)  # short chains on purpose
        first = [sample_posterior(body, pixels, geometry, **kw),
                 sample_posterior(body, pixels, geometry, prior=fit1, **kw),
                 sample_posterior(body, pixels, geometry, calibration=cal1,
                                  calibration_free=("source", "sid"), **kw)]
        size = _logprob._cache_size()
        with _CompileCounter() as counter:
            second = [sample_posterior(body, other, geometry, seed=3, **kw),
                      sample_posterior(body, other_g2, g2, prior=fit2, sigma_px=0.7 * SIGMA,
                                       nsteps=200, burn=20, thin=1),
                      sample_posterior(body, other_g2, g2, calibration=cal2,
                                       calibration_free=("source", "sid"), **kw)]
    assert counter.count == 0
    assert _logprob._cache_size() == size
    # each call used its own frame: the reference is that frame's fit, and the samples sit
    # around it (flat prior: within a few Monte Carlo SEs of tangent 0), not around the first
    np.testing.assert_allclose(np.asarray(second[0].reference.translation_mm),
                               np.asarray(dp.solve_pose(body, other, geometry,
                                                        sigma_px=SIGMA).pose.translation_mm),
                               atol=1e-9)
    shift = np.asarray(first[0].reference.local(second[0].reference))
    assert np.any(np.abs(shift) > 0.2 * second[0].std)
    assert np.all(np.abs(second[0].mean) < 0.5 * second[0].std)
    assert second[2].calibration_samples.shape == (second[2].samples.shape[0], 4)
    # the prior call used its own σ and prior: likelihood information C⁻¹ / 0.7² (C: the fit's
    # covariance at σ) plus the prior's C⁻¹
    lap_expected = np.linalg.inv(np.linalg.inv(np.asarray(fit2.covariance)) / 0.49
                                 + np.linalg.inv(np.asarray(fit2.covariance)))
    np.testing.assert_allclose(second[1].laplace_covariance, lap_expected, rtol=1e-5)


def test_cached_log_prob_evaluates_each_frame(scene):
    """The shared executable, fed another frame's flattened data, gives that frame's eager
    log-probability (and not the frame it was compiled for)."""
    import jax
    import jax.numpy as jnp

    from diffpose.analysis._logprob import _LogProb, _Model
    from diffpose.calibrate import Reference

    body, geometry, truth, pixels = scene
    models = []
    for k, px in enumerate((pixels, pixels + 0.3)):
        fit = dp.solve_pose(body, px, geometry, sigma_px=SIGMA)
        models.append(_Model(base=fit.pose, markers=jnp.asarray(body.markers_mm),
                             pixels=jnp.asarray(px), weights=jnp.ones(8).at[k].set(0.0),
                             inv_var=jnp.asarray(1.0 / (SIGMA * (1 + k)) ** 2),
                             ref=Reference.from_geometry(geometry, jnp.float64), prior_mean=None,
                             prior_whiten=None, calib_mean=None, calib_whiten=None,
                             calib_index=()))
    x = np.random.default_rng(3).normal(size=(16, 6)) * 1e-4
    lp = [_LogProb(m, 6) for m in models]
    assert lp[0].compile(16) is lp[1].compile(16)
    for f, m in zip(lp, models):
        np.testing.assert_allclose(f(x), np.asarray(jax.vmap(m.log_prob)(jnp.asarray(x))),
                                   rtol=1e-10)
    assert not np.allclose(lp[0](x), lp[1](x))
