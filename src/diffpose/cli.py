"""The `diffpose` command (also `python -m diffpose`).

Subcommands:

- `diffpose demo [--out DIR] [--cycles N] [--seed S] [--dose PHOTONS]`: the built-in knee
  demonstration (`diffpose.demo.run_demo`): simulated DICOM cine → tracking → kinematics.
- `diffpose calibrate --cage CAGE.csv --pixels PIXELS.csv [--image IMAGE] --out CAL.json
  [--pixel-spacing DU [DV]]
  [--shape ROWS COLS] [--mayacam CAM.txt] [--dlt DLT.csv [--dlt-origin ORIGIN]]
  [--reject-outliers] [--free-aspect]`: cage calibration from bead positions and their measured
  pixels (`diffpose.calibrate.calibrate_cage`); prints the report and writes the JSON
  calibration, optionally a MayaCam 2.0 file and the 11 DLT coefficients.
- `diffpose track FRAMES --body BODY.csv [--body ...] --calibration CAL.json [--initial
  INITIAL.csv] --out DIR [--polarity bright|dark] [--fps F] [--moving A --reference B]`:
  the tracking loop over a radiograph sequence (`diffpose.pipeline.run_track`).
- `diffpose solve POINTS.csv --body NAME=SPEC [--body ...] --calibration CAL [--camera J]
  [--units mm|cm|m] [--fps F] [--smooth] [--moving A --reference B] --out DIR`: poses from 2D
  points (XMALab, DeepXROMM, DeepLabCut) with XMALab / Autoscoper outputs
  (`diffpose.pipeline.solve_points`).
- `diffpose compare EST REF [--calibration CAL] ... --out DIR`: a pose series against a reference
  system (`diffpose._cli_compare.run_compare`, `diffpose.analysis.compare_poses`).
- `diffpose batch STUDY.toml [--scheduler ADDRESS]`: many trials on Dask, finished ones skipped
  (`diffpose._batch.run_batch`).
- `diffpose design --body BODY.csv | --random N ... --out DIR`: gradient-based bead layout
  that minimises the out-of-plane error bound (`diffpose.analysis.design_markers`).
- `diffpose --version`.

Exit codes: 0 success, 1 an error in the inputs (the message names the file and line) or, for
`batch`, a failed trial, 2 a usage error. Every command checks its arguments before work starts
and writes its outputs all together or not at all, with a `run.json` last (see docs/cli.md).
"""

from __future__ import annotations

import argparse
import math
import os
import sys


def _version() -> str:
    from . import __version__

    return __version__


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be positive and finite: {text!r}")
    return value


