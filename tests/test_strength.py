"""Automatic motion-prior strength (`estimate/_strength.py`): the restricted log-likelihood
against dense linear algebra, the selected density `q` on simulated white-noise-acceleration
series of known `q` (seed-fixed, many series, tolerances of several standard errors), and its
invariances (a straight line added, the time unit and origin)."""

import jax.numpy as jnp
import numpy as np
import pytest

from diffpose.estimate import _strength

NUM_SERIES = 200
NUM_FRAMES = 300


def _times(rng, num, dt=0.01):
    """Uneven sampling around `dt` seconds."""
    return np.cumsum(rng.uniform(0.8, 1.2, num)) * dt


def _model_series(rng, times, q, num):
    """Exactly the estimator's model: velocity changes `Δv_k ~ N(0, q h̄_k)` between the
    finite-difference velocities `v_k = (x_{k+1} - x_k) / h_k`."""
    h = np.diff(times)
    hbar = 0.5 * (h[:-1] + h[1:])
    dv = rng.normal(size=(num, times.size - 2)) * np.sqrt(q * hbar)
    v = rng.normal(size=(num, 1)) + np.concatenate([np.zeros((num, 1)), np.cumsum(dv, 1)], 1)
    return np.concatenate([np.zeros((num, 1)), np.cumsum(v * h, 1)], 1)


def _continuous_series(rng, times, q, num):
    """Continuous white-noise acceleration of density `q`, sampled exactly (position and
    velocity increments over `h` have covariance `q [[h³/3, h²/2], [h²/2, h]]`)."""
    x = np.zeros((num, times.size))
    v = rng.normal(size=num)
    for k, h in enumerate(np.diff(times)):
        cov = q * np.array([[h**3 / 3, h**2 / 2], [h**2 / 2, h]])
        w = rng.normal(size=(num, 2)) @ np.linalg.cholesky(cov).T
        x[:, k + 1] = x[:, k] + h * v + w[:, 0]
        v = v + w[:, 1]
    return x


def _observe(rng, x, sd_px, missing=0.05):
    """Measurements with per-frame SDs varying by 4× and some frames missing (`var = inf`)."""
    sd = sd_px * rng.uniform(0.5, 2.0, x.shape)
    z = x + rng.normal(size=x.shape) * sd
    var = np.where(rng.uniform(size=x.shape) < missing, np.inf, sd**2)
    return z, var


def _select(z, var, times):
    return np.asarray(_strength.select_strength(jnp.asarray(z), jnp.asarray(var),
                                                jnp.asarray(times)))


# noise-dominated (noise SD 0.1 against a per-frame process SD √(q h³) = 0.03) and
# process-dominated (0.01 against 0.1)
REGIMES = [(1e3, 0.1), (1e4, 0.01)]


@pytest.mark.parametrize("q, sd", REGIMES)
def test_known_q_recovered(q, sd):
    rng = np.random.default_rng(int(q))
    times = _times(rng, NUM_FRAMES)
    z, var = _observe(rng, _model_series(rng, times, q, NUM_SERIES), sd)
    log_ratio = np.log(_select(z, var, times) / q)
    se = log_ratio.std() / np.sqrt(NUM_SERIES)
    # the geometric mean of q̂ within 10 % of q; 10 % is more than 5 SE for these series
    assert np.log(1.1) > 5 * se
    assert abs(log_ratio.mean()) < np.log(1.1), (log_ratio.mean(), se)
    # and every single series within a factor 3
    assert np.all(np.abs(log_ratio) < np.log(3.0))


@pytest.mark.parametrize("q, sd, low, high", [(1e3, 0.1, 0.9, 1.1), (1e4, 0.01, 0.6, 1.0)])
def test_continuous_white_noise_acceleration(q, sd, low, high):
    """The estimator's discrete prior is exact at low frequencies only (at the Nyquist
    frequency a sampled continuous WNA has a third of its second-difference variance), so
    where the noise hides the high frequencies q̂ is unbiased, and where it does not, q̂ is
    low by ≈ 25 % (measured 0.74)."""
    rng = np.random.default_rng(11 + int(q))
    times = _times(rng, NUM_FRAMES)
    z, var = _observe(rng, _continuous_series(rng, times, q, NUM_SERIES), sd)
    log_ratio = np.log(_select(z, var, times) / q)
    assert np.log(1.1) > 5 * log_ratio.std() / np.sqrt(NUM_SERIES)
    assert low < np.exp(log_ratio.mean()) < high


def _dense_loglik(r, z, times, q):
    """The module's formula, `-½ [zᵀRz - bᵀA⁻¹b] - ½ log det A - ½ (T-2) log q`, with
    dense NumPy matrices."""
    num = times.size
    h = np.diff(times)
    hbar = 0.5 * (h[:-1] + h[1:])
    d = np.zeros((num - 2, num))
    for k in range(num - 2):
        d[k, k:k + 3] = [1 / h[k], -(1 / h[k] + 1 / h[k + 1]), 1 / h[k + 1]]
    p1 = d.T @ np.diag(1 / hbar) @ d
    rm = np.diag(r)
    a = rm + p1 / q
    b = rm @ z
    return (-0.5 * (z @ rm @ z - b @ np.linalg.solve(a, b)) - 0.5 * np.linalg.slogdet(a)[1]
            - 0.5 * (num - 2) * np.log(q)), p1


def _bands(times):
    coef, hbar = _strength.second_difference_rows(jnp.diff(jnp.asarray(times)))
    return _strength._pentadiagonal_bands(coef, hbar, times.size)


