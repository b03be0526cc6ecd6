"""The `diffpose design` subcommand: bead layouts for out-of-plane precision.

`add_parser(subparsers)` registers it on the `diffpose` command's subparsers; `run_design`
is the command (it returns the exit code: 0 success, 1 an error in the inputs, with a message
that names the file and line).

Inputs: the starting layout (`--body BODY.csv` with x,y,z in mm per bead, body frame, header
optional; or `--random N` beads uniform in the box), the geometry (`--calibration CAL.json`
written by `diffpose calibrate`, or `--sid MM --pixel-spacing MM [MM] --shape ROWS COLS`, or by
default the knee set-up: SID 1100 mm, 0.2 mm pixels, 1000 × 1000), the expected poses
(`--poses POSES.csv` with columns rx_rad,ry_rad,rz_rad,tx_mm,ty_mm,tz_mm: world-from-body
rotation vector and translation, e.g. the results CSV of `diffpose track` with `--poses-body`;
or by default `--knee-poses K` femur poses of the simulated medial-lateral knee view through
0-55° of flexion), the constraints (`--box`, `--min-separation`, `--fixed`) and the noise
(`--sigma`). Writes `markers.csv`, `history.csv` and `design.png` to `--out DIR`.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys

from .io import csv_number as _finite
from .io import read_csv_rows, read_markers_csv

KNEE_SID_MM = 1100.0
KNEE_PIXEL_MM = 0.2
KNEE_SHAPE = (1000, 1000)
POSE_COLUMNS = ("rx_rad", "ry_rad", "rz_rad", "tx_mm", "ty_mm", "tz_mm")


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register `design` (and its arguments) on `subparsers`; sets `func=run_design`."""
    p = subparsers.add_parser(
        "design",
        help="optimise bead positions for the out-of-plane precision of a single view",
        description="Gradient-based bead layout (diffpose.analysis design_markers): minimise the "
        "Cramér-Rao SD of the out-of-plane translation over expected poses, inside a box in the "
        "body frame, with a minimum bead separation and no overlapping projections; optionally "
        "verify the gain by Monte Carlo with the pose solver. Writes markers.csv, history.csv "
        "and design.png.",
    )
    start = p.add_mutually_exclusive_group(required=True)
    start.add_argument("--body", metavar="BODY.csv",
                       help="starting layout: one bead per row, x,y,z in mm (body frame); a "
                       "header line (x_mm,y_mm,z_mm or x,y,z) is optional")
    start.add_argument("--random", type=_int, metavar="N",
                       help="start from N beads uniform in the box (seeded by --seed)")
    p.add_argument("--seed", type=_int, default=0, help="seed of --random (default 0)")
    p.add_argument("--calibration", metavar="CAL.json",
                   help="geometry from a diffpose calibration/geometry JSON file")
    p.add_argument("--sid", type=_float, metavar="MM",
                   help="source-to-image distance (with --pixel-spacing and --shape)")
    p.add_argument("--pixel-spacing", type=_float, nargs="+", metavar="MM",
                   help="pixel spacing du [dv], mm")
    p.add_argument("--shape", type=_int, nargs=2, metavar=("ROWS", "COLS"), help="image size")
    p.add_argument("--poses", metavar="POSES.csv",
                   help=f"expected poses, columns {','.join(POSE_COLUMNS)} (world-from-body "
                   "rotation vector in radians and translation in mm)")
    p.add_argument("--poses-body", metavar="NAME",
                   help="with a `diffpose track` results CSV holding several bodies: the body "
                   "whose poses to use")
    p.add_argument("--knee-poses", type=_int, default=12, metavar="K",
                   help="without --poses: K femur poses of the simulated medial-lateral knee "
                   "view, 0-55 deg flexion (default 12); they assume the knee set-up (source at "
                   "the world origin, beam along +z)")
    p.add_argument("--box", type=_float, nargs="+", default=[20.0], metavar="MM",
                   help="bead region in the body frame: H (= -H..H on every axis), LO HI (the "
                   "same on every axis) or LOX LOY LOZ HIX HIY HIZ (default: 20)")
    p.add_argument("--min-separation", type=_float, default=5.0, metavar="MM",
                   help="minimum distance between beads, mm (default 5)")
    p.add_argument("--sigma", type=_float, default=0.1, metavar="PX",
                   help="centroid noise SD, pixels (default 0.1)")
    p.add_argument("--objective", choices=("mean", "worst"), default="mean",
                   help="minimise the mean (default) or the worst out-of-plane SD over the poses")
    p.add_argument("--radius", type=_float, default=0.5, metavar="MM",
                   help="bead radius for the image-overlap rule, mm (default 0.5)")
    p.add_argument("--fixed", type=_int, nargs="+", default=None, metavar="I",
                   help="0-based indices of beads that must not move")
    p.add_argument("--iterations", type=_int, default=600, metavar="N",
                   help="optimiser iterations (default 600)")
    p.add_argument("--verify", type=_int, default=0, metavar="TRIALS",
                   help="Monte Carlo trials per pose to check the gain with the solver "
                   "(default 0: skip)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=run_design)
    return p


def read_body_csv(path):
    """`(n, 3)` bead positions (mm) from a CSV with x,y,z per row; the header is optional
    (the format of `diffpose.io.read_markers_csv`; any layout, even a degenerate
    start, is accepted here: `design_markers` checks it)."""
    return read_markers_csv(path)[0]


def read_poses_csv(path, body: str | None = None):
    """`Pose (P,)` from a CSV with columns rx_rad,ry_rad,rz_rad,tx_mm,ty_mm,tz_mm.

    The `diffpose track` results CSV has these columns too: its rows with empty pose fields
    (untracked frames) are skipped, and where it has a `body` column naming several bodies,
    `body` picks one.
    """
    import numpy as np

    from .geometry import Pose

    rows = read_csv_rows(path, comments=True)[1]
    no0, first = rows[0]
    header = [h.lower() for h in first]
    missing = [c for c in POSE_COLUMNS if c not in header]
    if missing:
        raise ValueError(f"{path}: line {no0}: missing column(s) {', '.join(missing)}; the "
                         f"header must name {','.join(POSE_COLUMNS)}.")
    idx = [header.index(c) for c in POSE_COLUMNS]
    data = [(no, cells + [""] * (len(header) - len(cells))) for no, cells in rows[1:]]
    if "body" in header:
        b = header.index("body")
        names = sorted({cells[b] for _, cells in data})
        if body is None and len(names) > 1:
            raise ValueError(f"{path}: the file has poses of several bodies ({', '.join(names)});"
                             " pick one with --poses-body.")
        if body is not None:
            if body not in names:
                raise ValueError(f"{path}: no body {body!r} (found: {', '.join(names)}).")
            data = [(no, cells) for no, cells in data if cells[b] == body]
    elif body is not None:
        raise ValueError(f"{path}: --poses-body given, but the file has no 'body' column.")
    vals = []
    for no, cells in data:
        fields = [cells[i] for i in idx]
        if all(f == "" for f in fields):  # an untracked frame of a track file
            continue
        vals.append([_finite(path, no, c, f) for c, f in zip(POSE_COLUMNS, fields,
                                                             strict=True)])
    if not vals:
        raise ValueError(f"{path}: no pose rows after the header.")
    v = np.array(vals)
    return Pose.from_rotvec(v[:, :3], v[:, 3:])


def knee_view_poses(count: int):
    """`count` femur poses of the simulated medial-lateral knee view, 0 → 55° of flexion, and
    the knee set-up's geometry (`diffpose.simulate.knee_flexion_sequence`)."""
    import numpy as np

    from .simulate import knee_flexion_sequence

    if count < 1:
        raise ValueError(f"--knee-poses must be at least 1; got {count}.")
    seq = knee_flexion_sequence(cycles=1, sigma_px=0.0)
    half = seq.num_frames // 2  # the flexion half of the cycle
    idx = np.unique(np.linspace(0, half, count).round().astype(int))
    return seq.femur_pose[idx], seq.geometry


def _box(values):
    import numpy as np

    v = [float(x) for x in values]
    if len(v) == 1:
        if not v[0] > 0:
            raise ValueError(f"--box H must be positive; got {v[0]:g}.")
        lo, hi = np.full(3, -v[0]), np.full(3, v[0])
    elif len(v) == 2:
        lo, hi = np.full(3, v[0]), np.full(3, v[1])
    elif len(v) == 6:
        lo, hi = np.array(v[:3]), np.array(v[3:])
    else:
        raise ValueError(f"--box takes 1, 2 or 6 numbers (mm); got {len(v)}.")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(hi < lo):
        raise ValueError(f"--box must have LO <= HI on every axis; got lo={lo.tolist()}, "
                         f"hi={hi.tolist()}.")
    return lo, hi


def _geometry(args):
    from .geometry import XrayGeometry

    explicit = (args.sid, args.pixel_spacing, args.shape)
    if args.calibration is not None:
        if any(x is not None for x in explicit):
            raise ValueError("give either --calibration or --sid/--pixel-spacing/--shape, not "
                             "both.")
        from .calibrate import load_geometry

        return load_geometry(args.calibration)
    if all(x is None for x in explicit):
        return XrayGeometry.from_sid(KNEE_SID_MM, KNEE_PIXEL_MM, KNEE_SHAPE)
    if any(x is None for x in explicit):
        raise ValueError("--sid, --pixel-spacing and --shape go together; give all three (or "
                         "--calibration, or none for the knee set-up).")
    if not (args.sid > 0 and math.isfinite(args.sid)):
        raise ValueError(f"--sid must be positive; got {args.sid:g}.")
    spacing = args.pixel_spacing
    if len(spacing) > 2 or not all(s > 0 and math.isfinite(s) for s in spacing):
        raise ValueError("--pixel-spacing takes du or du dv, positive (mm).")
    if min(args.shape) < 1:
        raise ValueError("--shape ROWS COLS must be positive.")
    return XrayGeometry.from_sid(args.sid, spacing if len(spacing) == 2 else spacing[0],
                                 tuple(args.shape))


def _write_csv(path, header, rows):
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def _design(args) -> int:
    import numpy as np

    from .analysis import design_markers, verify_design
    from .plots import plot_design

    lo, hi = _box(args.box)
    geometry = _geometry(args)
    if args.poses is not None:
        poses = read_poses_csv(args.poses, args.poses_body)
    else:
        poses, _ = knee_view_poses(args.knee_poses)
    if args.body is not None:
        start = read_body_csv(args.body)
        where = args.body
    else:
        if args.random < 4:
            raise ValueError(f"--random needs at least 4 beads; got {args.random}.")
        start = np.random.default_rng(args.seed).uniform(lo, hi, (args.random, 3))
        where = f"--random {args.random}"
    if args.verify < 0:
        raise ValueError(f"--verify must be >= 0 trials; got {args.verify}.")
    if args.iterations < 1:
        raise ValueError(f"--iterations must be positive; got {args.iterations}.")
    fixed = None
    if args.fixed:
        fixed = np.asarray(args.fixed, dtype=int)
        if np.any((fixed < 0) | (fixed >= start.shape[0])):
            raise ValueError(f"--fixed indices must be in [0, {start.shape[0]}); got "
                             f"{args.fixed}.")
    import warnings

    from .geometry import CoplanarMarkersWarning

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", CoplanarMarkersWarning)
            design = design_markers(start, geometry, poses, box_mm=(lo, hi),
                                    min_separation_mm=args.min_separation, sigma_px=args.sigma,
                                    objective=args.objective, fixed=fixed,
                                    bead_radius_mm=args.radius, iterations=args.iterations)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None
    for w in caught:
        if issubclass(w.category, CoplanarMarkersWarning):
            print(f"diffpose design: warning: {w.message}", file=sys.stderr)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    print(design.summary())
    os.makedirs(args.out, exist_ok=True)
    markers_path = os.path.join(args.out, "markers.csv")
    _write_csv(markers_path, ["x_mm", "y_mm", "z_mm", "fixed"],
               [[repr(float(x)) for x in row] + [int(f)]  # exact: the separation holds
                for row, f in zip(design.markers_mm, design.fixed, strict=True)])
    cols = design.history.as_columns()
    _write_csv(os.path.join(args.out, "history.csv"), list(cols),
               [[f"{cols[c][i]:.9g}" for c in cols] for i in range(len(cols["iteration"]))])
    import matplotlib.pyplot as plt

    fig = plot_design(design, path=os.path.join(args.out, "design.png"))
    plt.close(fig)
    if args.verify:
        check = verify_design(design, geometry, poses, trials=args.verify, seed=args.seed)
        count = poses.batch_shape[0] if poses.batch_shape else 1
        print(f"  Monte Carlo ({args.verify} trials x {count} poses, solve_sequence): "
              f"out-of-plane RMS error "
              f"{check.before.rmse[5] * 1e3:.1f} -> {check.after.rmse[5] * 1e3:.1f} um, gain "
              f"{100 * check.gain:.1f} +/- {100 * check.gain_standard_error:.1f}%")
    print(f"wrote {markers_path}, history.csv and design.png in {args.out}")
    return 0


def run_design(args) -> int:
    """The `design` command; returns the exit code (1 with a message for bad input)."""
    try:
        return _design(args)
    except (ValueError, OSError) as exc:
        print(f"diffpose design: error: {exc}", file=sys.stderr)
        return 1
