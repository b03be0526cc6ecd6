"""A lineax solver for block-banded least-squares and symmetric systems, in O(T).

The whole-sequence problem of `solve_smoothed` has unknowns `y (T, 6)` (one pose increment per
frame) and residuals `{"frames": (T, m), "prior": (T-2, 6)}`: frame `t`'s reprojection residuals
depend on `y[t]` only, prior residual `k` on `y[k], y[k+1], y[k+2]`. So the Jacobian has at most
three non-zero blocks per row block and columns of frames `t ≡ c (mod 3)` never share a row:
6 JVPs recover the frame blocks and 18 coloured JVPs of the prior part (`J @ P_c`, one per
colour and coordinate; 9 for a separable prior, `band_from_jacobian`) the prior blocks. The
normal matrix `JᵀJ` is then block-pentadiagonal (half-bandwidth 2 frames) and is factorised as
a block-tridiagonal matrix of super-blocks of `SUPER` = 2 frames (12 × 12; 4 frames of 24 × 24
took as long) by a `lax.scan`, which keeps the inverses of the diagonal factors for the solves
and the selected inversion — linear time and memory, no dense `6T × 6T` matrix anywhere.

The same solver handles the square symmetric operator that optimistix' implicit adjoint hands
it (the Hessian of the least-squares cost, same band): there 30 probes with colours `t mod 5`
recover the band.
"""

from __future__ import annotations

from typing import cast

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx

SUPER = 2  # frames per super-block; must be ≥ the half-bandwidth (2)


def _probes(num_frames, colours, dtype):
    """`(colours * 6, T, 6)` probe vectors: ones on frames of one colour in one coordinate."""
    t = jnp.arange(num_frames)
    out = []
    for c in range(colours):
        sel = (t % colours == c).astype(dtype)
        for d in range(6):
            out.append(jnp.zeros((num_frames, 6), dtype).at[:, d].set(sel))
    return jnp.stack(out)


def _separable_probes(num_frames, dtype):
    """`(9, T, 6)`: ones on frames of one colour in rotation coordinate `j` and translation
    coordinate `j` together (colour-major)."""
    t = jnp.arange(num_frames)
    out = []
    for c in range(3):
        sel = (t % 3 == c).astype(dtype)
        for d in range(3):
            out.append(jnp.zeros((num_frames, 6), dtype).at[:, d].set(sel).at[:, 3 + d].set(sel))
    return jnp.stack(out)


def band_from_jacobian(operator, num_frames, dtype, separable=False):
    """Blocks of J: per-frame rows `(T, m, 6)` and prior rows `(T-2, 3, 6, 6)`.

    `separable`: the prior's rows 0-2 depend on coordinates 0-2 only and rows 3-5 on 3-5 only
    (the smoother's prior: rotational accelerations depend on the rotation increments alone,
    translational ones on the translations), so one probe carries a rotation and a
    translation coordinate at once: 9 JVPs of the prior instead of 18."""
    # a frame's residuals depend on its own increment only: one probe per coordinate (all
    # frames at once) recovers their blocks; the prior rows need the 3 colours. Only the
    # part of the JVP that each uses is computed (the rest is dead code to XLA).
    frames = jax.vmap(lambda p: operator.mv(p)["frames"])(_probes(num_frames, 1, dtype))
    frames = jnp.moveaxis(frames, 0, -1)  # (T, m, 6)
    if separable:
        pr = jax.vmap(lambda p: operator.mv(p)["prior"])(_separable_probes(num_frames, dtype))
        pr = pr.reshape(3, 3, num_frames - 2, 6)  # (colour, coord j, K, rows)
        zero = jnp.zeros_like(pr[..., :3])
        pr = jnp.concatenate([jnp.concatenate([pr[..., :3], zero], -1),   # rotation coords
                              jnp.concatenate([zero, pr[..., 3:]], -1)], axis=1)
    else:
        pr = jax.vmap(lambda p: operator.mv(p)["prior"])(_probes(num_frames, 3, dtype))
        pr = pr.reshape(3, 6, num_frames - 2, 6)  # (colour, coord, K, 6)
    k = jnp.arange(num_frames - 2)
    prior = jnp.stack(
        [jnp.moveaxis(pr[(k + j) % 3, :, k, :], 1, -1) for j in range(3)], axis=1
    )  # (K, 3, 6 rows, 6 coords)
    return frames, prior


def batched_gram(a, b):
    """`Σ_m a[t, m, i] b[t, m, j]` → `(T, i, j)`, as `m` broadcast products added one by one.

    XLA's CPU backend runs the same contraction as an einsum (batched small matrix products)
    4-5× slower: 2.7 vs 0.5 ms for `T` = 10,240, `m` = 12, 6 × 6."""
    out = a[:, 0, :, None] * b[:, 0, None, :]
    for m in range(1, a.shape[1]):
        out = out + a[:, m, :, None] * b[:, m, None, :]
    return out


