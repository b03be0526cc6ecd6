"""Automatic strength of the motion prior: maximum (restricted) marginal likelihood, per DOF.

Each DOF is treated as a 1-D linear-Gaussian model: the per-frame estimates `z_t` (from
`solve_sequence`) are the truth plus noise of their own variance `s_t²` (the per-frame
covariance), and the truth has white-noise acceleration of spectral density `q`:
`(x_{k+2}-x_{k+1})/h_{k+1} - (x_{k+1}-x_k)/h_k ~ N(0, q h̄_k)`. That prior is an intrinsic
Gaussian Markov random field (its null space, straight lines, gets a flat prior), so the
restricted marginal likelihood is

    log L(q) = -½ [zᵀRz - bᵀA⁻¹b] - ½ log det A - ½ (T-2) log q + const,

with `R = diag(1/s²)`, `P₁ = Dᵀ diag(1/h̄) D`, `A = R + P₁/q`, `b = R z`. `A` is pentadiagonal,
so every evaluation is one O(T) banded Cholesky (`lax.scan`); all DOFs and all grid values of
`q` run in the same scan. The maximiser is found on a log grid (coarse to fine) and refined by
a parabola through the best three points. A DOF that does not move has its likelihood
maximised at `q → 0`; `q` is floored where the prior is 10⁸ times stiffer than the
best-measured frame, which already makes that DOF's track a straight line. A DOF with no
finite variance at all gets the raw scale. (The same criterion as generalised maximum
likelihood for smoothing splines, Wahba 1985.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def second_difference_rows(h):
    """Coefficients `(K, 3)` of D and `h̄ (K,)` for sample spacings `h (T-1,)`."""
    h0, h1 = h[:-1], h[1:]
    coef = jnp.stack([1.0 / h0, -(1.0 / h0 + 1.0 / h1), 1.0 / h1], axis=-1)
    return coef, 0.5 * (h0 + h1)


def _pentadiagonal_bands(coef, hbar, num):
    """Bands `(a0 (T,), a1 (T-1,), a2 (T-2,))` of `P₁ = Dᵀ diag(1/h̄) D`."""
    w = 1.0 / hbar
    a0 = jnp.zeros(num, coef.dtype)
    a1 = jnp.zeros(num - 1, coef.dtype)
    a2 = jnp.zeros(num - 2, coef.dtype)
    k = num - 2
    for i in range(3):
        a0 = a0.at[i:i + k].add(w * coef[:, i] ** 2)
        for j in range(i + 1, 3):
            val = w * coef[:, i] * coef[:, j]
            if j - i == 1:
                a1 = a1.at[i:i + k].add(val)
            else:
                a2 = a2.at[i:i + k].add(val)
    return a0, a1, a2


def _loglik(a0, a1, a2, r, z, q):
    """Restricted log-likelihood for a batch: `r, z (B, T)`, `q (B,)`."""
    b = r * z
    lost_tol = max(1e-9, 1e3 * float(jnp.finfo(z.dtype).eps))
    diag = r + a0[None] / q[:, None]
    off1 = jnp.pad(a1, (1, 0))[None] / q[:, None]  # off1[t] = A[t, t-1]
    off2 = jnp.pad(a2, (2, 0))[None] / q[:, None]  # off2[t] = A[t, t-2]

    def step(carry, inputs):
        l0_1, l0_2, l1_1, w_1, w_2 = carry
        d, o1, o2, bt = inputs
        l2 = o2 / l0_2
        l1 = (o1 - l2 * l1_1) / l0_1
        pivot = d - l1**2 - l2**2
        # a pivot that lost (almost) all its digits to cancellation: the grid point is too stiff
        # for the dtype and is discarded rather than trusted (9 of float64's 16 digits; in
        # float32, 1000 ulp: at 1e-9 it detected nothing and the likelihood of stiff grid
        # points, all rounding, chose an out-of-plane prior 800x too stiff)
        lost = pivot <= lost_tol * jnp.abs(d)
        l0 = jnp.sqrt(jnp.maximum(pivot, 1e-300))
        w = (bt - l1 * w_1 - l2 * w_2) / l0
        return (l0, l0_1, l1, w, w_1), (jnp.log(l0), w, lost)

    ones = jnp.ones_like(q)
    zeros = jnp.zeros_like(q)
    init = (ones, ones, zeros, zeros, zeros)
    _, (logl0, w, lost) = jax.lax.scan(step, init, (diag.T, off1.T, off2.T, b.T))
    num = z.shape[1]
    quad = jnp.sum(r * z**2, axis=1) - jnp.sum(w**2, axis=0)
    ll = -0.5 * quad - jnp.sum(logl0, axis=0) - 0.5 * (num - 2) * jnp.log(q)
    return jnp.where(jnp.any(lost, axis=0) | ~jnp.isfinite(ll), -jnp.inf, ll)


@jax.jit
def select_strength(z, var, times):
    """ML process-noise densities `q (D,)` for per-DOF series `z (D, T)` with variances
    `var (D, T)` (`inf` = missing) sampled at `times (T,)`."""
    h = jnp.diff(times)
    coef, hbar = second_difference_rows(h)
    a0, a1, a2 = _pentadiagonal_bands(coef, hbar, z.shape[1])
    r = jnp.where(jnp.isfinite(var) & (var > 0), 1.0 / jnp.where(var > 0, var, 1.0), 0.0)
    z = jnp.where(r > 0, z, 0.0)
    # Remove each series' weighted straight-line fit. Lines are the prior's null space, so the
    # restricted likelihood is unchanged in exact arithmetic, but the Cholesky no longer has
    # to cancel ~750 mm offsets (which made the choice depend on where the world origin is).
    tt = times[None] - jnp.sum(r * times[None], axis=1, keepdims=True) / jnp.maximum(
        jnp.sum(r, axis=1, keepdims=True), 1e-300)
    zm = jnp.sum(r * z, axis=1, keepdims=True) / jnp.maximum(jnp.sum(r, axis=1, keepdims=True),
                                                             1e-300)
    slope = jnp.sum(r * tt * (z - zm), axis=1, keepdims=True) / jnp.maximum(
        jnp.sum(r * tt**2, axis=1, keepdims=True), 1e-300)
    z = jnp.where(r > 0, z - zm - slope * tt, 0.0)
    # scale of q from the raw second differences of the measurements
    dz = coef[:, 0] * z[:, :-2] + coef[:, 1] * z[:, 1:-1] + coef[:, 2] * z[:, 2:]
    both = (r[:, :-2] > 0) & (r[:, 1:-1] > 0) & (r[:, 2:] > 0)
    # (Δv)² / h̄ estimates q (the prior's variance of Δv is q h̄): the grid's centre, in the
    # density's own units (mm²/s³ or rad²/s³) whatever the unit of `times`
    raw = jnp.nanmedian(jnp.where(both, dz**2 / hbar, jnp.nan), axis=1)
    raw = jnp.where(jnp.isfinite(raw) & (raw > 0), raw, 1.0)
    # log10 grid of q / raw over [-10, 2] in quarter decades, searched coarse to fine: every
    # decade first, then the quarter decades within 1.25 decades of the best one. For a
    # unimodal likelihood this finds the same maximum and neighbours as the full 49-point
    # grid at half the cost (the scan's work is linear in the number of grid values).
    dofs = z.shape[0]

    def loglik_at(exps):  # exps (D, G) -> (D, G)
        g = exps.shape[1]
        q = (raw[:, None] * 10.0 ** exps).reshape(-1)
        ll = _loglik(a0, a1, a2, jnp.repeat(r, g, 0), jnp.repeat(z, g, 0), q)
        return ll.reshape(dofs, g)

    coarse = jnp.broadcast_to(jnp.linspace(-10.0, 2.0, 13), (dofs, 13))
    ll_c = loglik_at(coarse)
    centre = jnp.clip(coarse[:, 0] + jnp.argmax(ll_c, axis=1), -8.75, 0.75)
    exps = centre[:, None] + 0.25 * jnp.arange(-5, 6)[None]
    ll = loglik_at(exps)
    step = 0.25
    k = jnp.clip(jnp.argmax(ll, axis=1), 1, exps.shape[1] - 2)
    y0, y1, y2 = (jnp.take_along_axis(ll, (k + d)[:, None], 1)[:, 0] for d in (-1, 0, 1))
    finite = jnp.isfinite(y0) & jnp.isfinite(y1) & jnp.isfinite(y2)
    y0, y1, y2 = (jnp.where(finite, y, 0.0) for y in (y0, y1, y2))
    denom = y0 - 2 * y1 + y2
    ok = finite & (denom < 0)
    shift = jnp.where(ok, 0.5 * (y0 - y2) / jnp.where(ok, denom, -1.0), 0.0)
    best = jnp.take_along_axis(exps, k[:, None], 1)[:, 0] + jnp.clip(shift, -1.0, 1.0) * step
    ll = jnp.concatenate([ll_c, ll], axis=1)
    # no finite grid point at all (degenerate data): fall back to the raw scale
    best = jnp.where(jnp.any(jnp.isfinite(ll), axis=1), best, 0.0)
    # Beyond a prior-to-data stiffness ratio of 1e8 the track is a straight line already; a
    # stiffer prior only costs the nonlinear solve its precision (float64 round-off).
    has_data = jnp.any(r > 0, axis=1)
    q_floor = jnp.max(a0) / (1e8 * jnp.where(has_data, jnp.max(r, axis=1), 1.0))
    # A DOF without a single finite variance has no likelihood to maximise and no data scale:
    # it gets the grid's centre (the raw scale, 1 in the units of the series per unit of
    # time³ when there are no second differences either), not the floor, which would then be
    # ~1e293 (no prior at all on a DOF the data do not determine)
    return jnp.where(has_data, jnp.maximum(raw * 10.0**best, q_floor), raw)
