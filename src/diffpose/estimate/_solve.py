"""`solve_pose` and `solve_sequence`: projection-Procrustes registration by least squares.

Per frame (thesis §2.2.2, "3D-to-2D Registration Module", with the ray-distance criterion of
eqs. 11–12 replaced by its maximum-likelihood counterpart, the reprojection error in pixels):

1. two scaled-orthographic hypotheses from the points alone (`_sop.py`), or the given `init`;
2. a few safeguarded Gauss–Newton steps with an analytic Jacobian on each hypothesis (fixed
   count, so a batch of frames runs as dense vectorised arithmetic);
3. the final solve from the best: safeguarded Gauss–Newton to the statistical tolerance
   for a concrete call (steps 2 and 3 as one loop over the batch: `_multistart.py`), an
   optimistix least-squares solve (its Gauss–Newton by default, or the given `solver`) when
   the call is traced, with implicit differentiation of the solution;
4. statuses, the noise level and the covariances.

A batch is one `jax.vmap` inside one `eqx.filter_jit`: it compiles once per input shape.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.core
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from ..geometry import Pose, RigidBody, XrayGeometry
from ..geometry.projection import pinhole_entries
from ._camera import (
    Camera,
    gauss_newton,
    linearise,
    retracted_residuals,
    spd_inverse_lists,
    usum,
)
from ._fit import PoseFit
from ._multistart import solve_from_starts
from ._sop import (
    body_axes,
    is_collinear,
    mirror_pose,
    sop_hypotheses,
    visible_axes,
    weighted_spread,
)
from ._status import Status
from ._validate import as_float_array, check_inputs


def default_solver(dtype=jnp.float64):
    """Gauss–Newton with Cholesky on the normal equations.

    The start is already refined by damped Gauss–Newton steps, so an undamped solver needs one
    or two steps to meet its tolerance; optimistix' trust-region LM spends many more steps near
    the optimum for no gain in accuracy. Pass `solver=optx.LevenbergMarquardt(...)` for poor
    `init` poses.
    """
    tol = 1e-10 if dtype == jnp.float64 else 1e-4
    return optx.GaussNewton(rtol=tol, atol=tol, linear_solver=lx.Normal(lx.Cholesky()))


def chi2_quantile(dof, z=4.264891):
    """Wilson–Hilferty approximation of the χ² quantile (z = 4.26: upper 1e-5)."""
    k = jnp.maximum(dof, 1.0)
    return k * (1.0 - 2.0 / (9.0 * k) + z * jnp.sqrt(2.0 / (9.0 * k))) ** 3


def f_cost_bound(dof, pooled_dof, p=1e-5, max_half_dof=64):
    """Cost bound (in units of the pooled variance `s²`) that a frame with `dof` residual
    degrees of freedom exceeds with probability `p` when `s²` is itself estimated on
    `pooled_dof`: `dof` times the upper-`p` quantile of F(dof, pooled_dof).

    The χ² test at an estimated noise level is an F test; the χ² quantile is its limit for
    a large pool, but at 6-28 pooled dof the F quantile is 18-1.7 times the χ² one
    (per frame dof). A frame's dof `k = 2n - 6` is even, so the tail has a finite sum:
    `P(F > f) = I_y(d/2, k/2) = y^(d/2) Σ_{j<k/2} (d/2)_j (1-y)^j / j!`,
    `y = d / (d + k f)` (`(a)_j` the rising factorial), solved for `y` by 64 halvings of
    `log y` in [-745, 0]: elementwise, no special function (`betainc`'s continued fraction
    cost more to compile and to run than the solve's own loop). `max_half_dof` (static)
    bounds `k/2`.
    """
    k = jnp.maximum(dof, 2.0)
    d = jnp.maximum(pooled_dof, 1.0)
    shape = jnp.broadcast_shapes(k.shape, d.shape)
    k, d = jnp.broadcast_to(k, shape), jnp.broadcast_to(d, shape)
    a, m = 0.5 * d, 0.5 * k
    log_p = jnp.log(p)

    def log_tail(log_y):
        log_1my = jnp.log(-jnp.expm1(log_y))
        log_term, total = a * log_y, jnp.exp(a * log_y)
        for j in range(1, max_half_dof):
            log_term = log_term + jnp.log((a + j - 1) / j) + log_1my
            total = total + jnp.where(j < m, jnp.exp(log_term), 0.0)
        return jnp.log(total)

    def halve(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        above = log_tail(mid) > log_p  # the tail is larger at larger y (smaller F)
        return jnp.where(above, lo, mid), jnp.where(above, mid, hi)

    lo = jnp.full(shape, -745.0, k.dtype)
    lo, hi = jax.lax.fori_loop(0, 64, halve, (lo, jnp.zeros_like(lo)))
    y = jnp.exp(0.5 * (lo + hi))
    return d * (1.0 / y - 1.0)


NONLINEAR_RISE = 16.8
"""`Status.NONLINEAR` by default: a candidate pose whose cost exceeds the solution's by less
than this many σ² (≈ the χ²₆ 99% quantile: the data do not exclude it) ..."""
NONLINEAR_EXCESS = 9.0
"""... while the covariance puts it more than this many σ² further away (its squared
Mahalanobis distance minus the actual rise) than the cost says: tuned by seed-fixed Monte Carlo
(docs/core.md)."""

GN_REL_TOL = 1e-10
"""The default solve stops when the next step's predicted cost decrease is below this times
the frame's noise level (cost / dof): the pose is within 1e-5 of its SD of the optimum."""
GN_ABS_TOL_PX2 = 1e-20
"""... or below this many px² (noise-free data, where the noise level is ~0)."""
GN_REL_TOL_F32, GN_ABS_TOL_PX2_F32 = 1e-4, 1e-8
"""The same in float32 (the pose within 1e-2 of its SD), as `default_solver`'s 1e-4."""


def _canonical_pixels(markers, cam: Camera):
    """Pixels of the body 1 m in front of the source: a harmless stand-in for frames that have
    too few markers, so that no NaN or division by zero enters their (discarded) solve."""
    z = jnp.array([0.0, 0.0, 1000.0], markers.dtype)
    c = markers - jnp.mean(markers, axis=0) + z  # camera coordinates
    u, v, _, _, _, _ = pinhole_entries((c[:, 0], c[:, 1], c[:, 2]), cam.pp, cam.f, 0.0)
    return jnp.stack([u, v], axis=-1)


def _refined_hypotheses(markers, axes, px, w, cam, gn_steps, init=None, mirror=False):
    """The starting hypotheses after `gn_steps` Gauss–Newton steps: `(poses (k,), costs (k,),
    index of the best)`.

    The two scaled-orthographic hypotheses (or `init` twice); with `mirror`, a third: the
    planar-ambiguity mirror (`mirror_pose`) of the better of those two after its own
    refinement. Near face-on the two minima of a planar body lie so close that both SOP
    hypotheses fall into one of them; the mirror start finds the other, or, where the two
    have merged into one flat valley, lands part-way along it: either way the solver learns
    how far the likelihood really extends along the weakest direction.
    """
    hyps = _starts(markers, axes, px, w, cam, init)
    poses, costs = jax.vmap(lambda h: gauss_newton(h, markers, px, w, cam, gn_steps))(hyps)
    costs = jnp.where(jnp.isfinite(costs), costs, jnp.inf)
    if mirror:
        best = Pose(jnp.where(costs[0] <= costs[1], poses.quaternion_wxyz[0],
                              poses.quaternion_wxyz[1]),
                    jnp.where(costs[0] <= costs[1], poses.translation_mm[0],
                              poses.translation_mm[1]))
        m, mcost = gauss_newton(mirror_pose(best, markers, axes, cam, w), markers, px, w, cam,
                                gn_steps)
        mcost = jnp.where(jnp.isfinite(mcost), mcost, jnp.inf)
        poses = Pose(jnp.concatenate([poses.quaternion_wxyz, m.quaternion_wxyz[None]]),
                     jnp.concatenate([poses.translation_mm, m.translation_mm[None]]))
        costs = jnp.concatenate([costs, mcost[None]])
    return poses, costs, jnp.argmin(costs)


def _frame_inputs(markers, pixels, visible, cam):
    """Per frame: what the solve uses. A frame with too few or collinear markers is solved
    on harmless stand-in pixels (`_canonical_pixels`) and its result discarded."""
    nvis = usum(visible.astype(jnp.int32))
    _, scatter = weighted_spread(markers, visible.astype(markers.dtype))
    enough = nvis >= 4
    degenerate = enough & is_collinear(scatter)
    usable = enough & ~degenerate
    w = jnp.where(usable, visible, True).astype(markers.dtype)
    px = jnp.where(usable, jnp.where(visible[:, None], pixels, cam.pp), _canonical_pixels(
        markers, cam))
    return dict(nvis=nvis, enough=enough, degenerate=degenerate, usable=usable, w=w, px=px)


def _starts(markers, axes, px, w, cam, init):
    """The two starting hypotheses `(2,)`: scaled-orthographic, or `init` twice."""
    if init is None:
        return sop_hypotheses(markers, px, w, cam, axes)
    return Pose(jnp.stack([init.quaternion_wxyz] * 2), jnp.stack([init.translation_mm] * 2))


def _frame_optimistix(markers, axes, pixels, visible, init, cam, solver, max_steps, gn_steps):
    """One frame by optimistix from the best refined hypothesis (the traced path)."""
    inp = _frame_inputs(markers, pixels, visible, cam)
    px, w = inp["px"], inp["w"]
    axes = visible_axes(markers, w, axes)
    hposes, hcosts, k = _refined_hypotheses(markers, axes, px, w, cam, gn_steps, init,
                                            mirror=True)
    start = jax.lax.stop_gradient(hposes[k])
    y0 = jnp.zeros(6, markers.dtype)
    sol = optx.least_squares(
        retracted_residuals, solver, y0, args=(start, markers, px, w, cam),
        max_steps=max_steps, throw=False,
    )
    pose = start.retract(sol.value)
    done = sol.result == optx.RESULTS.successful
    lin = linearise(pose, markers, px, w, cam)
    return _frame_outputs(inp, visible, hposes, hcosts, k, pose, lin, sol.stats["num_steps"],
                          done, gn_steps)


def _frame_outputs(inp, visible, hposes, hcosts, k, pose, lin, num_steps, done,
                   gn_steps) -> dict[str, Any]:
    """Per frame: the solution's cost, covariance, residuals and its separation from the
    two candidates that did not start the solve."""
    usable, nvis = inp["usable"], inp["nvis"]
    res, front, cst = lin.residuals(), lin.front, lin.cost()
    converged = done & jnp.isfinite(cst)
    behind = jnp.any(~front & (inp["w"] > 0))
    jtj, _ = lin.normal_equations()
    cov_unit = spd_inverse_lists(jtj)
    rest = jnp.where(k == 0, jnp.array([1, 2]), jnp.where(k == 1, jnp.array([0, 2]),
                                                         jnp.array([0, 1])))
    others = jax.lax.stop_gradient(hposes[rest])
    alt_cost = hcosts[rest]
    # How far the other candidates ended up, in the metric of this solution's information
    # (unit noise): the squared Mahalanobis distance that the covariance assigns them, which
    # for a quadratic cost is also the cost rise it predicts there. A not-quite-converged copy
    # of the same minimum lies a few σ away; a mirror solution of a well spread body lies
    # hundreds of σ away at a far higher cost.
    diff = jax.vmap(pose.local)(others)
    separation = sum(diff[:, a] * jtj[a][b] * diff[:, b] for a in range(6) for b in range(6))
    resid_out = jnp.where(visible[:, None] & usable, res, jnp.nan)
    return dict(
        pose=pose, alt=others, cost=cst, alt_cost=alt_cost, separation=separation,
        converged=converged & usable, behind=behind, cov_unit=cov_unit, nvis=nvis,
        enough=inp["enough"], degenerate=inp["degenerate"], usable=usable,
        steps=num_steps + gn_steps, residuals=resid_out,
        rms=jnp.sqrt(cst / jnp.maximum(nvis, 1)),
    )


def _frame_axes(markers, w, axes, given=None):
    """`(B,3,3)`: each frame's visible markers' axes (`visible_axes`).

    `given`: those computed by `_given_axes` (NaN for a frame that uses the body's), so that
    the solve's own executable does not carry them (~0.25 s of its compile); None (a traced
    call): computed here, under a batch-level branch on any hidden marker."""
    if given is not None:
        return jnp.where(jnp.isnan(given[:, :1, :1]), axes, given)
    return jax.lax.cond(
        jnp.any(w <= 0), lambda: jax.vmap(lambda v: visible_axes(markers, v, axes))(w),
        lambda: jnp.broadcast_to(axes, w.shape[:1] + axes.shape))


@eqx.filter_jit
def _visible_axes_batch(markers, visible, cam):
    """Per frame, the visible markers' axes where some marker of a usable frame is hidden,
    NaN elsewhere (`_frame_axes`): a small executable of its own."""
    zeros = jnp.zeros(visible.shape[1:] + (2,), markers.dtype)  # pixels: not used for `w`
    w = jax.vmap(lambda v: _frame_inputs(markers, zeros, v, cam)["w"])(visible)
    axes = body_axes(markers)
    found = jax.vmap(lambda v: visible_axes(markers, v, axes))(w)
    return jnp.where(jnp.all(w > 0, axis=-1)[:, None, None], jnp.nan, found)


def _given_axes(markers, visible, cam):
    """`_visible_axes_batch`, or all NaN (no executable, no work) when no usable frame has
    a hidden marker: the host decides (a concrete call)."""
    hidden = jnp.any(~visible, axis=-1) & (jnp.sum(visible, axis=-1) >= 4)
    if bool(jnp.any(hidden)):
        return _visible_axes_batch(markers, visible, cam)
    return jnp.full(visible.shape[:1] + (3, 3), jnp.nan, markers.dtype)


def _solve_frames(markers, axes, pixels, visible, init, cam, solver, max_steps, gn_steps,
                  given_axes=None):
    """All frames of a batch: per-frame outputs stacked on a leading axis."""
    in_axes = None if init is None else (0 if init.batch_shape else None)
    if solver is not None:
        frame = lambda p, v, i: _frame_optimistix(markers, axes, p, v, i, cam,  # noqa: E731
                                                  solver, max_steps, gn_steps)
        return jax.vmap(frame, in_axes=(0, 0, in_axes))(pixels, visible, init)
    # the default for concrete inputs: Gauss–Newton to the statistical tolerance (see
    # `solve_sequence`); no gradient is asked of this path
    # float32 resolves the cost to ~1e-7 of itself: its tolerance sits above that
    rel, tiny = ((GN_REL_TOL, GN_ABS_TOL_PX2) if markers.dtype == jnp.float64
                 else (GN_REL_TOL_F32, GN_ABS_TOL_PX2_F32))
    inp = jax.vmap(lambda p, v: _frame_inputs(markers, p, v, cam))(pixels, visible)
    axes = _frame_axes(markers, inp["w"], axes, given_axes)
    hyps = jax.vmap(lambda x, v, a, i: _starts(markers, a, x, v, cam, i),
                    in_axes=(0, 0, 0, in_axes))(inp["px"], inp["w"], axes, init)
    hposes, hcosts, k, pose, lin, num_steps, done = solve_from_starts(
        markers, axes, inp["px"], inp["w"], cam, hyps, gn_steps, max_steps, rel, tiny)
    return jax.vmap(lambda i, v, hp, hc, kk, p, ln, ns, d: _frame_outputs(
        i, v, hp, hc, kk, p, ln, ns, d, gn_steps))(inp, visible, hposes, hcosts, k, pose, lin,
                                                   num_steps, done)


def _solve_batch(markers, pixels, visible, init, cam, sigma_px, max_rms_px, ambiguity_threshold,
                 solver, max_steps, gn_steps, keep=None, extent=None):
    """`keep`: None (all frames), an int `k` (the first `k`: drop padding) or "single"
    (frame 0 without its batch axis)."""
    given = None if solver is not None else _given_axes(markers, visible, cam)
    fit = _solve_batch_all(markers, pixels, visible, init, cam, sigma_px, max_rms_px,
                           ambiguity_threshold, solver, max_steps, gn_steps, extent, given)
    if keep is None:
        return fit
    return _take(fit, keep)


@eqx.filter_jit
def _take(tree, keep):
    """The first `keep` frames of every field (or frame 0 without its batch axis for
    `"single"`), in one dispatch. A separate executable from the solve, so that the lengths
    of one size bucket share the solve's (slicing inside it made `keep`, a static int,
    compile the whole solve again for every length); this one compiles in milliseconds."""
    return tree[0] if keep == "single" else tree[:keep]


@eqx.filter_jit
def _solve_batch_all(markers, pixels, visible, init, cam, sigma_px, max_rms_px,
                     ambiguity_threshold, solver, max_steps, gn_steps, extent=None,
                     given_axes=None):
    axes = body_axes(markers)
    out = _solve_frames(markers, axes, pixels, visible, init, cam, solver, max_steps, gn_steps,
                        given_axes)

    dtype = markers.dtype
    dof = 2.0 * out["nvis"].astype(dtype) - 6.0
    solved = out["usable"] & out["converged"] & ~out["behind"]
    # `sigma_px` NaN: not given (estimated here), `max_rms_px` inf: no threshold. Both are
    # arrays in one executable (None for either used to compile the whole solve again).
    given = jnp.isfinite(sigma_px)
    # Robust first pass (median of cost/dof, Wilson–Hilferty median of χ²_k/k), then the
    # pooled estimate over frames that pass a χ² screen at that level. With `sigma_px` given
    # it is computed on a gradient-free copy of the costs and not used (its backward pass
    # then cannot bring a 0 · NaN from a batch with nothing to estimate from).
    cost_est = jnp.where(given, jax.lax.stop_gradient(out["cost"]), out["cost"])
    ratio = jnp.where(solved & (dof > 0), cost_est / jnp.maximum(dof, 1.0), jnp.nan)
    med_k = jnp.nanmedian(jnp.where(solved & (dof > 0), dof, jnp.nan))
    wh = (1.0 - 2.0 / (9.0 * med_k)) ** 3
    s2_0 = jnp.nanmedian(ratio) / wh
    keep = solved & (dof > 0) & (cost_est <= s2_0 * chi2_quantile(dof))
    total_dof = jnp.sum(jnp.where(keep, dof, 0.0))
    s2 = jnp.sum(jnp.where(keep, cost_est, 0.0)) / jnp.maximum(total_dof, 1.0)
    s2 = jnp.where(total_dof > 0, s2, jnp.nan)
    chi2_usable = given | (total_dof >= 30.0)
    s2 = jnp.where(given, sigma_px**2, s2)
    s2_0 = jnp.where(given, s2, s2_0)

    high = jnp.zeros_like(solved)
    high = high | (chi2_usable & (dof > 0) & (out["cost"] > s2 * chi2_quantile(dof)))
    # Too few residual dof for a calibrated χ² test (a short call): still flag frames a
    # hundred times beyond the robust (median) level, e.g. a random frame among a few good.
    high = high | (~chi2_usable & (dof > 0) & (out["cost"] > 100.0 * s2_0 * chi2_quantile(dof)))
    # ... and, where some frames were pooled, the F test at the pooled level: the cost over
    # s² is F-distributed for a good frame; an exchange of two beads among six (a cost 30-100
    # times the χ² quantile, e.g. 56 px² at σ = 0.19 px) passed the 100× rule in a call of
    # five good frames.
    frame_dofs = 2.0 * jnp.arange(4, markers.shape[0] + 1, dtype=dtype) - 6.0
    bounds = jax.lax.cond(
        chi2_usable, lambda: jnp.full_like(frame_dofs, jnp.inf),
        lambda: f_cost_bound(frame_dofs, total_dof, max_half_dof=markers.shape[0] - 3))
    bound = bounds[jnp.clip(out["nvis"] - 4, 0, markers.shape[0] - 4)]
    high = high | (~chi2_usable & (total_dof > 0) & (dof > 0) & (out["cost"] > s2 * bound))
    high = high | (out["rms"] > max_rms_px)
    # Per candidate (T, 2): the actual cost rise over the solution and the one the covariance
    # predicts (its squared Mahalanobis distance), both in units of σ².
    rise = (out["alt_cost"] - out["cost"][:, None]) / s2
    predicted = out["separation"] / s2
    # ambiguous: a distinct pose (≥ 10σ away) whose cost is within the threshold
    distinct = predicted > 100.0
    ambiguous = jnp.any(distinct & (rise < ambiguity_threshold), axis=-1)
    # nonlinear: a pose the data hardly tell from the solution (rise below the χ²₆ 99%
    # quantile) that the covariance puts many σ away: the likelihood extends far beyond the
    # covariance's ellipsoid along that direction (the two planar minima merging).
    nonlinear = jnp.any((rise < NONLINEAR_RISE) & (predicted - rise > NONLINEAR_EXCESS), axis=-1)
    # the reported alternative: the lowest-cost distinct candidate, else the lowest-cost one
    rank = jnp.where(distinct, rise, rise + jnp.inf)
    j = jnp.where(jnp.any(distinct, axis=-1), jnp.argmin(rank, axis=-1),
                  jnp.argmin(rise, axis=-1))
    any_distinct = jnp.take_along_axis(distinct, j[:, None], axis=-1)[:, 0]
    alt_cost = jnp.take_along_axis(out["alt_cost"], j[:, None], axis=-1)[:, 0]
    alt = jax.tree_util.tree_map(lambda a: jnp.take_along_axis(
        a, j[:, None, None], axis=1)[:, 0], out["alt"])

    status = jnp.full(out["cost"].shape, Status.AMBIGUOUS, jnp.int32)
    status = jnp.where(~ambiguous, Status.OK, status)
    status = jnp.where(~ambiguous & nonlinear, Status.NONLINEAR, status)
    status = jnp.where(high, Status.HIGH_RESIDUAL, status)
    status = jnp.where(~out["converged"], Status.NOT_CONVERGED, status)
    status = jnp.where(out["behind"], Status.BEHIND_SOURCE, status)
    if extent is not None:
        # A finite centroid more than one image size outside the image cannot be a bead's
        # image: the frame has a bad measurement (whatever the solver made of it: an absurd
        # pixel is best "fitted" by putting that marker behind the source).
        far = jnp.any((pixels < -extent) | (pixels > 2.0 * extent - 1.0), axis=-1)
        absurd = jnp.any(far & visible, axis=-1) & out["usable"]
        status = jnp.where(absurd, Status.HIGH_RESIDUAL, status)
    status = jnp.where(out["degenerate"], Status.DEGENERATE_MARKERS, status)
    status = jnp.where(~out["enough"], Status.TOO_FEW_MARKERS, status)

    usable = out["usable"]
    nan = jnp.asarray(jnp.nan, dtype)
    cov = s2 * out["cov_unit"]
    cov = jnp.where(usable[:, None, None] & jnp.all(jnp.isfinite(cov), axis=(-2, -1))[:, None,
                                                                                       None],
                    cov, nan)
    pose = out["pose"]
    pose = Pose(jnp.where(usable[:, None], pose.quaternion_wxyz, nan),
                jnp.where(usable[:, None], pose.translation_mm, nan))
    alt = Pose(jnp.where(usable[:, None], alt.quaternion_wxyz, nan),
               jnp.where(usable[:, None], alt.translation_mm, nan))
    return PoseFit(
        pose=pose,
        status=status,
        converged=out["converged"],
        rms_px=jnp.where(usable, out["rms"], nan),
        cost=jnp.where(usable, out["cost"], nan),
        num_visible=out["nvis"].astype(jnp.int32),
        num_steps=out["steps"].astype(jnp.int32),
        covariance=cov,
        sigma_px=jnp.sqrt(s2),
        residuals_px=out["residuals"],
        alternative=alt,
        alternative_cost=jnp.where(usable & any_distinct, alt_cost, jnp.where(usable, jnp.inf,
                                                                               nan)),
    )


def solve_sequence(body: RigidBody, pixels, geometry: XrayGeometry, *, mask=None, init=None,
                   sigma_px=None, solver=None, max_steps: int = 64, gn_steps: int = 3,
                   max_rms_px=None, ambiguity_threshold: float = 9.0, _keep=None) -> PoseFit:
    """Solve the pose of `body` in every frame of a sequence, in one compiled call.

    Arguments:
        body: the `RigidBody` (markers in its own frame, mm).
        pixels: `(T, n, 2)` measured marker centroids `(u, v)` in pixels (top-left pixel
            centre at (0, 0)), in the body's marker order. NaN or inf means "not visible".
        geometry: the `XrayGeometry`.
        mask: optional `(T, n)` bool, False = not visible.
        init: optional starting `Pose`, unbatched or with batch `(T,)` (e.g. warm starts from
            tracking). Without it every frame starts from the two scaled-orthographic
            hypotheses of `initial_pose` and ambiguity is checked.
        sigma_px: the centroid noise level (pixels) for the covariances and the residual test;
            `None` estimates it from the residuals of all good frames of this call.
        solver: `None` (default), or an optimistix least-squares solver for the final solve.
            With `None` the final solve is safeguarded Gauss–Newton until the next step's
            predicted cost decrease is below 1e-10 (float32: 1e-4) of the frame's noise
            level (the pose within 1e-5 of its SD of the optimum), on the analytic
            Jacobian; when the call is traced (under `jax.jit`, `jax.grad`, `jax.vmap`) it
            is optimistix' Gauss–Newton
            (`default_solver`, tolerance 1e-10), whose implicit adjoint gives the gradients.
            Both reach the same optimum (tested to 1e-4 of the SD, same statuses).
        max_steps: the step limit of the final solve per frame (`NOT_CONVERGED` beyond).
        gn_steps: fixed Gauss–Newton steps on each hypothesis before the final solve.
        max_rms_px: optional extra threshold on `rms_px` for the `HIGH_RESIDUAL` status (the
            thesis' registration-error test); the χ² test at the noise level always applies
            when the noise level is given or estimable (≥ 30 residual degrees of freedom).
        ambiguity_threshold: a frame is `AMBIGUOUS` when the other hypothesis reaches a
            distinct pose (at least 10σ away in the metric of the solution's information)
            whose cost exceeds the best by less than this many σ² (a likelihood-ratio
            statistic; 9 ≈ 3σ). `alternative_cost` is `inf` when no distinct pose was found.

    Returns:
        A `PoseFit` with batch shape `(T,)`. Never raises on bad frames: each frame gets a
        status. Raises `ValueError`/`TypeError` for wrong shapes, types or settings.

    Differentiable with respect to `pixels`, `body.markers_mm` and the geometry's arrays
    (implicit differentiation through the optimistix solution, which a traced call uses).
    """
    args = check_inputs(body, pixels, geometry, mask=mask, init=init, sigma_px=sigma_px,
                        max_steps=max_steps, gn_steps=gn_steps, max_rms_px=max_rms_px)
    pixels, visible, init = args
    keep = _keep
    markers = body.markers_mm.astype(pixels.dtype)
    if solver is None and _is_traced(pixels, visible, init, body, geometry, sigma_px,
                                     max_rms_px, ambiguity_threshold):
        # under jit, grad or vmap the result may be differentiated: optimistix' solve, whose
        # implicit adjoint differentiates the optimum
        solver = default_solver(pixels.dtype)
    cam = Camera.from_geometry(geometry, pixels.dtype)
    # Numbers go in as arrays so that new values do not recompile (sigma_px and max_rms_px
    # not given as NaN and inf, below).
    as_arr = lambda x: None if x is None else jnp.asarray(x, pixels.dtype)  # noqa: E731
    num = pixels.shape[0]
    size = padded_length(num)
    if size != num:
        # Pad to a size bucket with frames that have no visible marker: they take no part in
        # the noise estimate and are dropped below; sequences of similar length then share
        # one compiled executable.
        pad = size - num
        pixels, visible = _pad_frames(pixels, visible, pad)
        if init is not None and init.batch_shape:
            init = Pose(jnp.concatenate([init.quaternion_wxyz,
                                         jnp.tile(init.quaternion_wxyz[-1:], (pad, 1))]),
                        jnp.concatenate([init.translation_mm,
                                         jnp.tile(init.translation_mm[-1:], (pad, 1))]))
    if keep is None and size != num:
        keep = num
    return _solve_batch(markers, pixels, visible, init, cam,
                        as_arr(jnp.nan if sigma_px is None else sigma_px),
                        as_arr(jnp.inf if max_rms_px is None else max_rms_px),
                        as_arr(ambiguity_threshold), solver, *_step_counts(solver, max_steps,
                                                                           gn_steps), keep,
                        jnp.asarray(geometry.shape[::-1], pixels.dtype))


def _pad_frames(pixels, visible, pad: int):
    """`pad` frames after the last with no visible marker (zeros for their pixels)."""
    return (jnp.concatenate([pixels, jnp.zeros((pad,) + pixels.shape[1:], pixels.dtype)]),
            jnp.concatenate([visible, jnp.zeros((pad,) + visible.shape[1:], bool)]))


def _step_counts(solver, max_steps, gn_steps):
    """`max_steps, gn_steps` for `_solve_batch`: int32 arrays on the default path (one
    executable for every value), Python ints where optimistix' solve needs them static."""
    if solver is not None:
        return int(max_steps), int(gn_steps)
    return (jnp.asarray(min(int(max_steps), 2**31 - 1), jnp.int32),
            jnp.asarray(int(gn_steps), jnp.int32))


def _is_traced(*trees) -> bool:
    leaves = jax.tree_util.tree_leaves(trees)
    return any(isinstance(leaf, jax.core.Tracer) for leaf in leaves)


def padded_length(num: int) -> int:
    """The compile bucket of a sequence length: 1, 2, 4 or 8 up to 8 (a short batch costs
    its dispatch, not its frames), then the next of `m · 2^e` with `m ∈ {4, 5, 6, 7}` (at
    most 25% padding)."""
    if num <= 8:
        return 1 << max(int(num) - 1, 0).bit_length()
    e = max(int(np.floor(np.log2(num))) - 2, 0)
    for m in (4, 5, 6, 7, 8):
        if m * 2**e >= num:
            return m * 2**e
    raise AssertionError("unreachable")


def solve_pose(body: RigidBody, pixels, geometry: XrayGeometry, *, mask=None, init=None,
               sigma_px=None, **kwargs) -> PoseFit:
    """Solve one frame: `pixels (n, 2)`, optional `mask (n,)`; see `solve_sequence`.

    Without `sigma_px` the noise level is estimated from this frame alone (2n - 6 degrees of
    freedom), so the covariance is only roughly scaled and the χ² residual test is skipped.
    """
    pixels_arr = as_float_array(pixels, "pixels")
    if np.ndim(pixels_arr) != 2:
        raise ValueError(f"solve_pose: pixels must have shape (n, 2); got {np.shape(pixels)}. "
                         "Use solve_sequence for (T, n, 2).")
    m = None
    if mask is not None:
        m = jnp.asarray(mask)[None]
        if m.shape[1:] != (np.shape(pixels)[0],):
            raise ValueError(f"solve_pose: mask must have shape ({np.shape(pixels)[0]},); got "
                             f"{np.shape(mask)}.")
    if init is not None and (not isinstance(init, Pose) or init.batch_shape != ()):
        raise TypeError("solve_pose: init must be an unbatched Pose.")
    return solve_sequence(body, pixels_arr[None], geometry, mask=m, init=init,
                          sigma_px=sigma_px, _keep="single", **kwargs)


# initial_pose's smallest batch: one frame (a click fit) and find_bodies' hypothesis chunks
# share one executable (a 64-frame batch runs in well under a millisecond)
_MIN_INITIAL_BATCH = 64


def initial_pose(body: RigidBody, pixels, geometry: XrayGeometry, mask=None,
                 gn_steps: int = 3) -> Pose:
    """A global starting pose from the 2D points alone (no user input, any orientation).

    Both scaled-orthographic (mirror) hypotheses are built (see `diffpose.estimate._sop`)
    and refined by `gn_steps` Gauss–Newton steps; the one with the lower reprojection cost is
    returned. `pixels` is `(n, 2)` or `(…, n, 2)` (batched over leading axes), `mask` the
    matching `(…, n)`. Frames with fewer than 4 visible markers give NaN.
    """
    pixels = as_float_array(pixels, "pixels")
    if pixels.ndim < 2:
        raise ValueError(f"initial_pose: pixels must have shape (..., n, 2); got "
                         f"{pixels.shape}.")
    shape = pixels.shape
    batch = shape[:-2]
    flat = jnp.reshape(pixels, (-1,) + shape[-2:])
    m = None if mask is None else jnp.reshape(jnp.asarray(mask), flat.shape[:-1])
    flat, visible, _ = check_inputs(body, flat, geometry, mask=m, init=None, sigma_px=None,
                                    max_steps=1, gn_steps=gn_steps, max_rms_px=None)
    num = flat.shape[0]
    pad = max(padded_length(num), _MIN_INITIAL_BATCH) - num
    if pad:
        # to the size buckets of `solve_sequence`, at least `_MIN_INITIAL_BATCH` frames
        # (frames with no visible marker, dropped below): lengths of one bucket share an
        # executable
        flat, visible = _pad_frames(flat, visible, pad)
    markers = body.markers_mm.astype(flat.dtype)
    cam = Camera.from_geometry(geometry, flat.dtype)
    given = None if _is_traced(flat, visible, body, geometry) else _given_axes(markers, visible,
                                                                               cam)
    start = _initial_batch(markers, flat, visible, cam, jnp.asarray(int(gn_steps), jnp.int32),
                           given)
    if pad:
        start = _take(start, num)
    return Pose(start.quaternion_wxyz.reshape(batch + (4,)),
                start.translation_mm.reshape(batch + (3,)))


@eqx.filter_jit
def _initial_batch(markers, pixels, visible, cam, gn_steps, given_axes=None):
    w = visible.astype(markers.dtype)
    axes = body_axes(markers)
    axes = _frame_axes(markers, w, axes, given_axes)
    px = jnp.where(visible[..., None], pixels, cam.pp)
    hyps = jax.vmap(lambda x, v, a: _starts(markers, a, x, v, cam, None))(px, w, axes)
    # the refined hypotheses alone (no converging steps): the loop of `solve_sequence`
    poses, _, k, _, _, _, _ = solve_from_starts(markers, axes, px, w, cam, hyps, gn_steps, 0,
                                                0.0, 0.0)
    rows = jnp.arange(px.shape[0])
    ok = (jnp.sum(visible, axis=-1) >= 4)[:, None]
    return Pose(jnp.where(ok, poses.quaternion_wxyz[rows, k], jnp.nan),
                jnp.where(ok, poses.translation_mm[rows, k], jnp.nan))
