"""The reported covariance of `solve_smoothed` (issue 10): the smoothed track's noise variance
by fixed random probes through the linearised joint smoother (`_noise_probes`, with the
centroid noise model `_noise_model` fitted to the per-frame residuals), its bias from the
per-frame-minus-smoothed scatter by frequency band (`_band_powers`, `_calibrated`), and the
scatter test that relaxes a prior the data contradict (`_scatter_ratio`). See
`_calibrate_covariance` and docs/smoothing.md#what-the-covariance-reports."""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import Pose
from ._banded import batched_gram
from ._fit import PoseFit
from ._status import Status

# per-frame statuses whose poses count as measured
_GOOD = (Status.OK, Status.AMBIGUOUS)

# the scatter ratio is tested against at least 1 + this (the calibration of S: a few per cent)
_SCATTER_FLOOR = 0.25


def _detector_block(frame):
    zero = jnp.zeros((3, 3), frame.dtype)
    return jnp.block([[frame, zero], [zero, frame]])


@jax.jit
def _scatter_terms(pose: Pose, covariance, per_frame: Pose, per_cov, big, usable):
    """Per frame and DOF (detector axes): `d = z - x̂` (per-frame minus smoothed pose), the
    per-frame and smoothed variances `S`, `P`, the variance `S - P` that `d` has if the prior
    is right, and the frames where all of them are finite. JAX, so that `jax.grad` runs
    through its users."""
    big = jnp.asarray(big, covariance.dtype)
    d = pose.local(per_frame) @ big.T
    s_dd = jnp.diagonal(jnp.asarray(per_cov), axis1=1, axis2=2)
    p_dd = jnp.diagonal(jnp.einsum("ij,tjk,lk->til", big, covariance, big), axis1=1,
                        axis2=2)
    expect = jnp.clip(s_dd - p_dd, 0.0, None)
    ok = jnp.asarray(usable) & jnp.all(jnp.isfinite(d), -1) & jnp.all(jnp.isfinite(expect), -1)
    return d, s_dd, p_dd, expect, ok


def _scatter_ratio(pose: Pose, covariance, per_frame: Pose, per_cov, big, usable,
                   num_se=(3.5,)):
    """Per DOF (detector axes): how much more the per-frame poses scatter about the smoothed
    track than they should if the prior were right, at several time scales.

    For a linear-Gaussian smoother the residual `d = z - x̂` (per-frame minus smoothed) has
    variance `S - P` per frame and negative correlations between frames, so the mean of `d`
    over a block of `w` frames has a variance of at most `Σ (S - P) / w²`. An over-smoothed
    track (a motion the prior cannot follow: a reversal, a small fast oscillation on a DOF that
    otherwise moves along a line) leaves a smooth bias in `d` that block means expose long
    before the frame-by-frame scatter does. Returns, for each entry of `num_se`, the largest
    ratio over block sizes `w = 1, 2, 4, …` minus its limit (that many standard errors of the
    ratio under the model, and never below `1 + _SCATTER_FLOOR`): positive = the prior is
    rejected for that DOF (`(len(num_se), 6)`).

    The floor: the per-frame covariances `S` are calibrated to a few per cent (σ is estimated,
    the model is linearised), and over 10,000 frames 3.5 SE is only 5 %: without a floor, a
    smooth knee had its rotation prior relaxed a million-fold, and with it a bridged frame lost
    its interpolation (worse than per-frame in that rotation). A genuine over-smoothing bias
    shows at the longer blocks at many times the expected scatter.

    Also returns, per DOF, `mean(S) / mean(P)`: how much the prior still adds."""
    d, s_dd, p_dd, expect, ok = (np.asarray(x) for x in
                                 _scatter_terms(pose, covariance, per_frame, per_cov, big,
                                                usable))
    gain = np.mean(s_dd[ok], 0) / np.maximum(np.mean(p_dd[ok], 0), 1e-300)
    d, expect = d[ok], expect[ok]
    num_se = np.asarray(num_se, float)[:, None]
    worst = np.full((num_se.shape[0], 6), -np.inf)
    w = 1
    while d.shape[0] // w >= 16:
        m = d.shape[0] // w
        dm = d[: m * w].reshape(m, w, 6).sum(1)
        em = expect[: m * w].reshape(m, w, 6).sum(1)
        ratio = np.sum(dm**2, 0) / np.maximum(np.sum(em, 0), 1e-300)
        worst = np.maximum(worst, ratio - (1.0 + np.maximum(num_se * np.sqrt(2.0 / m),
                                                            _SCATTER_FLOOR)))
        w *= 2
    return worst, gain


