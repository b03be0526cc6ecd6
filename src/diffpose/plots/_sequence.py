"""Matplotlib figures (host-side; the Agg backend, written to files, never shown)."""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

DEFAULT_KINEMATICS_LABELS = (
    "flexion",
    "ab/adduction",
    "int/ext rotation",
    "t_x medial-lateral",
    "t_y anterior",
    "t_z proximal",
)


def _as_dofs(x, name: str, num_frames: int) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (num_frames, 6):
        raise ValueError(f"plot_kinematics: {name} must have shape (T, 6) = ({num_frames}, 6); "
                         f"got {a.shape}.")
    return a


def plot_kinematics(times_s, dofs, truth=None, labels: Sequence[str] = DEFAULT_KINEMATICS_LABELS,
                    path="kinematics.png", *, degrees: bool = False, valid=None,
                    title: str | None = None, dpi: int = 120) -> str:
    """Plot six joint DOFs against time and write the figure to a PNG.

    Arguments:
        times_s: `(T,)` frame times, seconds.
        dofs: `(T,6)` estimated DOFs: three rotations (radians, the library's unit, unless
            `degrees=True`) then three translations (mm), e.g. the `cardan_angles` and the
            translation of a `relative_pose`. NaN entries leave gaps.
        truth: optional `(T,6)` true DOFs in the same units, drawn as a dashed line.
        labels: six names for the panels (units are appended).
        path: the PNG to write (parent folders are created).
        degrees: the rotations in `dofs` and `truth` are already in degrees.
        valid: optional `(T,)` bool; frames that are False (e.g. a non-OK solver status) are
            drawn as red crosses instead of on the line.
        title: optional figure title.

    The rotations are shown in degrees and the translations in mm. Returns `path` as a string.
    """
    import matplotlib

    matplotlib.use("Agg")  # files only: never needs a display
    import matplotlib.pyplot as plt

    t = np.asarray(times_s, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"plot_kinematics: times_s must have shape (T,); got {t.shape}.")
    est = _as_dofs(dofs, "dofs", t.shape[0])
    ref = None if truth is None else _as_dofs(truth, "truth", t.shape[0])
    labels = tuple(labels)
    if len(labels) != 6 or not all(isinstance(s, str) for s in labels):
        raise ValueError(f"plot_kinematics: labels must be six strings; got {labels!r}.")
    ok = np.ones(t.shape, bool) if valid is None else np.asarray(valid, dtype=bool)
    if ok.shape != t.shape:
        raise ValueError(f"plot_kinematics: valid must have shape {t.shape}; got {ok.shape}.")

    scale = np.array([1.0 if degrees else 180.0 / np.pi] * 3 + [1.0] * 3)
    est = est * scale
    ref = None if ref is None else ref * scale

    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True, constrained_layout=True)
    for i, ax in enumerate(axes.ravel()):
        unit = "deg" if i < 3 else "mm"
        if ref is not None:
            ax.plot(t, ref[:, i], "k--", lw=1.2, label="truth")
        ax.plot(t, np.where(ok, est[:, i], np.nan), "-", color="tab:blue", lw=1.2,
                label="estimate")
        if not np.all(ok):
            ax.plot(t[~ok], est[~ok, i], "x", color="tab:red", ms=5, label="non-OK frame")
        ax.set_title(labels[i])
        ax.set_ylabel(f"{labels[i]} ({unit})")
        ax.grid(True, alpha=0.3)
        if i >= 3:
            ax.set_xlabel("time (s)")
        # A near-constant DOF would otherwise be drawn at a meaningless 1e-12 scale.
        lo, hi = ax.get_ylim()
        if hi - lo < 0.5:
            mid = 0.5 * (hi + lo)
            ax.set_ylim(mid - 0.25, mid + 0.25)
    axes[0, 0].legend(loc="best", fontsize="small")
    if title:
        fig.suptitle(title)
    path = os.fspath(path)
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _figure_out(fig, path, dpi, plt) -> str:
    """Save to a temporary name next to `path`, then rename (no half-written PNG)."""
    path = os.fspath(path)
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    fmt = os.path.splitext(path)[1].lstrip(".").lower() or "png"
    tmp = os.path.join(parent, f".tmp-{os.getpid()}-{os.path.basename(path)}")
    try:
        fig.savefig(tmp, dpi=dpi, format=fmt)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only: never needs a display
    import matplotlib.pyplot as plt

    return plt


