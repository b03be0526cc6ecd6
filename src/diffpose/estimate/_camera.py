"""The projection model in the form the solvers use, with an analytic Jacobian.

Written for one frame; the solvers batch it with `jax.vmap`.

Performance note: everything here is written as scalar-component arithmetic on `(n,)` arrays
(XLA's CPU backend runs tiny batched matrix products several times slower than the same
arithmetic written out), with each sum over markers one reduction (`usum`: written as `n - 1`
additions of slices it tripled the traced graph and was no faster at 10,000 frames). The maths
is the ordinary pinhole model, taken from `diffpose.geometry.projection` (its component form);
what is here is the pose's part, and `retracted_residuals`, the residual both solvers minimise.
"""

from __future__ import annotations

import functools
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero

from ..geometry import Pose, XrayGeometry
from ..geometry.projection import camera_entries, pinhole_entries, pinhole_gradient_entries
from ..geometry.so3 import left_jacobian_apply, rotation_entries

MIN_DEPTH_MM = 1e-3
BEHIND_PENALTY_PX = 1e4


def usum(values):
    """Sum of a `(n, …)` array over its first axis, in its own dtype.

    One reduction (it was `n - 1` elementwise additions of slices, which tripled the traced
    batch graph: `solve_sequence`'s first call 6.2-6.8 s against 4.0-5.8 s now, and no
    faster at run time, 10,000 frames 0.10-0.14 s either way; paired fresh processes,
    2026-12-24)."""
    return jnp.sum(values, axis=0, dtype=values.dtype)


class Camera(eqx.Module):
    """`uv = pp + f * c_xy / c_z` with `c = frame @ (p - source)`: an `XrayGeometry` unpacked
    for the projection kernel of `diffpose.geometry.projection`."""

    frame: jnp.ndarray  # rows: detector u, detector v, detector normal
    source: jnp.ndarray
    pp: jnp.ndarray
    f: jnp.ndarray

    @classmethod
    def from_geometry(cls, geometry: XrayGeometry, dtype=None) -> "Camera":
        fields = (geometry.detector_frame(), geometry.source_mm, geometry.principal_point_px,
                  geometry.focal_length_px())
        if dtype is not None:
            fields = tuple(f.astype(dtype) for f in fields)
        return cls(*fields)

    @property
    def handedness(self) -> jnp.ndarray:
        """det(frame): +1 when u × v is the detector normal, -1 when it is minus the normal."""
        return jnp.linalg.det(self.frame)


class Linearisation(eqx.Module):
    """Residuals and Jacobian rows at one pose, as component arrays of shape `(n,)`."""

    ru: jnp.ndarray
    rv: jnp.ndarray
    ju: tuple  # 6 arrays (n,): d ru / d (δω, δt)
    jv: tuple
    front: jnp.ndarray

    def cost(self):
        return usum(self.ru * self.ru + self.rv * self.rv)

    def normal_equations(self):
        """`JᵀJ` as nested lists (6×6) and `Jᵀr` as a list (6)."""
        ju, jv = self.ju, self.jv
        jtj: list[list[Any]] = [[None] * 6 for _ in range(6)]
        for a in range(6):
            for b in range(a, 6):
                jtj[a][b] = jtj[b][a] = usum(ju[a] * ju[b] + jv[a] * jv[b])
        g = [usum(ju[a] * self.ru + jv[a] * self.rv) for a in range(6)]
        return jtj, g

    def residuals(self):
        return jnp.stack([self.ru, self.rv], axis=-1)


def linearise(pose: Pose, markers, pixels, weights, cam: Camera) -> Linearisation:
    """Weighted reprojection residuals and their Jacobian in the tangent `(δω, δt)` of
    `Pose.retract`, for one frame.

    Markers on or behind the source plane get a large constant residual and zero Jacobian, so
    a step that moves markers behind the source is always rejected by a decrease test.
    """
    r = rotation_entries(pose.quaternion_wxyz)
    t = pose.translation_mm
    bx, by, bz = markers[:, 0], markers[:, 1], markers[:, 2]
    rb = [r[i][0] * bx + r[i][1] * by + r[i][2] * bz for i in range(3)]  # R b (world axes)
    c = camera_entries(cam.frame, cam.source, rb[0] + t[0], rb[1] + t[1], rb[2] + t[2])
    u, v, front, x, y, iz = pinhole_entries(c, cam.pp, cam.f, MIN_DEPTH_MM)
    ru = jnp.where(front, u - pixels[:, 0], BEHIND_PENALTY_PX) * weights
    rv = jnp.where(front, v - pixels[:, 1], BEHIND_PENALTY_PX) * weights
    gu, gv = pinhole_gradient_entries(cam.frame, cam.f, x, y, iz, weights * front)

    # p = exp(δω) R b + t + δt: d/dδω of g·p is (R b) × g, d/dδt is g.
    def rows(g):
        return (rb[1] * g[2] - rb[2] * g[1], rb[2] * g[0] - rb[0] * g[2],
                rb[0] * g[1] - rb[1] * g[0], g[0], g[1], g[2])

    return Linearisation(ru, rv, rows(gu), rows(gv), front)


