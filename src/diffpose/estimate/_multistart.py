"""The default per-frame solve of `solve_sequence` as one loop over a batch of frames.

Per frame: `gn_steps` damped Gauss–Newton steps from each of the two scaled-orthographic
hypotheses (or `init` twice), the same from the planar mirror of the better of the two
(`mirror_pose`), then safeguarded Gauss–Newton from the best of the three to the statistical
tolerance. The values are those of `_refined_hypotheses(..., mirror=True)` followed by
`gauss_newton_converge` (`_camera.py`); what differs is the graph.

Written at the level of the batch, with one `lax.while_loop` whose iteration counter is
shared by all frames: an iteration is either one Gauss–Newton step of every frame still
running or, at the three phase changes (known in advance: the same iteration for every
frame), the load of every frame's next start, chosen by a `lax.cond` on that shared counter.
So the compiled frame holds one Gauss–Newton step instead of three copies (XLA's compile time
grows with the graph; issue 13), and no step is computed only to be thrown away.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..geometry import Pose
from ._camera import Camera, _damped_step, linearise, usum
from ._sop import mirror_pose


def _where(pred, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)


def solve_from_starts(markers, axes, px, w, cam: Camera, hyps: Pose, gn_steps: int,
                      max_steps: int, rel_tol: float, abs_tol: float):
    """The three refined starts and the converged solve of a batch of `B` frames.

    `px (B,n,2)`, `w (B,n)`, `axes (B,3,3)` each frame's visible markers' principal axes
    (`visible_axes`), `hyps` a `Pose` of batch shape `(B, 2)`. The convergence test is
    that of `gauss_newton_converge`. Returns `(poses (B,3), costs (B,3) (inf where not
    finite), best (B,), pose (B,), its Linearisation (B,), converging steps (B,), done (B,))`.
    """
    dtype = markers.dtype
    # int32 values (ints or traced scalars): the step counts only move the loop's phase
    # changes and its limit, so each value is not a new compile
    g = jnp.asarray(gn_steps, jnp.int32)
    load1, load2, load3 = g, 2 * g + 1, 3 * g + 2
    first = 3 * g + 3  # the first converging iteration
    # (the counter is int32: an "unlimited" max_steps near 2³¹ must not wrap the limit)
    limit = first + jnp.minimum(jnp.asarray(max_steps, jnp.int32), 2**31 - 1 - first)
    dof = jnp.maximum(2.0 * jax.vmap(usum)(w) - 6.0, 1.0)
    lam0 = jnp.asarray(1e-6, dtype)
    cost_batch = jax.vmap(lambda p, x, v: linearise(p, markers, x, v, cam).cost())

    def step_one(pose, cst, lam, done, k, dof_f, x, v, converging):
        # the linearisation is recomputed here rather than carried: it is cheap next to the
        # 6 × 6 solve, and a carry of 15 (B, n) arrays costs more in copies through the loop
        lin = linearise(pose, markers, x, v, cam)
        step, finite, grad = _damped_step(lin, lam)
        predicted = -sum(grad[a] * step[a] for a in range(6))
        now_done = (converging & finite & jnp.isfinite(cst)
                    & (predicted <= rel_tol * cst / dof_f + abs_tol))
        trial = pose.retract(step)
        cost_t = linearise(trial, markers, x, v, cam).cost()
        better = (cost_t < cst) & ~now_done
        new = (_where(better, trial, pose), jnp.where(better, cost_t, cst),
               jnp.where(better, lam * 0.1, lam * 10.0), now_done,
               k + converging.astype(k.dtype))
        # a frame that has converged keeps everything (as a vmapped while-loop does)
        return _where(done, (pose, cst, lam, done, k), new)

    def step_all(carry):
        it, pose, cst, lam, done, k, rq, rt, rc = carry
        pose, cst, lam, done, k = jax.vmap(
            step_one, in_axes=(0, 0, 0, 0, 0, 0, 0, 0, None))(
                pose, cst, lam, done, k, dof, px, w, it >= first)
        return it + 1, pose, cst, lam, done, k, rq, rt, rc

    def load_all(carry):
        it, pose, cst, lam, done, k, rq, rt, rc = carry
        slot = jnp.where(it == load1, 0, jnp.where(it == load2, 1, 2))
        put = jnp.arange(3) == slot
        rq = jnp.where(put[None, :, None], pose.quaternion_wxyz[:, None], rq)
        rt = jnp.where(put[None, :, None], pose.translation_mm[:, None], rt)
        rc = jnp.where(put[None], jnp.where(jnp.isfinite(cst), cst, jnp.inf)[:, None], rc)
        rows = jnp.arange(rq.shape[0])

        def mirror_start(_):
            b01 = jnp.where(rc[:, 0] <= rc[:, 1], 0, 1)
            best = Pose(rq[rows, b01], rt[rows, b01])
            return jax.vmap(lambda p, a, v: mirror_pose(p, markers, a, cam, v))(best, axes, w)

        def other_start(_):
            kb = jnp.argmin(rc, axis=1)
            second = Pose(hyps.quaternion_wxyz[:, 1], hyps.translation_mm[:, 1])
            best = Pose(rq[rows, kb], rt[rows, kb])
            return _where(it == load1, second, best)

        start = jax.lax.cond(it == load2, mirror_start, other_start, None)
        return (it + 1, start, cost_batch(start, px, w), jnp.full_like(lam, lam0), done, k,
                rq, rt, rc)

    def cond(carry):
        it, done = carry[0], carry[4]
        return jnp.any(~done) & (it < limit)

    def body(carry):
        it = carry[0]
        loading = (it == load1) | (it == load2) | (it == load3)
        return jax.lax.cond(loading, load_all, step_all, carry)

    num = px.shape[0]
    h0 = Pose(hyps.quaternion_wxyz[:, 0], hyps.translation_mm[:, 0])
    carry = (jnp.asarray(0, jnp.int32), h0, cost_batch(h0, px, w), jnp.full((num,), lam0),
             jnp.zeros((num,), bool), jnp.zeros((num,), jnp.int32),
             jnp.zeros((num, 3, 4), dtype), jnp.zeros((num, 3, 3), dtype),
             jnp.full((num, 3), jnp.inf, dtype))
    _, pose, _, _, done, k, rq, rt, rc = jax.lax.while_loop(cond, body, carry)
    lin = jax.vmap(lambda p, x, v: linearise(p, markers, x, v, cam))(pose, px, w)
    return Pose(rq, rt), rc, jnp.argmin(rc, axis=1), pose, lin, k, done