def plot_comparison(comparison, path="comparison.png", *, axes: str | None = None,
                    abscissa: str = "reference", title: str | None = None,
                    dpi: int = 120) -> str:
    """Bland–Altman plots and error series of a [`compare_poses`][diffpose.analysis.
    compare_poses] result, written to a PNG.

    Top row: per DOF, the difference (estimate − reference) against the reference's value
    (`abscissa="reference"`, the default) or the mean of the two methods' values
    (`abscissa="mean"`, the classic Bland–Altman abscissa), from `Comparison.values`, with the
    bias and the limits of agreement (bias ± 1.96 SD). The default follows Krouwer (Stat. Med.
    2008): when one method is a reference and the other is much noisier (a single-plane
    out-of-plane translation), the mean carries the noisy method's error and draws a spurious
    slope; the reference's value does not. Bottom row: the error against time (or frame), with
    the reported per-frame 95% interval (± z·SD) shaded when the estimate carries
    covariances. Rotations in degrees, translations in mm.

    Arguments:
        comparison: a `Comparison`.
        path: the PNG to write (parent folders are created).
        axes: which axes set (`"detector"`, `"world"` or `"body"`; default the first, i.e.
            the detector axes when a geometry was given).
        abscissa: `"reference"` or `"mean"` (see above).
        title: optional figure title.

    Returns `path` as a string.
    """
    from ..analysis import Comparison

    if abscissa not in ("reference", "mean"):
        raise ValueError(f"plot_comparison: abscissa must be 'reference' or 'mean'; got "
                         f"{abscissa!r}.")
    if not isinstance(comparison, Comparison):
        raise TypeError(f"plot_comparison: comparison must be a Comparison (from "
                        f"compare_poses); got {type(comparison).__name__}.")
    frame = comparison.frames[0] if axes is None else axes
    if frame not in comparison.frames:
        raise ValueError(f"plot_comparison: axes must be one of {comparison.frames}; got "
                         f"{axes!r}.")
    from scipy import stats as _stats

    plt = _pyplot()
    names = comparison.dof_names[frame]
    st = comparison.statistics[frame]
    err = comparison.errors[frame]
    est, ref = comparison.values[frame]
    sd = comparison.sd[frame]
    used = comparison.used
    z = float(_stats.norm.ppf(0.5 + comparison.level / 2))
    x_time = comparison.times_s if comparison.times_s is not None else np.arange(err.shape[0])
    x_label = "time (s)" if comparison.times_s is not None else "frame"
    order = [3, 4, 5, 0, 1, 2]  # translations first, out-of-plane third, as in the report
    fig, grid = plt.subplots(2, 6, figsize=(22, 7.5), constrained_layout=True)
    for col, i in enumerate(order):
        k = 180.0 / np.pi if i < 3 else 1.0
        unit = "deg" if i < 3 else "mm"
        ax = grid[0, col]
        x = ref[used, i] if abscissa == "reference" else 0.5 * (est[used, i] + ref[used, i])
        ax.plot(x * k, err[used, i] * k, ".", ms=2.5, color="tab:blue", alpha=0.6)
        ax.axhline(st.bias[i] * k, color="k", lw=1.2, label=f"bias {st.bias[i] * k:.3g}")
        for lim in (st.loa_low[i], st.loa_high[i]):
            ax.axhline(lim * k, color="tab:red", ls="--", lw=1.0)
        ax.plot([], [], color="tab:red", ls="--",
                label=f"LoA [{st.loa_low[i] * k:.3g}, {st.loa_high[i] * k:.3g}]")
        ax.set_title(f"{names[i]}: Bland–Altman")
        ax.set_xlabel(f"reference ({unit})" if abscissa == "reference"
                      else f"mean of the two methods ({unit})")
        ax.set_ylabel(f"estimate − reference ({unit})")
        ax.legend(loc="best", fontsize="x-small")
        ax.grid(True, alpha=0.3)
        ax = grid[1, col]
        if sd is not None and np.any(np.isfinite(sd[:, i])):
            band = np.where(used, z * sd[:, i] * k, np.nan)
            ax.fill_between(x_time, -band, band, color="tab:orange", alpha=0.25, lw=0,
                            label=f"reported {round(100 * comparison.level)}%")
        ax.plot(x_time, err[:, i] * k, "-", color="tab:blue", lw=0.8, label="error")
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_title(f"{names[i]}: error")
        ax.set_xlabel(x_label)
        ax.set_ylabel(f"({unit})")
        ax.legend(loc="best", fontsize="x-small")
        ax.grid(True, alpha=0.3)
    fig.suptitle(title or f"estimate vs reference on the {frame} axes "
                 f"({comparison.num_used} of {comparison.num_frames} frames)")
    return _figure_out(fig, path, dpi, plt)


_UNCERTAINTY_LABELS = ("rotation about u", "rotation about v", "rotation about the normal",
                       "in-plane u", "in-plane v", "out-of-plane (depth)")


