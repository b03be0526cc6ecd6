"""`Comparison`: the result of `compare_poses`, with its readable report, thesis table and CSV
files (the per-DOF statistics and the per-frame errors, written atomically).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import tempfile

import numpy as np

from ._agreement import ErrorStatistics, LagCheck

__all__ = ["BODY_DOF_NAMES", "DETECTOR_DOF_NAMES", "Comparison"]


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