def batched_transpose_apply(a, v):
    """`Σ_m a[t, m, i] v[t, m]` → `(T, i)` (the batched `aᵀ v`), unrolled over `m` for the
    same reason as `batched_gram`."""
    out = a[:, 0, :] * v[:, 0, None]
    for m in range(1, a.shape[1]):
        out = out + a[:, m, :] * v[:, m, None]
    return out


def _normal_band(frames, prior, num_frames):
    """`JᵀJ` band: `B0 (T,6,6)` diagonal, `B1 (T,6,6)` = A[t,t+1], `B2 (T,6,6)` = A[t,t+2]."""
    b0 = batched_gram(frames, frames)
    b1 = jnp.zeros_like(b0)
    b2 = jnp.zeros_like(b0)
    for a in range(3):
        b0 = b0.at[a:num_frames - 2 + a].add(batched_gram(prior[:, a], prior[:, a]))
        for b in range(a + 1, 3):
            blk = batched_gram(prior[:, a], prior[:, b])
            if b - a == 1:
                b1 = b1.at[a:num_frames - 2 + a].add(blk)
            else:
                b2 = b2.at[a:num_frames - 2 + a].add(blk)
    return b0, b1, b2


def _band_from_square(operator, num_frames, dtype):
    probes = _probes(num_frames, 5, dtype)
    cols = jax.vmap(operator.mv)(probes).reshape(5, 6, num_frames, 6)  # (c, coord, T, 6)
    t = jnp.arange(num_frames)

    def block(offset):  # A[t, t+offset] as (T, 6 rows, 6 cols)
        j = jnp.clip(t + offset, 0, num_frames - 1)
        blk = jnp.moveaxis(cols[j % 5, :, t, :], 1, -1)
        valid = (t + offset < num_frames)[:, None, None]
        return jnp.where(valid, blk, 0.0)

    b0 = block(0)
    return 0.5 * (b0 + jnp.swapaxes(b0, 1, 2)), block(1), block(2)