def _nonnegative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be non-negative and finite: {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="diffpose",
        description="Differentiable single-plane X-ray pose estimation of bead-marked rigid "
        "bodies.",
    )
    parser.add_argument("--version", action="version", version=f"diffpose {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    demo = sub.add_parser(
        "demo",
        help="simulate a knee radiograph cine, track femur and tibia from the DICOM file, "
        "report the kinematics",
        description="The whole pipeline on built-in data: render a medial-lateral single-"
        "plane knee flexion cine (0-55-0 deg at 60 deg/s, 30 fps, flat panel), write it as a "
        "compressed multi-frame DICOM with a calibration, body and first-frame CSV files, read "
        "them back, track both bones and compare the femur-relative-to-tibia kinematics with "
        "the truth. Writes the inputs and poses.csv, kinematics.csv, kinematics.png and "
        "overlays/*.png.",
    )
    demo.add_argument("--out", default="diffpose_demo", metavar="DIR",
                      help="output folder (default: ./diffpose_demo)")
    demo.add_argument("--cycles", type=_positive_float, default=3.0, metavar="N",
                      help="number of flexion-extension cycles (default: 3)")
    demo.add_argument("--seed", type=int, default=0, metavar="S",
                      help="seed of the anatomy texture and image noise (default: 0)")
    demo.add_argument("--dose", type=_positive_float, default=4000.0, metavar="PHOTONS",
                      help="photons per pixel of the unattenuated beam (default: 4000, the flat "
                           "panel's clinical level)")
    demo.set_defaults(func=_run_demo)

    cal = sub.add_parser(
        "calibrate",
        help="calibrate the X-ray geometry from one radiograph of a two-plane cage",
        description="Single-view cage calibration (thesis 1.3.4 and a maximum-likelihood "
        "refinement). CAGE.csv has one row per bead with columns plane,x_mm,y_mm,z_mm (plane "
        "= fiducial or control; world = cage frame, mm); PIXELS.csv has columns u_px,v_px, one "
        "row per bead in the same order (u = column, v = row, centre of the top-left pixel at "
        "(0, 0); empty or NaN = not seen). Other columns are ignored. Prints the calibration "
        "report and writes the JSON calibration (diffpose.calibrate.load_calibration reads it).",
    )
    cal.add_argument("--cage", required=True, metavar="CAGE.csv",
                     help="bead positions: columns plane,x_mm,y_mm,z_mm")
    cal.add_argument("--pixels", required=True, metavar="PIXELS.csv",
                     help="measured bead centres: columns u_px,v_px, rows in the cage's order")
    cal.add_argument("--out", required=True, metavar="CAL.json",
                     help="where to write the calibration (JSON)")
    cal.add_argument("--pixel-spacing", type=_positive_float, nargs="+", default=None,
                     metavar="MM", help="detector pixel spacing du [dv], mm (default: unknown; "
                     "a virtual detector with 1 mm pixels is used, so the SID is then the focal "
                     "length in pixels)")
    cal.add_argument("--shape", type=_positive_int, nargs=2, default=None,
                     metavar=("ROWS", "COLS"), help="image size (default: the smallest image "
                     "holding every seen bead)")
    cal.add_argument("--mayacam", default=None, metavar="CAM.txt",
                     help="also write a MayaCam 2.0 camera file (XMALab, Autoscoper)")
    cal.add_argument("--dlt", default=None, metavar="DLT.csv",
                     help="also write the 11 DLT coefficients L1..L11, one per line")
    cal.add_argument("--dlt-origin", default="top_left_0",
                     choices=("top_left_0", "top_left_1", "bottom_left_1", "xmalab"),
                     help="image coordinates of the DLT coefficients: top_left_0 = diffpose/OpenCV "
                     "(default), top_left_1 = 1-based, bottom_left_1 = xmalab = 1-based with v up")
    cal.add_argument("--reject-outliers", action="store_true",
                     help="refit once without the beads flagged as outliers")
    cal.add_argument("--free-aspect", action="store_true",
                     help="also estimate the pixel aspect (dv, with du fixed)")
    cal.add_argument("--image", default=None, metavar="IMAGE",
                     help="a radiograph of the cage (DICOM/PNG/TIFF; the first frame): PIXELS.csv "
                     "then holds approximate clicks for a few beads (at least 4 fiducial and 2 "
                     "control; others empty) and every bead is detected around its predicted "
                     "position (the image's size and, unless --pixel-spacing, its spacing tag "
                     "are used)")
    cal.add_argument("--polarity", choices=("bright", "dark"), default="bright",
                     help="with --image: beads brighter (default) or darker than the background")
    cal.add_argument("--bead-radius", type=_positive_float, default=0.5, metavar="MM",
                     help="with --image: cage bead radius in mm (default 0.5)")
    cal.set_defaults(func=_run_calibrate)

    trk = sub.add_parser(
        "track",
        help="track bead-marked bodies through a radiograph sequence; write poses, "
        "kinematics, plots and overlays",
        description="The tracking loop of thesis Fig. 2-3 over a DICOM cine (single or multi-"
        "frame, compressed or not), a folder of DICOM/PNG/TIFF files or a glob. BODY.csv: "
        "bead centres x_mm,y_mm,z_mm (optional radius_mm) in the body's frame; the body is "
        "named after the file. INITIAL.csv: body,marker,u_px,v_px, the first-frame bead "
        "positions (marker = 0-based row in the body file; u = column, v = row, top-left "
        "pixel centre at (0, 0)). Writes poses.csv, kinematics.csv and kinematics.png (the "
        "first body relative to the second, or --moving/--reference) and overlays/*.png.",
    )
    trk.add_argument("frames", metavar="FRAMES",
                     help="DICOM file, folder of DICOM/PNG/TIFF files, or a glob pattern")
    trk.add_argument("--body", action="append", required=True, metavar="BODY.csv",
                     help="a rigid-body file (repeat for several bodies)")
    trk.add_argument("--calibration", required=True, metavar="CAL.json",
                     help="calibration or geometry JSON (diffpose calibrate)")
    trk.add_argument("--initial", default=None, metavar="INITIAL.csv",
                     help="first-frame bead positions: body,marker,u_px,v_px (default: "
                     "found automatically, diffpose.find_bodies)")
    trk.add_argument("--out", required=True, metavar="DIR", help="output folder")
    trk.add_argument("--polarity", choices=("bright", "dark"), default="bright",
                     help="beads brighter (flat panel, default) or darker (raw intensifier) "
                     "than their surroundings")
    trk.add_argument("--fps", type=_positive_float, default=None,
                     help="frame rate, when the file has no frame timing")
    trk.add_argument("--sigma", type=_positive_float, default=None, metavar="PX",
                     help="centroid noise for the covariances (default: estimated)")
    trk.add_argument("--moving", default=None, help="body whose motion is reported")
    trk.add_argument("--reference", default=None, help="body it is reported relative to")
    trk.add_argument("--cardan", default="xyz",
                     choices=("xyz", "xzy", "yxz", "yzx", "zxy", "zyx"),
                     help="Cardan sequence of the kinematics (default: xyz)")
    trk.add_argument("--overlays", type=int, default=6, metavar="N",
                     help="number of quality-control overlay images (default: 6)")
    trk.set_defaults(func=_run_track)

    slv = sub.add_parser(
        "solve",
        help="poses of named bodies from a 2D-points file (XMALab, DeepXROMM, DeepLabCut); "
        "write diffpose, XMALab and Autoscoper pose files, SDs, plots",
        description="Per-frame single-plane poses (diffpose.pipeline.solve_points) of rigid "
        "bodies from one camera's 2D marker tracks. POINTS: an XMALab / DeepXROMM 2D points CSV "
        "(<marker>_cam<j>_X,<marker>_cam<j>_Y columns) or a DeepLabCut CSV. Each --body is "
        "NAME=FILE (an XMALab rigid-body reference, or a diffpose body CSV with a label column, "
        "matched to the points file's markers by name), NAME=FILE:m1,m2,... (the file's "
        "markers, in order, are these points-file markers) or NAME=m1,m2,... (positions from "
        "--markers3d). Writes per body <body>_poses.csv, <body>_transforms.csv (XMALab), "
        "<body>_transforms_sd.csv, <body>.tra (Autoscoper), <body>_pose.png (6 DOFs with +-2 SD "
        "bands); kinematics.csv/png with --moving/--reference; summary.csv; run.json.",
    )
    slv.add_argument("points", metavar="POINTS", help="2D points CSV (XMALab or DeepLabCut)")
    slv.add_argument("--camera", type=_positive_int, default=1,
                     help="camera number in the points file, from 1 (default 1)")
    slv.add_argument("--body", action="append", required=True, metavar="NAME=SPEC",
                     help="a body: NAME=FILE, NAME=FILE:m1,m2,... or NAME=m1,m2,... (repeat)")
    slv.add_argument("--markers3d", default=None, metavar="POINTS3D.csv",
                     help="XMALab 3D points CSV with the positions of bodies given as marker "
                     "names")
    slv.add_argument("--calibration", required=True, metavar="CAL",
                     help="diffpose JSON, MayaCam 2.0 / 1 file, or XMALab DLT (MergedDlts) file")
    slv.add_argument("--units", choices=("mm", "cm", "m"), default="mm",
                     help="length unit of the XMALab files (calibration, references, 3D points; "
                     "also of the XMALab and .tra outputs); default mm")
    slv.add_argument("--fps", type=_positive_float, default=None,
                     help="frame rate (frame times in the outputs; the motion prior of --smooth)")
    slv.add_argument("--smooth", action="store_true",
                     help="solve the whole sequence with a motion prior (solve_smoothed)")
    slv.add_argument("--sigma", type=_positive_float, default=None, metavar="PX",
                     help="centroid noise for the covariances (default: estimated)")
    slv.add_argument("--moving", default=None, help="body whose motion is reported")
    slv.add_argument("--reference", default=None, help="body it is reported relative to")
    slv.add_argument("--cardan", default="xyz",
                     choices=("xyz", "xzy", "yxz", "yzx", "zxy", "zyx"),
                     help="Cardan sequence of the kinematics (default: xyz)")
    slv.add_argument("--one-based", action="store_true",
                     help="the points were exported with XMALab's 'offset 1' option")
    slv.add_argument("--y-up", action="store_true",
                     help="the points were exported with XMALab's 'y inverted' option")
    slv.add_argument("--likelihood-threshold", type=_nonnegative_float, default=None,
                     metavar="P", help="DeepLabCut: points below this likelihood are missing")
    slv.add_argument("--points-distorted", action="store_true",
                     help="the points are distorted image coordinates: undistort them with the "
                     "MayaCam file's undistortion coefficients (default: taken as undistorted)")
    slv.add_argument("--image-size", type=_positive_int, nargs=2, default=None,
                     metavar=("W", "H"), help="image size (needed with a DLT calibration)")
    slv.add_argument("--pixel-spacing", type=_positive_float, default=None, metavar="MM",
                     help="detector pixel spacing (default: a virtual 1 mm; poses are exact "
                     "either way)")
    slv.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    slv.add_argument("--out", required=True, metavar="DIR", help="output folder")
    slv.set_defaults(func=_run_solve)

    bat = sub.add_parser(
        "batch",
        help="run the trials of a study (TOML) on Dask; skip finished ones",
        description="Many trials (diffpose solve from points, or diffpose track from images) "
        "as one Dask task each: a LocalCluster by default, --scheduler for an existing one. "
        "Each trial writes its outputs and run.json in <out>/<trial>/; a trial whose run.json "
        "matches its inputs' hash is skipped; a failing trial (or a worker dying under it) is "
        "reported and the others complete. Writes <out>/batch_summary.csv. See docs/cli.md "
        "for the TOML layout.",
    )
    bat.add_argument("study", metavar="STUDY.toml", help="the study file")
    bat.add_argument("--scheduler", default=None, metavar="ADDRESS",
                     help="address of a running Dask scheduler (default: a LocalCluster)")
    bat.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                     help="LocalCluster worker processes (default: the CPU count, at most 4)")
    bat.add_argument("--threads-per-worker", type=_positive_int, default=1, metavar="N",
                     help="LocalCluster threads per worker (default 1)")
    bat.add_argument("--force", action="store_true", help="rerun finished trials too")
    bat.add_argument("--only", action="append", default=None, metavar="TRIAL",
                     help="run only this trial (repeat)")
    bat.set_defaults(func=_run_batch)

    from ._cli_compare import add_compare_parser as _add_compare

    _add_compare(sub)

    from ._cli_design import add_parser as _add_design

    _add_design(sub)
    return parser


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive: {text!r}")
    return value


