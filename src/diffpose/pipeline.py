"""From a radiograph sequence and a calibration to 6-DOF kinematics, plots and CSV.

`track_to_outputs` writes what `diffpose track` and `diffpose demo` produce from a `Track`:

- `poses.csv`: per frame and body, the statuses, the pose and its out-of-plane SD
  (`diffpose.io.write_track_csv`);
- `kinematics.csv` and `kinematics.png`: the moving body relative to the reference body
  (`relative_pose`, Cardan angles in degrees and translation in mm);
- `overlays/frame_XXXXX.png`: a few frames with the detected beads (green), the beads that
  were rejected or missed (red crosses at the fit's reprojection), for quality control.

`run_track` is the whole job from files: read the frames (`diffpose.io.read_radiographs`), the
calibration, the bodies and the first-frame positions, track, write the outputs.

`solve_points` (from `diffpose._solve_points`) is the job of `diffpose solve`: poses of named
bodies from a 2D-points file. Both write their outputs all together or not at all, with a
`run.json` last (`diffpose._outputs.RunFolder`).
"""

from __future__ import annotations

import csv
import os

import numpy as np

from ._outputs import PLOT_LOCK, RunFolder, atomic_file, atomic_path, check_out_dir, inputs_record
from ._solve_points import PointsSolution as PointsSolution
from ._solve_points import solve_points as solve_points
from .analysis import cardan_angles, relative_pose
from .geometry import XrayGeometry, project
from .images import DetectionParams, Track, TrackingParams, TrackStatus, track
from .io import read_body_csv, read_initial_csv, write_track_csv

__all__ = ["joint_kinematics", "track_to_outputs", "run_track", "write_overlay", "solve_points",
           "PointsSolution",
           "status_counts"]

KINEMATICS_COLUMNS = ("rot1_deg", "rot2_deg", "rot3_deg", "tx_mm", "ty_mm", "tz_mm")


def joint_kinematics(reference_pose, moving_pose, sequence: str = "xyz") -> np.ndarray:
    """`(T, 6)`: the moving body in the reference body's frame, as Cardan angles (degrees, in
    `sequence` order) and the translation (mm, reference body axes)."""
    rel = relative_pose(reference_pose, moving_pose)
    ang = np.degrees(np.asarray(cardan_angles(rel, sequence)))
    return np.concatenate([ang, np.asarray(rel.translation_mm)], axis=-1)


def _status_names(tr: Track, name: str) -> list[str]:
    """Per frame: the final fit's status name where the loop tracked the body, else the
    loop's own status name (why it was lost)."""
    from .estimate import Status

    fit = tr.fits.get(name)
    out = []
    for i, code in enumerate(tr.status[name]):
        if code <= TrackStatus.REDETECTED and fit is not None:
            out.append(Status(int(fit.status[i])).name)
        else:
            out.append(TrackStatus(int(code)).name)
    return out


def write_kinematics_csv(path, tr: Track, dofs, valid, *, columns=KINEMATICS_COLUMNS,
                         truth=None, comment: str = "") -> str:
    """`frame, time_s`, the six DOFs, optionally `true_…` columns, `valid` and each body's
    status name (`<body>_status`)."""
    path = os.fspath(path)
    statuses = {name: _status_names(tr, name) for name in tr.names}
    with atomic_file(path) as f:
        w = csv.writer(f)
        if comment:
            f.write(f"# {comment}\n")
        header = ["frame", "time_s", *columns]
        if truth is not None:
            header += [f"true_{c}" for c in columns]
        header += ["valid", *(f"{name}_status" for name in tr.names)]
        w.writerow(header)
        for i in range(dofs.shape[0]):
            t = "" if tr.times_s is None else f"{tr.times_s[i]:.6f}"
            row = [i, t, *("" if not np.isfinite(x) else f"{x:.6f}" for x in dofs[i])]
            if truth is not None:
                row += [f"{x:.6f}" for x in truth[i]]
            row += [int(bool(valid[i])), *(statuses[name][i] for name in tr.names)]
            w.writerow(row)
    return path