def plot_pose_uncertainty(times_s, fit, geometry, path="pose_uncertainty.png", *,
                          sd_detector=None, truth=None, valid=None, num_sd: float = 2.0,
                          title: str | None = None, dpi: int = 120) -> str:
    """The six pose DOFs of a series on the detector axes with ±`num_sd` SD bands.

    Values are those of [`pose_dofs`][diffpose.analysis.pose_dofs]: translations of the body
    origin relative to the focal spot along in-plane u, in-plane v and the detector normal
    (out-of-plane, i.e. the depth), mm; rotations since the first finite frame about those
    axes, shown in degrees. The bands are ±`num_sd` standard deviations from the fit's
    covariance on the detector axes (`PoseFit.std_detector`) or from `sd_detector`.

    Arguments:
        times_s: `(T,)` frame times, seconds.
        fit: a `PoseFit` with batch `(T,)` (frames whose status is not OK are drawn as red
            crosses, without a band) or a `Pose` `(T,)`.
        geometry: the `XrayGeometry` of the view.
        path: the PNG to write (parent folders are created).
        sd_detector: optional `(T, 6)` SDs on the detector axes (radians, mm; NaN = unknown)
            for a `Pose`, or to override the fit's.
        truth: optional `Pose` `(T,)` drawn dashed.
        valid: optional `(T,)` bool; False frames are drawn as red crosses.
        num_sd: the band's half-width in SDs (default 2).
        title: optional figure title.

    Returns `path` as a string.
    """
    from ..analysis import pose_dofs
    from ..estimate import PoseFit
    from ..geometry import Pose, XrayGeometry

    fn = "plot_pose_uncertainty"
    t = np.array(times_s, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"{fn}: times_s must have shape (T,); got {t.shape}.")
    num = t.shape[0]
    if not isinstance(geometry, XrayGeometry):
        raise TypeError(f"{fn}: geometry must be an XrayGeometry; got "
                        f"{type(geometry).__name__}.")
    if isinstance(fit, PoseFit):
        pose = fit.pose
        ok = np.asarray(fit.ok, dtype=bool)
        sd = np.stack([np.asarray(v) for v in fit.std_detector(geometry).values()], axis=-1)
    elif isinstance(fit, Pose):
        pose, ok, sd = fit, np.ones(fit.batch_shape, bool), None
    else:
        raise TypeError(f"{fn}: fit must be a PoseFit or a Pose; got {type(fit).__name__}.")
    if pose.batch_shape != (num,):
        raise ValueError(f"{fn}: fit must hold {num} poses (one per time); got batch shape "
                         f"{pose.batch_shape}.")
    if sd_detector is not None:
        sd = np.array(sd_detector, dtype=np.float64)
        if sd.shape != (num, 6):
            raise ValueError(f"{fn}: sd_detector must have shape ({num}, 6); got {sd.shape}.")
    if valid is not None:
        v = np.array(valid)
        if v.dtype != bool or v.shape != (num,):
            raise ValueError(f"{fn}: valid must be a ({num},) bool array.")
        ok = ok & v
    if not (isinstance(num_sd, (int, float)) and num_sd > 0):
        raise ValueError(f"{fn}: num_sd must be a positive number; got {num_sd!r}.")
    dofs = pose_dofs(pose, geometry)
    ref = None
    if truth is not None:
        if not isinstance(truth, Pose) or truth.batch_shape != (num,):
            raise ValueError(f"{fn}: truth must be a Pose with batch shape ({num},).")
        q = np.asarray(pose.quaternion_wxyz)
        good = np.all(np.isfinite(q), axis=1)
        origin = Pose(q[np.argmax(good)], np.zeros(3)) if np.any(good) else None
        ref = pose_dofs(truth, geometry, origin=origin)

    plt = _pyplot()
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True, constrained_layout=True)
    order = [3, 4, 5, 0, 1, 2]
    for ax, i in zip(axes.ravel(), order):
        k = 180.0 / np.pi if i < 3 else 1.0
        unit = "deg" if i < 3 else "mm"
        y = np.where(ok, dofs[:, i] * k, np.nan)
        if sd is not None and np.any(np.isfinite(sd[:, i])):
            half = num_sd * sd[:, i] * k
            ax.fill_between(t, y - half, y + half, color="tab:blue", alpha=0.25, lw=0,
                            label=f"±{num_sd:g} SD")
        if ref is not None:
            ax.plot(t, ref[:, i] * k, "k--", lw=1.0, label="truth")
        ax.plot(t, y, "-", color="tab:blue", lw=1.0, label="estimate")
        ax.set_title(_UNCERTAINTY_LABELS[i])
        ax.set_ylabel(f"({unit})")
        ax.grid(True, alpha=0.3)
        if i < 3:
            ax.set_xlabel("time (s)")
        lo, hi = ax.get_ylim()  # the OK frames (and their bands) set the scale
        if hi - lo < 1e-3:
            mid = 0.5 * (hi + lo)
            lo, hi = mid - 0.5e-3, mid + 0.5e-3
        ax.set_ylim(lo, hi)
        bad = ~ok & np.isfinite(dofs[:, i])
        if np.any(bad):
            # A failed frame can be far off (a wrong local minimum): drawn at the axis edge
            # instead of rescaling the panel.
            yb = dofs[bad, i] * k
            out = (yb < lo) | (yb > hi)
            label = "non-OK frame" + (" (off-scale: at the edge)" if np.any(out) else "")
            ax.plot(t[bad], np.clip(yb, lo, hi), "x", color="tab:red", ms=4, label=label,
                    clip_on=False)
    axes[0, 0].legend(loc="best", fontsize="small")
    fig.suptitle(title or "pose on the detector axes with uncertainty bands")
    return _figure_out(fig, path, dpi, plt)
