"""Joint pose + geometry refinement (`refine_jointly`): recovery, gauge, posterior, structure,
scaling and bad input.

All sequences have 500 frames (one compile bucket) and pass `sigma_px`, so that the per-frame
solver and the joint solver each compile once per configuration.
"""

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import pytest

import diffpose as dp
from diffpose.calibrate import (
    BASE_NAMES,
    GeometryPrior,
    JointFit,
    Reference,
    _joint,
    geometry_from_theta,
    refine_jointly,
)

T = 500
SIGMA = 0.1
PERTURBATION = np.array([1.0, -0.5, 0.8, 0.003, -0.002, 0.001, 1.0, -0.7, 3.0])


def knee(sigma_px, seed=0):
    seq = dp.simulate.knee_flexion_sequence(cycles=10, sigma_px=sigma_px, seed=seed)
    return seq, np.asarray(seq.femur_px[:T]), seq.femur_pose[:T]


def perturbed(geometry, theta):
    """`geometry` moved by the calibration increments `theta (9,)` (see `_single_view.py`)."""
    ref = Reference.from_geometry(geometry, jnp.float64)
    return geometry_from_theta(np.asarray(theta, float), ref, False, geometry.shape)


def assert_same_geometry(a, b, tol_mm=1e-6, tol_px=1e-6):
    np.testing.assert_allclose(np.asarray(a.source_mm), np.asarray(b.source_mm), atol=tol_mm)
    np.testing.assert_allclose(float(a.sid_mm), float(b.sid_mm), atol=tol_mm)
    np.testing.assert_allclose(np.asarray(a.principal_point_px),
                               np.asarray(b.principal_point_px), atol=tol_px)
    np.testing.assert_allclose(np.asarray(a.detector_frame()), np.asarray(b.detector_frame()),
                               atol=1e-9)


@pytest.fixture(scope="module")
def clean():
    return knee(0.0)


@pytest.fixture(scope="module")
def noisy():
    return knee(SIGMA)


# --- recovery and gauge -----------------------------------------------------------------------
def test_recovers_truth_noise_free(clean):
    seq, px, truth_pose = clean
    truth = seq.geometry
    start = perturbed(truth, PERTURBATION)
    fit = refine_jointly(start, seq.femur, px, prior=GeometryPrior.from_sd(truth),
                         sigma_px=SIGMA)
    assert isinstance(fit, JointFit) and bool(fit.converged) and fit.posterior_finite
    assert fit.parameter_names == BASE_NAMES
    assert_same_geometry(fit.geometry, truth)
    err = np.asarray(truth_pose.local(fit.poses.pose))
    assert np.abs(err[:, :3]).max() < 1e-9 and np.abs(err[:, 3:]).max() < 1e-6
    assert float(fit.data_chi2) < 1e-10 and float(fit.prior_chi2) < 1e-10
    np.testing.assert_allclose(np.asarray(fit.change), -PERTURBATION, atol=1e-6)
    assert np.all(np.asarray(fit.poses.status) == dp.Status.OK)
    assert fit.poses.covariance.shape == (T, 6, 6)


def test_intrinsics_from_motion_alone(clean):
    """Without a prior only the principal point and SID are freed; the data identify them."""
    seq, px, truth_pose = clean
    truth = seq.geometry
    start = perturbed(truth, np.r_[np.zeros(6), 1.5, -1.0, 4.0])
    fit = refine_jointly(start, seq.femur, px, sigma_px=SIGMA)
    assert fit.parameter_names == ("principal_point_u_px", "principal_point_v_px", "sid_mm")
    assert fit.prior_covariance is None and fit.data_share() is None
    assert bool(fit.converged) and fit.posterior_finite
    assert_same_geometry(fit.geometry, truth)
    assert np.abs(np.asarray(truth_pose.local(fit.poses.pose))).max() < 1e-6


def test_prior_only_parameters_stay_at_prior_mean(clean):
    """Source and detector rotation are a gauge: the data are indifferent, the prior decides,
    and the poses follow the camera rigidly (every projection stays exact)."""
    seq, px, truth_pose = clean
    truth = seq.geometry
    prior_mean = perturbed(truth, [0.7, -0.4, 0.9, 0.002, 0.001, -0.0015, 0, 0, 0])
    fit = refine_jointly(truth, seq.femur, px, prior=GeometryPrior.from_sd(prior_mean),
                         sigma_px=SIGMA)
    assert bool(fit.converged)
    assert_same_geometry(fit.geometry, prior_mean)
    np.testing.assert_allclose(np.asarray(fit.prior_offset), 0.0, atol=1e-7)
    assert float(fit.data_chi2) < 1e-10
    # the poses moved with the camera: world-frame error ~1 mm, projections unchanged
    err = np.asarray(truth_pose.translation_mm - fit.poses.pose.translation_mm)
    assert np.abs(err).max() > 0.3
    reproj = np.asarray(dp.project(fit.geometry, fit.poses.pose.apply(seq.femur.markers_mm)))
    np.testing.assert_allclose(reproj, px, atol=1e-6)


