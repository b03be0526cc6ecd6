"""The `diffpose compare` subcommand: validate a pose series against a reference system.

`add_compare_parser(subparsers)` registers it on the `diffpose` command's subparsers;
`run_compare(args)` is the command (returns the exit code: 0 success; input errors raise a
`ValueError` naming the file and line, which `diffpose` turns into exit code 1).

    diffpose compare EST REF [--calibration CAL] [--format auto|diffpose|xmalab|tra]
        [--ref-format ...] [--body NAME] [--ref-body NAME] [--units mm|cm|m] [--fps F]
        [--level 0.95] [--max-lag N] --out DIR

Inputs: pose files of one body, world-from-body, in the same world frame:

- `diffpose`: the per-frame results CSV of `diffpose track` (`poses.csv`: `frame, time_s,
  body, …, fit_status, rx_rad, ry_rad, rz_rad, tx_mm, ty_mm, tz_mm, qw, qx, qy, qz, sd_t_u_mm,
  sd_t_v_mm, sd_t_out_mm, …`) or `diffpose solve` (`<body>_poses.csv`: `frame, time_s, status,
  …, sd_rot_u_deg, sd_rot_v_deg, sd_rot_out_deg, sd_t_u_mm, …`); a file with several bodies
  needs `--body`. Empty pose fields and a status other than OK are frames left out. The SD
  columns (detector axes) give the per-DOF coverage; they are taken as uncorrelated.
- `xmalab`: XMALab rigid-body transformations CSV (`diffpose.io.read_xmalab_transforms`).
- `tra`: Autoscoper `.tra` (`diffpose.io.read_tra`).

`auto` picks by extension and header. Frames are matched by the `frame` column when both files
have one, else by row. `--calibration` (a `diffpose calibrate` JSON file or a MayaCam 2.0 file)
gives the detector axes; without it the world axes are reported. Writes `comparison.csv`
(per-DOF statistics), `errors.csv` (per-frame errors), `report.txt` and `comparison.png` to
`--out DIR`, each written to a temporary name and renamed.
"""

from __future__ import annotations

import argparse
import math
import os
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from .io import read_csv_rows

if TYPE_CHECKING:
    from .geometry import XrayGeometry

FORMATS = ("auto", "diffpose", "xmalab", "tra")
UNITS_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
_ROTVEC = ("rx_rad", "ry_rad", "rz_rad")
_TRANS = ("tx_mm", "ty_mm", "tz_mm")
_QUAT = ("qw", "qx", "qy", "qz")
_SD_T = ("sd_t_u_mm", "sd_t_v_mm", "sd_t_out_mm")
_SD_R = ("sd_rot_u", "sd_rot_v", "sd_rot_out")  # + "_rad" or "_deg"


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be positive and finite: {text!r}")
    return v


def _level(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1): {text!r}")
    return v


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1: {text!r}")
    return v


def add_compare_parser(subparsers) -> argparse.ArgumentParser:
    """Register `compare` (and its arguments) on `subparsers`; sets `func=run_compare`."""
    p = subparsers.add_parser(
        "compare",
        help="compare a pose series with a reference system's (bias, precision, RMS, 95%% PI, "
        "limits of agreement, coverage, lag)",
        description="Validation of single-plane poses against a reference (e.g. biplanar "
        "XMALab or Autoscoper results; diffpose.analysis.compare_poses): per DOF on the "
        "detector axes (in-plane u, v, out-of-plane) and on the body axes, the thesis' bias, "
        "precision and 95%% prediction interval, RMS, Bland-Altman limits of agreement, the "
        "share of frames inside the reported 95%% intervals, and a time-lag check. Writes "
        "comparison.csv, errors.csv, report.txt and comparison.png.",
    )
    p.add_argument("estimate", help="the poses to validate (diffpose CSV, XMALab transforms "
                   "CSV or .tra)")
    p.add_argument("reference", help="the reference poses, same body and world frame")
    p.add_argument("--calibration", default=None, metavar="CAL",
                   help="the estimate's view: a diffpose calibration JSON or a MayaCam 2.0 "
                   "file (without it: world axes instead of detector axes)")
    p.add_argument("--format", default="auto", choices=FORMATS,
                   help="format of both files (default: auto, from extension and header)")
    p.add_argument("--ref-format", default=None, choices=FORMATS,
                   help="format of the reference file, when it differs")
    p.add_argument("--body", default=None, help="body to compare in multi-body files")
    p.add_argument("--ref-body", default=None,
                   help="its name in the reference file, when it differs")
    p.add_argument("--units", default="mm", choices=tuple(UNITS_MM),
                   help="length unit of XMALab/.tra files and of a MayaCam calibration "
                   "(default: mm; diffpose CSVs are always mm)")
    p.add_argument("--fps", type=_positive, default=None,
                   help="frame rate for the lag in seconds (default: the time_s column)")
    p.add_argument("--level", type=_level, default=0.95,
                   help="coverage of intervals and regions (default: 0.95)")
    p.add_argument("--max-lag", type=_count, default=None, metavar="FRAMES",
                   help="largest shift searched by the lag check (default: min(50, T/4))")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=run_compare)
    return p