def _super_blocks(b0, b1, b2):
    """Block-tridiagonal form: `D (S,n,n)` and `E (S,n,n)` = coupling of super-block s to s+1
    (`n = 6 SUPER`)."""
    t = b0.shape[0]
    s = -(-t // SUPER)
    pad = s * SUPER - t
    eye = jnp.broadcast_to(jnp.eye(6, dtype=b0.dtype), (pad, 6, 6))
    b0 = jnp.concatenate([b0, eye])
    b1 = jnp.concatenate([b1, jnp.zeros_like(eye)])
    b2 = jnp.concatenate([b2, jnp.zeros_like(eye)])
    b0, b1, b2 = (b.reshape(s, SUPER, 6, 6) for b in (b0, b1, b2))
    n = 6 * SUPER
    d = jnp.zeros((s, n, n), b0.dtype)
    e = jnp.zeros((s, n, n), b0.dtype)
    for a in range(SUPER):
        d = d.at[:, 6 * a:6 * a + 6, 6 * a:6 * a + 6].set(b0[:, a])
        for off, band in ((1, b1), (2, b2)):
            if a + off < SUPER:
                d = d.at[:, 6 * a:6 * a + 6, 6 * (a + off):6 * (a + off) + 6].set(band[:, a])
                d = d.at[:, 6 * (a + off):6 * (a + off) + 6, 6 * a:6 * a + 6].set(
                    jnp.swapaxes(band[:, a], 1, 2))
            else:
                b = a + off - SUPER
                e = e.at[:, 6 * a:6 * a + 6, 6 * b:6 * b + 6].set(band[:, a])
    return d, e, pad


def _mm(a, b):
    """`a @ b` of two small matrices as a broadcast product summed over the inner axis: inside
    a `lax.scan` step XLA's CPU backend runs this about twice as fast as a dot (the selected
    inversion 15 vs 8 ms at 10,240 frames)."""
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


def block_tridiagonal_cholesky(d, e):
    """`L` of `A = L Lᵀ` for block-tridiagonal SPD `A` (diagonal `d`, super-diagonal `e`).

    Returns the diagonal factors `L_s` and the sub-diagonal factors `C_s = L[s, s-1]`
    (`C_0 = 0`). Non-positive pivots give NaN, which callers turn into a status.
    """

    def scan_fn(carry, inputs):
        c_prev = carry
        d_s, e_s = inputs
        lower = jnp.linalg.cholesky(d_s - _mm(c_prev, c_prev.T))
        # next sub-diagonal block: C_{s+1} = E_sᵀ L_s^{-T}
        c_next = jax.scipy.linalg.solve_triangular(lower, e_s, lower=True).T
        return c_next, (lower, c_prev)

    zero = jnp.zeros_like(d[0])
    _, (lowers, cs) = jax.lax.scan(scan_fn, zero, (d, e))
    return lowers, cs


def inverse_lowers(lowers):
    """`L_s⁻¹` of every diagonal factor, batched (one triangular solve outside any scan), so
    that the solves and the selected inversion below are matrix products inside their scans:
    a triangular solve inside a `lax.scan` step costs XLA's CPU backend several times a 12 × 12
    product (the whole solve 12 vs 5 ms, the marginals 26 vs 17 ms at 10,240 frames)."""
    eye = jnp.eye(lowers.shape[-1], dtype=lowers.dtype)
    return jax.vmap(lambda lower: jax.scipy.linalg.solve_triangular(lower, eye, lower=True))(
        lowers)


def block_tridiagonal_solve_many(linv, cs, rhs):
    """Solve `L Lᵀ x = rhs` for `K` right-hand sides at once, `rhs (S, K, n)`, given `L_s⁻¹`
    (`inverse_lowers`) and `C_s`: the matrix-vector products as broadcast products summed
    (10 ms for 8 at 10,240 frames, against 26 ms for the `vmap` of a one-vector solve; one
    vector 4.2 ms, against 3.8 ms written with dots)."""

    def apply(m, v):  # (K, n): m @ v for each row v
        return jnp.sum(m[None] * v[:, None, :], axis=-1)

    def apply_t(m, v):  # (K, n): mᵀ @ v
        return jnp.sum(m[None] * v[:, :, None], axis=1)

    def fwd(y_prev, inputs):
        li, c, b = inputs
        y = apply(li, b - apply(c, y_prev))
        return y, y

    _, ys = jax.lax.scan(fwd, jnp.zeros_like(rhs[0]), (linv, cs, rhs))
    c_next = jnp.concatenate([cs[1:], jnp.zeros_like(cs[:1])])

    def bwd(x_next, inputs):
        li, c_n, y = inputs
        x = apply_t(li, y - apply_t(c_n, x_next))
        return x, x

    _, xs = jax.lax.scan(bwd, jnp.zeros_like(rhs[0]), (linv, c_next, ys), reverse=True)
    return xs


def block_tridiagonal_marginals(linv, cs):
    """Diagonal blocks `(S, n, n)` of `A⁻¹` from its factor (`L_s⁻¹`, `C_s`), by the backward
    recursion `Σ_s = L_s^{-T} (I + C_{s+1}ᵀ Σ_{s+1} C_{s+1}) L_s^{-1}` (selected inversion),
    written as `Σ_s = L_s^{-T} L_s^{-1} + M_sᵀ Σ_{s+1} M_s` with `M_s = C_{s+1} L_s^{-1}`:
    everything but the two products with `Σ_{s+1}` is batched outside the scan."""
    c_next = jnp.concatenate([cs[1:], jnp.zeros_like(cs[:1])])
    own = jnp.einsum("sji,sjk->sik", linv, linv)
    m = c_next @ linv

    def bwd(sigma_next, inputs):
        own_s, m_s = inputs
        sigma = own_s + _mm(m_s.T, _mm(sigma_next, m_s))
        sigma = 0.5 * (sigma + sigma.T)
        return sigma, sigma

    _, sigmas = jax.lax.scan(bwd, jnp.zeros_like(linv[0]), (own, m), reverse=True)
    return sigmas


class BandedState(eqx.Module):
    linv: jnp.ndarray  # L_s⁻¹ of the scaled matrix's diagonal factors (`inverse_lowers`)
    cs: jnp.ndarray
    scale: jnp.ndarray  # (T, 6): the factor is of diag(scale) A diag(scale) (`_unit_diagonal`)
    frames: jnp.ndarray | None
    prior: jnp.ndarray | None


def _unit_diagonal(b0, b1, b2):
    """The band of `D^{-1/2} A D^{-1/2}` (`D` = diag A) and `D^{-1/2}` `(T, 6)`.

    The unknowns mix radians and millimetres, well and badly measured directions: the
    diagonal of `JᵀJ` spans ~10⁷ (in-plane rotation against out-of-plane translation), which
    float32 cannot factorise (with JAX's x64 off every smoothed frame came back NOT_CONVERGED:
    Gauss–Newton steps of 0.02-0.04 that never shrank). Scaled to a unit diagonal, only the
    correlations between the unknowns are left for the Cholesky factor; in float64 the results
    are the same to rounding. A non-positive diagonal entry keeps scale 1 (its pivot fails)."""
    diag = jnp.diagonal(b0, axis1=1, axis2=2)
    s = jnp.where(diag > 0, 1.0 / jnp.sqrt(jnp.where(diag > 0, diag, 1.0)), 1.0)
    one = jnp.ones((2, 6), s.dtype)
    s1 = jnp.concatenate([s[1:], one[:1]])  # s[t + 1]
    s2 = jnp.concatenate([s[2:], one])  # s[t + 2]
    return (s[:, :, None] * b0 * s[:, None, :], s[:, :, None] * b1 * s1[:, None, :],
            s[:, :, None] * b2 * s2[:, None, :]), s


def _factor_band(b0, b1, b2, frames=None, prior=None) -> BandedState:
    (b0, b1, b2), scale = _unit_diagonal(b0, b1, b2)
    d, e, _ = _super_blocks(b0, b1, b2)
    lowers, cs = block_tridiagonal_cholesky(d, e)
    return BandedState(inverse_lowers(lowers), cs, scale, frames, prior)


def factor_least_squares(frames, prior, num_frames) -> BandedState:
    """Factor `JᵀJ` of a Jacobian given by its blocks (`frames (T, m, 6)`, `prior
    (T-2, 3, 6, 6)`, as `band_from_jacobian` returns them)."""
    return _factor_band(*_normal_band(frames, prior, num_frames), frames, prior)


class BandedSequenceSolver(lx.AbstractLinearSolver):
    """Least-squares / SPD solves for the whole-sequence problem's band structure (see module
    docstring). `num_frames` is static; the operator's input is `(T, 6)`."""

    num_frames: int = eqx.field(static=True)
    separable: bool = eqx.field(static=True, default=False)  # see `band_from_jacobian`

    def init(self, operator, options):
        del options
        dtype = jax.tree_util.tree_leaves(operator.in_structure())[0].dtype
        if isinstance(operator.out_structure(), dict):
            frames, prior = band_from_jacobian(operator, self.num_frames, dtype,
                                               self.separable)
            return factor_least_squares(frames, prior, self.num_frames)
        return _factor_band(*_band_from_square(operator, self.num_frames, dtype))

    def compute(self, state: BandedState, vector, options):
        del options
        t = self.num_frames
        if state.frames is not None:
            prior = cast(jnp.ndarray, state.prior)  # set together with `frames`
            rhs = batched_transpose_apply(state.frames, vector["frames"])
            for j in range(3):
                rhs = rhs.at[j:t - 2 + j].add(batched_transpose_apply(prior[:, j],
                                                                      vector["prior"]))
        else:
            rhs = vector
        x = self.solve_normal(state, rhs)
        ok = jnp.all(jnp.isfinite(x))
        result = lx.RESULTS.where(ok, lx.RESULTS.successful, lx.RESULTS.singular)
        return jnp.where(ok, x, 0.0), result, {}

    def solve_normal(self, state: BandedState, rhs):
        """`(JᵀJ)⁻¹ rhs` for a right-hand side `(T, 6)` already in parameter space."""
        return self.solve_normal_many(state, rhs[None])[0]

    def solve_normal_many(self, state: BandedState, rhs):
        """`(JᵀJ)⁻¹` applied to `K` right-hand sides `(K, T, 6)` in parameter space."""
        t = self.num_frames
        k = rhs.shape[0]
        s = state.linv.shape[0]
        pad = s * SUPER - t
        rhs = jnp.concatenate([rhs * state.scale, jnp.zeros((k, pad, 6), rhs.dtype)], axis=1)
        rhs = jnp.moveaxis(rhs.reshape(k, s, 6 * SUPER), 1, 0)  # (S, K, n)
        x = block_tridiagonal_solve_many(state.linv, state.cs, rhs)
        return jnp.moveaxis(x, 0, 1).reshape(k, s * SUPER, 6)[:, :t] * state.scale

    def transpose(self, state, options):
        if state.frames is not None:
            raise NotImplementedError("BandedSequenceSolver: transpose of a least-squares solve")
        return state, options

    def conj(self, state, options):
        return state, options

    def assume_full_rank(self):
        return True

    def marginal_covariances(self, state: BandedState):
        """Diagonal 6×6 blocks `(T, 6, 6)` of `(JᵀJ)⁻¹`."""
        sig = block_tridiagonal_marginals(state.linv, state.cs)
        s = sig.shape[0]
        blocks = jnp.stack([sig[:, 6 * a:6 * a + 6, 6 * a:6 * a + 6] for a in range(SUPER)],
                           axis=1)
        blocks = blocks.reshape(s * SUPER, 6, 6)[: self.num_frames]
        return state.scale[:, :, None] * blocks * state.scale[:, None, :]