def test_posterior_below_prior_where_data_inform(noisy):
    seq, px, _ = noisy
    truth = seq.geometry
    prior = GeometryPrior.from_sd(truth, sid_mm=5.0, principal_point_px=2.0)
    fit = refine_jointly(truth, seq.femur, px, prior=prior, sigma_px=SIGMA)
    assert bool(fit.converged) and fit.posterior_finite and fit.prior_consistent
    se = dict(zip(fit.parameter_names, np.asarray(fit.standard_errors)))
    pse = dict(zip(fit.parameter_names, np.asarray(fit.prior_standard_errors)))
    share = dict(zip(fit.parameter_names, fit.data_share()))
    assert se["sid_mm"] < 0.2 * pse["sid_mm"]
    assert se["principal_point_u_px"] < pse["principal_point_u_px"]
    for name in BASE_NAMES[:6]:  # gauge: the posterior is the prior
        assert abs(share[name]) < 1e-4, (name, share[name])
    cov = np.asarray(fit.covariance)
    np.testing.assert_allclose(cov, cov.T, rtol=1e-10, atol=1e-16)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    # per-frame marginals include the geometry's uncertainty: at least the per-frame ones
    per = dp.solve_sequence(seq.femur, px, truth, sigma_px=SIGMA)
    var_joint = np.diagonal(np.asarray(fit.poses.covariance), axis1=1, axis2=2)
    var_frame = np.diagonal(np.asarray(per.covariance), axis1=1, axis2=2)
    assert np.all(var_joint >= var_frame * (1 - 1e-6))
    # ... and the gauge's: the world-frame position is no better known than the source
    assert np.all(np.sqrt(var_joint[:, 3:]) > 2.0 * (1 - 1e-6))
    text = fit.report()
    for word in ("SID", "posterior SD", "sid_mm", "rotation_x_deg", "fixed by the prior"):
        assert word in text


def test_posterior_is_calibrated():
    """Monte Carlo: with the prior mean at the truth, E[(SID error / posterior SD)²] equals the
    data share (the estimate is shrunk towards the truth by the prior)."""
    z2, shares = [], []
    for seed in range(24):
        seq, px, _ = knee(SIGMA, seed=100 + seed)
        g = seq.geometry
        fit = refine_jointly(g, seq.femur, px, prior=GeometryPrior.from_sd(g), sigma_px=SIGMA)
        z2.append((float(fit.geometry.sid_mm - g.sid_mm) / float(fit.standard_errors[-1])) ** 2)
        shares.append(fit.data_share()[-1])
    expected = float(np.mean(shares))
    assert 0.9 < expected < 1.0
    # mean of 24 (scaled) χ²₁ values: SD ≈ √(2/24) ≈ 0.29; ±3.5 SE
    assert abs(np.mean(z2) - expected) < 1.0


def test_prior_conflict_is_flagged(clean):
    """A detector tilted 0.5° about its centre moves the principal point by ~48 px: a prior
    centred there with a 2 px SD rules the truth out, and the data say so."""
    seq, px, _ = clean
    truth = seq.geometry
    rot = np.asarray(dp.Pose.from_rotvec(np.radians([0.5, 0, 0]), np.zeros(3))
                     .rotation_matrix())
    centre = np.array([0.0, 0.0, float(truth.sid_mm)])
    origin = centre + rot @ (np.asarray(truth.detector_origin_mm) - centre)
    tilted = dp.XrayGeometry(truth.source_mm, origin, rot @ np.asarray(truth.detector_u),
                             rot @ np.asarray(truth.detector_v), truth.pixel_spacing_mm,
                             truth.shape)
    assert abs(float(tilted.principal_point_px[1] - truth.principal_point_px[1])) > 40
    bad = refine_jointly(tilted, seq.femur, px, prior=GeometryPrior.from_sd(tilted),
                         sigma_px=SIGMA)
    assert bad.prior_consistent is False and "CONFLICT" in bad.report()
    stat, dof = bad.prior_conflict()
    assert dof >= 3 and stat > 30  # the 1e-3 threshold for 3 dof is ~16


def test_left_out_frames_keep_their_status(noisy):
    seq, px, _ = noisy
    mask = np.ones(px.shape[:2], bool)
    mask[10:20, 3:] = False  # 3 visible markers: too few
    fit = refine_jointly(seq.geometry, seq.femur, px, prior=GeometryPrior.from_sd(seq.geometry),
                         sigma_px=SIGMA, mask=mask)
    status = np.asarray(fit.poses.status)
    assert np.all(status[10:20] == dp.Status.TOO_FEW_MARKERS)
    assert np.all(np.isnan(np.asarray(fit.poses.pose.translation_mm[10:20])))
    assert fit.num_frames_used == T - 10
    assert np.all(np.isfinite(np.asarray(fit.poses.pose.translation_mm[20:])))


