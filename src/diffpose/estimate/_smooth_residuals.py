"""The residuals of `solve_smoothed`'s joint problem: every visible marker's reprojection
residual over σ (Huber-weighted when asked) and the white-noise-acceleration prior's
normalised accelerations on the detector axes (pseudo-Huber with Newton's curvature when
robust), for the whole sequence as one pytree."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..geometry import Pose
from ..geometry import so3 as _so3
from ._camera import retracted_residuals


def _world_rotvec_increments(q_from, q_to):
    """`log(R_to R_fromᵀ)` for quaternion arrays `(…,4)`."""
    return _so3.rotvec_from_quat(_so3.quat_multiply(q_to, _so3.quat_conjugate(q_from)))


@jax.custom_jvp
def _newton_huber(r, c):
    """Residuals whose least squares is the pseudo-Huber loss
    `ρ_c(r) = 2c² (√(1 + (r/c)²) - 1)` (quadratic below `c`, linear above; smooth, so that
    Gauss–Newton converges instead of oscillating at the kink of the plain Huber loss), with
    the curvature of Newton's method.

    Gauss–Newton on `√ρ` (the obvious residual) over-estimates the curvature where the loss is
    linear and converges linearly (a robust pass needed 8 steps at 10,000 frames). Here the
    value is `g = ½ρ'/√(½ρ'')` and the derivative JAX sees is `√(½ρ'')` (Triggs et al.,
    Bundle adjustment — a modern synthesis, 2000, §4.3, for a scalar residual): the gradient
    `Σ g g' ∇r = Σ ½ρ' ∇r` and the Gauss–Newton matrix `Σ ½ρ'' ∇r ∇rᵀ` are those of the
    pseudo-Huber cost, so the minimiser is the same and the steps are Newton's (4 at 10,000
    frames). The scale `√(½ρ'')` is held constant inside the derivative, so that second
    derivatives (the implicit adjoint's Hessian) are also the pseudo-Huber cost's. `c = inf`
    is the identity (a Gaussian prior)."""
    return r * (1.0 + (r / c) ** 2) ** 0.25


@_newton_huber.defjvp
def _newton_huber_jvp(primals, tangents):
    r, c = primals
    dr, dc = tangents
    x2 = (r / c) ** 2
    scale = jax.lax.stop_gradient((1.0 + x2) ** -0.75)  # √(½ρ''(r))
    # d/dc chosen so that d(g g')/dc = ∂(½ρ')/∂c = r x² (1 + x²)^(-3/2) / c
    by_c = jax.lax.stop_gradient(r * x2 * (1.0 + x2) ** -0.75 / c)
    return _newton_huber(r, c), scale * dr + by_c * dc


def _huber_scale(r, c):
    """The prior's normalised accelerations `r` under the pseudo-Huber loss of threshold `c`
    (`None`: Gaussian): see `_newton_huber`."""
    if c is None:
        return r
    return _newton_huber(r, jnp.broadcast_to(c, r.shape))


def _prior_residuals(base: Pose, y, times, frame, sqrt_q, prior_huber=None):
    """The prior's normalised accelerations `(T-2, 6)` of the poses `base.retract(y)`.

    The translations' differences are taken as `Δbase + Δy`, not as differences of the
    retracted translations: those are ~700 mm from the source, and in float32 their rounding
    (~6e-5 mm) made the out-of-plane accelerations jitter by several hundredths of the prior's
    SD from one Gauss–Newton step to the next, so that the solve never met its tolerance."""
    h = jnp.diff(times)
    hbar = 0.5 * (h[:-1] + h[1:])
    quats = base.retract(y).quaternion_wxyz
    omega = _world_rotvec_increments(quats[:-1], quats[1:]) / h[:, None]
    vel = (jnp.diff(base.translation_mm, axis=0) + jnp.diff(y[:, 3:], axis=0)) / h[:, None]
    acc = jnp.concatenate([jnp.diff(omega, axis=0), jnp.diff(vel, axis=0)], axis=-1)
    acc_det = jnp.concatenate([acc[:, :3] @ frame.T, acc[:, 3:] @ frame.T], axis=-1)
    return _huber_scale(acc_det / (jnp.sqrt(hbar)[:, None] * sqrt_q), prior_huber)


def _frame_residuals(y, base: Pose, markers, pixels, weights, cam, inv_sigma, huber):
    """Every frame's reprojection residuals over σ at `base.retract(y)`, `(T, 2n)`. Through
    `retracted_residuals`, whose JVP is the analytic Jacobian: the banded solver's 6 probes of
    the frame blocks cost a product each, not forward-mode autodiff through the projection."""
    def one(y_t, b, px, w):
        r = retracted_residuals(y_t, (b, markers, px, w, cam)) * inv_sigma
        if huber is not None:
            s2 = jnp.sum(r**2, axis=-1, keepdims=True)
            big = s2 > huber**2
            s = jnp.sqrt(jnp.where(big, s2, 1.0))
            # √ρ scaling of the Huber loss: ρ(s) = 2c s - c² beyond c
            r = jnp.where(big, r * jnp.sqrt(jnp.maximum(2 * huber / s - huber**2 / s2, 0.0)),
                          r)
        return r.reshape(-1)

    return jax.vmap(one)(y, base, pixels, weights)


def _residuals(y, args):
    (base, markers, pixels, weights, cam, inv_sigma, times, frame, sqrt_q, huber, prior_huber,
     real) = args
    frames = _frame_residuals(y, base, markers, pixels, weights, cam, inv_sigma, huber)
    # Frames that only pad the sequence to its compile bucket are pinned to their base pose
    # (a unit residual on y) and left out of the prior. Left to follow the prior's
    # extrapolation, a tail of a few hundred marker-less frames under a stiff prior made the
    # last super-block of the banded Cholesky lose every digit (a 10,000-frame knee: all
    # frames NOT_CONVERGED, "singular").
    pad = (1.0 - real.astype(y.dtype))[:, None]
    prior = _prior_residuals(base, y, times, frame, sqrt_q, prior_huber)
    return {
        "frames": jnp.concatenate([frames, pad * y], axis=-1),
        "prior": prior * real[2:, None].astype(y.dtype),
    }


def _objective(y, args):
    """The joint problem's cost at `y`: half the sum of squares of the frame residuals (whose
    marker Huber scaling is `√ρ`) plus the prior's pseudo-Huber cost `Σ ½ρ_c(a)`, written as
    `a² / (1 + √(1 + (a/c)²))` (`½a²` at `c = inf`). Not `½ Σ _residuals²`: the robust prior's
    residuals carry Newton's curvature, not the cost's value (`_newton_huber`)."""
    prior_huber = args[10]
    # the same residuals with the Gaussian prior: `prior` is then the accelerations `a`
    res = _residuals(y, args[:10] + (None,) + args[11:])
    a = res["prior"]
    if prior_huber is None:
        prior = 0.5 * jnp.sum(a**2)
    else:
        x = a / jnp.broadcast_to(prior_huber, a.shape)
        prior = jnp.sum(a**2 / (1.0 + jnp.sqrt(1.0 + x**2)))
    return 0.5 * jnp.sum(res["frames"] ** 2) + prior
