"""From a radiograph sequence and a calibration to 6-DOF kinematics, plots and CSV.

`track_to_outputs` writes what `diffpose track` and `diffpose demo` produce from a `Track`:

- `poses.csv`: per frame and body, the statuses, the pose and its out-of-plane SD
  (`diffpose.io._tables.write_track_csv`);
- `kinematics.csv` and `kinematics.png`: the moving body relative to the reference body
  (`relative_pose`, Cardan angles in degrees and translation in mm);
- `overlays/frame_XXXXX.png`: a few frames with the detected beads (green), the beads that
  were rejected or missed (red crosses at the fit's reprojection), for quality control.

`run_track` is the whole job from files: read the frames (`diffpose.io.read_radiographs`), the
calibration, the bodies and the first-frame positions, track, write the outputs.
"""

from __future__ import annotations

import csv
import os

import numpy as np

from .analysis import cardan_angles, relative_pose
from .geometry import XrayGeometry, project
from .images import DetectionParams, Track, TrackingParams, TrackStatus, track
from .io._tables import read_body_csv, read_initial_csv, write_track_csv

__all__ = ["joint_kinematics", "track_to_outputs", "run_track", "write_overlay"]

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
    with open(path, "w", newline="") as f:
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
    if not cv2.imwrite(path, rgb):
        raise OSError(f"could not write {path}")
    return path


def _overlay_frames(tr: Track, count: int) -> list[int]:
    """The first frame, the worst frames (lost or recovered) and evenly spaced others."""
    n = tr.num_frames
    bad = sorted({i for name in tr.names for i in np.nonzero(tr.status[name] != 0)[0]})
    picks = [0] + bad[: max(count // 2, 1)]
    for i in np.linspace(0, n - 1, count).astype(int):
        if len(picks) >= count:
            break
        if i not in picks:
            picks.append(int(i))
    return sorted(set(picks))[:count]


def track_to_outputs(tr: Track, geometry: XrayGeometry, frames, out_dir, *, moving=None,
                     reference=None, sequence: str = "xyz", overlays: int = 6,
                     truth_dofs=None, columns=KINEMATICS_COLUMNS, labels=None,
                     title: str | None = None) -> dict:
    """Write poses, kinematics, plots and overlays for a `Track`; return their paths and a
    summary (tracked fraction per body, the DOFs and their valid frames).

    With two bodies and no `moving`/`reference`, the first is reported relative to the
    second. `truth_dofs (T, 6)` (simulations) adds `true_…` columns and the dashed truth line
    in the plot; `columns` and `labels` name the six DOFs in the CSV and the plot."""
    from .plots import plot_kinematics

    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    paths = {"poses": write_track_csv(os.path.join(out_dir, "poses.csv"), tr, geometry)}
    names = tr.names
    if moving is None and reference is None and len(names) == 2:
        moving, reference = names[0], names[1]
    summary = {"tracked_fraction": {n: float(np.mean(tr.tracked(n))) for n in names},
               "num_frames": tr.num_frames}
    if moving is not None and reference is not None:
        for n in (moving, reference):
            if n not in tr.bodies:
                raise ValueError(f"no body named {n!r} (bodies: {', '.join(names)}).")
        dofs = joint_kinematics(tr.poses[reference], tr.poses[moving], sequence)
        valid = tr.tracked(moving) & tr.tracked(reference) & np.all(np.isfinite(dofs), axis=1)
        if tr.fits.get(moving) is not None and tr.fits.get(reference) is not None:
            from .estimate import Status

            valid &= (np.asarray(tr.fits[moving].status) == Status.OK) & (
                np.asarray(tr.fits[reference].status) == Status.OK)
        times = tr.times_s if tr.times_s is not None else np.arange(tr.num_frames, dtype=float)
        paths["kinematics"] = write_kinematics_csv(
            os.path.join(out_dir, "kinematics.csv"), tr, dofs, valid, columns=columns,
            truth=truth_dofs, comment=f"{moving} relative to {reference}: Cardan "
            f"'{sequence}' angles (deg), translation along {reference}'s axes (mm); valid = "
            f"both bodies tracked with status OK")
        if labels is None:
            labels = (f"rotation 1 ({sequence[0]})", f"rotation 2 ({sequence[1]})",
                      f"rotation 3 ({sequence[2]})", "t_x", "t_y", "t_z")
        paths["kinematics_png"] = plot_kinematics(
            times, dofs, truth_dofs, labels, os.path.join(out_dir, "kinematics.png"),
            degrees=True, valid=valid, title=title or f"{moving} relative to {reference}")
        summary.update(dofs=dofs, valid=valid, moving=moving, reference=reference)
    over = []
    for i in _overlay_frames(tr, overlays):
        img = np.asarray(frames[i])
        if img.ndim == 2:
            over.append(write_overlay(os.path.join(out_dir, "overlays", f"frame_{i:05d}.png"),
                                      img, tr, i, geometry))
    paths["overlays"] = over
    summary["paths"] = paths
    return summary


def run_track(frames_path, body_paths, calibration_path, initial_path, out_dir, *,
              polarity: str = "bright", fps=None, sigma_px=None, moving=None, reference=None,
              sequence: str = "xyz", overlays: int = 6, progress=None,
              params: TrackingParams | None = None, **outputs) -> dict:
    """The whole job from files (what `diffpose track` runs). Returns the summary of
    `track_to_outputs` plus the `Track` under `"track"`; `outputs` (`truth_dofs`, `columns`,
    `labels`, `title`) are passed on to `track_to_outputs`."""
    from .calibrate import load_geometry
    from .io import read_radiographs

    radiographs = read_radiographs(frames_path)
    geometry = load_geometry(calibration_path)
    if tuple(geometry.shape) != tuple(radiographs.shape):
        raise ValueError(f"{frames_path}: frames are {radiographs.shape[0]} × "
                         f"{radiographs.shape[1]} (rows × columns) but the calibration "
                         f"{calibration_path} is for {geometry.shape[0]} × {geometry.shape[1]}.")
    bodies = {}
    for p in body_paths:
        b = read_body_csv(p)
        if b.name in bodies:
            raise ValueError(f"{p}: two bodies are named {b.name!r} (names come from the file "
                             f"names).")
        bodies[b.name] = b
    initial = read_initial_csv(initial_path, bodies)
    if params is None:
        params = TrackingParams(detection=DetectionParams(polarity=polarity))
    times = None
    if fps is None and radiographs.frame_time_s is not None:
        times = np.asarray(radiographs.frame_time_s, dtype=np.float64)
    tr = track(radiographs.frames, bodies, geometry, initial, params=params, times_s=times,
               fps=fps, sigma_px=sigma_px, progress=progress)
    summary = track_to_outputs(tr, geometry, radiographs.frames, out_dir, moving=moving,
                               reference=reference, sequence=sequence, overlays=overlays,
                               **outputs)
    summary["track"] = tr
    summary["radiographs"] = radiographs
    return summary