def _calibrate_covariance(fit: PoseFit, per_frame: Pose, per_cov, big, usable, probes):
    """The reported covariance: the smoothed track's noise variance plus its estimated bias,
    not the posterior `P` of the motion prior.

    `P` (the marginal of the joint posterior) counts the prior's own uncertainty: under the
    prior the truth could wiggle within it. A real trajectory is one fixed motion: over
    repeated noise its error is the smoother's noise variance `N` plus the squared bias `b²`
    of what the prior does not follow. On a smooth knee at 1,000 frames/s `N` is 0.6–0.9 of `P`
    for white noise and `b²` ~ 0; with the slow centroid drift of the motion library `N` is up
    to 3–4× `P` in the out-of-plane rotations; at the reversals of a chewing cycle `b²` is
    several times `P`. So, per DOF on the detector axes:

    - `N = ρ P` with `ρ = Σ N / Σ P` over the usable frames, `N` from the probes of
      `_noise_probes` (the linearised joint smoother's exact response to the fitted noise
      model, time-correlated drift and the coupling between DOFs included; a per-DOF
      stationary formula was off by 2–3× for the drift). A frame bridged by the prior keeps
      at least `P` (its error is the motion in the gap, which is what `P` describes);
    - `b²`: the power of the per-frame-minus-smoothed scatter `d` beyond what the probes
      show for noise alone (`e - x`), in frequency bands (`_band_powers`): below 4× the
      smoother's cut-off (`ω_c` ≈ 2.8 / L rad per frame, `L = S/P`), where the bias of a
      smooth motion lives and the noise of `d` is small, its positive part; in each octave
      above, its excess where it exceeds one standard error of the noise-only power (from the
      spread over the probes): a tremor or the second-order coupling of two fast rotations
      shows there. The full-band positive part (the previous estimate) had an SD of ~5 `P` at
      `L` ~ 170 and widened smooth tracks 3-fold (coverage 0.98–1.00); a 3-SE test in the
      upper octaves left a chewing rotation at 30 frames/s at 0.77. Added to every frame, on
      sequences of at least 10 usable frames.

    Written in JAX so that it runs under `jax.grad` of the smoothed poses."""
    cov = _calibrated(fit.pose, fit.covariance, per_frame, per_cov, big, usable, probes,
                      int(np.sum(usable)) >= 10)
    return eqx.tree_at(lambda f: f.covariance, fit, cov)


# an octave above 4 ω_c counts where its excess power exceeds this many standard errors of
# its noise-only power (motion library, 12 cases x 6 DOFs: 1 SE left 3% of the cells below
# 0.93 coverage, the lowest 0.927; 2 SE and 3 SE left the chewing rotation about the detector's
# v axis at 30 frames/s at 0.86 and 0.77, the price of fewer over-covered cells; 3 SE from
# 16 ω_c up left a near-static body's tremor at 30 frames/s at 0.86, the tremor and the
# chewing's coupling sit there)
_BAND_SE = 1.0
_NUM_BANDS = 12  # octaves above the smoother's cut-off (enough for L up to ~10⁴ frames)


def _band_powers(x, ok, cutoff):
    """Mean power per frame of `x (..., T, 6)` (zero outside the frames `ok`) in frequency
    bands per DOF: `[0, 4 ω_c)`, then octaves `[2ʲ ω_c, 2ʲ⁺¹ ω_c)`, j = 2…, with `ω_c =
    cutoff (6,)` in rad per frame. `(..., _NUM_BANDS, 6)`; they sum to the mean of `x²` over
    `ok` (Parseval)."""
    num = x.shape[-2]
    size = 1 << int(np.ceil(np.log2(num)))
    spec = jnp.fft.rfft(jnp.where(ok[:, None], x, 0.0), n=size, axis=-2)
    power = jnp.abs(spec) ** 2
    weight = jnp.full(power.shape[-2], 2.0).at[0].set(1.0)
    if size % 2 == 0:
        weight = weight.at[-1].set(1.0)
    power = power * weight[:, None] / (size * jnp.maximum(jnp.sum(ok), 1))
    omega = 2.0 * jnp.pi * jnp.fft.rfftfreq(size)
    rel = omega[:, None] / cutoff[None]  # (F, 6)
    band = jnp.clip(jnp.floor(jnp.log2(jnp.maximum(rel, 1e-30))), 1.0, _NUM_BANDS) - 1.0
    onehot = (band[..., None] == jnp.arange(_NUM_BANDS)).astype(x.dtype)  # (F, 6, B)
    return jnp.moveaxis(jnp.einsum("...fd,fdb->...db", power, onehot), -1, -2)


