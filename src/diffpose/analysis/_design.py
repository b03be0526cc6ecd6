"""`design_markers`: bead positions that minimise the out-of-plane error over expected poses.

The objective is the Cramér–Rao SD of the out-of-plane translation
([`out_of_plane_sd`][diffpose.analysis._budget.out_of_plane_sd]: the bound of
[`crlb`][diffpose.crlb] on the detector normal) at each of a batch of expected poses, averaged
(`objective="mean"`) or its smooth maximum (`"worst"`), differentiated by `jax.grad` with
respect to the bead positions in the body frame. The optimiser is Adam written out (no optax),
with the box as a projection (clipping) after every step and the minimum separation and the
image-overlap rule as smooth quadratic penalties whose weight grows geometrically over the
run (a penalty continuation). A final host-side repair pushes any pair still closer than the
minimum separation apart (within the box, never moving fixed beads) and the result is
verified: every returned layout satisfies the box and the separation exactly.

Thesis context: §3.3.3–§3.4 (out-of-plane precision is the weak DOF of a single view and
degrades most when beads are removed), §4.2.2 (optimising the set-up).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..estimate import check_positive_scalar
from ..geometry import CoplanarMarkersWarning, Pose, RigidBody, XrayGeometry, depth_mm, project
from ._budget import MonteCarloSD, _check_common, monte_carlo_sd, out_of_plane_sd

OBJECTIVES = ("mean", "worst")
# Temperature of the smooth maximum, relative to the starting mean SD: the soft maximum
# overshoots the true one by at most tau * log(P).
_WORST_TAU = 0.01
_REPAIR_MARGIN = 1e-9


@dataclasses.dataclass(frozen=True)
class DesignHistory:
    """Per-iteration record of a `design_markers` run (all `(iterations,)` NumPy arrays).

    Attributes:
        objective: the optimised objective (mean or smooth-max out-of-plane SD, mm).
        mean_sd_mm, worst_sd_mm: mean and maximum over the poses of the out-of-plane SD, mm.
        separation_violation_mm: the largest shortfall of a pair's distance below
            `min_separation_mm` (0 when satisfied).
        overlaps: number of (pose, pair) projections closer than the overlap distance.
        penalty_weight: the penalty weight of the continuation at that iteration.
        step_mm: the largest bead displacement of that iteration.
    """

    objective: np.ndarray
    mean_sd_mm: np.ndarray
    worst_sd_mm: np.ndarray
    separation_violation_mm: np.ndarray
    overlaps: np.ndarray
    penalty_weight: np.ndarray
    step_mm: np.ndarray

    def as_columns(self) -> dict[str, np.ndarray]:
        """The history as named columns (for a CSV), with an `iteration` column first."""
        cols = {"iteration": np.arange(self.objective.shape[0])}
        cols.update({f.name: getattr(self, f.name) for f in dataclasses.fields(self)})
        return cols


@dataclasses.dataclass(frozen=True)
class Design:
    """The result of [`design_markers`][diffpose.analysis._design.design_markers].

    Attributes:
        markers_mm: `(n, 3)` designed bead centres in the body frame, mm; inside the box and
            every pair at least `min_separation_mm` apart (verified).
        initial_markers_mm: `(n, 3)` the start.
        fixed: `(n,)` bool, beads that were not moved.
        objective: `"mean"` or `"worst"`.
        history: the per-iteration `DesignHistory`.
        sd_before_mm, sd_after_mm: `(P,)` out-of-plane Cramér–Rao SD at each pose (mm) for
            the start and the design.
        overlaps_before, overlaps_after: (pose, pair) projections closer than the overlap
            distance (those beads could not be told apart in that image).
        min_distance_mm: the smallest pair distance of the design.
        repair_shift_mm: how far the final repair moved any bead (0 when the penalties had
            already met the separation).
        box_mm: `(lo (3,), hi (3,))`; min_separation_mm, sigma_px, bead_radius_mm: the
            settings; reference_mm: the body-frame point whose out-of-plane SD is reported
            (the origin unless `design_markers` was given another).
    """

    markers_mm: np.ndarray
    initial_markers_mm: np.ndarray
    fixed: np.ndarray
    objective: str
    history: DesignHistory
    sd_before_mm: np.ndarray
    sd_after_mm: np.ndarray
    overlaps_before: int
    overlaps_after: int
    min_distance_mm: float
    repair_shift_mm: float
    box_mm: tuple
    min_separation_mm: float
    sigma_px: float
    bead_radius_mm: float
    reference_mm: np.ndarray

    @property
    def mean_sd_before_mm(self) -> float:
        return float(self.sd_before_mm.mean())

    @property
    def mean_sd_after_mm(self) -> float:
        return float(self.sd_after_mm.mean())

    @property
    def gain(self) -> float:
        """Relative reduction of the objective's statistic (mean or worst SD) by the bound:
        `1 - after / before`."""
        agg = np.max if self.objective == "worst" else np.mean
        return float(1.0 - agg(self.sd_after_mm) / agg(self.sd_before_mm))

    def body(self, name: str = "designed") -> RigidBody:
        """The design as a `RigidBody` with the design's bead radius."""
        return RigidBody(self.markers_mm, self.bead_radius_mm, name=name)

    def summary(self) -> str:
        worst_b, worst_a = float(self.sd_before_mm.max()), float(self.sd_after_mm.max())
        return "\n".join([
            f"design_markers ({self.objective}), {self.markers_mm.shape[0]} beads "
            f"({int(self.fixed.sum())} fixed), {self.sd_before_mm.shape[0]} poses, "
            f"sigma = {self.sigma_px:g} px",
            f"  out-of-plane SD (bound): mean {self.mean_sd_before_mm * 1e3:.1f} -> "
            f"{self.mean_sd_after_mm * 1e3:.1f} um, worst {worst_b * 1e3:.1f} -> "
            f"{worst_a * 1e3:.1f} um (gain {100 * self.gain:.1f}% on the {self.objective})",
            f"  min pair distance {self.min_distance_mm:.3f} mm (required "
            f"{self.min_separation_mm:g}); image overlaps {self.overlaps_before} -> "
            f"{self.overlaps_after}; final repair moved beads by at most "
            f"{self.repair_shift_mm:.3g} mm",
        ])