# --- the linear solver --------------------------------------------------------------------------
def small_problem(num=4):
    seq, px, truth_pose = knee(SIGMA)
    g = perturbed(seq.geometry, PERTURBATION)
    rng = np.random.default_rng(0)
    base = truth_pose[:num].retract(jnp.asarray(rng.normal(0, 1e-3, (num, 6))))
    prior, _ = _joint._prior_term(GeometryPrior.from_sd(seq.geometry), g, tuple(range(9)),
                                  jnp.float64)
    n = seq.femur.num_markers
    return _joint._Problem(base, seq.femur.markers_mm, jnp.asarray(px[:num]),
                           jnp.ones((num, n)), Reference.from_geometry(g, jnp.float64),
                           jnp.asarray(1 / SIGMA), prior, jnp.ones((num, 6)) * 0.5,
                           jnp.ones(9) * 2.0, tuple(range(9)))


@jax.jit
def _arrow_and_dense(problem, lam):
    y0 = problem.zeros()
    flat0, unravel = jax.flatten_util.ravel_pytree(y0)
    res0, jvp = jax.linearize(problem.residuals, y0)
    r_flat = jax.flatten_util.ravel_pytree(res0)[0]
    dense = jax.jacfwd(lambda f: jax.flatten_util.ravel_pytree(
        problem.residuals(unravel(f)))[0])(flat0)
    struct = jax.eval_shape(lambda: y0)
    solver = _joint.ArrowLinearSolver()
    state = solver.init(lx.FunctionLinearOperator(jvp, struct), {})
    x, result, _ = solver.compute(state, res0, {})
    covs = solver.marginal_covariances(state)
    # the Levenberg-Marquardt form (J; √λ I) y = (r; 0)
    damped = lx.FunctionLinearOperator(
        lambda y: (jvp(y), jax.tree.map(lambda v: jnp.sqrt(lam) * v, y)), struct)
    x_lm, _, _ = solver.compute(solver.init(damped, {}),
                                (res0, jax.tree.map(jnp.zeros_like, y0)), {})
    def flat(t):
        return jax.flatten_util.ravel_pytree(t)[0]
    return flat(x), result == lx.RESULTS.successful, covs, flat(x_lm), dense, r_flat


def test_arrow_solver_matches_dense():
    """Least-squares step, LM step and the marginal / cross covariance blocks against dense
    SVD solves of the same Jacobian."""
    lam = 3.7
    x, ok, (cov_theta, cov_pose, cov_cross), x_lm, dense, r = (
        a if isinstance(a, tuple) else np.asarray(a)
        for a in _arrow_and_dense(small_problem(), lam))
    assert bool(ok)
    u, sv, vt = np.linalg.svd(dense, full_matrices=False)
    np.testing.assert_allclose(x, vt.T @ ((u.T @ r) / sv), rtol=1e-7, atol=1e-10)
    inv = (vt.T / sv**2) @ vt  # (JᵀJ)⁻¹; flat order: poses (T*6), then theta
    scale = np.abs(inv).max()
    np.testing.assert_allclose(np.asarray(cov_theta), inv[-9:, -9:], rtol=1e-8,
                               atol=1e-11 * scale)
    for t in range(4):
        rows = slice(6 * t, 6 * t + 6)
        np.testing.assert_allclose(np.asarray(cov_pose[t]), inv[rows, rows], rtol=1e-8,
                                   atol=1e-11 * scale)
        np.testing.assert_allclose(np.asarray(cov_cross[t]), inv[rows, -9:], rtol=1e-8,
                                   atol=1e-11 * scale)
    expect = np.linalg.solve(dense.T @ dense + lam * np.eye(dense.shape[1]), dense.T @ r)
    np.testing.assert_allclose(x_lm, expect, rtol=1e-7, atol=1e-12)


def _largest_intermediate(jaxpr) -> int:
    big = 0
    for eqn in jaxpr.eqns:
        for v in eqn.outvars:
            big = max(big, int(np.prod(getattr(v.aval, "shape", ()))))
        for p in eqn.params.values():
            for sub in (p if isinstance(p, (tuple, list)) else (p,)):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    big = max(big, _largest_intermediate(inner))
    return big