def _to_uint8(img) -> np.ndarray:
    a = np.asarray(img, dtype=np.float64)
    lo, hi = np.percentile(a, [0.5, 99.5])
    if not hi > lo:
        hi = lo + 1.0
    return np.clip((a - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)


def write_overlay(path, image, tr: Track, frame: int, geometry: XrayGeometry) -> str:
    """One frame with every body's beads: green circles at the accepted centroids, red
    crosses where the fitted pose projects a bead that was not used (missed or rejected)."""
    import cv2

    rgb = cv2.cvtColor(_to_uint8(image), cv2.COLOR_GRAY2BGR)
    colours = [(60, 220, 60), (60, 200, 255), (255, 160, 60), (220, 60, 220)]
    for k, name in enumerate(tr.names):
        col = colours[k % len(colours)]
        c = tr.centroids_px[name][frame]
        pose = tr.poses[name][frame]
        proj = np.asarray(project(geometry, pose.apply(tr.bodies[name].markers_mm)))
        for m in range(c.shape[0]):
            if np.all(np.isfinite(c[m])):
                cv2.circle(rgb, (int(round(c[m, 0])), int(round(c[m, 1]))), 7, col, 1,
                           cv2.LINE_AA)
            elif np.all(np.isfinite(proj[m])):
                u, v = int(round(proj[m, 0])), int(round(proj[m, 1]))
                cv2.drawMarker(rgb, (u, v), (40, 40, 255), cv2.MARKER_TILTED_CROSS, 10, 1)
        ok = np.all(np.isfinite(c), axis=1)
        if np.any(ok):
            u, v = c[ok].mean(axis=0)
            status = TrackStatus(int(tr.status[name][frame])).name
            cv2.putText(rgb, f"{name}: {status}", (int(u) + 12, int(v)),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.5, col, 1, cv2.LINE_AA)
    cv2.putText(rgb, f"frame {frame}", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                (255, 255, 255), 1, cv2.LINE_AA)
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(tmp, rgb):
            raise OSError(f"could not write {path}")
    return path


def _overlay_frames(tr: Track, count: int) -> list[int]:
    """The first frame, the worst frames (lost or recovered) and evenly spaced others."""
    n = tr.num_frames
    bad = sorted({int(i) for name in tr.names for i in np.nonzero(tr.status[name] != 0)[0]})
    picks = [0] + bad[: max(count // 2, 1)]
    for i in np.linspace(0, n - 1, count).astype(int):
        if len(picks) >= count:
            break
        if i not in picks:
            picks.append(int(i))
    return sorted(set(picks))[:count]


TRACK_OUTPUTS = ("poses.csv", "kinematics.csv", "kinematics.png", "overlays", "summary.csv")
CARDAN_SEQUENCES = ("xyz", "xzy", "yxz", "yzx", "zxy", "zyx")


def status_counts(tr: Track) -> dict:
    """Per body: `{"track": {TrackStatus name: count}, "fit": {Status name: count}}`."""
    from .estimate import Status

    out = {}
    for name in tr.names:
        codes = np.asarray(tr.status[name])
        entry = {"track": {s.name: int(np.sum(codes == s)) for s in TrackStatus
                           if np.any(codes == s)}}
        fit = tr.fits.get(name)
        if fit is not None:
            fc = np.asarray(fit.status)
            entry["fit"] = {s.name: int(np.sum(fc == s)) for s in Status if np.any(fc == s)}
        out[name] = entry
    return out


def write_track_summary(path, tr: Track) -> str:
    """One row per body: frames, tracked fraction, the loop's and the final fit's status
    counts (`track_<STATUS>`, `fit_<STATUS>` columns), median RMS (px) of the tracked frames."""
    from .estimate import Status

    counts = status_counts(tr)
    tcols = [s.name for s in TrackStatus]
    fcols = [s.name for s in Status]
    with atomic_file(path) as f:
        w = csv.writer(f)
        w.writerow(["body", "frames", "tracked_fraction", *(f"track_{c.lower()}" for c in tcols),
                    *(f"fit_{c.lower()}" for c in fcols), "median_rms_px"])
        for name in tr.names:
            c = counts[name]
            rms = np.asarray(tr.rms_px[name])[tr.tracked(name)]
            rms = rms[np.isfinite(rms)]
            w.writerow([name, tr.num_frames, f"{float(np.mean(tr.tracked(name))):.6f}",
                        *(c["track"].get(k, 0) for k in tcols),
                        *(c.get("fit", {}).get(k, 0) for k in fcols),
                        f"{np.nanmedian(rms):.6g}" if rms.size else ""])
    return os.fspath(path)


def resolve_pair(names, moving, reference, *, label=("moving", "reference")):
    """`(moving, reference)` checked against the body names: both or neither (with exactly two
    bodies and neither, the first relative to the second). A ValueError names the argument."""
    names = list(names)
    if (moving is None) != (reference is None):
        raise ValueError(f"give both {label[0]} and {label[1]}, or neither.")
    if moving is None:
        return (names[0], names[1]) if len(names) == 2 else (None, None)
    for arg, n in zip(label, (moving, reference)):
        if n not in names:
            raise ValueError(f"{arg}: no body named {n!r} (bodies: {', '.join(names)}).")
    if moving == reference:
        raise ValueError(f"{label[0]} and {label[1]} are the same body ({moving!r}).")
    return moving, reference


def _check_sequence(sequence):
    if sequence not in CARDAN_SEQUENCES:
        raise ValueError(f"sequence must be one of {', '.join(CARDAN_SEQUENCES)}; got "
                         f"{sequence!r}.")


def _check_count(value, label):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{label} must be a non-negative integer; got {value!r}.")
    return int(value)


def track_to_outputs(tr: Track, geometry: XrayGeometry, frames, out_dir, *, moving=None,
                     reference=None, sequence: str = "xyz", overlays: int = 6,
                     truth_dofs=None, columns=KINEMATICS_COLUMNS, labels=None,
                     title: str | None = None, inputs: dict | None = None,
                     options: dict | None = None, run_info: dict | None = None) -> dict:
    """Write poses, kinematics, plots and overlays for a `Track`; return their paths and a
    summary (tracked fraction per body, the DOFs and their valid frames).

    With two bodies and no `moving`/`reference`, the first is reported relative to the
    second. `truth_dofs (T, 6)` (simulations) adds `true_…` columns and the dashed truth line
    in the plot; `columns` and `labels` name the six DOFs in the CSV and the plot.

    The outputs are written together (`diffpose._outputs.RunFolder`): into a staging folder,
    then moved into `out_dir` with a `run.json` (kind `"track"`, `inputs` — their SHA-256 —,
    versions, `options`, per-body status counts, the output list) written last. A failure
    leaves `out_dir` as it was; a success replaces the previous track run's outputs there
    (other files in `out_dir`, such as the inputs, are kept)."""
    from .plots import plot_kinematics

    names = tr.names
    moving, reference = resolve_pair(names, moving, reference)
    _check_sequence(sequence)
    overlays = _check_count(overlays, "overlays")
    summary = {"tracked_fraction": {n: float(np.mean(tr.tracked(n))) for n in names},
               "num_frames": tr.num_frames}
    with RunFolder(out_dir, kind="track", owned=TRACK_OUTPUTS) as run:
        write_track_csv(run.path("poses.csv"), tr, geometry)
        rel = {"poses": "poses.csv"}
        if moving is not None and reference is not None:
            dofs = joint_kinematics(tr.poses[reference], tr.poses[moving], sequence)
            valid = tr.tracked(moving) & tr.tracked(reference) & np.all(np.isfinite(dofs),
                                                                        axis=1)
            if tr.fits.get(moving) is not None and tr.fits.get(reference) is not None:
                from .estimate import Status

                valid &= (np.asarray(tr.fits[moving].status) == Status.OK) & (
                    np.asarray(tr.fits[reference].status) == Status.OK)
            times = (tr.times_s if tr.times_s is not None
                     else np.arange(tr.num_frames, dtype=float))
            write_kinematics_csv(
                run.path("kinematics.csv"), tr, dofs, valid, columns=columns,
                truth=truth_dofs, comment=f"{moving} relative to {reference}: Cardan "
                f"'{sequence}' angles (deg), translation along {reference}'s axes (mm); valid "
                f"= both bodies tracked with status OK")
            if labels is None:
                labels = (f"rotation 1 ({sequence[0]})", f"rotation 2 ({sequence[1]})",
                          f"rotation 3 ({sequence[2]})", "t_x", "t_y", "t_z")
            with PLOT_LOCK, atomic_path(run.path("kinematics.png")) as tmp:
                plot_kinematics(times, dofs, truth_dofs, labels, tmp, degrees=True,
                                valid=valid, title=title or f"{moving} relative to {reference}")
            rel.update(kinematics="kinematics.csv", kinematics_png="kinematics.png")
            summary.update(dofs=dofs, valid=valid, moving=moving, reference=reference)
        over = []
        for i in _overlay_frames(tr, overlays) if overlays else []:
            img = np.asarray(frames[i])
            if img.ndim == 2:
                name = os.path.join("overlays", f"frame_{i:05d}.png")
                write_overlay(run.path(name), img, tr, i, geometry)
                over.append(name)
        opts = {"moving": moving, "reference": reference, "sequence": sequence,
                "overlays": overlays}
        opts.update(options or {})
        write_track_summary(run.path("summary.csv"), tr)
        summary["run"] = run.commit(
            **(run_info or {}), inputs=inputs or {}, options=opts, num_frames=tr.num_frames,
            bodies={n: {"status_counts": c, "tracked_fraction": summary["tracked_fraction"][n]}
                    for n, c in status_counts(tr).items()},
            kinematics=None if moving is None else {"moving": moving, "reference": reference,
                                                     "valid_frames": int(np.sum(valid))})
    paths: dict[str, str | list[str]] = {k: run.final(v) for k, v in rel.items()}
    paths["overlays"] = [run.final(v) for v in over]
    summary["paths"] = paths
    summary["paths"]["run"] = run.final("run.json")
    return summary


def run_track(frames_path, body_paths, calibration_path, initial_path, out_dir, *,
              polarity: str = "bright", fps=None, sigma_px=None, moving=None, reference=None,
              sequence: str = "xyz", overlays: int = 6, progress=None,
              params: TrackingParams | None = None, **outputs) -> dict:
    """The whole job from files (what `diffpose track` runs). Returns the summary of
    `track_to_outputs` plus the `Track` under `"track"`; `outputs` (`truth_dofs`, `columns`,
    `labels`, `title`) are passed on to `track_to_outputs`.

    Every argument is checked before any tracking: the output folder (not a file, writable),
    the body files and their names, `moving`/`reference` against those names, the Cardan
    `sequence`, `overlays`, the calibration, the first-frame positions, and the frames' size
    against the calibration. Nothing is written until tracking succeeded (see
    `track_to_outputs` for how the outputs are replaced)."""
    from .calibrate import load_geometry
    from .io import read_radiographs

    check_out_dir(out_dir, label="out_dir")
    _check_sequence(sequence)
    overlays = _check_count(overlays, "overlays")
    if polarity not in ("bright", "dark"):
        raise ValueError(f"polarity must be 'bright' or 'dark'; got {polarity!r}.")
    if isinstance(body_paths, (str, os.PathLike)):
        body_paths = [body_paths]
    bodies = {}
    for p in body_paths:
        b = read_body_csv(p)
        if b.name in bodies:
            raise ValueError(f"{p}: two bodies are named {b.name!r} (names come from the file "
                             f"names).")
        bodies[b.name] = b
    moving, reference = resolve_pair(list(bodies), moving, reference)
    geometry = load_geometry(calibration_path)
    initial = None if initial_path is None else read_initial_csv(initial_path, bodies)
    radiographs = read_radiographs(frames_path)
    if tuple(geometry.shape) != tuple(radiographs.shape):
        raise ValueError(f"{frames_path}: frames are {radiographs.shape[0]} × "
                         f"{radiographs.shape[1]} (rows × columns) but the calibration "
                         f"{calibration_path} is for {geometry.shape[0]} × {geometry.shape[1]}.")
    if params is None:
        params = TrackingParams(detection=DetectionParams(polarity=polarity))
    times = None
    if fps is None and radiographs.times_s is not None:
        times = np.asarray(radiographs.times_s, dtype=np.float64)
    inputs = inputs_record({"frames": frames_path, "bodies": [os.fspath(p) for p in body_paths],
                            "calibration": calibration_path,
                            "initial": None if initial_path is None else initial_path})
    tr = track(radiographs.frames, bodies, geometry, initial, params=params, times_s=times,
               fps=fps, sigma_px=sigma_px, progress=progress)
    summary = track_to_outputs(tr, geometry, radiographs.frames, out_dir, moving=moving,
                               reference=reference, sequence=sequence, overlays=overlays,
                               inputs=inputs,
                               options={"polarity": polarity, "fps": fps, "sigma_px": sigma_px},
                               **outputs)
    summary["track"] = tr
    summary["radiographs"] = radiographs
    return summary