def _read_csv(path, columns):
    """Rows `(line_no, {column: text})` of a CSV file with a header naming `columns`.

    Column names are matched without regard to case or surrounding spaces; other columns are
    ignored; blank lines and lines starting with `#` are skipped. Errors are ValueErrors naming
    the file (and line).
    """
    from .io import read_csv_rows

    table = read_csv_rows(path, comments=True)[1]
    header_no, header = table[0][0], [h.lower() for h in table[0][1]]
    missing = [c for c in columns if c not in header]
    if missing:
        raise ValueError(f"{path}: line {header_no}: missing column(s) "
                         f"{', '.join(missing)}; the header must name {','.join(columns)} "
                         f"(found: {','.join(h for h in header if h) or 'nothing'}).")
    index = {c: header.index(c) for c in columns}
    rows = []
    for no, cells in table[1:]:
        cells = cells + [""] * (len(header) - len(cells))
        rows.append((no, {c: cells[i] for c, i in index.items()}))
    if not rows:
        raise ValueError(f"{path}: no data rows after the header.")
    return rows


def _number(path, no, column, text, allow_missing=False):
    if allow_missing and text == "":
        return math.nan
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{path}: line {no}: {column} = {text!r} is not a number.") from None
    if math.isinf(value) or (math.isnan(value) and not allow_missing):
        raise ValueError(f"{path}: line {no}: {column} = {text!r} must be a finite number.")
    return value


