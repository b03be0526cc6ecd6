"""The arrow-structured linear solver of `refine_jointly`: many frames' pose blocks coupled only
through the shared calibration parameters θ, so `JᵀJ` is block-diagonal with a dense border;
solved by the Schur complement on θ (a lineax solver, also for optimistix' implicit adjoint)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx


# --- the linear solver -----------------------------------------------------------------------
class ArrowState(eqx.Module):
    a: jnp.ndarray  # (T, m, 6) pose blocks A_t of J
    perp: jnp.ndarray  # (T, m, p) B_t - A_t Z_t: the border with the pose columns projected out
    z: jnp.ndarray  # (T, 6, p) Z_t = U_t⁻¹ W_t
    extra: jnp.ndarray  # (T,) weight of each frame's extra rows (√λ, or 1 for an empty frame)
    chol_u: jnp.ndarray  # (T, 6, 6) Cholesky factors of U_t = A_tᵀA_t + extra² I
    c: jnp.ndarray | None  # (q, p) prior rows of J
    sqrt_lam: jnp.ndarray | None  # Levenberg–Marquardt damping √λ (damped operators only)
    chol_s: jnp.ndarray  # (p, p) Cholesky factor of the Schur complement S


def _cho_solve(low, rhs):
    tri = jax.scipy.linalg.solve_triangular
    return tri(low.T, tri(low, rhs, lower=True), lower=False)


class ArrowLinearSolver(lx.AbstractLinearSolver):
    """Least-squares solves for Jacobians with arrow structure, by the Schur complement.

    The operator maps `{"poses": (T, 6), "theta": (p,)}` to `{"frames": (T, m)}` (plus
    `"prior": (q,)` when present), with frame `t`'s rows depending on `poses[t]` and `theta`
    only; or it is optimistix' Levenberg–Marquardt operator `y ↦ (J y, √λ y)`. Returns the
    least-squares solution `(JᵀJ + λI)⁻¹ Jᵀ v`. Frames whose rows are all zero (no visible
    marker) get `U_t = I`, i.e. a zero increment. Sizes are read from the operator, so the
    solver has no configuration.
    """

    def init(self, operator, options):
        del options
        struct = operator.in_structure()
        num, p = struct["poses"].shape[0], struct["theta"].shape[0]
        dtype = struct["theta"].dtype
        probes = {
            "poses": jnp.concatenate([
                jnp.broadcast_to(jnp.eye(6, dtype=dtype)[:, None, :], (6, num, 6)),
                jnp.zeros((p, num, 6), dtype)]),
            "theta": jnp.concatenate([jnp.zeros((6, p), dtype), jnp.eye(p, dtype=dtype)]),
        }
        out = jax.vmap(operator.mv)(probes)
        damped = isinstance(out, tuple)
        res, sqrt_lam = (out[0], out[1]["theta"][6, 0]) if damped else (out, None)
        a = jnp.moveaxis(res["frames"][:6], 0, -1)
        b = jnp.moveaxis(res["frames"][6:], 0, -1)
        c = res["prior"][6:].T if "prior" in res else None
        eye6 = jnp.eye(6, dtype=dtype)
        # Each frame gets six extra rows `extra · I`: √λ for the damping, 1 for a frame
        # without rows (a zero increment).
        empty = jnp.sum(a**2, axis=(1, 2)) == 0
        lam = jnp.zeros((), dtype)
        if sqrt_lam is not None:  # damped
            # λ → ∞ (optimistix' "no step") would overflow; the step is ~0 either way.
            lam = jnp.minimum(sqrt_lam**2, jnp.asarray(1e100 if dtype == jnp.float64 else 1e30,
                                                       dtype))
        extra = jnp.sqrt(lam) + empty.astype(dtype)
        u = jnp.einsum("tmi,tmj->tij", a, a) + (extra**2)[:, None, None] * eye6
        chol_u = jnp.linalg.cholesky(u)
        z = jax.vmap(_cho_solve)(chol_u, jnp.einsum("tmi,tmj->tij", a, b))
        # S = Σ_t |[B_t; 0] - [A_t; extra I] Z_t|² + CᵀC + λI, from the projected columns
        # rather than as Σ BᵀB - Σ WᵀU⁻¹W: where the poses nearly absorb a geometry column
        # (a principal-point shift looks like a camera turn) S ≪ Σ BᵀB, and that difference
        # would cost digits in proportion; a squared residual costs none.
        perp = b - jnp.einsum("tmi,tij->tmj", a, z)
        s = (jnp.einsum("tmi,tmj->ij", perp, perp)
             + jnp.einsum("t,tki,tkj->ij", extra**2, z, z) + lam * jnp.eye(p, dtype=dtype))
        if c is not None:
            s = s + c.T @ c
        chol_s = jnp.linalg.cholesky(0.5 * (s + s.T))
        return ArrowState(a, perp, z, extra, chol_u, c, sqrt_lam, chol_s)

    def compute(self, state: ArrowState, vector, options):
        del options
        res, damp = vector if isinstance(vector, tuple) else (vector, None)
        r = res["frames"]
        g_pose = jnp.einsum("tmi,tm->ti", state.a, r)
        g_theta = jnp.einsum("tmj,tm->j", state.perp, r)
        if damp is not None:
            # the extra rows' right-hand side (zero in optimistix' use, kept for exactness)
            g_pose = g_pose + state.extra[:, None] * damp["poses"]
            g_theta = (g_theta - jnp.einsum("t,tij,ti->j", state.extra, state.z, damp["poses"])
                       + state.sqrt_lam * damp["theta"])
        if state.c is not None:
            g_theta = g_theta + state.c.T @ res["prior"]
        d_theta = _cho_solve(state.chol_s, g_theta)
        d_pose = (jax.vmap(_cho_solve)(state.chol_u, g_pose)
                  - jnp.einsum("tij,j->ti", state.z, d_theta))
        ok = jnp.all(jnp.isfinite(d_theta)) & jnp.all(jnp.isfinite(d_pose))
        result = lx.RESULTS.where(ok, lx.RESULTS.successful, lx.RESULTS.singular)
        return ({"poses": jnp.where(ok, d_pose, 0.0), "theta": jnp.where(ok, d_theta, 0.0)},
                result, {})

    def transpose(self, state, options):
        raise NotImplementedError("ArrowLinearSolver: transpose of a least-squares solve (no "
                                  "reverse-mode differentiation through refine_jointly)")

    def conj(self, state, options):
        return state, options

    def assume_full_rank(self):
        return True

    @staticmethod
    def marginal_covariances(state: ArrowState):
        """`(JᵀJ)⁻¹`'s geometry block `(p, p)`, its diagonal pose blocks `(T, 6, 6)` and its
        pose-geometry blocks `(T, 6, p)`."""
        p = state.chol_s.shape[0]
        s_inv = _cho_solve(state.chol_s, jnp.eye(p, dtype=state.chol_s.dtype))
        s_inv = 0.5 * (s_inv + s_inv.T)
        eye6 = jnp.eye(6, dtype=state.chol_s.dtype)
        u_inv = jax.vmap(lambda low: _cho_solve(low, eye6))(state.chol_u)
        pose = u_inv + jnp.einsum("tij,jk,tlk->til", state.z, s_inv, state.z)
        return s_inv, 0.5 * (pose + jnp.swapaxes(pose, 1, 2)), -state.z @ s_inv


# --- the problem -------------------------------------------------------------------------------