def test_restricted_loglik_matches_dense():
    rng = np.random.default_rng(5)
    num = 25
    times = np.cumsum(rng.uniform(0.5, 1.5, num))
    var = rng.uniform(0.5, 2.0, num)
    r = 1 / var
    r[[3, 4, 17]] = 0.0  # missing frames carry no information
    z = np.where(r > 0, rng.normal(size=num) + 0.3 * times, 0.0)
    qs = np.array([1e-3, 1e-2, 0.1, 1.0, 10.0])
    a0, a1, a2 = _bands(times)
    ll = np.asarray(_strength._loglik(a0, a1, a2, jnp.asarray(np.tile(r, (qs.size, 1))),
                                      jnp.asarray(np.tile(z, (qs.size, 1))), jnp.asarray(qs)))
    dense = np.array([_dense_loglik(r, z, times, q)[0] for q in qs])
    np.testing.assert_allclose(ll, dense, rtol=1e-10, atol=1e-9)

    # independently: the limit of the ordinary marginal likelihood of the observed frames,
    # z_obs ~ N(0, S + q P₁⁺ + κ U Uᵀ) with U an orthonormal basis of the straight lines and
    # κ → ∞, differs from the restricted likelihood by a constant in q only
    p1 = _dense_loglik(r, z, times, 1.0)[1]
    pinv = np.linalg.pinv(p1, rcond=1e-12, hermitian=True)
    u = np.linalg.qr(np.stack([np.ones(num), times - times.mean()], 1))[0]
    obs = r > 0
    kappa = 1e9

    def marginal(q):
        cov = (np.diag(np.where(obs, 1 / np.where(obs, r, 1.0), 0.0)) + q * pinv
               + kappa * u @ u.T)[np.ix_(obs, obs)]
        zo = z[obs]
        return -0.5 * (zo @ np.linalg.solve(cov, zo) + np.linalg.slogdet(cov)[1])

    ref = np.array([marginal(q) for q in qs])
    np.testing.assert_allclose(ll - ll[0], ref - ref[0], rtol=1e-6, atol=1e-5)


def test_selected_q_is_the_likelihood_maximiser():
    """The grid search and its parabolic refinement land within 6 % of the maximiser of the
    restricted likelihood found on a fine grid (measured: 2–4 %, always above)."""
    rng = np.random.default_rng(8)
    times = _times(rng, NUM_FRAMES)
    num = 20
    z, var = _observe(rng, _model_series(rng, times, 1e3, num), 0.1, missing=0.0)
    q_hat = _select(z, var, times)
    a0, a1, a2 = _bands(times)
    factors = np.exp(np.linspace(-0.4, 0.4, 161))
    zc = z - z.mean(1, keepdims=True)  # a constant is in the prior's null space
    for i in range(num):
        grid = q_hat[i] * factors
        ll = np.asarray(_strength._loglik(
            a0, a1, a2, jnp.asarray(np.tile(1 / var[i], (grid.size, 1))),
            jnp.asarray(np.tile(zc[i], (grid.size, 1))), jnp.asarray(grid)))
        best = int(np.argmax(ll))
        assert 0 < best < grid.size - 1  # an interior maximum
        assert abs(np.log(q_hat[i] / grid[best])) < np.log(1.06)


def test_invariant_to_straight_lines_and_time_unit():
    rng = np.random.default_rng(21)
    times = _times(rng, NUM_FRAMES)
    num = 12
    # rows from noise- to process-dominated: the maximum sits at different grid positions
    z, var = _observe(rng, _model_series(rng, times, 1e3, num),
                      np.geomspace(0.003, 1.0, num)[:, None])
    q = _select(z, var, times)
    # a line far from the origin (a body 750 mm from the world origin moving at 80 mm/s)
    line = 750.0 + rng.uniform(-50, 50, (num, 1)) + rng.uniform(-80, 80, (num, 1)) * times
    np.testing.assert_allclose(_select(z + line, var, times), q, rtol=1e-6)
    # q in mm²/s³ scales as time⁻³: times in milliseconds give q / 1000³
    np.testing.assert_allclose(_select(z, var, 1000.0 * times), q / 1000.0**3, rtol=1e-6)
    # and the origin of time does not matter
    np.testing.assert_allclose(_select(z, var, times + 3600.0), q, rtol=1e-6)
    # nor the order of the series (each DOF is its own problem)
    perm = rng.permutation(num)
    np.testing.assert_allclose(_select(z[perm], var[perm], times), q[perm], rtol=1e-12)


def test_dof_without_data_gets_a_finite_moderate_strength():
    # a DOF whose every variance is inf (no frame measures it) has no likelihood: it must get
    # a finite, moderate density (the raw scale), not the 1e8 stiffness floor divided by a
    # zero precision (~1e293), while the other DOFs are unaffected
    rng = np.random.default_rng(4)
    t = _times(rng, NUM_FRAMES)
    z = _model_series(rng, t, 2.0, 2) + rng.normal(size=(2, NUM_FRAMES)) * 0.01
    var = np.full((2, NUM_FRAMES), 1e-4)
    q_ref = np.asarray(_strength.select_strength(jnp.asarray(z), jnp.asarray(var),
                                                 jnp.asarray(t)))
    var[1] = np.inf
    q = np.asarray(_strength.select_strength(jnp.asarray(z), jnp.asarray(var), jnp.asarray(t)))
    assert q[0] == pytest.approx(q_ref[0], rel=1e-12)
    assert np.isfinite(q[1]) and q[1] == 1.0
