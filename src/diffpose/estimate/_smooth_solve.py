"""The joint solve's iteration: Gauss–Newton steps with the banded solver, safeguarded by a
backtracking line search on the cost.

The robust prior's residuals carry Newton's curvature of the pseudo-Huber loss
(`_smooth_residuals._newton_huber`: 4 steps where Gauss–Newton on `√ρ` takes 8), and Newton's
method on a loss that is linear in its tails overshoots from a start where some normalised
accelerations are beyond the threshold: on knee, impact and near-static motions at 250 frames/s
the full steps raised the cost from the first step (4,333 → 4,712 → 69,340 → …, a singular
factor by the sixth), so every such robust pass failed and `solve_smoothed` returned its
Gaussian fallback. The Newton direction is still a descent direction (the curvature is
positive), so halving the step until the cost decreases enough (Armijo) makes the iteration
converge from any start and leaves it unchanged wherever the full steps already decrease the
cost (the Gaussian prior, and robust passes that converged before).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

from ._banded import BandedSequenceSolver
from ._smooth_residuals import _objective, _residuals

_ARMIJO = 1e-4  # sufficient decrease: cost(y + t d) ≤ cost(y) + _ARMIJO · t · ∇cost·d
_MAX_HALVINGS = 30
_ROUNDING_ULPS = 64  # the cost's rounding, in units of eps × |cost|


def _leaves(tree):
    return jax.tree_util.tree_leaves(tree)


def _small(diff, value, rtol, atol):
    """optimistix' Cauchy test: `max |diff| / (atol + rtol |value|) < 1` over a pytree."""
    return jnp.max(jnp.concatenate([jnp.ravel(jnp.abs(d) / (atol + rtol * jnp.abs(v)))
                                    for d, v in zip(_leaves(diff), _leaves(value),
                                                    strict=True)])) < 1


def gauss_newton_line_search(args, y0, solver: BandedSequenceSolver, max_steps: int, rtol,
                             atol):
    """Minimise the joint cost from `y0`; returns `(y, num_steps, result)` (`result` an
    `optx.RESULTS` member: successful, max steps reached, or a failure for a singular factor
    or a non-finite cost). Stops, as optimistix' `GaussNewton` does, once the last increment
    and the change of every residual it made are within `atol + rtol × |value|`, and counts
    its steps as optimistix does (linearisations, the last of which only tests that). Not
    differentiable (a `while_loop`): `solve_joint` adds the implicit adjoint."""
    fn = lambda v: _residuals(v, args)  # noqa: E731
    cost = lambda v: _objective(v, args)  # noqa: E731

    def body(carry):
        k, y, dy, r_prev, c_y, _, _ = carry
        r, jvp = jax.linearize(fn, y)
        done = (k > 0) & _small(dy, y, rtol, atol) & _small(
            jax.tree_util.tree_map(jnp.subtract, r, r_prev), r, rtol, atol)
        op = lx.FunctionLinearOperator(jvp, jax.eval_shape(lambda: y))
        d, solved, _ = solver.compute(solver.init(op, {}),
                                      jax.tree_util.tree_map(jnp.negative, r), {})
        # the cost's directional derivative: ∇cost = Jᵀr (the residuals' gradient is the
        # cost's also for the robust prior), so ∇cost·d = r·(J d)
        slope = sum(jnp.sum(a * b) for a, b in zip(_leaves(r), _leaves(jvp(d)), strict=True))

        # near the optimum the predicted decrease is below the cost's rounding: a step whose
        # cost is within that of sufficient decrease is accepted whole (halving it there
        # only leaves the iterate short of the optimum)
        noise = _ROUNDING_ULPS * jnp.finfo(y.dtype).eps * jnp.abs(c_y)

        def enough(t, c_t):
            return c_t <= c_y + _ARMIJO * t * slope + noise

        def short(s):
            t, c_t = s
            return ~enough(t, c_t) & (t > 2.0**-_MAX_HALVINGS)

        t, c_t = jax.lax.while_loop(short, lambda s: (0.5 * s[0], cost(y + 0.5 * s[0] * d)),
                                    (jnp.asarray(1.0, y.dtype), cost(y + d)))
        ok = (solved == lx.RESULTS.successful) & jnp.isfinite(c_t) & enough(t, c_t)
        bad = ~done & ~ok
        # as in optimistix, `max_steps` counts linearisations: the last one only tests
        # convergence, so `max_steps` allows `max_steps - 1` increments
        keep = done | bad | (k + 1 >= max_steps)
        step = jnp.where(keep, 0.0, t * d)
        return k + 1, y + step, step, r, jnp.where(keep, c_y, c_t), done, bad

    def cond(carry):
        k, _, _, _, _, done, bad = carry
        return (k < max_steps) & ~done & ~bad

    zeros = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype),
                                   jax.eval_shape(fn, y0))
    c0 = cost(y0)
    k, y, _, _, _, done, bad = jax.lax.while_loop(
        cond, body, (jnp.asarray(0), y0, jnp.zeros_like(y0), zeros, c0, jnp.asarray(False),
                     ~jnp.isfinite(c0)))
    result = optx.RESULTS.where(done, optx.RESULTS.successful, optx.RESULTS.where(
        bad, optx.RESULTS.nonlinear_divergence, optx.RESULTS.nonlinear_max_steps_reached))
    return y, k, result


def solve_joint(args, y0, solver: BandedSequenceSolver, max_steps: int, rtol, atol,
                traced: bool):
    """`gauss_newton_line_search` from `y0`; where the result may be differentiated
    (`traced`), optimistix' Gauss–Newton then starts at that solution (it stops after one
    step) for its implicit adjoint, which differentiates the optimum whatever path led to it.
    Returns `(y, num_steps, result)`."""
    fixed = jax.lax.stop_gradient((args, y0))
    y, k, result = gauss_newton_line_search(*fixed, solver, max_steps, rtol, atol)
    if not traced:
        return y, k, result
    sol = optx.least_squares(_residuals, optx.GaussNewton(rtol=rtol, atol=atol,
                                                          linear_solver=solver),
                             jax.lax.stop_gradient(y), args, max_steps=max_steps, throw=False,
                             adjoint=optx.ImplicitAdjoint(linear_solver=solver))
    result = optx.RESULTS.where(result == optx.RESULTS.successful, sol.result, result)
    return sol.value, k + sol.stats["num_steps"], result