def _read_cage(path):
    """`(fiducial (n,3), control (m,3), plane labels)` from a cage CSV."""
    import numpy as np

    fid, ctl, labels = [], [], []
    for no, row in _read_csv(path, ("plane", "x_mm", "y_mm", "z_mm")):
        plane = row["plane"].lower()
        if plane not in ("fiducial", "control"):
            raise ValueError(f"{path}: line {no}: plane = {row['plane']!r}; it must be "
                             "'fiducial' or 'control'.")
        xyz = [_number(path, no, c, row[c]) for c in ("x_mm", "y_mm", "z_mm")]
        (fid if plane == "fiducial" else ctl).append(xyz)
        labels.append(plane)
    for name, beads in (("fiducial", fid), ("control", ctl)):
        if not beads:
            raise ValueError(f"{path}: no '{name}' beads; a two-plane cage needs both fiducial "
                             "and control beads.")
    return np.array(fid), np.array(ctl), labels


def _read_pixels(path, count):
    import numpy as np

    rows = _read_csv(path, ("u_px", "v_px"))
    if len(rows) != count:
        raise ValueError(f"{path}: {len(rows)} data rows, but the cage has {count} beads; give "
                         "one u_px,v_px row per cage bead, in the cage file's order (leave both "
                         "empty, or NaN, for a bead not seen).")
    out = []
    for no, row in rows:
        uv = [_number(path, no, c, row[c], allow_missing=True) for c in ("u_px", "v_px")]
        if math.isnan(uv[0]) != math.isnan(uv[1]):
            raise ValueError(f"{path}: line {no}: only one of u_px, v_px is given; give both, or "
                             "neither for a bead not seen.")
        out.append(uv)
    return np.array(out, dtype=np.float64)