@functools.partial(jax.jit, static_argnums=(7,))
def _calibrated(pose, covariance, per_frame, per_cov, big, usable, probes, with_bias):
    d, s_dd, p_dd, _, ok = _scatter_terms(pose, covariance, per_frame, per_cov, big, usable)
    bigj = jnp.asarray(big, covariance.dtype)
    okf = ok[:, None].astype(covariance.dtype)
    e, x = probes
    rho = jnp.sum(okf * jnp.mean(x**2, 0), 0) / jnp.maximum(jnp.sum(okf * p_dd, 0), 1e-300)
    if with_bias:
        length = jnp.where(ok[:, None], s_dd / jnp.where(p_dd > 0, p_dd, 1.0), jnp.nan)
        cutoff = 2.83 / jnp.maximum(jnp.nanmedian(length, 0), 1.0)
        data = _band_powers(d, ok, cutoff)  # (B, 6)
        noise = _band_powers(e - x, ok, cutoff)  # (K, B, 6)
        excess = data - jnp.mean(noise, 0)
        se = jnp.std(noise, 0, ddof=1)
        upper = (jnp.arange(_NUM_BANDS) > 0)[:, None] & (excess > _BAND_SE * se)
        b2 = jnp.maximum(excess[0], 0.0) + jnp.sum(jnp.where(upper, excess, 0.0), 0)
    else:
        b2 = jnp.zeros(6, covariance.dtype)
    # D C D on the detector axes, back to world axes (Bᵀ D B C Bᵀ D B), plus the bias. A
    # frame bridged by the prior (no usable measurement) keeps at least its posterior
    # variance: its error is the motion in the gap, which is what P describes
    scale = jnp.where(usable[:, None], rho[None], jnp.maximum(rho, 1.0)[None])  # (T, 6)
    m = jnp.einsum("ji,tj,jk->tik", bigj, jnp.sqrt(scale), bigj)
    cov = jnp.einsum("tij,tjk,tlk->til", m, covariance, m)
    return cov + (bigj.T @ jnp.diag(b2) @ bigj)[None]


def _noise_autocorrelation(residuals_px, ok, max_lag):
    """Pooled autocorrelation `κ(k)`, k = 1…max_lag, of the per-frame solve's marker
    residuals over frames `ok` (every bead and coordinate a series; NaN = not seen), and the
    number of products behind each lag. The lagged sums are products of FFTs (zero-padded to
    twice the length: no wrap-around), O(T log T) instead of O(T × max_lag)."""
    r = np.where(ok[:, None, None], np.asarray(residuals_px, float), np.nan)
    r = r.reshape(r.shape[0], -1)
    valid = np.isfinite(r)
    r = np.where(valid, r, 0.0)
    c0 = np.sum(r * r) / max(valid.sum(), 1)
    size = 1 << int(np.ceil(np.log2(2 * r.shape[0])))

    def lagged(x):  # Σ_t x[t] x[t+k] pooled over series, k = 1…max_lag
        f = np.fft.rfft(x, n=size, axis=0)
        return np.fft.irfft(np.sum(f * np.conj(f), axis=1), n=size)[1:max_lag + 1]

    sums = lagged(r)
    pairs = np.rint(lagged(valid.astype(float)))
    good = (pairs > 0) & (c0 > 0)
    kappa = np.where(good, sums / np.maximum(pairs, 1.0) / max(c0, 1e-300), 0.0)
    return kappa, pairs


def _fit_ar1(kappa):
    """`κ(k) ≈ φ aᵏ`: the share `φ ∈ [0, 1]` of the centroid noise that is correlated and
    its lag-one correlation `a`, by least squares over a grid of correlation lengths."""
    lags = np.arange(1, kappa.size + 1)
    best = (np.inf, 0.0, 0.0)
    for length in np.geomspace(0.5, max(4.0 * kappa.size, 1.0), 48):
        a = np.exp(-1.0 / length)
        basis = a**lags
        phi = float(np.clip(np.dot(kappa, basis) / np.dot(basis, basis), 0.0, 1.0))
        err = float(np.sum((kappa - phi * basis) ** 2))
        if err < best[0]:
            best = (err, phi, a)
    return best[1], best[2]