class _Series:
    """One file's poses: frame numbers, times, quaternions, translations, SDs."""

    def __init__(self, frames, times, q, t, sd, label):
        self.frames, self.times, self.q, self.t, self.sd, self.label = (frames, times, q, t,
                                                                         sd, label)


def _detect_format(path):
    ext = os.path.splitext(path)[1].lower()
    if ext == ".tra":
        return "tra"
    first = read_csv_rows(path, comments=True)[1][0][1]
    header = {c.lower() for c in first}
    if header & {"rx_rad", "qw"}:
        return "diffpose"
    return "xmalab"


def _read_diffpose(path, body):
    table = read_csv_rows(path, comments=True)[1]
    no0, header = table[0]
    names = [h.lower() for h in header]
    col = {n: i for i, n in enumerate(names)}
    have_q = all(c in col for c in _QUAT)
    have_rv = all(c in col for c in _ROTVEC)
    if not all(c in col for c in _TRANS) or not (have_q or have_rv):
        raise ValueError(f"{path}: line {no0}: a diffpose pose CSV needs columns "
                         f"{','.join(_TRANS)} and {','.join(_QUAT)} or {','.join(_ROTVEC)} "
                         f"(found: {','.join(header)}).")
    data = table[1:]
    if "body" in col:
        present = list(dict.fromkeys(r[col["body"]] for _, r in data if len(r) > col["body"]))
        if body is None:
            if len(present) > 1:
                raise ValueError(f"{path}: the file holds several bodies ({', '.join(present)}); "
                                 f"choose one with --body.")
        elif body not in present:
            raise ValueError(f"{path}: no body {body!r} in the file (bodies: "
                             f"{', '.join(present) or 'none'}).")
        if body is not None:
            data = [(no, r) for no, r in data if r[col["body"]] == body]
    elif body is not None:
        raise ValueError(f"{path}: the file has no body column; leave out --body.")
    if not data:
        raise ValueError(f"{path}: no pose rows.")

    def num(no, r, name, missing=True):
        text = r[col[name]] if col[name] < len(r) else ""
        if missing and text.lower() in ("", "nan"):
            return math.nan
        try:
            v = float(text)
        except ValueError:
            raise ValueError(f"{path}: line {no}: column {name} (column {col[name] + 1}) = "
                             f"{text!r} is not a number.") from None
        if not math.isfinite(v):
            raise ValueError(f"{path}: line {no}: column {name} = {text!r} must be finite "
                             f"(leave the field empty for a missing pose).")
        return v

    status_col = next((c for c in ("fit_status", "status") if c in col), None)
    sd_cols = []
    for c in _SD_R:
        if c + "_rad" in col:
            sd_cols.append((c + "_rad", 1.0))
        elif c + "_deg" in col:
            sd_cols.append((c + "_deg", math.pi / 180.0))
        else:
            sd_cols.append((None, 1.0))
    sd_cols += [(c if c in col else None, 1.0) for c in _SD_T]
    n = len(data)
    frames = np.arange(n)
    times = np.full(n, np.nan) if "time_s" in col else None
    q = np.full((n, 4), np.nan)
    t = np.full((n, 3), np.nan)
    sd = np.full((n, 6), np.nan)
    for k, (no, r) in enumerate(data):
        if "frame" in col:
            f = num(no, r, "frame", missing=False)
            if f != round(f) or f < 0:
                raise ValueError(f"{path}: line {no}: frame = {r[col['frame']]!r} is not a "
                                 f"frame number (0, 1, 2, ...).")
            frames[k] = int(f)
        if times is not None:
            times[k] = num(no, r, "time_s")
        status = r[col[status_col]].strip().upper() if (status_col is not None and
                                                         col[status_col] < len(r)) else ""
        if status not in ("", "OK"):
            continue
        tt = [num(no, r, c) for c in _TRANS]
        if have_q:
            qq = [num(no, r, c) for c in _QUAT]
        else:
            qq = None
            rv = [num(no, r, c) for c in _ROTVEC]
        vals = tt + (qq if qq is not None else rv)
        if all(math.isnan(v) for v in vals):
            continue
        if any(math.isnan(v) for v in vals):
            raise ValueError(f"{path}: line {no}: the pose is only partly given (some of "
                             f"{', '.join(_TRANS + (_QUAT if have_q else _ROTVEC))} empty).")
        t[k] = tt
        if qq is not None:
            norm = math.sqrt(sum(v * v for v in qq))
            if abs(norm - 1) > 1e-3:
                raise ValueError(f"{path}: line {no}: the quaternion qw,qx,qy,qz has norm "
                                 f"{norm:.6g}; it must be a unit quaternion.")
            q[k] = np.asarray(qq) / norm
        else:
            from .geometry import Pose

            q[k] = np.asarray(Pose.from_rotvec(np.asarray(rv), np.zeros(3)).quaternion_wxyz)
        for j, (c, scale) in enumerate(sd_cols):
            if c is not None:
                v = num(no, r, c)
                if v < 0:
                    raise ValueError(f"{path}: line {no}: {c} must not be negative.")
                sd[k, j] = v * scale
    if len(set(frames.tolist())) != n:
        raise ValueError(f"{path}: a frame number appears twice (for one body).")
    if times is not None and np.all(np.isnan(times)):
        times = None
    return _Series(frames, times, q, t, sd if np.any(np.isfinite(sd)) else None, path)