def _run_calibrate(args) -> int:
    import numpy as np

    from .calibrate import (
        CalibrationCage,
        calibrate_cage,
        geometry_to_dlt,
        save_calibration,
        write_mayacam,
    )

    spacing = args.pixel_spacing
    if spacing is not None and len(spacing) > 2:
        raise ValueError(f"--pixel-spacing takes du or du dv (mm); got {len(spacing)} values.")
    fid, ctl, labels = _read_cage(args.cage)
    pixels = _read_pixels(args.pixels, len(labels))
    is_fid = np.array([p == "fiducial" for p in labels])
    try:
        cage = CalibrationCage(fid, ctl)
    except ValueError as err:
        raise ValueError(f"{args.cage}: {err}") from None
    if args.image is not None:
        from .calibrate import calibrate_from_image
        from .images import DetectionParams
        from .io import read_radiographs

        rad = read_radiographs(args.image)
        if spacing is None and rad.pixel_spacing_mm is not None:
            spacing = rad.pixel_spacing_mm
            print(f"pixel spacing {spacing} mm from {rad.pixel_spacing_source}")
        try:
            res = calibrate_from_image(np.asarray(rad.frames[0]), cage, pixels[is_fid],
                                       pixels[~is_fid], bead_radius_mm=args.bead_radius,
                                       pixel_spacing_mm=spacing,
                                       detection=DetectionParams(polarity=args.polarity),
                                       free=("aspect",) if args.free_aspect else ())
        except ValueError as err:
            raise ValueError(f"{args.image} with {args.pixels}: {err}") from None
        cal = res.calibration
        print(res.report())
    else:
        try:
            cal = calibrate_cage(cage, pixels[is_fid], pixels[~is_fid],
                                 pixel_spacing_mm=spacing,
                                 shape=None if args.shape is None else tuple(args.shape),
                                 free=("aspect",) if args.free_aspect else (),
                                 reject_outliers=args.reject_outliers)
        except ValueError as err:
            raise ValueError(f"{args.cage} with {args.pixels}: {err}") from None
        print(cal.report())
    save_calibration(args.out, cal)
    print(f"wrote {args.out}")
    if args.mayacam:
        write_mayacam(args.mayacam, cal.geometry)
        print(f"wrote {args.mayacam} (MayaCam 2.0; OpenCV camera, top-left pixel centre at "
              "(0, 0); the pixel spacing is not stored)")
    if args.dlt:
        coeffs = geometry_to_dlt(cal.geometry, origin=args.dlt_origin)
        with open(args.dlt, "w", encoding="utf-8") as f:
            f.write("".join(f"{float(c)!r}\n" for c in coeffs))
        print(f"wrote {args.dlt} (11 DLT coefficients, image coordinates '{args.dlt_origin}')")
    if not bool(cal.converged):
        print("diffpose calibrate: warning: the refinement did not converge; check the bead "
              "order and the pixel file.", file=sys.stderr)
    return 0


