"""Error budgets: the single-view pose precision per DOF against the layout and the set-up.

The bound is the Cramér–Rao bound of [`crlb`][diffpose.crlb] (isotropic Gaussian centroid
noise of SD `sigma_px` on every marker; thesis §2.2.5 measures the same quantity as the SD of
repeated static measurements) expressed on the detector axes: rotations about (u, v,
out-of-plane), then the translation along (in-plane u, in-plane v, out-of-plane), where
out-of-plane is the detector normal. Translations are those of the body origin (the
`Pose.translation_mm` that `PoseFit` reports), or of a `reference_mm` point of the body frame.

The thesis (§3.3.3, §3.4) found that going from 8 to 4 beads per bone degrades the
out-of-plane translation most; `error_budget` maps that and the other levers (layout spread,
source-to-object distance, view direction, centroid noise), and `monte_carlo_sd` checks the
bound with the actual solver.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import numbers
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..estimate import DETECTOR_DOF_NAMES, MIN_DEPTH_MM, Camera, check_positive_scalar
from ..geometry import Pose, RigidBody, XrayGeometry, depth_mm
from ..geometry.so3 import matrix_from_quat, quat_from_rotvec, quat_multiply, skew

DOF_NAMES = DETECTOR_DOF_NAMES
"""`("rot_u", "rot_v", "rot_out", "t_u", "t_v", "t_out")`: the order of every SD vector here."""

T_OUT = 5


# --- the bound --------------------------------------------------------------------------------

def _markers_of(body_or_markers, where: str):
    if isinstance(body_or_markers, RigidBody):
        return body_or_markers.markers_mm
    m = jnp.asarray(body_or_markers)
    if m.ndim != 2 or m.shape[-1] != 3:
        raise ValueError(f"{where}: markers_mm must have shape (n, 3); got {m.shape}.")
    if m.shape[0] < 4:
        raise ValueError(f"{where}: a single-view pose needs at least 4 markers; got "
                         f"{m.shape[0]}.")
    if not jnp.issubdtype(m.dtype, jnp.floating):
        m = m.astype(jnp.result_type(float))
    return m


def _check_common(poses, geometry, where: str):
    if not isinstance(poses, Pose):
        raise TypeError(f"{where}: poses must be a diffpose.Pose (one pose or a batch); got "
                        f"{type(poses).__name__}.")
    if not isinstance(geometry, XrayGeometry):
        raise TypeError(f"{where}: geometry must be a diffpose.XrayGeometry; got "
                        f"{type(geometry).__name__}.")


def _jacobian(q, t, markers, cam: Camera):
    """`J (2n, 6)` of the reprojection at one pose (all u rows, then all v rows), in the
    tangent of `Pose.retract`, written with small matrix products.

    `JᵀJ` is `estimate._camera.information`, whose unrolled scalar form is fast to run but
    compiles slowly under reverse-mode differentiation (minutes for `jax.grad` over a batch of
    poses); the design needs that gradient, so it uses this form.
    """
    rb = markers @ matrix_from_quat(q).T  # (n,3) R b, world axes
    c = (rb + (t - cam.source)) @ cam.frame.T  # (n,3) detector coordinates
    # Markers on or behind the source plane carry no information (as in `linearise`).
    front = c[:, 2] > MIN_DEPTH_MM
    iz = 1.0 / jnp.where(front, c[:, 2], 1.0)
    x, y = c[:, 0] * iz, c[:, 1] * iz
    fr = cam.frame
    gu = (cam.f[0] * iz * front)[:, None] * (fr[0][None] - x[:, None] * fr[2][None])
    gv = (cam.f[1] * iz * front)[:, None] * (fr[1][None] - y[:, None] * fr[2][None])
    return jnp.concatenate([jnp.concatenate([jnp.cross(rb, gu), gu], axis=-1),
                            jnp.concatenate([jnp.cross(rb, gv), gv], axis=-1)], axis=0)


def _sd_one(q, t, markers, cam: Camera, reference):
    """Unit-noise SDs `(6,)` on the detector axes at one pose."""
    jac = _jacobian(q, t, markers, cam)
    # A reference point p moves by δω × (R p) + δt under Pose.retract's increment.
    rp = matrix_from_quat(q) @ reference
    dtype = jac.dtype
    eye, zero = jnp.eye(3, dtype=dtype), jnp.zeros((3, 3), dtype)
    to_point = jnp.block([[eye, zero], [-skew(rp), eye]])
    f = cam.frame
    rows = jnp.block([[f, zero], [zero, f]]) @ to_point  # (6,6): one row per reported DOF
    # diag(A (JᵀJ)⁻¹ Aᵀ) = column norms of R⁻ᵀ Aᵀ with J = QR. QR instead of the normal
    # equations: the out-of-plane column of J is ~100× weaker than the others, and squaring
    # that condition number loses float32 entirely. Columns are scaled to unit norm first.
    # A ridge of eps^(3/4) on the column-scaled problem (whose singular values are O(0.1-1)
    # for usable layouts) keeps R invertible, so a degenerate layout gives huge, not NaN, SDs
    # and finite gradients (a smaller ridge overflows the gradient of the QR); its effect on
    # the variances is ~eps^1.5 relative, i.e. invisible.
    sq = jnp.sum(jac * jac, axis=0)
    scale = jnp.sqrt(jnp.where(sq > 0, sq, 1.0))  # a zero column (a line of beads) stays 0
    ridge = float(np.finfo(dtype).eps) ** 0.75 * jnp.eye(6, dtype=dtype)
    r = jnp.linalg.qr(jnp.concatenate([jac / scale, ridge]), mode="r")
    half = jax.scipy.linalg.solve_triangular(r.T, (rows / scale).T, lower=True)
    var = jnp.sum(half * half, axis=0)
    return jnp.sqrt(jnp.maximum(var, jnp.finfo(var.dtype).tiny))


def detector_sd(body_or_markers, poses: Pose, geometry: XrayGeometry, sigma_px, *,
                reference_mm=None) -> jnp.ndarray:
    """Cramér–Rao standard deviations `(…, 6)` of a single-view pose on the detector axes.

    Order [`DOF_NAMES`][diffpose.analysis._budget.DOF_NAMES]: rotation about u, v and the
    detector normal (radians), then translation along in-plane u, in-plane v and
    out-of-plane (mm). It is `sqrt(diag)` of `to_detector_frame(crlb(...))` for isotropic
    centroid noise `sigma_px` (pixels, > 0) on every marker, with every marker counted as
    visible (the bound ignores the detector's edges).

    Arguments:
        body_or_markers: a `RigidBody` or its `markers_mm (n, 3)` in the body frame, n ≥ 4.
        poses: world-from-body `Pose`, any batch shape `(…)`.
        geometry: the `XrayGeometry`.
        sigma_px: centroid noise SD, pixels.
        reference_mm: optional `(3,)` point in the body frame whose translation is reported
            (default: the body origin, as in `PoseFit`).

    Pure JAX: jit-able, vmap-able and differentiable with respect to the markers (this is
    what `design_markers` optimises). Degenerate layouts (collinear markers) give huge, not
    NaN, values.
    """
    sigma = check_positive_scalar(sigma_px, "sigma_px", allow_none=False)
    markers = _markers_of(body_or_markers, "detector_sd")
    _check_common(poses, geometry, "detector_sd")
    dtype = jnp.result_type(markers.dtype, poses.translation_mm.dtype)
    markers = markers.astype(dtype)
    ref = jnp.zeros(3, dtype) if reference_mm is None else jnp.asarray(reference_mm, dtype)
    if ref.shape != (3,):
        raise ValueError(f"detector_sd: reference_mm must have shape (3,); got {ref.shape}.")
    cam = Camera.from_geometry(geometry, dtype)
    batch = poses.batch_shape
    q = poses.quaternion_wxyz.astype(dtype).reshape(-1, 4)
    t = poses.translation_mm.astype(dtype).reshape(-1, 3)
    return (sigma * _sd_batch(q, t, markers, cam, ref)).reshape(batch + (6,))


@jax.jit
def _sd_batch(q, t, markers, cam, ref):
    return jax.vmap(lambda qi, ti: _sd_one(qi, ti, markers, cam, ref))(q, t)


def out_of_plane_sd(body_or_markers, poses: Pose, geometry: XrayGeometry, sigma_px, *,
                    reference_mm=None) -> jnp.ndarray:
    """Cramér–Rao SD `(…,)` of the out-of-plane translation (along the detector normal), mm.

    The last entry of [`detector_sd`][diffpose.analysis._budget.detector_sd]; same arguments,
    same conventions, differentiable with respect to the markers.
    """
    return detector_sd(body_or_markers, poses, geometry, sigma_px,
                       reference_mm=reference_mm)[..., T_OUT]


# --- sweeps -----------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class BudgetSweep:
    """One lever of an error budget.

    Attributes:
        parameter: what was varied (`"bead_count"`, `"spread"`, `"depth_mm"`, `"view_rad"`,
            `"sigma_px"`).
        values: `(k,)` the values of the lever.
        sd: `(k, 6)` SD per DOF (`DOF_NAMES` order; radians and mm), the mean over the poses
            of each pose's Cramér–Rao SD (and, for `bead_count`, over the bead subsets).
        sd_spread: `(k, 6)` the SD of that quantity over the bead subsets for `bead_count`
            (how much the choice of beads matters), zeros otherwise.
    """

    parameter: str
    values: np.ndarray
    sd: np.ndarray
    sd_spread: np.ndarray

    def ratio(self, reference_index: int = -1) -> np.ndarray:
        """`sd / sd[reference_index]`: relative change of each DOF along the sweep."""
        return self.sd / self.sd[reference_index]

    def table(self, *, micro: bool = True) -> str:
        """A markdown table: translations in µm (or mm), rotations in millidegrees."""
        unit = "µm" if micro else "mm"
        scale_t = 1e3 if micro else 1.0
        head = (f"| {self.parameter} | " + " | ".join(
            f"{n} (mdeg)" if n.startswith("rot") else f"{n} ({unit})" for n in DOF_NAMES) + " |")
        lines = [head, "|" + "---|" * (len(DOF_NAMES) + 1)]
        for v, row in zip(self.values, self.sd, strict=True):
            cells = [f"{math.degrees(x) * 1e3:.1f}" if n.startswith("rot") else
                     f"{x * scale_t:.1f}" for n, x in zip(DOF_NAMES, row, strict=True)]
            lines.append(f"| {v:g} | " + " | ".join(cells) + " |")
        return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class ErrorBudget:
    """The result of [`error_budget`][diffpose.analysis._budget.error_budget].

    Attributes:
        baseline: `(6,)` mean SD over the poses of the body as given (`DOF_NAMES` order).
        sweeps: the `BudgetSweep` of every lever that was asked for, keyed by its parameter.
        sigma_px: the centroid noise of the baseline.
        num_markers: markers in the body.
    """

    baseline: np.ndarray
    sweeps: dict
    sigma_px: float
    num_markers: int

    def __getitem__(self, name: str) -> BudgetSweep:
        return self.sweeps[name]


def _as_values(values, name: str, *, positive: bool = True) -> np.ndarray | None:
    if values is None:
        return None
    arr = np.atleast_1d(np.asarray(values, dtype=np.float64))
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"error_budget: {name} must be a non-empty 1-D sequence; got shape "
                         f"{np.shape(values)}.")
    if not np.all(np.isfinite(arr)) or (positive and np.any(arr <= 0)):
        need = "positive and finite" if positive else "finite"
        raise ValueError(f"error_budget: every value of {name} must be {need}; got {values!r}.")
    return arr


def _axis_world(geometry: XrayGeometry, view_axis) -> np.ndarray:
    if isinstance(view_axis, str):
        if view_axis not in ("u", "v"):
            raise ValueError(f"error_budget: view_axis must be 'u', 'v' or a 3-vector; got "
                             f"{view_axis!r}.")
        axis = np.asarray(geometry.detector_u if view_axis == "u" else geometry.detector_v)
    else:
        axis = np.asarray(view_axis, dtype=np.float64)
        if axis.shape != (3,) or not np.all(np.isfinite(axis)) or np.linalg.norm(axis) == 0:
            raise ValueError(f"error_budget: view_axis must be 'u', 'v' or a non-zero "
                             f"3-vector; got {view_axis!r}.")
    return axis / np.linalg.norm(axis)


def rotate_view(poses: Pose, geometry: XrayGeometry, angle_rad, view_axis="v") -> Pose:
    """`poses` turned by `angle_rad` about a world axis through each body origin.

    `view_axis` is `"u"` or `"v"` (the detector axes) or a world 3-vector. Turning a
    medial-lateral knee view by ±90° about `"v"` gives an anterior-posterior view.
    """
    axis = _axis_world(geometry, view_axis)
    dq = quat_from_rotvec(jnp.asarray(axis * float(angle_rad), poses.quaternion_wxyz.dtype))
    return Pose(quat_multiply(dq, poses.quaternion_wxyz), poses.translation_mm)


def at_depth(poses: Pose, geometry: XrayGeometry, depth_mm) -> Pose:
    """`poses` moved along the detector normal so that each body origin is `depth_mm` from the
    source (the source-object distance; magnification = `sid_mm / depth_mm`)."""
    n = geometry.detector_normal
    t = poses.translation_mm
    current = jnp.einsum("...i,i->...", t - geometry.source_mm, n)
    return Pose(poses.quaternion_wxyz, t + (depth_mm - current)[..., None] * n)


def _check_count_subsets(counts, n):
    out = []
    for k in counts:
        if not float(k).is_integer() or not 4 <= k <= n:
            raise ValueError(f"error_budget: every bead count must be an integer in [4, {n}] "
                             f"(the body has {n} markers); got {k!r}.")
        out.append(int(k))
    return out


def bead_subsets(num_markers: int, count: int, subsets: int, seed: int = 0) -> np.ndarray:
    """`(s, count)` marker index sets: all `C(n, count)` subsets if there are at most
    `subsets` of them, else `subsets` distinct ones drawn at random (seeded)."""
    total = math.comb(num_markers, count)
    if total <= subsets:
        return np.array(list(itertools.combinations(range(num_markers), count)))
    rng = np.random.default_rng(seed)
    chosen: set = set()
    while len(chosen) < subsets:
        chosen.add(tuple(sorted(rng.choice(num_markers, count, replace=False).tolist())))
    return np.array(sorted(chosen))


def error_budget(body: RigidBody, poses: Pose, geometry: XrayGeometry, sigma_px, *,
                 bead_counts: Sequence[int] | None = None,
                 spreads: Sequence[float] | None = None,
                 depths_mm: Sequence[float] | None = None,
                 view_angles_rad: Sequence[float] | None = None,
                 sigmas_px: Sequence[float] | None = None,
                 view_axis="v", subsets: int = 20, seed: int = 0,
                 reference_mm=None) -> ErrorBudget:
    """Cramér–Rao SD per DOF of `body` over a batch of `poses`, and how it moves with each lever.

    Every entry is the mean over `poses` of the per-pose SD from
    [`detector_sd`][diffpose.analysis._budget.detector_sd] (detector axes; radians, mm). Levers
    (each optional; `None` skips it), one at a time about the body, poses and noise given:

    - `bead_counts`: use `k` of the `n` markers (averaged over up to `subsets` subsets, all of
      them when there are fewer; seeded by `seed`) — the thesis' 8 → 6 → 4 beads (§3.2.5);
    - `spreads`: the layout scaled by `s` about its centroid (s = 1 is the body as given);
    - `depths_mm`: each pose moved along the detector normal to put the body origin this far
      from the source (magnification `sid / depth`);
    - `view_angles_rad`: each pose turned about the world `view_axis` ("u", "v" or a
      3-vector) through the body origin (0 = as given; see `rotate_view`);
    - `sigmas_px`: the centroid noise (the bound is linear in it).

    The bound counts every marker as visible, even where a lever moves it off the detector or
    onto another marker's projection.

    Raises `ValueError` for a non-positive `sigma_px`, bead counts outside `[4, n]`, empty or
    non-finite sweeps, and `TypeError` for a body that is not a `RigidBody`.
    """
    if not isinstance(body, RigidBody):
        raise TypeError(f"error_budget: body must be a diffpose.RigidBody; got "
                        f"{type(body).__name__}.")
    _check_common(poses, geometry, "error_budget")
    sigma = check_positive_scalar(sigma_px, "sigma_px", allow_none=False)
    if not isinstance(subsets, numbers.Integral) or subsets < 1:
        raise ValueError(f"error_budget: subsets must be a positive integer; got {subsets!r}.")
    markers = np.asarray(body.markers_mm, dtype=np.float64)
    n = markers.shape[0]
    sd_fn = jax.jit(lambda m, p, s: detector_sd(m, p, geometry, s, reference_mm=reference_mm))

    def mean_sd(m, p, s=sigma):
        if not bool(jnp.all(depth_mm(geometry, p.apply(jnp.asarray(m))) > MIN_DEPTH_MM)):
            raise ValueError("error_budget: some markers are on or behind the source plane at "
                             "some pose (check the poses, or the depths_mm lever).")
        sd = np.asarray(sd_fn(jnp.asarray(m), p, s)).reshape(-1, 6)
        if not np.all(np.isfinite(sd)):
            raise ValueError("error_budget: the bound is not finite at some pose (a degenerate "
                             "layout).")
        return sd.mean(0)

    baseline = mean_sd(markers, poses)
    sweeps = {}
    counts = _as_values(bead_counts, "bead_counts")
    if counts is not None:
        ks = _check_count_subsets(counts, n)
        rows, spread = [], []
        for k in ks:
            per = np.array([mean_sd(markers[idx], poses)
                            for idx in bead_subsets(n, k, subsets, seed)])
            rows.append(per.mean(0))
            spread.append(per.std(0))
        sweeps["bead_count"] = BudgetSweep("bead_count", np.array(ks, float), np.array(rows),
                                           np.array(spread))
    zeros = lambda k: np.zeros((k, 6))  # noqa: E731
    scales = _as_values(spreads, "spreads")
    if scales is not None:
        c = markers.mean(0)
        rows = [mean_sd(c + s * (markers - c), poses) for s in scales]
        sweeps["spread"] = BudgetSweep("spread", scales, np.array(rows), zeros(len(rows)))
    depths = _as_values(depths_mm, "depths_mm")
    if depths is not None:
        rows = [mean_sd(markers, at_depth(poses, geometry, d)) for d in depths]
        sweeps["depth_mm"] = BudgetSweep("depth_mm", depths, np.array(rows), zeros(len(rows)))
    angles = _as_values(view_angles_rad, "view_angles_rad", positive=False)
    if angles is not None:
        rows = [mean_sd(markers, rotate_view(poses, geometry, a, view_axis)) for a in angles]
        sweeps["view_rad"] = BudgetSweep("view_rad", angles, np.array(rows), zeros(len(rows)))
    noise = _as_values(sigmas_px, "sigmas_px")
    if noise is not None:
        rows = [mean_sd(markers, poses, float(s)) for s in noise]
        sweeps["sigma_px"] = BudgetSweep("sigma_px", noise, np.array(rows), zeros(len(rows)))
    return ErrorBudget(baseline=baseline, sweeps=sweeps, sigma_px=float(sigma), num_markers=n)


# --- Monte Carlo with the actual solver -------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class MonteCarloSD:
    """Root-mean-square pose errors of the solver over noisy repeats of known poses.

    Attributes:
        rmse: `(6,)` the mean over poses of `rmse_per_pose` (`DOF_NAMES` order; radians, mm);
            comparable with the mean Cramér–Rao SD of `error_budget`/`design_markers`.
        rmse_per_pose: `(P, 6)` RMS error of each pose over its good trials.
        standard_error: `(6,)` approximate standard error of `rmse` (delta method, assuming
            Gaussian errors: `rmse_pose / sqrt(2 trials)` per pose, combined over poses).
        bound: `(P, 6)` the Cramér–Rao SDs at the same poses, for comparison.
        num_trials: trials per pose; `num_failed`: frames whose solve did not end with
            status OK (left out of the RMSE; see `PoseFit.messages`).
    """

    rmse: np.ndarray
    rmse_per_pose: np.ndarray
    standard_error: np.ndarray
    bound: np.ndarray
    num_trials: int
    num_failed: int


def monte_carlo_sd(body: RigidBody, poses: Pose, geometry: XrayGeometry, sigma_px, *,
                   trials: int = 100, seed: int = 0, init_at_truth: bool = True,
                   reference_mm=None) -> MonteCarloSD:
    """Measure the per-DOF precision of `solve_sequence` at `poses` by simulation.

    Each pose's markers are projected (`project`), Gaussian noise of `sigma_px` pixels is
    added independently to u and v, `trials` times (seeded by `seed`), and every noisy frame is
    solved in one `solve_sequence` call (with `sigma_px` given). The error of a frame is
    `truth.local(estimate)` (world-frame rotation vector, then translation of the body origin
    or `reference_mm`) rotated onto the detector axes. `init_at_truth=True` (default) starts
    every solve at the true pose: this measures local precision, the quantity the Cramér–Rao
    bound predicts, without the mirror ambiguities of nearly planar layouts; with `False` each
    frame is solved from scratch (`initial_pose` hypotheses) and gross failures show.
    All markers are counted as visible, as in the bound.
    """
    from ..estimate import solve_sequence
    from ..geometry import project

    if not isinstance(body, RigidBody):
        raise TypeError(f"monte_carlo_sd: body must be a diffpose.RigidBody; got "
                        f"{type(body).__name__}.")
    _check_common(poses, geometry, "monte_carlo_sd")
    sigma = check_positive_scalar(sigma_px, "sigma_px", allow_none=False)
    if not isinstance(trials, numbers.Integral) or isinstance(trials, bool) or trials < 2:
        raise ValueError(f"monte_carlo_sd: trials must be an integer >= 2; got {trials!r}.")
    if reference_mm is not None:
        ref = np.asarray(reference_mm, dtype=np.float64)
        if ref.shape != (3,) or not np.all(np.isfinite(ref)):
            raise ValueError(f"monte_carlo_sd: reference_mm must be a finite (3,) point; got "
                             f"shape {ref.shape}.")
    flat = Pose(poses.quaternion_wxyz.reshape(-1, 4), poses.translation_mm.reshape(-1, 3))
    num_poses = flat.batch_shape[0]
    clean = np.asarray(project(geometry, flat.apply(body.markers_mm)))
    rng = np.random.default_rng(seed)
    noisy = clean[None] + sigma * rng.standard_normal((int(trials),) + clean.shape)
    truth = Pose(jnp.tile(flat.quaternion_wxyz, (trials, 1)),
                 jnp.tile(flat.translation_mm, (trials, 1)))
    fit = solve_sequence(body, noisy.reshape((-1,) + clean.shape[1:]), geometry,
                         init=truth if init_at_truth else None, sigma_px=sigma)
    err = np.array(truth.local(fit.pose))
    if reference_mm is not None:
        r_est = np.asarray(fit.pose.rotation_matrix())
        r_true = np.asarray(truth.rotation_matrix())
        err[:, 3:] += (r_est - r_true) @ ref
    f = np.asarray(geometry.detector_frame())
    err = np.concatenate([err[:, :3] @ f.T, err[:, 3:] @ f.T], axis=-1)
    ok = np.asarray(fit.ok) & np.all(np.isfinite(err), axis=-1)
    err = err.reshape(int(trials), num_poses, 6)
    ok = ok.reshape(int(trials), num_poses)
    sq = np.where(ok[..., None], err**2, 0.0).sum(0)
    good = ok.sum(0)
    if np.any(good < 2):
        raise ValueError("monte_carlo_sd: fewer than 2 good solves at some pose; check that "
                         "the markers are in front of the source and the layout is not "
                         "degenerate.")
    per_pose = np.sqrt(sq / good[:, None])
    se = np.sqrt(np.sum((per_pose / np.sqrt(2.0 * good[:, None]))**2, axis=0)) / num_poses
    bound = np.asarray(detector_sd(body, flat, geometry, sigma, reference_mm=reference_mm))
    return MonteCarloSD(rmse=per_pose.mean(0), rmse_per_pose=per_pose, standard_error=se,
                        bound=bound, num_trials=int(trials), num_failed=int((~ok).sum()))