COPLANAR_TOLERANCE = 0.05
"""`design_markers` warns (`CoplanarMarkersWarning`) when the designed layout's smallest
principal extent is below this fraction of its largest: `RigidBody`'s default tolerance."""

# --- validation -------------------------------------------------------------------------------

def _check_box(box_mm, markers: np.ndarray, fixed: np.ndarray):
    try:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in box_mm)
    except (TypeError, ValueError):
        raise ValueError("design_markers: box_mm must be a pair (lo (3,), hi (3,)) in mm.") \
            from None
    lo, hi = np.broadcast_to(lo, (3,)).copy(), np.broadcast_to(hi, (3,)).copy()
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(hi < lo):
        raise ValueError(f"design_markers: box_mm must be finite with lo <= hi on every axis; "
                         f"got lo={lo.tolist()}, hi={hi.tolist()}.")
    outside = np.any((markers < lo - 1e-9) | (markers > hi + 1e-9), axis=1)
    if np.any(outside & fixed):
        raise ValueError(f"design_markers: fixed bead(s) {np.flatnonzero(outside & fixed)} lie "
                         "outside box_mm; enlarge the box or move them.")
    if np.any(outside):
        raise ValueError(f"design_markers: starting bead(s) {np.flatnonzero(outside)} lie "
                         "outside box_mm; start inside the box (e.g. np.clip(markers, lo, hi)).")
    return lo, hi


