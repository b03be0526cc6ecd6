"""The built-in demonstration: knee kinematics from a simulated single-plane radiograph cine.

`run_demo` runs the whole pipeline of thesis Fig. 2-3 on built-in data:

1. simulate a medial-lateral knee flexion sequence (`diffpose.simulate`: femur and tibia with
   8 × 1 mm tantalum beads each, 0–55° at 60°/s, 30 fps) and render it as radiographs (flat
   panel, partial-volume beads on moving anatomy, quantum and electronic noise, motion blur,
   and a dense ball that hides one femur bead for a few frames);
2. write the cine as a compressed multi-frame DICOM file with its geometry and timing tags,
   the geometry as a calibration JSON, the bodies and the first-frame bead positions (what a
   user would click, to the nearest pixel) as CSV;
3. read everything back from the files and track both bones (`diffpose.pipeline.run_track`:
   bead detection, prediction, registration, failure tests, recovery, final solve);
4. report the femur-relative-to-tibia kinematics and each bone's translation error split
   into in-plane u, v and out-of-plane, against the truth and the predicted SDs.

This is what `diffpose demo` runs.
"""

from __future__ import annotations

import os

import numpy as np

from . import estimate
from .estimate import Status
from .images import TrackStatus
from .pipeline import joint_kinematics
from .simulate import knee_flexion_sequence

DOF_COLUMNS = ("flexion_deg", "abduction_deg", "rotation_deg", "tx_mm", "ty_mm", "tz_mm")
DOF_LABELS = ("flexion", "ab/adduction", "int/ext rotation", "t_x medial-lateral",
              "t_y anterior", "t_z proximal")
_AXES = ("u", "v", "out")
_ORDER = ("tibia", "femur")


def _joint_dofs(reference, moving) -> np.ndarray:
    """`(T,6)`: Cardan "xyz" angles in degrees, then the translation in mm."""
    return joint_kinematics(reference, moving, "xyz")


def _status_counts(fit) -> dict[str, int]:
    codes = np.asarray(fit.status)
    return {s.name: int(np.sum(codes == s)) for s in Status if np.any(codes == s)}


def _rms(x, axis=0):
    return np.sqrt(np.mean(np.square(x), axis=axis))


def solve_knee(seq) -> dict:
    """Solve each bone of a `KneeSequence` over all its frames: one `solve_sequence` call per
    body (no loop over frames), the noise level estimated from the residuals. Returns
    `{"tibia": PoseFit, "femur": PoseFit}` with batch shape `(T,)`."""
    return {name: estimate.solve_sequence(seq.bodies[name], seq.pixels[name], seq.geometry)
            for name in _ORDER}


def summarize(seq, fits) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    """Compare solved poses with a `KneeSequence`'s truth.

    Returns `(summary, est (T,6), truth (T,6), used (T,))`: the femur-relative-to-tibia DOFs
    (Cardan "xyz" angles in degrees, translation in mm), estimated and true, and the frames
    where both bodies' status is `OK`, which are the only ones in the statistics (see
    `run_demo` for the summary's keys).
    """
    geometry = seq.geometry
    est = _joint_dofs(fits["tibia"].pose, fits["femur"].pose)
    truth = _joint_dofs(seq.tibia_pose, seq.femur_pose)
    used = np.asarray(fits["tibia"].ok) & np.asarray(fits["femur"].ok)
    err = est - truth
    err[:, :3] = (err[:, :3] + 180.0) % 360.0 - 180.0
    err_used = err[used]
    nan6 = np.full(6, np.nan)
    rms = _rms(err_used) if used.any() else nan6
    bias = np.mean(err_used, axis=0) if used.any() else nan6

    frame = np.asarray(geometry.detector_frame())
    bodies = {}
    for name in _ORDER:
        fit = fits[name]
        ok = np.asarray(fit.ok)
        # Translation error of the body origin, world frame, onto the (u, v, normal) axes.
        d = np.asarray(fit.pose.translation_mm) - np.asarray(seq.poses[name].translation_mm)
        d_det = (d @ frame.T)[ok]
        sd_pred = fit.std_detector(geometry)
        nan3 = np.full(3, np.nan)
        any_ok = bool(ok.any())
        vals = dict(
            translation_rms_mm=_rms(d_det) if any_ok else nan3,
            translation_bias_mm=np.mean(d_det, axis=0) if any_ok else nan3,
            translation_sd_mm=np.std(d_det, axis=0, ddof=1) if ok.sum() > 1 else nan3,
            predicted_sd_mm=np.array([np.mean(sd_pred[f"t_{a}"][ok]) for a in _AXES])
            if any_ok else nan3,
        )
        bodies[name] = dict(
            status_counts=_status_counts(fit),
            frames_used=int(ok.sum()),
            frames_excluded=int((~ok).sum()),
            sigma_px_estimated=float(fit.sigma_px),
            **{k: {a: float(v[i]) for i, a in enumerate(_AXES)} for k, v in vals.items()},
        )
    summary = dict(
        num_frames=seq.num_frames,
        frames_used=int(used.sum()),
        frames_excluded=int((~used).sum()),
        fps=seq.fps,
        sigma_px=seq.sigma_px,
        rms_error={c: float(v) for c, v in zip(DOF_COLUMNS, rms)},
        bias={c: float(v) for c, v in zip(DOF_COLUMNS, bias)},
        bodies=bodies,
    )
    return summary, est, truth, used