def _io_function(name):
    from . import io

    fn = getattr(io, name, None)
    if fn is None:
        raise ValueError(f"reading this format needs diffpose.io.{name}, which this version "
                         f"of diffpose does not have; convert the file to a diffpose pose CSV.")
    return fn


def _pick_pose(result, path, body):
    from .geometry import Pose

    if isinstance(result, tuple) and result and isinstance(result[0], dict):
        result = result[0]
    if isinstance(result, dict):
        if body is None:
            if len(result) != 1:
                raise ValueError(f"{path}: the file holds several bodies ({', '.join(result)}); "
                                 f"choose one with --body.")
            return next(iter(result.values()))
        if body not in result:
            raise ValueError(f"{path}: no body {body!r} in the file (bodies: "
                             f"{', '.join(result)}).")
        return result[body]
    if isinstance(result, (list, tuple)) and result and all(isinstance(p, Pose) for p in result):
        if body is None:
            if len(result) != 1:
                raise ValueError(f"{path}: the file holds {len(result)} volumes; choose one "
                                 f"with --body INDEX (0-based).")
            return result[0]
        try:
            return result[int(body)]
        except (ValueError, IndexError):
            raise ValueError(f"{path}: --body must be a volume index 0..{len(result) - 1} "
                             f"for this file.") from None
    if isinstance(result, Pose):
        if body not in (None, "0"):
            raise ValueError(f"{path}: the file holds one body; leave out --body.")
        return result
    raise ValueError(f"{path}: unexpected reader result {type(result).__name__}.")


def _read_other(path, fmt, body, units):
    reader = _io_function("read_xmalab_transforms" if fmt == "xmalab" else "read_tra")
    pose = _pick_pose(reader(path, units=units), path, body)  # the readers return mm
    q = np.array(pose.quaternion_wxyz, dtype=np.float64)
    t = np.array(pose.translation_mm, dtype=np.float64)
    if q.ndim != 2:
        raise ValueError(f"{path}: expected one pose per frame.")
    return _Series(np.arange(q.shape[0]), None, q, t, None, path)