def _check_feasible(n: int, lo, hi, sep: float, markers: np.ndarray, fixed: np.ndarray):
    # Balls of radius sep/2 about the beads are disjoint and lie in the box grown by sep/2, so
    # their total volume cannot exceed its volume (a necessary condition, packing density 1).
    room = float(np.prod(hi - lo + sep))
    need = n * math.pi / 6.0 * sep**3
    if need > room:
        raise ValueError(f"design_markers: {n} beads cannot be {sep:g} mm apart inside the "
                         f"box {lo.tolist()} to {hi.tolist()} mm (at most "
                         f"{int(room / (math.pi / 6.0 * sep**3))} fit by volume); use fewer "
                         "beads, a larger box or a smaller min_separation_mm.")
    idx = np.flatnonzero(fixed)
    for a in range(idx.size):
        for b in range(a + 1, idx.size):
            d = float(np.linalg.norm(markers[idx[a]] - markers[idx[b]]))
            if d < sep:
                raise ValueError(f"design_markers: fixed beads {idx[a]} and {idx[b]} are "
                                 f"{d:.3g} mm apart, less than min_separation_mm = {sep:g}; "
                                 "the constraints cannot be met.")


def _check_start(markers: np.ndarray):
    if not np.all(np.isfinite(markers)):
        raise ValueError("design_markers: markers_mm contains NaN or inf.")
    sv = np.linalg.svd(markers - markers.mean(0), compute_uv=False)
    if sv[0] <= 1e-9 or sv[1] / sv[0] < 1e-6:
        raise ValueError("design_markers: degenerate start: the beads are collinear or "
                         "coincide, so the bound (and its gradient) is undefined; start from a "
                         "layout spread in at least two directions (a random one in the box "
                         "will do).")


# --- the optimisation -------------------------------------------------------------------------

def _pair_indices(n: int):
    i, j = np.triu_indices(n, 1)
    return jnp.asarray(i), jnp.asarray(j)


def _safe_norm(x):
    # NaN-safe at coincident points: the gradient of sqrt at 0 is inf.
    sq = jnp.sum(x * x, axis=-1)
    safe = jnp.where(sq > 0, sq, 1.0)
    return jnp.where(sq > 0, jnp.sqrt(safe), 0.0)


def _overlap_terms(markers, poses: Pose, geometry: XrayGeometry, radius_mm, factor, pi, pj):
    """`(P, pairs)` shortfall `1 - d_px / d_min_px` (positive = overlapping projections)."""
    world = poses.apply(markers)  # (P, n, 3)
    px = project(geometry, world)
    f = jnp.mean(geometry.focal_length_px())
    r_px = radius_mm * f / depth_mm(geometry, world)  # (P, n)
    d = _safe_norm(px[:, pi] - px[:, pj])
    d_min = factor * (r_px[:, pi] + r_px[:, pj])
    return 1.0 - d / d_min