def _run_track(args) -> int:
    import numpy as np

    from ._outputs import check_out_dir
    from .pipeline import resolve_pair, run_track

    # everything that can be checked without reading the frames, before any work
    check_out_dir(args.out, label="--out")
    names = [os.path.splitext(os.path.basename(p))[0] for p in args.body]
    resolve_pair(names, args.moving, args.reference, label=("--moving", "--reference"))
    if args.overlays < 0:
        raise ValueError(f"--overlays must be 0 or more; got {args.overlays}.")
    s = run_track(args.frames, args.body, args.calibration, args.initial, args.out,
                  polarity=args.polarity, fps=args.fps, sigma_px=args.sigma, moving=args.moving,
                  reference=args.reference, sequence=args.cardan, overlays=args.overlays,
                  progress=None)
    tr = s["track"]
    print(s["radiographs"])
    print(tr.summary())
    if "dofs" in s:
        print(f"kinematics: {s['moving']} relative to {s['reference']}, "
              f"{int(np.sum(s['valid']))} of {tr.num_frames} frames valid")
    for key, path in s["paths"].items():
        if key != "overlays":
            print(f"wrote {path}")
    if s["paths"]["overlays"]:
        print(f"wrote {len(s['paths']['overlays'])} overlay image(s) in "
              f"{os.path.dirname(s['paths']['overlays'][0])}")
    return 0


def _run_solve(args) -> int:
    from ._outputs import check_out_dir
    from ._points_bodies import parse_body_spec
    from .pipeline import resolve_pair, solve_points

    check_out_dir(args.out, label="--out")
    bodies = {}
    for text in args.body:
        name, spec = parse_body_spec(text)
        if name in bodies:
            raise ValueError(f"--body {text!r}: a second body named {name!r}.")
        bodies[name] = spec
    if args.moving is not None or args.reference is not None:
        resolve_pair(list(bodies), args.moving, args.reference,
                     label=("--moving", "--reference"))
    s = solve_points(args.points, bodies, args.calibration, camera=args.camera,
                     units=args.units, fps=args.fps, smooth=args.smooth, sigma_px=args.sigma,
                     markers3d=args.markers3d, moving=args.moving, reference=args.reference,
                     sequence=args.cardan, one_based=args.one_based, y_up=args.y_up,
                     likelihood_threshold=args.likelihood_threshold,
                     points_distorted=args.points_distorted, image_size=args.image_size,
                     pixel_spacing_mm=args.pixel_spacing, out_dir=args.out,
                     plots=not args.no_plots)
    print(s.summary())
    print(f"wrote {len(s.paths) - 1} result file(s) and {s.paths['run']} in {args.out}")
    return 0


def _run_batch(args) -> int:
    from ._batch import run_batch

    report = run_batch(args.study, scheduler=args.scheduler, workers=args.workers,
                       threads_per_worker=args.threads_per_worker, force=args.force,
                       only=args.only, verbose=True)
    return 0 if report.ok else 1


def _run_demo(args) -> int:
    from .demo import run_demo

    run_demo(args.out, cycles=args.cycles, seed=args.seed, photons_per_pixel=args.dose,
             verbose=True)
    return 0


def main(argv=None) -> int:
    """Run the `diffpose` command with `argv` (default: `sys.argv[1:]`); returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help(sys.stderr)
        return 2
    from ._cache import use_fast_cpu_compile

    use_fast_cpu_compile()  # before the first JAX computation: compiles ~35-40% faster
    if os.environ.get("DIFFPOSE_NO_CACHE", "") in ("", "0"):
        from ._cache import enable_compilation_cache

        try:
            enable_compilation_cache()
        except OSError:  # read-only home: run without the cache
            pass
    try:
        return int(args.func(args))
    except (ValueError, OSError) as exc:
        print(f"diffpose {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
