"""`compare_poses`: validation of a pose series against a reference system (e.g. biplanar).

Per DOF on the detector axes (in-plane u, in-plane v, out-of-plane) and on the body's axes:
the thesis' bias / precision / 95% prediction interval (§3.2.4–3.2.5), RMS, Bland–Altman limits
of agreement, the share of frames inside the reported 95% regions and a time-lag check.
Host-side NumPy; the pose algebra goes through the public `Pose` methods.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import tempfile

import numpy as np
from scipy import stats

from ..estimate import PoseFit, Status
from ..geometry import Pose, XrayGeometry
from ._agreement import ErrorStatistics, LagCheck, check_lag, error_statistics

__all__ = ["BODY_DOF_NAMES", "DETECTOR_DOF_NAMES", "Comparison", "compare_poses",
           "pose_dofs"]

DETECTOR_DOF_NAMES = ("rot_u", "rot_v", "rot_out", "t_u", "t_v", "t_out")
BODY_DOF_NAMES = ("rot_x", "rot_y", "rot_z", "t_x", "t_y", "t_z")
WORLD_DOF_NAMES = ("rot_wx", "rot_wy", "rot_wz", "t_wx", "t_wy", "t_wz")
_LABELS = {
    "rot_u": "rotation about u", "rot_v": "rotation about v",
    "rot_out": "rotation about the normal", "t_u": "in-plane u", "t_v": "in-plane v",
    "t_out": "out-of-plane", "rot_x": "rotation about body x", "rot_y": "rotation about body y",
    "rot_z": "rotation about body z", "t_x": "body x", "t_y": "body y", "t_z": "body z",
    "rot_wx": "rotation about world x", "rot_wy": "rotation about world y",
    "rot_wz": "rotation about world z", "t_wx": "world x", "t_wy": "world y",
    "t_wz": "world z",
}


def _pose_arrays(pose, name: str, fn: str):
    """(quaternion (T,4), translation (T,3)) float64 NumPy copies of a `(T,)` Pose."""
    if not isinstance(pose, Pose):
        raise TypeError(f"{fn}: {name} must be a diffpose Pose or PoseFit with one pose per "
                        f"frame; got {type(pose).__name__}.")
    if len(pose.batch_shape) != 1:
        raise ValueError(f"{fn}: {name} must be a batch of poses of shape (T,), one per frame; "
                         f"got batch shape {pose.batch_shape}.")
    q = np.array(pose.quaternion_wxyz, dtype=np.float64)
    t = np.array(pose.translation_mm, dtype=np.float64)
    return q, t


# Host-side quaternion algebra in NumPy (scalar-first, as `Pose.quaternion_wxyz`): the same
# maths as `geometry.so3`, kept here so that a comparison costs no JAX compilation per
# sequence length (the statistics are host-side anyway; tests check it against `Pose`).
def _qmul(a, b):
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def _qconj(q):
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _qrotvec(q):
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., :1] < 0, -q, q)
    w, xyz = q[..., 0], q[..., 1:]
    n = np.linalg.norm(xyz, axis=-1)
    small = n < 1e-8
    n_safe = np.where(small, 1.0, n)
    w_safe = np.where(small, w, 1.0)
    factor = np.where(small, 2.0 / w_safe - (2.0 / 3.0) * n**2 / w_safe**3,
                      2.0 * np.arctan2(n_safe, w) / n_safe)
    return factor[..., None] * xyz


def _rotmat(q) -> np.ndarray:
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _rotvec_between(q_a, q_b) -> np.ndarray:
    """World-frame rotation vectors `log(R_a R_bᵀ)` (the `Pose.retract` increment from b
    to a)."""
    return _qrotvec(_qmul(q_a, _qconj(q_b)))


def pose_dofs(pose: Pose, geometry: XrayGeometry | None = None, *, origin: Pose | None = None
              ) -> np.ndarray:
    """Six DOFs `(T, 6)` of a pose series, for plotting and for comparing series.

    Order `(rotation about a, b, c, translation along a, b, c)` with the axes `a, b, c`:

    - with a `geometry`: the detector axes (in-plane u, in-plane v, out-of-plane = the
      detector normal). Translations are the body origin's position relative to the focal
      spot (so the out-of-plane value is its depth), mm; rotations are the world-frame
      rotation vector of `R R₀ᵀ` (the rotation since `origin`) on those axes, radians.
    - `geometry=None`: the world axes, with the translation itself.

    `origin` is the pose the rotations are measured from (default: the first frame whose pose
    is finite). Values depend only on the geometry and the poses, not on the choice of world
    frame. NaN poses give NaN rows.
    """
    fn = "pose_dofs"
    q, t = _pose_arrays(pose, "pose", fn)
    ok = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(t), axis=1)
    if origin is None:
        if not np.any(ok):
            return np.full((q.shape[0], 6), np.nan)
        q0 = q[np.argmax(ok)]
    else:
        if not isinstance(origin, Pose) or origin.batch_shape != ():
            raise TypeError(f"{fn}: origin must be a single (unbatched) Pose.")
        q0 = np.array(origin.quaternion_wxyz, dtype=np.float64)
    return _dofs(q, t, ok, q0, geometry)


def _dofs(q, t, ok, q0, geometry):
    qs = np.where(ok[:, None], q, np.array([1.0, 0, 0, 0]))
    rot = _rotvec_between(qs, np.broadcast_to(q0, qs.shape))
    if geometry is None:
        out = np.concatenate([rot, t], axis=1)
    else:
        f = np.asarray(geometry.detector_frame(), dtype=np.float64)
        src = np.asarray(geometry.source_mm, dtype=np.float64)
        out = np.concatenate([rot @ f.T, (t - src) @ f.T], axis=1)
    out[~ok] = np.nan
    return out


def _rotate_cov(cov, a):
    """`A Σ Aᵀ` with `A = blockdiag(a, a)` per frame (`a` (3,3) or (T,3,3)), block by block so
    that an unknown (NaN) rotation block leaves the translation block finite."""
    rr, rt, tt = cov[:, :3, :3], cov[:, :3, 3:], cov[:, 3:, 3:]
    sub = "ij,tjk,lk->til" if a.ndim == 2 else "tij,tjk,tlk->til"
    rr, rt, tt = (np.einsum(sub, a, b, a) for b in (rr, rt, tt))
    top = np.concatenate([rr, rt], axis=2)
    bottom = np.concatenate([np.swapaxes(rt, 1, 2), tt], axis=2)
    return np.concatenate([top, bottom], axis=1)


def _mahalanobis(e, cov):
    """Squared Mahalanobis distances `(T,)`; NaN where the covariance is not finite or not
    positive definite."""
    out = np.full(e.shape[0], np.nan)
    ok = np.all(np.isfinite(cov), axis=(1, 2)) & np.all(np.isfinite(e), axis=1)
    if not np.any(ok):
        return out
    c = 0.5 * (cov[ok] + np.swapaxes(cov[ok], 1, 2))
    lam, vec = np.linalg.eigh(c)
    pd = lam[:, 0] > 1e-14 * np.maximum(lam[:, -1], 1e-300)
    proj = np.einsum("tji,tj->ti", vec, e[ok])
    m = np.sum(proj**2 / np.where(lam > 0, lam, 1.0), axis=1)
    idx = np.flatnonzero(ok)
    out[idx[pd]] = m[pd]
    return out


def _share(inside, n):
    return (float(inside) / n) if n else None


@dataclasses.dataclass(frozen=True)
class Comparison:
    """Result of [`compare_poses`][diffpose.analysis.compare_poses].

    Axes sets (`frames`): `"detector"` (in-plane u, in-plane v, out-of-plane; needs a
    geometry) or `"world"` (without one), and `"body"` (the reference body's own axes). For
    each, keyed by that name:

    - `dof_names[a]`: six names, rotations first (`rot_u, rot_v, rot_out, t_u, t_v, t_out`
      on the detector; `rot_x … t_z` on the body).
    - `errors[a]`: `(T, 6)` per-frame errors, estimate minus reference (radians, mm); NaN in
      frames not compared. Rotation errors are the rotation vector of `R_est R_refᵀ` (world
      frame, the `Pose.retract` / `PoseFit.covariance` increment) on the axes; on the body
      axes both blocks are those of the relative pose `ref⁻¹ ∘ est`.
    - `values[a]`: `(estimate (T,6), reference (T,6))` as in [`pose_dofs`][diffpose.analysis.
      pose_dofs] (the Bland–Altman abscissa: the reference value or their mean).
    - `statistics[a]`: an [`ErrorStatistics`][diffpose.analysis.ErrorStatistics] of the
      errors (bias, SD, RMS, 95% PI, limits of agreement, tests).
    - `sd[a]`: `(T, 6)` the reported per-frame SD of the error (estimate's covariance, plus
      the reference's when given), or None without covariances.
    - `coverage[a]`: `(6,)` share of frames with |error| ≤ z·SD (z = 1.96 at level 0.95),
      NaN for a DOF without an SD; `coverage_n[a]` the frames it is over.

    And: `coverage_6d` / `coverage_translation_3d` (shares of frames inside the 6-D pose and
    3-D translation Mahalanobis regions at `level`, χ² quantiles; None without full
    covariances; the same on every axes set) with their frame counts; `lag` (a
    [`LagCheck`][diffpose.analysis.LagCheck] on the detector/world DOF series); `used (T,)`
    the frames compared; counts `num_frames`, `num_used`, `num_reference_missing`,
    `num_estimate_missing` and `estimate_status_counts` (status name → frames of a
    `PoseFit` estimate left out for it); `times_s`; `level`.
    """

    frames: tuple[str, ...]
    dof_names: dict
    errors: dict
    values: dict
    statistics: dict
    sd: dict
    coverage: dict
    coverage_n: dict
    coverage_6d: float | None
    coverage_6d_n: int
    coverage_translation_3d: float | None
    coverage_translation_3d_n: int
    lag: LagCheck
    used: np.ndarray
    num_frames: int
    num_used: int
    num_reference_missing: int
    num_estimate_missing: int
    estimate_status_counts: dict
    times_s: np.ndarray | None
    level: float

    # --- readable output ------------------------------------------------------------------
    def table(self, frame: str = "detector") -> list[dict]:
        """One dict per DOF of the axes set `frame`: name, unit and every statistic
        (library units: mm and radians) plus coverage."""
        frame = self._frame(frame)
        st: ErrorStatistics = self.statistics[frame]
        rows = []
        for i, name in enumerate(self.dof_names[frame]):
            row = {"axes": frame, "dof": name, "unit": "rad" if i < 3 else "mm"}
            row.update(st.row(name))
            row["coverage"] = (float(self.coverage[frame][i]) if self.coverage[frame] is not None
                               else float("nan"))
            row["coverage_n"] = (int(self.coverage_n[frame][i])
                                 if self.coverage_n[frame] is not None else 0)
            rows.append(row)
        return rows

    def _frame(self, frame):
        if frame not in self.frames:
            raise ValueError(f"Comparison: unknown axes set {frame!r}; this comparison has "
                             f"{', '.join(self.frames)}.")
        return frame

    def report(self) -> str:
        """A short readable table per axes set (translations mm, rotations degrees), the
        out-of-plane translation on its own line, then coverage and the time-lag check."""
        lines = [f"{self.num_frames} frames, {self.num_used} compared"]
        miss = []
        if self.num_reference_missing:
            miss.append(f"reference missing in {self.num_reference_missing}")
        if self.num_estimate_missing:
            s = f"estimate missing or not OK in {self.num_estimate_missing}"
            if self.estimate_status_counts:
                s += " (" + ", ".join(f"{k} {v}" for k, v in
                                      self.estimate_status_counts.items()) + ")"
            miss.append(s)
        if miss:
            lines[0] += " (" + "; ".join(miss) + ")"
        pct = round(100 * self.level)
        head = (f"  {'DOF':<39}{'bias':>9}{'SD':>9}{'RMS':>9}{f'{pct}% PI ±':>10}"
                f"{'LoA low':>9}{'LoA high':>9}{'p(bias)':>9}{'p(norm)':>9}{'inside':>8}")
        for frame in self.frames:
            st = self.statistics[frame]
            names = self.dof_names[frame]
            lines.append("")
            lines.append(f"{frame} axes (translations mm, rotations deg; error = estimate - "
                         f"reference; t = {st.t_quantile[0]:.3f} for n = {st.n[0]}):")
            lines.append(head)
            out_plane = {"t_out"}
            groups = [("in-plane translation" if frame == "detector" else "translation",
                       [i for i in (3, 4, 5) if names[i] not in out_plane]),
                      ("out-of-plane translation", [i for i in (3, 4, 5)
                                                    if names[i] in out_plane]),
                      ("rotation", [0, 1, 2])]
            for title, idx in groups:
                if not idx:
                    continue
                lines.append(f"  {title}")
                for i in idx:
                    lines.append(self._line(frame, i))
        if self.coverage_6d is not None or self.coverage_translation_3d is not None:
            lines.append("")
            parts = []
            if self.coverage_6d is not None:
                parts.append(_cov_text("6-D pose region", self.coverage_6d,
                                       self.coverage_6d_n))
            if self.coverage_translation_3d is not None:
                parts.append(_cov_text("3-D translation region", self.coverage_translation_3d,
                                       self.coverage_translation_3d_n))
            lines.append(f"frames inside the reported {pct}% regions: " + "; ".join(parts))
        lines.append(self.lag.summary())
        return "\n".join(lines)

    def thesis_table(self, frame: str = "detector") -> str:
        """The errors in the layout of the thesis' Tables 3-1 / 3-2: rows Bias (Mean),
        Precision (SD) and 95% PI (t·SD), columns the three translations (µm) then the three
        rotations (degrees × 10⁻³), the out-of-plane translation third."""
        frame = self._frame(frame)
        st = self.statistics[frame]
        names = self.dof_names[frame]
        order = [3, 4, 5, 0, 1, 2]
        scale = [1e3 if i >= 3 else 180e3 / math.pi for i in order]
        t = st.t_quantile[0]
        lines = [f"{'':<22}" + "".join(f"{names[i]:>12}" for i in order),
                 f"{'':<22}" + "".join(f"{'(µm)' if i >= 3 else '(1e-3 deg)':>12}"
                                       for i in order)]
        for label, field in (("Bias (Mean)", "bias"), ("Precision (SD)", "sd"),
                             (f"{round(100 * self.level)}% PI ({t:.3f} SD)", "pi_half_width")):
            vals = getattr(st, field)
            lines.append(f"{label:<22}" + "".join(f"{vals[i] * k:>12.1f}"
                                                  for i, k in zip(order, scale)))
        return "\n".join(lines)

    def _line(self, frame, i):
        st = self.statistics[frame]
        name = self.dof_names[frame][i]
        k = 180.0 / math.pi if i < 3 else 1.0
        label = f"{name} ({_LABELS[name]})"
        cov = self.coverage[frame]
        inside = "n/a" if cov is None or not np.isfinite(cov[i]) else f"{cov[i]:.3f}"
        p_norm = st.normality_p[i]
        pn = "n/a" if not np.isfinite(p_norm) else "> 0.1" if p_norm > 0.1 else f"{p_norm:.3f}"
        return (f"    {label:<37}{st.bias[i] * k:>9.4f}{st.sd[i] * k:>9.4f}{st.rms[i] * k:>9.4f}"
                f"{st.pi_half_width[i] * k:>10.4f}{st.loa_low[i] * k:>9.4f}"
                f"{st.loa_high[i] * k:>9.4f}{st.bias_p[i]:>9.3g}{pn:>9}{inside:>8}")

    def to_csv(self, path) -> str:
        """Write the per-DOF statistics of every axes set (one row per axes set and DOF,
        library units: mm, radians) with the comparison's summary as leading `#` lines.
        Written to a temporary name in the same folder, then renamed."""
        rows = [r for frame in self.frames for r in self.table(frame)]
        header = list(rows[0].keys())
        notes = [f"# frames: {self.num_frames}; compared: {self.num_used}; reference missing: "
                 f"{self.num_reference_missing}; estimate missing or not OK: "
                 f"{self.num_estimate_missing}",
                 f"# level: {self.level}"]
        if self.coverage_6d is not None:
            notes.append(f"# coverage_6d: {self.coverage_6d:.6f} (n = {self.coverage_6d_n})")
        if self.coverage_translation_3d is not None:
            notes.append(f"# coverage_translation_3d: {self.coverage_translation_3d:.6f} "
                         f"(n = {self.coverage_translation_3d_n})")
        notes.append("# " + self.lag.summary())

        def fmt(v):
            if isinstance(v, str):
                return v
            if isinstance(v, (int, np.integer)):
                return str(int(v))
            return f"{v:.9g}" if np.isfinite(v) else ""

        return _atomic_write(path, notes, header, [[fmt(r[h]) for h in header] for r in rows])

    def errors_to_csv(self, path) -> str:
        """Write the per-frame errors (and SDs where known) of every axes set: one row per
        frame, `frame, time_s, used`, then `<axes>_<dof>` and `<axes>_sd_<dof>` columns
        (mm, radians; empty = not compared/unknown). Atomic like `to_csv`."""
        header = ["frame", "time_s", "used"]
        cols = []
        for frame in self.frames:
            header += [f"{frame}_{n}" for n in self.dof_names[frame]]
            cols.append(self.errors[frame])
            if self.sd[frame] is not None:
                header += [f"{frame}_sd_{n}" for n in self.dof_names[frame]]
                cols.append(self.sd[frame])
        data = np.concatenate(cols, axis=1)
        rows = []
        for i in range(self.num_frames):
            t = "" if self.times_s is None else f"{self.times_s[i]:.9g}"
            rows.append([str(i), t, "1" if self.used[i] else "0",
                         *(f"{x:.9g}" if np.isfinite(x) else "" for x in data[i])])
        return _atomic_write(path, [], header, rows)

    def plot(self, path="comparison.png", **kwargs) -> str:
        """[`plot_comparison`][diffpose.plots.plot_comparison] of this comparison."""
        from ..plots import plot_comparison

        return plot_comparison(self, path, **kwargs)


def _cov_text(what, share, n):
    se = math.sqrt(max(share * (1 - share), 0.0) / n) if n else float("nan")
    return f"{what} {share:.3f} ± {se:.3f} (n = {n})"


def _atomic_write(path, notes, header, rows) -> str:
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".csv", dir=folder)
    try:
        with os.fdopen(fd, "w", newline="") as f:
            for line in notes:
                f.write(line + "\n")
            w = csv.writer(f)
            w.writerow(header)
            w.writerows(rows)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _covariance_arg(x, name, num, fn):
    if x is None:
        return None
    if isinstance(x, (str, bytes)):
        raise TypeError(f"{fn}: {name} must be an array; got {type(x).__name__}.")
    try:
        a = np.array(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{fn}: {name} must be an array of numbers.") from None
    return a


def compare_poses(estimate, reference, geometry: XrayGeometry | None, *, valid=None,
                  times_s=None, frame_rate_hz=None, reference_covariance=None,
                  estimate_sd_detector=None, level: float = 0.95, max_lag_frames=None
                  ) -> Comparison:
    """Compare a pose series with a reference system's (e.g. single-plane vs biplanar).

    Errors are estimate minus reference per frame: the rotation vector of `R_est R_refᵀ` and
    `t_est − t_ref` (world frame, the parametrisation of `PoseFit.covariance`), expressed on

    - the **detector axes** (in-plane u, in-plane v, out-of-plane = the detector normal;
      rotations about them): what single-plane accuracy depends on, and invariant to the
      choice of world frame;
    - the **body axes** of the reference pose (the relative pose `ref⁻¹ ∘ est`).

    Per DOF: the thesis' bias (mean), precision (SD) and "95% PI" (t·SD; §3.2.4–3.2.5), the
    prediction interval for a new error, RMS, Bland–Altman limits of agreement (bias ± 1.96 SD),
    a t-test of the bias and a KS normality test ([`error_statistics`][diffpose.analysis.
    error_statistics]). When the estimate carries covariances (a `PoseFit`, or
    `estimate_sd_detector`): the share of frames inside the reported per-DOF intervals and the
    6-D / 3-D-translation Mahalanobis regions at `level` (calibrated covariances give ≈ level).
    A time-lag check ([`check_lag`][diffpose.analysis.check_lag]) on the six DOF series.

    Arguments:
        estimate: a `PoseFit` (batch `(T,)`; only frames with status OK are compared, its
            `covariance` gives the coverage) or a `Pose` `(T,)`, world-from-body.
        reference: a `Pose` `(T,)` of the same body in the same world frame and frames (or a
            `PoseFit`, whose covariance is then added to the estimate's). Frames with a NaN
            pose are skipped and counted.
        geometry: the `XrayGeometry` of the estimate's view (for the detector axes), or
            None to use the world axes instead.
        valid: optional `(T,)` bool, False = leave the frame out.
        times_s: optional `(T,)` increasing frame times (seconds); or `frame_rate_hz`. Used
            for the lag in seconds (frames are taken as uniformly spaced).
        reference_covariance: optional `(T, 6, 6)` covariance of the reference poses (same
            parametrisation as `PoseFit.covariance`), added to the estimate's.
        estimate_sd_detector: optional `(T, 6)` SDs of a `Pose` estimate on the detector axes
            (order `rot_u, rot_v, rot_out, t_u, t_v, t_out`; radians, mm; NaN = unknown), e.g.
            from a results file; taken as uncorrelated.
        level: coverage of the intervals and regions (default 0.95).
        max_lag_frames: the largest shift searched by the lag check (default min(50, T/4)).

    Returns a [`Comparison`][diffpose.analysis.Comparison]. Raises `TypeError` for inputs of
    the wrong kind and `ValueError` for mismatched lengths, an all-NaN reference or fewer than
    3 frames to compare.
    """
    fn = "compare_poses"
    # --- inputs --------------------------------------------------------------------------
    est_cov = ref_cov = None
    status = None
    if isinstance(estimate, PoseFit):
        est_pose = estimate.pose
        status = np.asarray(estimate.status)
        est_cov = np.array(estimate.covariance, dtype=np.float64)
    elif isinstance(estimate, Pose):
        est_pose = estimate
    else:
        raise TypeError(f"{fn}: estimate must be a PoseFit or a Pose with one pose per frame; "
                        f"got {type(estimate).__name__}.")
    if isinstance(reference, PoseFit):
        ref_cov = np.array(reference.covariance, dtype=np.float64)
        reference = reference.pose
    q_e, t_e = _pose_arrays(est_pose, "estimate", fn)
    q_r, t_r = _pose_arrays(reference, "reference", fn)
    T = q_e.shape[0]
    if q_r.shape[0] != T:
        raise ValueError(f"{fn}: estimate and reference must have the same number of frames; "
                         f"got {T} and {q_r.shape[0]}.")
    if geometry is not None and not isinstance(geometry, XrayGeometry):
        raise TypeError(f"{fn}: geometry must be an XrayGeometry or None; got "
                        f"{type(geometry).__name__}.")
    if est_cov is not None and est_cov.shape != (T, 6, 6):
        raise ValueError(f"{fn}: the estimate's covariance must have shape ({T}, 6, 6); got "
                         f"{est_cov.shape}.")
    rc = _covariance_arg(reference_covariance, "reference_covariance", T, fn)
    if rc is not None:
        if rc.shape != (T, 6, 6):
            raise ValueError(f"{fn}: reference_covariance must have shape ({T}, 6, 6); got "
                             f"{rc.shape}.")
        ref_cov = rc if ref_cov is None else ref_cov + rc
    sd_det = _covariance_arg(estimate_sd_detector, "estimate_sd_detector", T, fn)
    if sd_det is not None:
        if est_cov is not None:
            raise ValueError(f"{fn}: estimate_sd_detector is for a Pose estimate; a PoseFit "
                             f"carries its own covariance.")
        if sd_det.shape != (T, 6):
            raise ValueError(f"{fn}: estimate_sd_detector must have shape ({T}, 6); got "
                             f"{sd_det.shape}.")
        if np.any(sd_det[np.isfinite(sd_det)] < 0):
            raise ValueError(f"{fn}: estimate_sd_detector must be non-negative (NaN = "
                             f"unknown).")
        if geometry is None:
            raise ValueError(f"{fn}: estimate_sd_detector is on the detector axes and needs "
                             f"the geometry.")
    if valid is not None:
        try:
            keep = np.array(valid)
        except (TypeError, ValueError):
            raise TypeError(f"{fn}: valid must be a (T,) bool array.") from None
        if keep.dtype != bool:
            raise TypeError(f"{fn}: valid must be a bool array; got dtype {keep.dtype}.")
        if keep.shape != (T,):
            raise ValueError(f"{fn}: valid must have shape ({T},); got {keep.shape}.")
    else:
        keep = np.ones(T, bool)
    frame_dt, times = _time_arg(times_s, frame_rate_hz, T, fn)
    lvl = float(level) if isinstance(level, (int, float, np.floating)) and not isinstance(
        level, bool) else None
    if lvl is None or not 0 < lvl < 1:
        raise ValueError(f"{fn}: level must be a number in (0, 1); got {level!r}.")

    # --- which frames ----------------------------------------------------------------------
    ref_ok = np.all(np.isfinite(q_r), axis=1) & np.all(np.isfinite(t_r), axis=1)
    if not np.any(ref_ok):
        raise ValueError(f"{fn}: the reference has no finite pose in any of its {T} frames.")
    est_ok = np.all(np.isfinite(q_e), axis=1) & np.all(np.isfinite(t_e), axis=1) & keep
    status_counts = {}
    if status is not None:
        good = status == Status.OK
        for code in np.unique(status[~good]):
            status_counts[Status(int(code)).name] = int(np.sum(status == code))
        est_ok &= good
    used = ref_ok & est_ok
    n_used = int(used.sum())
    if n_used < 3:
        raise ValueError(f"{fn}: only {n_used} frame(s) have both a reference and a usable "
                         f"estimate (reference missing in {int((~ref_ok).sum())}, estimate "
                         f"missing or not OK in {int((~est_ok).sum())} of {T}); at least 3 "
                         f"are needed.")

    # --- errors on the axes sets -----------------------------------------------------------
    ident = np.array([1.0, 0, 0, 0])
    qe = np.where(used[:, None], q_e, ident)
    qr = np.where(used[:, None], q_r, ident)
    d_rot = _rotvec_between(qe, qr)
    d_t = np.where(used[:, None], t_e - t_r, 0.0)
    world_err = np.concatenate([d_rot, d_t], axis=1)
    r_ref = _rotmat(qr)  # world-from-body of the reference, per frame
    frames = ("detector" if geometry is not None else "world", "body")
    f = (np.asarray(geometry.detector_frame(), np.float64) if geometry is not None
         else np.eye(3))
    errors = {frames[0]: np.concatenate([d_rot @ f.T, d_t @ f.T], axis=1),
              "body": np.concatenate([np.einsum("tji,tj->ti", r_ref, d_rot),
                                      np.einsum("tji,tj->ti", r_ref, d_t)], axis=1)}
    for e in errors.values():
        e[~used] = np.nan
    names = {frames[0]: DETECTOR_DOF_NAMES if geometry is not None else WORLD_DOF_NAMES,
             "body": BODY_DOF_NAMES}
    statistics = {a: error_statistics(errors[a], level=lvl, names=names[a]) for a in frames}

    # --- DOF values (Bland–Altman abscissa, lag check) -------------------------------------
    first = int(np.argmax(used))
    q0 = q_r[first]
    values = {frames[0]: (_dofs(q_e, t_e, est_ok, q0, geometry),
                          _dofs(q_r, t_r, ref_ok, q0, geometry))}
    r0 = _rotmat(q0)
    body_vals = []
    for q, t, ok in ((q_e, t_e, est_ok), (q_r, t_r, ref_ok)):
        v = _dofs(q, t - t_r[first], ok, q0, None)
        body_vals.append(np.concatenate([v[:, :3] @ r0, v[:, 3:] @ r0], axis=1))
    values["body"] = tuple(body_vals)

    # --- covariances and coverage ----------------------------------------------------------
    cov_world = None
    cov: dict[str, np.ndarray] = {}
    if est_cov is not None:
        cov_world = est_cov if ref_cov is None else est_cov + ref_cov
    elif sd_det is not None:
        det = np.zeros((T, 6, 6))
        idx = np.arange(6)
        det[:, idx, idx] = sd_det**2
        det[:, :3, :3] = np.where(np.all(np.isfinite(sd_det[:, :3]), axis=1)[:, None, None],
                                  det[:, :3, :3], np.nan)
        det[:, 3:, 3:] = np.where(np.all(np.isfinite(sd_det[:, 3:]), axis=1)[:, None, None],
                                  det[:, 3:, 3:], np.nan)
        cov_world = _rotate_cov(det, f.T)
        if ref_cov is not None:
            cov_world = cov_world + ref_cov
        # Per-DOF SDs the user gave stay as given (NaN = unknown) on the detector axes.
    elif ref_cov is not None:
        cov_world = ref_cov
    z = float(stats.norm.ppf(0.5 + lvl / 2))
    sd: dict[str, np.ndarray | None] = {a: None for a in frames}
    coverage: dict[str, np.ndarray | None] = {a: None for a in frames}
    coverage_n: dict[str, np.ndarray | None] = {a: None for a in frames}
    cov6 = cov3 = None
    n6 = n3 = 0
    if cov_world is not None:
        cov_world = np.where(used[:, None, None], cov_world, np.nan)
        cov[frames[0]] = _rotate_cov(cov_world, f)
        cov["body"] = _rotate_cov(cov_world, np.swapaxes(r_ref, 1, 2))
        for a in frames:
            var = np.diagonal(cov[a], axis1=1, axis2=2).copy()
            var[~(var >= 0)] = np.nan
            s = np.sqrt(var)
            if a == "detector" and sd_det is not None and ref_cov is None:
                s = np.where(used[:, None], sd_det, np.nan)
            sd[a] = s
            has = np.isfinite(s) & used[:, None]
            inside = (np.abs(np.where(has, errors[a], 0.0)) <= z * np.where(has, s, 0.0)) & has
            coverage_n[a] = n_a = has.sum(axis=0)
            with np.errstate(invalid="ignore", divide="ignore"):
                coverage[a] = np.where(n_a > 0, inside.sum(axis=0) / np.maximum(n_a, 1),
                                       np.nan)
        m6 = _mahalanobis(world_err, cov_world)
        m3 = _mahalanobis(d_t, cov_world[:, 3:, 3:])
        ok6, ok3 = np.isfinite(m6), np.isfinite(m3)
        n6, n3 = int(ok6.sum()), int(ok3.sum())
        cov6 = _share(np.sum(m6[ok6] <= stats.chi2.ppf(lvl, 6)), n6)
        cov3 = _share(np.sum(m3[ok3] <= stats.chi2.ppf(lvl, 3)), n3)

    lag = check_lag(values[frames[0]][0], values[frames[0]][1], frame_interval_s=frame_dt,
                    max_lag_frames=max_lag_frames, level=lvl)
    return Comparison(
        frames=frames, dof_names=names, errors=errors, values=values, statistics=statistics,
        sd=sd, coverage=coverage, coverage_n=coverage_n, coverage_6d=cov6, coverage_6d_n=n6,
        coverage_translation_3d=cov3, coverage_translation_3d_n=n3, lag=lag, used=used,
        num_frames=T, num_used=n_used, num_reference_missing=int((~ref_ok).sum()),
        num_estimate_missing=int((~est_ok).sum()), estimate_status_counts=status_counts,
        times_s=times, level=lvl)


def _time_arg(times_s, frame_rate_hz, T, fn):
    if times_s is not None and frame_rate_hz is not None:
        raise ValueError(f"{fn}: give times_s or frame_rate_hz, not both.")
    if frame_rate_hz is not None:
        if isinstance(frame_rate_hz, bool) or not isinstance(frame_rate_hz,
                                                             (int, float, np.floating)):
            raise TypeError(f"{fn}: frame_rate_hz must be a number.")
        rate = float(frame_rate_hz)
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"{fn}: frame_rate_hz must be positive and finite; got {rate}.")
        return 1.0 / rate, np.arange(T) / rate
    if times_s is None:
        return None, None
    if isinstance(times_s, (str, bytes)):
        raise TypeError(f"{fn}: times_s must be a (T,) array of seconds.")
    try:
        t = np.array(times_s, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{fn}: times_s must be a (T,) array of seconds.") from None
    if t.shape != (T,):
        raise ValueError(f"{fn}: times_s must have shape ({T},); got {t.shape}.")
    if not np.all(np.isfinite(t)) or (T > 1 and not np.all(np.diff(t) > 0)):
        raise ValueError(f"{fn}: times_s must be finite and strictly increasing.")
    return (float(np.median(np.diff(t))) if T > 1 else None), t