@functools.lru_cache(maxsize=16)
def _make_run(objective: str, iterations: int, n: int):
    pi, pj = _pair_indices(n)

    def stats(x, poses, geometry, sigma, sep, radius, factor, ref):
        sd = out_of_plane_sd(x, poses, geometry, sigma, reference_mm=ref)
        sep_short = 1.0 - _safe_norm(x[pi] - x[pj]) / sep
        ov = _overlap_terms(x, poses, geometry, radius, factor, pi, pj)
        return sd, sep_short, ov

    def loss(x, mu, scale, poses, geometry, sigma, sep, radius, factor, ref):
        sd, sep_short, ov = stats(x, poses, geometry, sigma, sep, radius, factor, ref)
        s = sd / scale
        obj = _WORST_TAU * jax.nn.logsumexp(s / _WORST_TAU) if objective == "worst" else \
            jnp.mean(s)
        pen = jnp.sum(jnp.maximum(sep_short, 0.0) ** 2) + \
            jnp.mean(jnp.sum(jnp.maximum(ov, 0.0) ** 2, axis=-1))
        return obj + mu * pen, (obj * scale, sd, sep_short, ov)

    grad = jax.grad(loss, has_aux=True)

    @jax.jit
    def run(x0, free, lo, hi, poses, geometry, sigma, sep, radius, factor, ref, lr, mu0, mu1,
            scale):
        b1, b2, eps = 0.9, 0.999, 1e-12
        frac = jnp.arange(iterations) / max(iterations - 1, 1)
        mus = mu0 * (mu1 / mu0) ** frac
        # Cosine decay of the step length (mm) to 1% of `lr`.
        lrs = lr * (0.01 + 0.99 * 0.5 * (1.0 + jnp.cos(jnp.pi * frac)))

        def step(carry, inputs):
            x, m, v, k = carry
            mu, lr_k = inputs
            g, (obj, sd, sep_short, ov) = grad(x, mu, scale, poses, geometry, sigma, sep,
                                               radius, factor, ref)
            g = jnp.where(free[:, None] & jnp.isfinite(g), g, 0.0)
            k = k + 1
            m = b1 * m + (1 - b1) * g
            v = b2 * v + (1 - b2) * g * g
            mhat = m / (1 - b1**k)
            vhat = v / (1 - b2**k)
            x_new = jnp.clip(x - lr_k * mhat / (jnp.sqrt(vhat) + eps), lo, hi)
            x_new = jnp.where(free[:, None], x_new, x)
            rec = (obj, jnp.mean(sd), jnp.max(sd), sep * jnp.max(jnp.maximum(sep_short, 0.0)),
                   jnp.sum(ov > 0), mu, jnp.max(jnp.abs(x_new - x)))
            return (x_new, m, v, k), rec

        init = (x0, jnp.zeros_like(x0), jnp.zeros_like(x0), jnp.zeros((), x0.dtype))
        (x, _, _, _), recs = jax.lax.scan(step, init, (mus, lrs))
        return x, recs

    return run, jax.jit(stats)


def _repair(x, fixed, lo, hi, sep, max_rounds=2000):
    """Push apart pairs closer than `sep` (host side, Gauss–Seidel over violating pairs),
    clipping to the box and never moving fixed beads. Returns the repaired copy or None."""
    x = x.copy()
    target = sep * (1.0 + _REPAIR_MARGIN)
    n = x.shape[0]
    rng = np.random.default_rng(0)
    for _ in range(max_rounds):
        moved = False
        for a in range(n):
            for b in range(a + 1, n):
                d_vec = x[b] - x[a]
                d = float(np.linalg.norm(d_vec))
                if d >= target:
                    continue
                if fixed[a] and fixed[b]:
                    return None
                direction = d_vec / d if d > 1e-12 else rng.normal(size=3)
                direction = direction / np.linalg.norm(direction)
                short = target - d
                wa, wb = (0.0, 1.0) if fixed[a] else (1.0, 0.0) if fixed[b] else (0.5, 0.5)
                x[a] = np.clip(x[a] - wa * short * direction, lo, hi)
                x[b] = np.clip(x[b] + wb * short * direction, lo, hi)
                moved = True
        if not moved:
            return x
    return None


def _min_distance(x):
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    return float(np.min(d[np.triu_indices(x.shape[0], 1)]))