def _noise_model(init: PoseFit, usable, correlated_noise: bool):
    """`(φ, a)`: the share of the centroid noise's variance that is correlated in time and
    its lag-one correlation, `κ(k) ≈ φ aᵏ` fitted to the autocorrelation of the per-frame
    solve's residuals; `(0, 0)` (white noise) unless the residuals show a correlation beyond
    their sampling noise, or with `correlated_noise=False`.

    The motion prior averages each DOF over an effective `L = S/P` frames (per-frame over
    smoothed variance), which divides white noise by `L` but not a slowly drifting centroid
    error (bead/model mismatch, a moving background): that part passes almost unchanged.
    `_noise_probes` draws noise of this model through the smoother, so the reported
    covariances carry it. Host-side: the residuals do not depend on the smoothed poses."""
    num = init.pose.batch_shape[0]
    ok = usable & np.isin(np.asarray(init.status), _GOOD)
    max_lag = int(min(200, max(num // 3, 1)))
    if not correlated_noise or ok.sum() < 10 or max_lag < 2:
        return np.zeros(2)
    kappa, num_pairs = _noise_autocorrelation(init.residuals_px, ok, max_lag)
    phi, a = _fit_ar1(kappa)
    # only a correlation the residuals show beyond their sampling noise (3 SE of the fitted
    # φ aᵏ projected on κ, with SE(κ(k)) = 1/√pairs(k)): short sequences are not widened
    # by noise in κ
    basis = a ** np.arange(1, max_lag + 1)
    se = np.sqrt(np.sum(basis**2 / np.maximum(num_pairs, 1))) / max(np.sum(basis**2), 1e-300)
    if phi <= 3.0 * se:
        return np.zeros(2)
    return np.array([phi, a])


# statuses of the per-frame solve whose pose is a measurement worth keeping; every other
# frame (too few markers, degenerate, behind the source, not converged, failing the residual
# test) is bridged by the motion prior
def _num_probes(num_frames: int) -> int:
    """Probes per call: 64 up to 512 frames (where they cost nothing), 16 at 2,048, 8 from
    4,096 frames on (their frames give many independent samples; ~60 ms at 10,240)."""
    return int(np.clip(32768 // max(num_frames, 1), 8, 64))


def _noise_probes(solver, state, usable, real, frame, noise_model):
    """The smoother's response to the centroid noise, by fixed random draws (`_num_probes`).
    Per draw and measured frame, `g = Jᵀε` for unit whitened pixel noise `ε` is drawn as
    `C ξ` (`F = JᵀJ = C Cᵀ`, the frame's information on the detector axes; `ξ` standard
    normal, a share `φ` of its variance correlated from frame to frame as `aᵏ`,
    `noise_model = (φ, a)` as `_noise_model` fits it to the per-frame residuals). From it the
    per-frame least-squares poses' noise `e = F⁻¹ g` (frame by frame) and the smoothed
    track's `x = M g` (one banded solve with the factor at the solution, `M` its inverse).
    On the detector axes, `(K, T, 6)` each: `mean(x²)` is the smoothed poses' noise variance
    (the exact response of the linearised joint smoother, its coupling of rotations and
    translations included, which a per-DOF formula misses by up to 2-3x for slowly drifting
    noise), and `e - x` is what the per-frame-minus-smoothed scatter is when the track has no
    bias. Fixed key: the same draws in every call (deterministic results, one compiled
    executable per size bucket)."""
    jf = state.frames  # (T, m, 6): the frame rows of J (whitened), zeros for hidden markers
    num = jf.shape[0]
    shape = (_num_probes(num), num, 6)
    # the per-frame information on the detector axes (u, v, out-of-plane for the rotation and
    # the translation), so that the draws, and with them the reported covariances, do not
    # depend on the orientation of the world frame
    big = _detector_block(frame)
    info = jnp.einsum("ij,tjk,lk->til", big, batched_gram(jf, jf), big)
    measured = usable & real
    chol = jnp.linalg.cholesky(jnp.where(measured[:, None, None], info,
                                         jnp.eye(6, dtype=jf.dtype)))
    k_white, k_slow = jax.random.split(jax.random.PRNGKey(0))
    white = jax.random.normal(k_white, shape, jf.dtype)
    phi, a = noise_model[0], noise_model[1]

    def ar1(kicks):
        def step(prev, kick):
            nxt = a * prev + jnp.sqrt(1.0 - a * a) * kick
            return nxt, nxt

        _, rest = jax.lax.scan(step, kicks[:, 0], jnp.moveaxis(kicks[:, 1:], 1, 0))
        return jnp.concatenate([kicks[:, :1], jnp.moveaxis(rest, 0, 1)], axis=1)

    slow = jax.lax.cond(phi > 0, lambda: ar1(jax.random.normal(k_slow, shape, jf.dtype)),
                        lambda: jnp.zeros(shape, jf.dtype))
    xi = jnp.sqrt(1.0 - phi) * white + jnp.sqrt(phi) * slow
    # Jᵀε of pixel noise ε is N(0, F) per frame, F = JᵀJ = C Cᵀ: drawn as C ξ (6 normals a
    # frame instead of one per residual; the time correlation is carried by ξ, exact while the
    # Jacobian changes little over the correlation time)
    g_det = jnp.where(measured[None, :, None], jnp.einsum("tij,ktj->kti", chol, xi), 0.0)
    x = solver.solve_normal_many(state, g_det @ big)  # world axes
    e_det = jnp.moveaxis(jax.scipy.linalg.cho_solve((chol, True), jnp.moveaxis(g_det, 0, -1)),
                         -1, 0)
    e_det = jnp.where(measured[None, :, None], e_det, 0.0)
    return e_det, x @ big.T