def _retracted_plain(y, args):
    start, markers, pixels, weights, cam = args
    return linearise(start.retract(y), markers, pixels, weights, cam).residuals()


@jax.custom_jvp
def retracted_residuals(y, args):
    """Reprojection residuals `(n, 2)` at `start.retract(y)` for one frame, `args = (start,
    markers, pixels, weights, cam)`: the residual the per-frame solve minimises, and the frame
    part of the smoother's.

    Its JVP uses the analytic Jacobian (`linearise`) instead of tracing forward-mode autodiff
    through the projection, which makes each optimistix step several times cheaper; tangents
    of `args` (pixels, markers, geometry: implicit differentiation) go through ordinary autodiff.
    """
    return _retracted_plain(y, args)


@functools.partial(retracted_residuals.defjvp, symbolic_zeros=True)
def retracted_residuals_jvp(primals, tangents):
    y, args = primals
    ty, targs = tangents
    start, markers, pixels, weights, cam = args
    lin = linearise(start.retract(y), markers, pixels, weights, cam)
    out = lin.residuals()
    t_out = jnp.zeros_like(out)
    if not isinstance(ty, SymbolicZero):
        d = jnp.concatenate([left_jacobian_apply(y[:3], ty[:3]), ty[3:]])
        du = sum(lin.ju[a] * d[a] for a in range(6))
        dv = sum(lin.jv[a] * d[a] for a in range(6))
        t_out = t_out + jnp.stack([du, dv], axis=-1)
    leaves = jax.tree_util.tree_leaves(targs, is_leaf=lambda x: isinstance(x, SymbolicZero))
    if any(not isinstance(leaf, SymbolicZero) for leaf in leaves):
        targs = jax.tree_util.tree_map(
            lambda t: jnp.zeros(t.shape, t.dtype)  # pyright: ignore[reportArgumentType]
            if isinstance(t, SymbolicZero) else t, targs,
            is_leaf=lambda x: isinstance(x, SymbolicZero))
        _, t_args = jax.jvp(lambda a: _retracted_plain(y, a), (args,), (targs,))
        t_out = t_out + t_args
    return out, t_out


def _cholesky_factor(a):
    """Lower Cholesky factor of an SPD matrix given as nested lists (unrolled, no LAPACK
    call), with the reciprocals of its diagonal. Pivots are clamped at the dtype's `tiny`."""
    n = len(a)
    tiny = jnp.finfo(jnp.result_type(a[0][0])).tiny
    low: list[list[Any]] = [[None] * n for _ in range(n)]
    inv: list[Any] = [None] * n
    for j in range(n):
        s = a[j][j] - sum((low[j][k] * low[j][k] for k in range(j)), start=0.0)
        low[j][j] = jnp.sqrt(jnp.maximum(s, tiny))
        inv[j] = 1.0 / low[j][j]
        for i in range(j + 1, n):
            low[i][j] = (a[i][j] - sum((low[i][k] * low[j][k] for k in range(j)), start=0.0)) \
                * inv[j]
    return low, inv


def _is_zero(x):
    return isinstance(x, float) and x == 0.0


def _terms(pairs):
    """`Σ a b` over the pairs whose factors are not the Python literal 0.0 (symbolic zeros of
    a unit right-hand side: fewer traced operations, the same values)."""
    total = 0.0
    for a, b in pairs:
        if not (_is_zero(a) or _is_zero(b)):
            total = total + a * b
    return total


def _cholesky_substitute(factor, b):
    """Solve `L Lᵀ x = b` from `_cholesky_factor`'s output; `b` a list whose entries may be
    the Python literal 0.0."""
    low, inv = factor
    n = len(b)
    y: list[Any] = [None] * n
    for i in range(n):
        r = b[i] - _terms((low[i][k], y[k]) for k in range(i))
        y[i] = 0.0 if _is_zero(r) else r * inv[i]
    x: list[Any] = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - _terms((low[k][i], x[k]) for k in range(i + 1, n))) * inv[i]
    return x


def _cholesky_solve(a, b):
    """Solve `a x = b` for SPD `a` given as nested lists (unrolled, no LAPACK call)."""
    return _cholesky_substitute(_cholesky_factor(a), b)


def spd_inverse_lists(a):
    """Inverse `(n,n)` of an SPD matrix given as nested lists: one factorisation, `n`
    substitutions with the unit vectors' zeros skipped."""
    n = len(a)
    factor = _cholesky_factor(a)
    cols = []
    for i in range(n):
        e = [1.0 if k == i else 0.0 for k in range(n)]
        cols.append(jnp.stack(_cholesky_substitute(factor, e)))
    inv = jnp.stack(cols, axis=-1)
    return 0.5 * (inv + inv.T)


def _where_lin(pred, a: Linearisation, b: Linearisation) -> Linearisation:
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)