def design_markers(markers_mm, geometry: XrayGeometry, poses: Pose, *, box_mm,
                   min_separation_mm, sigma_px, objective: str = "mean", fixed=None,
                   bead_radius_mm: float = 0.5, overlap_factor: float = 1.5,
                   iterations: int = 600, learning_rate_mm: float = 1.0,
                   penalty_weights=(1.0, 1e4), reference_mm=None) -> Design:
    """Optimise bead positions in the body frame for the out-of-plane precision of one view.

    Minimises the Cramér–Rao SD of the out-of-plane translation of the body origin (along the
    detector normal, mm; [`out_of_plane_sd`][diffpose.analysis._budget.out_of_plane_sd]) over
    the batch of expected `poses`: its mean (`objective="mean"`) or worst case (`"worst"`, a
    smooth maximum) — by Adam on `jax.grad` of the bound, subject to

    - every bead inside `box_mm = (lo (3,), hi (3,))` (body frame, mm): a projection each step;
    - every pair at least `min_separation_mm` apart (3D): a quadratic penalty, then a final
      repair, then verification;
    - no two projections closer than `overlap_factor × (r_i + r_j)` pixels in any pose's image,
      `r` the projected bead radius (`bead_radius_mm` × magnification): overlapping beads
      cannot be detected separately. This one is a penalty only; `Design.overlaps_after`
      says how many (pose, pair) overlaps remain.
    - `fixed (n,)` bool (or indices): beads that stay where they are (e.g. already implanted).

    The penalty weight grows geometrically from `penalty_weights[0]` to `[1]` over
    `iterations` Adam steps (objective normalised by its starting value; step length
    `learning_rate_mm` decaying to 1% by a cosine schedule).

    Arguments:
        markers_mm: `(n, 3)` starting layout, n ≥ 4, inside the box, not collinear.
        geometry: the `XrayGeometry`.
        poses: world-from-body `Pose` batch `(P,)` (or one pose) of the expected views.
        sigma_px: centroid noise SD (pixels, > 0); the designed layout does not depend on it,
            the reported SDs scale with it.
        reference_mm: optional `(3,)` body-frame point whose out-of-plane translation is
            optimised instead of the body origin's (e.g. a joint centre).

    Returns a [`Design`][diffpose.analysis._design.Design]; check the gain with the actual
    solver by [`verify_design`][diffpose.analysis._design.verify_design].

    Issues a `CoplanarMarkersWarning` when the designed layout is nearly coplanar (e.g. a box
    that is flat along one axis): it is written all the same, since a flat carrier may be what
    the anatomy allows, but its poses can be mirror-ambiguous.

    Raises `ValueError` for a non-positive `sigma_px` or `min_separation_mm`, a start outside
    the box, a degenerate (collinear or coincident) start, fixed beads that violate the
    constraints, or constraints that cannot be met (more beads than fit in the box at the
    minimum separation).
    """
    sigma = check_positive_scalar(sigma_px, "sigma_px", allow_none=False)
    sep = check_positive_scalar(min_separation_mm, "min_separation_mm", allow_none=False)
    radius = check_positive_scalar(bead_radius_mm, "bead_radius_mm", allow_none=False)
    factor = check_positive_scalar(overlap_factor, "overlap_factor", allow_none=False)
    lr = check_positive_scalar(learning_rate_mm, "learning_rate_mm", allow_none=False)
    if objective not in OBJECTIVES:
        raise ValueError(f"design_markers: objective must be 'mean' or 'worst'; got "
                         f"{objective!r}.")
    if not isinstance(iterations, numbers.Integral) or isinstance(iterations, bool) or \
            iterations < 1:
        raise ValueError(f"design_markers: iterations must be a positive integer; got "
                         f"{iterations!r}.")
    try:
        mu0, mu1 = (float(w) for w in penalty_weights)
    except (TypeError, ValueError):
        raise ValueError("design_markers: penalty_weights must be a pair (start, end) of "
                         "positive numbers.") from None
    if not (0 < mu0 <= mu1 < math.inf):
        raise ValueError(f"design_markers: penalty_weights must satisfy 0 < start <= end < inf; "
                         f"got {penalty_weights!r}.")
    _check_common(poses, geometry, "design_markers")
    x0 = np.asarray(markers_mm, dtype=np.float64)
    if x0.ndim != 2 or x0.shape[1] != 3:
        raise ValueError(f"design_markers: markers_mm must have shape (n, 3); got {x0.shape}.")
    n = x0.shape[0]
    if n < 4:
        raise ValueError(f"design_markers: a single-view pose needs at least 4 beads; got {n}.")
    if fixed is None:
        fixed_mask = np.zeros(n, bool)
    else:
        f_arr = np.asarray(fixed)
        if f_arr.dtype == np.bool_:
            if f_arr.shape != (n,):
                raise ValueError(f"design_markers: a boolean fixed mask must have shape ({n},); "
                                 f"got {f_arr.shape}.")
            fixed_mask = f_arr.copy()
        else:
            idx = f_arr.reshape(-1)
            if not np.issubdtype(idx.dtype, np.integer) or np.any((idx < 0) | (idx >= n)):
                raise ValueError(f"design_markers: fixed must be an (n,) bool mask or indices "
                                 f"in [0, {n}); got {fixed!r}.")
            fixed_mask = np.zeros(n, bool)
            fixed_mask[idx] = True
    if fixed_mask.all():
        raise ValueError("design_markers: every bead is fixed; there is nothing to design.")
    _check_start(x0)
    lo, hi = _check_box(box_mm, x0, fixed_mask)
    _check_feasible(n, lo, hi, sep, x0, fixed_mask)
    if poses.batch_shape == ():
        poses = Pose(poses.quaternion_wxyz[None], poses.translation_mm[None])
    poses = Pose(poses.quaternion_wxyz.reshape(-1, 4).astype(jnp.float64),
                 poses.translation_mm.reshape(-1, 3).astype(jnp.float64))
    if not (bool(jnp.all(jnp.isfinite(poses.quaternion_wxyz)))
            and bool(jnp.all(jnp.isfinite(poses.translation_mm)))):
        raise ValueError("design_markers: poses contain NaN or inf; pass only the expected "
                         "(finite) poses.")
    if not bool(jnp.all(depth_mm(geometry, poses.apply(jnp.asarray(x0))) > 1.0)):
        raise ValueError("design_markers: some starting beads are on or behind the source plane "
                         "at some pose; check the poses (world-from-body, mm).")

    run, stats = _make_run(objective, int(iterations), n)
    ref = np.zeros(3) if reference_mm is None else np.asarray(reference_mm, dtype=np.float64)
    if ref.shape != (3,) or not np.all(np.isfinite(ref)):
        raise ValueError(f"design_markers: reference_mm must be a finite (3,) point in the body "
                         f"frame; got shape {ref.shape}.")
    args = (poses, geometry, sigma, sep, radius, factor, jnp.asarray(ref))
    sd0, _, ov0 = (np.asarray(a) for a in stats(jnp.asarray(x0), *args))
    if not np.all(np.isfinite(sd0)) or np.any(sd0 > 1e6):
        raise ValueError("design_markers: degenerate start: the out-of-plane bound is not "
                         "finite at some pose (the layout does not determine the pose); start "
                         "from a layout spread in three directions.")
    scale = float(np.max(sd0) if objective == "worst" else np.mean(sd0))
    x, recs = run(jnp.asarray(x0), jnp.asarray(~fixed_mask), jnp.asarray(lo), jnp.asarray(hi),
                  *args, lr, mu0, mu1, scale)
    x = np.asarray(x)
    recs = [np.asarray(r) for r in recs]
    if not np.all(np.isfinite(x)):
        raise ValueError("design_markers: the optimisation produced non-finite bead positions "
                         "(the bound degenerated along the way); try a smaller "
                         "learning_rate_mm or another start.")
    repaired = _repair(x, fixed_mask, lo, hi, sep)
    if repaired is None:
        raise ValueError(f"design_markers: could not place {n} beads {sep:g} mm apart inside "
                         "the box; the constraints are too tight (use fewer beads, a larger box "
                         "or a smaller min_separation_mm).")
    shift = float(np.max(np.linalg.norm(repaired - x, axis=-1)))
    x = repaired
    # Verify exactly what the Design promises.
    dmin = _min_distance(x)
    if not (np.all(x >= lo) and np.all(x <= hi) and dmin >= sep
            and np.array_equal(x[fixed_mask], x0[fixed_mask])):
        raise RuntimeError("design_markers: internal error: the repaired layout violates the "
                           "constraints.")
    sd1, _, ov1 = (np.asarray(a) for a in stats(jnp.asarray(x), *args))
    sv = np.linalg.svd(x - x.mean(0), compute_uv=False)
    if sv[2] / sv[0] < COPLANAR_TOLERANCE:
        # A flat box (or flat fixed beads) gives a flat layout: its bound may look fine at
        # the design poses, but such bodies have mirror-ambiguous poses (`RigidBody` warns the
        # same way when the layout is used).
        warnings.warn(
            f"design_markers: the designed layout is nearly coplanar (out-of-plane spread "
            f"{sv[2] / sv[0]:.3f} of the in-plane spread, box extent "
            f"{(hi - lo).tolist()} mm): its poses can have mirror ambiguities that the solvers "
            "flag as AMBIGUOUS or NONLINEAR. Give the box depth along its thinnest axis if the "
            "bone allows.", CoplanarMarkersWarning, stacklevel=2)
    history = DesignHistory(objective=recs[0], mean_sd_mm=recs[1], worst_sd_mm=recs[2],
                            separation_violation_mm=recs[3], overlaps=recs[4].astype(int),
                            penalty_weight=recs[5], step_mm=recs[6])
    return Design(markers_mm=x, initial_markers_mm=x0, fixed=fixed_mask, objective=objective,
                  history=history, sd_before_mm=sd0, sd_after_mm=sd1,
                  overlaps_before=int(np.sum(ov0 > 0)), overlaps_after=int(np.sum(ov1 > 0)),
                  min_distance_mm=dmin, repair_shift_mm=shift, box_mm=(lo, hi),
                  min_separation_mm=float(sep), sigma_px=float(sigma),
                  bead_radius_mm=float(radius), reference_mm=ref)