def _read(path, fmt, body, units):
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no such file.")
    if fmt == "auto":
        fmt = _detect_format(path)
    if fmt == "diffpose":
        return _read_diffpose(path, body)
    return _read_other(path, fmt, body, units)


def _align(est: _Series, ref: _Series):
    frames = np.union1d(est.frames, ref.frames)
    n = frames.size

    def spread(s, x, width):
        out = np.full((n, width), np.nan)
        if x is not None:
            out[np.searchsorted(frames, s.frames)] = x.reshape(len(s.frames), width)
        return out

    q_e, t_e = spread(est, est.q, 4), spread(est, est.t, 3)
    q_r, t_r = spread(ref, ref.q, 4), spread(ref, ref.t, 3)
    sd = None if est.sd is None else spread(est, est.sd, 6)
    times = None
    for s in (est, ref):
        if s.times is not None:
            tt = spread(s, s.times, 1)[:, 0]
            if np.all(np.isfinite(tt)):
                times = tt
                break
    return frames, q_e, t_e, q_r, t_r, sd, times


def _geometry(path, units) -> XrayGeometry:
    from .calibrate import load_geometry, read_mayacam

    if path.lower().endswith(".json"):
        if units != "mm":
            raise ValueError(f"{path}: a diffpose calibration is in mm; --units applies to "
                             f"MayaCam/XMALab/.tra files only.")
        return load_geometry(path)
    # Only the detector axes are used: lens distortion does not change them.
    # (Without return_distortion, read_mayacam returns the geometry alone.)
    return cast("XrayGeometry", read_mayacam(path, units=units, ignore_distortion=True))


def run_compare(args) -> int:
    """Run `diffpose compare` with parsed `args`; prints the report and returns 0."""
    from ._outputs import check_out_dir
    from .analysis import compare_poses
    from .geometry import Pose

    out = check_out_dir(args.out, label="--out")
    est_fmt = args.format
    ref_fmt = args.ref_format or args.format
    est = _read(args.estimate, est_fmt, args.body, args.units)
    ref = _read(args.reference, ref_fmt, args.ref_body or args.body, args.units)
    geometry = None if args.calibration is None else _geometry(args.calibration, args.units)
    frames, q_e, t_e, q_r, t_r, sd, times = _align(est, ref)
    if frames.size < 3:
        raise ValueError(f"{args.estimate}, {args.reference}: fewer than 3 frames in common.")
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    # NaN frames stay NaN in the translation; a finite placeholder rotation keeps the
    # quaternion arithmetic warning-free (compare_poses skips the frame by its NaN).
    def pose(q, t):
        bad = ~np.all(np.isfinite(q), axis=1)
        t = t.copy()
        t[bad] = np.nan
        return Pose(np.where(bad[:, None], ident, q), t)

    estimate, reference = pose(q_e, t_e), pose(q_r, t_r)
    if sd is not None and geometry is None:
        sd = None  # detector-axis SDs need the detector
    kwargs: dict[str, Any] = dict(level=args.level, max_lag_frames=args.max_lag,
                                  estimate_sd_detector=sd)
    if args.fps is not None:
        kwargs["frame_rate_hz"] = args.fps
    elif times is not None and frames.size > 1 and np.all(np.diff(times) > 0):
        kwargs["times_s"] = times
    try:
        comp = compare_poses(estimate, reference, geometry, **kwargs)
    except ValueError as err:
        raise ValueError(f"{args.estimate} vs {args.reference}: {err}") from None
    os.makedirs(out, exist_ok=True)
    report = comp.report()
    axes = "world" if geometry is None else f"detector of {args.calibration}"
    header = (f"diffpose compare\nestimate:  {args.estimate}\nreference: {args.reference}\n"
              f"axes: {axes}\n\n")
    _write_text(os.path.join(out, "report.txt"), header + report + "\n")
    comp.to_csv(os.path.join(out, "comparison.csv"))
    comp.errors_to_csv(os.path.join(out, "errors.csv"))
    comp.plot(os.path.join(out, "comparison.png"))
    print(header + report)
    print(f"\nwrote {os.path.join(out, 'report.txt')}, comparison.csv, errors.csv, "
          f"comparison.png")
    return 0


def _write_text(path, text):
    from ._outputs import atomic_file

    with atomic_file(path) as f:
        f.write(text)