def _format_report(summary, fits) -> str:
    lines = []
    n, used = summary["num_frames"], summary["frames_used"]
    if "tracked_fraction" in summary:
        lines.append(f"diffpose demo: simulated knee flexion cine, {n} frames at "
                     f"{summary['fps']:g} fps, {summary['photons_per_pixel']:g} photons/pixel, "
                     f"read from {os.path.basename(summary['paths']['dicom'])} and tracked in "
                     f"{summary['track_seconds']:.1f} s (including compilation)")
        for name in _ORDER:
            counts = ", ".join(f"{k} {v}" for k, v in summary["track_status"][name].items())
            lines.append(f"  {name}: {100 * summary['tracked_fraction'][name]:.1f}% of frames "
                         f"tracked ({counts}); centroid error vs truth "
                         f"{summary['centroid_rms_px'][name]:.3f} px RMS")
    else:
        lines.append(f"diffpose demo: simulated knee flexion, {n} frames at "
                     f"{summary['fps']:g} fps, centroid noise sigma = {summary['sigma_px']:g} px")
    lines.append(f"femur relative to tibia (Cardan xyz), {used} of {n} frames used "
                 f"({summary['frames_excluded']} excluded: a body's status is not OK)")
    lines.append(f"  {'DOF':<22}{'RMS error':>12}{'bias':>12}")
    for col, label in zip(DOF_COLUMNS, DOF_LABELS):
        unit = "deg" if col.endswith("_deg") else "mm"
        lines.append(f"  {label + ' (' + unit + ')':<22}{summary['rms_error'][col]:>12.4f}"
                     f"{summary['bias'][col]:>12.4f}")
    for name, b in summary["bodies"].items():
        lines.append("")
        lines.append(f"{name}: solver status")
        lines.extend("  " + s for s in fits[name].summary().splitlines())
        lines.append("  translation error (fit - truth, detector axes, mm) over "
                     f"{b['frames_used']} OK frames ({b['frames_excluded']} excluded):")
        lines.append(f"  {'axis':<14}{'RMS':>10}{'bias':>10}{'pred. SD':>10}")
        for ax, label in zip(_AXES, ("in-plane u", "in-plane v", "out-of-plane")):
            lines.append(f"  {label:<14}{b['translation_rms_mm'][ax]:>10.4f}"
                         f"{b['translation_bias_mm'][ax]:>10.4f}"
                         f"{b['predicted_sd_mm'][ax]:>10.4f}")
        lines.append(f"  out-of-plane: mean predicted SD {b['predicted_sd_mm']['out']:.4f} mm vs "
                     f"measured {b['translation_sd_mm']['out']:.4f} mm (SD), "
                     f"{b['translation_rms_mm']['out']:.4f} mm (RMS)")
    if "paths" in summary:
        lines.append("")
        for key in ("dicom", "calibration", "initial", "poses", "kinematics", "kinematics_png"):
            lines.append(f"wrote {summary['paths'][key]}")
        if summary["paths"]["overlays"]:
            lines.append(f"wrote {len(summary['paths']['overlays'])} detection overlays in "
                         f"{os.path.dirname(summary['paths']['overlays'][0])}")
    return "\n".join(lines)


def _centroid_rms(tr, cine) -> dict:
    """RMS distance (px) of the accepted centroids to the true bead centres, per body."""
    out = {}
    for name in tr.names:
        t = cine.truth[name]
        ok = t.visible & ~t.overlapped
        d = np.where(ok[..., None], tr.centroids_px[name] - t.centres_px, np.nan)
        out[name] = float(np.sqrt(np.nanmean(d**2)))
    return out