@dataclasses.dataclass(frozen=True)
class DesignCheck:
    """Monte Carlo check of a design with the actual solver (`verify_design`).

    `before`, `after`: `MonteCarloSD` of the start and the design at the same poses and noise;
    `gain`: `1 - after / before` of the mean (over poses) out-of-plane RMS error, with
    `gain_standard_error` from the two runs' standard errors (delta method).
    """

    before: MonteCarloSD
    after: MonteCarloSD
    gain: float
    gain_standard_error: float


def verify_design(design: Design, geometry: XrayGeometry, poses: Pose, *, trials: int = 200,
                  seed: int = 0, sigma_px=None, init_at_truth: bool = True) -> DesignCheck:
    """Compare the start and the design by Monte Carlo with `solve_sequence`.

    Noisy pixels (`sigma_px`, default the design's) of the true `poses` are solved for both
    layouts with the same seed (`monte_carlo_sd`); the out-of-plane RMS error of the body
    origin (or of the design's `reference_mm`), averaged over the poses, gives the measured
    gain. Near-coplanar starting layouts
    are solved as they are (their `CoplanarMarkersWarning` is silenced here: starting at the
    truth, `init_at_truth=True`, measures precision without the mirror ambiguity).
    """
    if not isinstance(design, Design):
        raise TypeError("verify_design: design must be a Design from design_markers.")
    sigma = design.sigma_px if sigma_px is None else check_positive_scalar(
        sigma_px, "sigma_px", allow_none=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CoplanarMarkersWarning)
        start = RigidBody(design.initial_markers_mm, design.bead_radius_mm, name="start")
    kw: dict[str, Any] = dict(trials=trials, seed=seed, init_at_truth=init_at_truth,
                              reference_mm=design.reference_mm)
    before = monte_carlo_sd(start, poses, geometry, sigma, **kw)
    after = monte_carlo_sd(design.body(), poses, geometry, sigma, **kw)
    b, a = before.rmse[5], after.rmse[5]
    sb, sa = before.standard_error[5], after.standard_error[5]
    gain = 1.0 - a / b
    se = (a / b) * math.sqrt((sa / a) ** 2 + (sb / b) ** 2)
    return DesignCheck(before=before, after=after, gain=float(gain), gain_standard_error=float(se))