def test_scales_without_a_dense_matrix(noisy, monkeypatch):
    """T = 500: no intermediate anywhere in the compiled solve comes near (6T + p)² entries."""
    seq, px, _ = noisy
    captured = {}
    solve = _joint._solve

    def spy(problem, solver, max_steps):
        captured.update(problem=problem, solver=solver, max_steps=max_steps)
        return solve(problem, solver, max_steps)

    monkeypatch.setattr(_joint, "_solve", spy)
    fit = refine_jointly(seq.geometry, seq.femur, px, prior=GeometryPrior.from_sd(seq.geometry),
                         sigma_px=SIGMA)
    assert bool(fit.converged)
    problem = captured["problem"]

    def run(pr):
        return optx.least_squares(_joint._fn, captured["solver"], pr.zeros(), args=pr,
                                  max_steps=captured["max_steps"], throw=False).value

    jaxpr = eqx.filter_make_jaxpr(run)(problem)[0]
    size = problem.base.batch_shape[0]
    biggest = _largest_intermediate(jaxpr.jaxpr)
    assert biggest < (6 * size + 9) ** 2 / 50, biggest
    assert biggest < 40 * size * 2 * seq.femur.num_markers


# --- bad input ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small():
    seq, px, _ = knee(SIGMA)
    return seq.geometry, seq.femur, px


def test_bad_shapes_and_types(small):
    g, body, px = small
    with pytest.raises(ValueError, match=r"pixels must have shape \(T, 8, 2\)"):
        refine_jointly(g, body, px[:, :5], sigma_px=SIGMA)
    with pytest.raises(ValueError, match="empty sequence"):
        refine_jointly(g, body, px[:0], sigma_px=SIGMA)
    with pytest.raises(ValueError, match="mask must have shape"):
        refine_jointly(g, body, px, mask=np.ones((3, 8), bool), sigma_px=SIGMA)
    with pytest.raises(TypeError, match="geometry must be a diffpose.XrayGeometry"):
        refine_jointly("geometry", body, px)
    with pytest.raises(ValueError, match="max_steps must be an integer"):
        refine_jointly(g, body, px, max_steps=0)
    with pytest.raises(TypeError, match="init must be the PoseFit"):
        refine_jointly(g, body, px, sigma_px=SIGMA, init=dp.Pose.identity((T,)))
    with pytest.raises(TypeError, match="linear_solver=ArrowLinearSolver"):
        refine_jointly(g, body, px, sigma_px=SIGMA, solver=optx.GaussNewton(1e-8, 1e-8))
    with pytest.raises(ValueError, match="sigma_px must be positive"):
        refine_jointly(g, body, px, sigma_px=-1.0)


def test_bad_groups(small):
    g, body, px = small
    prior = GeometryPrior.from_sd(g)
    with pytest.raises(ValueError, match="unknown parameter group 'focal'"):
        refine_jointly(g, body, px, prior=prior, free=("sid", "focal"))
    with pytest.raises(ValueError, match="free names no parameter group"):
        refine_jointly(g, body, px, prior=prior, free=())
    with pytest.raises(ValueError, match=r"without a prior, \('source',\) cannot be freed"):
        refine_jointly(g, body, px, free=("source", "sid"))


def test_bad_prior(small):
    g, body, px = small
    cov = np.diag(np.r_[np.full(3, 4.0), np.full(3, 1e-4), 4.0, 4.0, 25.0])
    not_pd = cov.copy()
    not_pd[8, 8] = -1.0
    with pytest.raises(ValueError, match="not positive definite"):
        refine_jointly(g, body, px, prior=GeometryPrior(g, jnp.asarray(not_pd)))
    # singular along a freed direction: also rejected
    sing = cov.copy()
    sing[6, 6] = 0.0
    with pytest.raises(ValueError, match="not positive definite"):
        refine_jointly(g, body, px, prior=GeometryPrior(g, jnp.asarray(sing)))
    with pytest.raises(ValueError, match=r"prior.covariance must have shape \(9, 9\)"):
        refine_jointly(g, body, px, prior=GeometryPrior(g, jnp.eye(4)))
    nan = cov.copy()
    nan[0, 1] = nan[1, 0] = np.nan
    with pytest.raises(ValueError, match="finite and symmetric"):
        refine_jointly(g, body, px, prior=GeometryPrior(g, jnp.asarray(nan)))
    with pytest.raises(TypeError, match="prior must be a Calibration or a GeometryPrior"):
        refine_jointly(g, body, px, prior=np.eye(9))
    with pytest.raises(ValueError, match="positive and finite"):
        GeometryPrior.from_sd(g, sid_mm=0.0)
    with pytest.raises(ValueError, match="no covariance for"):
        refine_jointly(g, body, px, prior=GeometryPrior(g, jnp.eye(3), ("sid_mm", "a", "b")),
                       free=("principal_point",))


def test_no_usable_frame(small):
    g, body, px = small
    with pytest.raises(ValueError, match="no frame has a usable per-frame pose"):
        refine_jointly(g, body, np.full_like(px, np.nan), sigma_px=SIGMA)