def _damped_step(lin: Linearisation, lam):
    """The Levenberg-damped Gauss–Newton step at `lin` (zero where it is not finite), whether
    it was finite, and the gradient `Jᵀr` (a list of 6)."""
    jtj, g = lin.normal_equations()
    damped = [[jtj[a][b] + (lam * jnp.maximum(jtj[a][a], 1e-12) + 1e-12 if a == b else 0.0)
               for b in range(6)] for a in range(6)]
    step = jnp.stack(_cholesky_solve(damped, [-gi for gi in g]))
    finite = jnp.all(jnp.isfinite(step))
    return jnp.where(finite, step, 0.0), finite, g


def _try_step(pose: Pose, lin: Linearisation, cst, lam, step, markers, pixels, weights,
              cam: Camera, allowed=True):
    """Keep `pose.retract(step)` if it lowers the cost (and `allowed`), damping ×0.1; else
    stay, damping ×10. Returns the new `(pose, lin, cost, lam)`."""
    trial = pose.retract(step)
    lin_t = linearise(trial, markers, pixels, weights, cam)
    cost_t = lin_t.cost()
    better = (cost_t < cst) & allowed
    pose = jax.tree_util.tree_map(lambda a, b: jnp.where(better, a, b), trial, pose)
    return (pose, _where_lin(better, lin_t, lin), jnp.where(better, cost_t, cst),
            jnp.where(better, lam * 0.1, lam * 10.0))


def gauss_newton(pose: Pose, markers, pixels, weights, cam: Camera, steps: int):
    """`steps` safeguarded Gauss–Newton (Levenberg-damped) iterations.

    A step is kept only if the cost drops, otherwise the damping grows ×10; one residual and
    Jacobian evaluation per iteration (the accepted point's Jacobian is reused). The fixed
    iteration count vectorises with no while-loop. Returns `(pose, cost)`.
    """
    lin0 = linearise(pose, markers, pixels, weights, cam)

    def body(_, carry):
        pose, lin, cst, lam = carry
        step, _, _ = _damped_step(lin, lam)
        return _try_step(pose, lin, cst, lam, step, markers, pixels, weights, cam)

    c0 = lin0.cost()
    lam0 = jnp.asarray(1e-6, dtype=c0.dtype)
    pose, _, cst, _ = jax.lax.fori_loop(0, steps, body, (pose, lin0, c0, lam0))
    return pose, cst


def gauss_newton_converge(pose: Pose, markers, pixels, weights, cam: Camera, max_steps: int,
                          rel_tol: float, abs_tol: float):
    """Safeguarded Gauss–Newton iterations (as `gauss_newton`) until the statistical
    convergence test passes or `max_steps` is reached. Returns `(pose, cost, steps, done)`.

    The test is on the predicted cost decrease of the next step, `-gᵀ δ` (`g = Jᵀr`, `δ` the
    step, ≈ `gᵀ (JᵀJ)⁻¹ g`, the squared distance to the minimum in the metric of the
    information): converged when it is at most `rel_tol` times the frame's own noise level
    `cost / dof` plus `abs_tol` (px²), i.e. the pose is within `√rel_tol` of its SD of the
    optimum. A `lax.while_loop`: under `vmap` the loop runs while any frame is unconverged,
    so a batch already at its optima pays one linearisation and one 6 × 6 solve per frame.

    `solve_sequence` runs the same iterations inside `_multistart.solve_from_starts` (one
    loop over the batch for the starts and this solve); this per-frame form is the
    reference its test compares with.
    """
    lin0 = linearise(pose, markers, pixels, weights, cam)
    dof = jnp.maximum(2.0 * usum(weights) - 6.0, 1.0)

    def cond(carry):
        _, _, _, _, k, done = carry
        return (~done) & (k < max_steps)

    def body(carry):
        pose, lin, cst, lam, k, _ = carry
        step, finite, g = _damped_step(lin, lam)
        predicted = -sum(g[a] * step[a] for a in range(6))
        done = finite & jnp.isfinite(cst) & (predicted <= rel_tol * cst / dof + abs_tol)
        pose, lin, cst, lam = _try_step(pose, lin, cst, lam, step, markers, pixels, weights,
                                        cam, allowed=~done)
        return pose, lin, cst, lam, k + 1, done

    c0 = lin0.cost()
    lam0 = jnp.asarray(1e-6, dtype=c0.dtype)
    carry = (pose, lin0, c0, lam0, jnp.asarray(0, jnp.int32), jnp.asarray(False))
    pose, _, cst, _, k, done = jax.lax.while_loop(cond, body, carry)
    return pose, cst, k, done


def information(pose: Pose, markers, weights, cam: Camera):
    """`JᵀJ (6,6)` of the reprojection residuals at `pose` (unit noise), visible markers only."""
    dummy = jnp.zeros(markers.shape[:-1] + (2,), dtype=markers.dtype)
    jtj, _ = linearise(pose, markers, dummy, weights, cam).normal_equations()
    return jnp.stack([jnp.stack(row) for row in jtj])


def covariance_unit(pose: Pose, markers, weights, cam: Camera):
    """`(JᵀJ)⁻¹ (6,6)` at `pose`: the pose covariance for unit centroid noise."""
    dummy = jnp.zeros(markers.shape[:-1] + (2,), dtype=markers.dtype)
    jtj, _ = linearise(pose, markers, dummy, weights, cam).normal_equations()
    return spd_inverse_lists(jtj)