def run_demo(out_dir="diffpose_demo", *, cycles: float = 3, fps: float = 30.0, seed: int = 0,
             max_flexion_deg: float = 55.0, speed_deg_s: float = 60.0,
             photons_per_pixel: float = 4000.0, transfer_syntax: str = "rle",
             occlusion: bool = True, verbose: bool = True) -> dict:
    """Simulate a knee cine, write it to files, track both bones from the files, and report.

    The rendered frames use `ImagingParams.flat_panel(photons_per_pixel=...)` (12 bit,
    SID 1100 mm, 0.2 mm pixels, 1000 × 1000). `transfer_syntax` is that of the DICOM file
    (`diffpose.io.write_dicom`: "explicit", "rle", "jpeg-ls-lossless", "jpeg2000-lossless",
    ...). With `occlusion`, a steel ball hides one femur bead for about 4 frames.

    Writes in `out_dir`: `knee_cine.dcm`, `calibration.json`, `femur.csv`, `tibia.csv`,
    `initial.csv` (the inputs), and the outputs of `diffpose track`: `poses.csv`,
    `kinematics.csv` (time, the six estimated and true DOFs, valid flag, each bone's status),
    `kinematics.png`, `overlays/*.png`. Prints the report when `verbose`.

    Returns a summary dict: `num_frames`, `frames_used`, `frames_excluded`, `rms_error` and
    `bias` keyed by `DOF_COLUMNS` (degrees / mm), `bodies[name]` (status counts,
    `sigma_px_estimated`, `translation_rms_mm`, `translation_bias_mm`, `translation_sd_mm`,
    `predicted_sd_mm` keyed `u`, `v`, `out`), `tracked_fraction`, `centroid_rms_px`,
    `track_seconds`, the output `paths` (with `csv` and `png`) and the printed `report`.
    """
    import time

    from .calibrate import save_calibration
    from .io import write_body_csv, write_dicom, write_initial_csv
    from .pipeline import run_track
    from .simulate import ImagingParams, simulate_knee_cine

    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    seq = knee_flexion_sequence(fps=fps, cycles=cycles, max_flexion_deg=max_flexion_deg,
                                speed_deg_s=speed_deg_s, seed=seed)
    cine = simulate_knee_cine(seq, ImagingParams.flat_panel(photons_per_pixel=photons_per_pixel),
                              seed=seed, occlusion=occlusion)
    dcm = os.path.join(out_dir, "knee_cine.dcm")
    write_dicom(dcm, cine.frames, pixel_spacing_mm=cine.pixel_spacing_mm,
                frame_time_s=cine.frame_time_s, sid_mm=cine.sid_mm, sod_mm=cine.sod_mm,
                transfer_syntax=transfer_syntax)
    cal = os.path.join(out_dir, "calibration.json")
    save_calibration(cal, seq.geometry)
    body_paths = [write_body_csv(os.path.join(out_dir, f"{n}.csv"), seq.bodies[n])
                  for n in ("femur", "tibia")]
    # the user's clicks: each bead's centre in the first frame, to the nearest pixel
    clicks = {n: np.round(cine.truth[n].centres_px[0]) for n in ("femur", "tibia")}
    initial = write_initial_csv(os.path.join(out_dir, "initial.csv"), clicks)

    truth = _joint_dofs(seq.tibia_pose, seq.femur_pose)
    t0 = time.perf_counter()
    s = run_track(dcm, body_paths, cal, initial, out_dir, moving="femur", reference="tibia",
                  progress=False, truth_dofs=truth, columns=DOF_COLUMNS, labels=DOF_LABELS,
                  title="Femur relative to tibia from the simulated DICOM cine: estimate vs "
                  "truth")
    elapsed = time.perf_counter() - t0
    tr = s["track"]
    fits = {n: tr.fits[n] for n in _ORDER}
    summary, est, _, used = summarize(seq, fits)
    summary.update(
        tracked_fraction=s["tracked_fraction"], centroid_rms_px=_centroid_rms(tr, cine),
        track_seconds=elapsed, photons_per_pixel=photons_per_pixel,
        track_status={n: {st.name: int(np.sum(tr.status[n] == st)) for st in TrackStatus
                          if np.any(tr.status[n] == st)} for n in _ORDER},
    )
    paths = dict(s["paths"], dicom=dcm, calibration=cal, initial=initial)
    summary.update(paths=paths, csv=paths["kinematics"], png=paths["kinematics_png"])
    summary["report"] = _format_report(summary, fits)
    if verbose:
        print(summary["report"])
    return summary
