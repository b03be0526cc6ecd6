"""`solve_smoothed` on the motion library: real-trial-like motions, per-frame solves and
Butterworth filtering side by side (issue 10).

Cases: `dp.simulate.motion_library()` — chewing (3 Hz, abrupt reversals, ~90 mm/s, several mm
of out-of-plane sway), knee flexion, an impact (velocity to zero in 2 ms) and a near-static
body, each at 30, 250 and 1000 frames/s, 4/6/8 beads, body origins 0/66/200 mm from the beads.
Noise: `dp.simulate.noisy_pixels` — white centroid noise `--sigma` px plus a slowly drifting
per-bead offset (`--drift` px SD, 0.5 s correlation time).

Methods (errors of the user's body origin and rotation, on the detector axes):
- `per-frame`: `dp.solve_sequence` (noise level estimated);
- `smoothed`: `dp.solve_smoothed(..., times_s=case.times_s, init=per_frame)`, defaults;
- `BW auto`: a 2nd-order Butterworth run forwards and backwards (`scipy.signal.filtfilt`, 4th
  order zero-phase) at a cut-off picked per DOF by Winter's residual analysis, as XMALab users
  filter their exports.

Printed per case (pooled over its trials: at least `--seeds`, and enough for `--frames`
frames; each trial a new motion of the case's kind and new noise): per-frame RMSE / method
RMSE for in-plane translation (u, v), out-of-plane translation and the three rotations
(> 1 = better than per-frame), and the coverage of the smoothed covariance's 95% intervals
(each DOF) with its largest standard error (from the spread over trials).
Targets: in-plane and rotation ratios >= 1.00 on every case, out-of-plane >= 1.5 on chewing
and >= 3 on the knee, coverage in [0.93, 0.97].

Run: `python experiments/smoothing_motion_library.py [--seeds 4] [--frames 8000]
[--min-trials 16] [--sigma 0.15]`.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy import signal

import diffpose as dp

DOFS = ("rot_u", "rot_v", "rot_out", "t_u", "t_v", "t_out")


def detector_errors(truth: dp.Pose, est: dp.Pose, geometry) -> np.ndarray:
    """`(T, 6)` errors (rot on detector axes in rad, translation in mm) in `PoseFit` tangent."""
    e = np.asarray(truth.local(est))
    f = np.asarray(geometry.detector_frame())
    return np.concatenate([e[:, :3] @ f.T, e[:, 3:] @ f.T], axis=1)


def _winter_cutoff(x, fs):
    """Winter's residual analysis: the cut-off where the residual of the filtered series meets
    the line fitted to its high-frequency (noise) tail."""
    grid = np.linspace(0.5, 0.45 * fs, 60)
    res = []
    for fc in grid:
        b, a = signal.butter(2, fc / (fs / 2))
        res.append(np.sqrt(np.mean((x - signal.filtfilt(b, a, x)) ** 2)))
    res = np.asarray(res)
    tail = grid >= 0.25 * fs
    slope, icpt = np.polyfit(grid[tail], res[tail], 1)
    below = np.flatnonzero(res <= icpt)
    return grid[below[0]] if below.size else grid[-1]


def butterworth_auto(fit: dp.PoseFit, fs: float) -> dp.Pose:
    """Per-DOF Butterworth (4th order zero-phase) of per-frame poses at Winter's cut-off."""
    pose = fit.pose
    ref = pose[0]
    local = np.asarray(ref.local(pose))  # rotation vector of R_t R_0^T and translation
    out = np.empty_like(local)
    for d in range(6):
        x = local[:, d]
        fc = _winter_cutoff(x, fs)
        b, a = signal.butter(2, fc / (fs / 2))
        out[:, d] = signal.filtfilt(b, a, x)
    return ref.retract(out)


def run_case(case, sigma, drift, seeds, duration):
    """`seeds` trials of the case's kind, frame rate, bead count and origin offset: each trial
    a new motion (bead layout, origin direction, phases: `motion_case(seed=...)`) and new
    noise, so that coverage is averaged over trajectories, not over frames of one."""
    err = {"per-frame": [], "smoothed": [], "BW auto": []}
    inside = []
    for s in range(seeds):
        trial = dp.simulate.motion_case(case.kind, fps=case.fps, duration_s=duration,
                                        num_beads=case.body.num_markers,
                                        origin_offset_mm=case.origin_offset_mm, seed=100 + s)
        px = dp.simulate.noisy_pixels(trial, sigma, drift_px=drift, seed=1000 + s)
        per = dp.solve_sequence(trial.body, px, trial.geometry)
        sm = dp.solve_smoothed(trial.body, px, trial.geometry, times_s=trial.times_s, init=per)
        ok = np.asarray(per.ok) & np.asarray(sm.ok)
        bw = butterworth_auto(per, trial.fps)
        for name, pose in (("per-frame", per.pose), ("smoothed", sm.pose), ("BW auto", bw)):
            err[name].append(detector_errors(trial.poses, pose, trial.geometry)[ok])
        sd = np.sqrt(np.diagonal(np.asarray(sm.covariance_detector(trial.geometry)), axis1=1,
                                 axis2=2))[ok]
        inside.append(np.abs(err["smoothed"][-1]) <= 1.959964 * sd)
    rmse = {k: np.sqrt(np.mean(np.concatenate(v) ** 2, axis=0)) for k, v in err.items()}
    cover = np.concatenate(inside).mean(axis=0)
    # standard error from the spread of the per-trial coverages (frames of one trial are
    # correlated: they are not independent samples)
    per_trial = np.array([x.mean(axis=0) for x in inside])
    se = per_trial.std(axis=0, ddof=1) / np.sqrt(len(inside)) if seeds > 1 else np.full(6, np.nan)
    return rmse, cover, se


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=4,
                    help="trials per case at least (each a new motion and noise)")
    ap.add_argument("--frames", type=int, default=8000,
                    help="and at least this many frames per case (short cases get more trials)")
    ap.add_argument("--min-trials", type=int, default=16,
                    help="and at least this many trials per case: one trial of a long case "
                         "has few independent stretches (the drift and the smoother's "
                         "errors are correlated over hundreds of frames), so its coverage is "
                         "far from 0.95 either way and 4 trials cannot estimate it")
    ap.add_argument("--sigma", type=float, default=0.15)
    ap.add_argument("--drift", type=float, default=0.02)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--kinds", nargs="*", default=list(dp.simulate.MOTION_KINDS))
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args(argv)
    cases = [c for c in dp.simulate.motion_library(duration_s=args.duration)
             if c.kind in args.kinds]
    head = ("| case | frames | per-frame/smoothed in-plane u, v | out-of-plane | rot u, v, out "
            "| BW auto: in-plane | out-of-plane | rot | coverage rot u, v, out; t u, v, out "
            "| coverage SE (max) | trials |")
    print(f"sigma {args.sigma} px, drift {args.drift} px, {args.seeds} seeds")
    print(head)
    print("|" + "---|" * 11)
    worst = {"in-plane": np.inf, "rot": np.inf}
    t0 = time.perf_counter()
    cov_all, se_all = [], []
    for case in cases:
        seeds = max(args.seeds, args.min_trials, int(np.ceil(args.frames / case.num_frames)))
        rmse, cover, se = run_case(case, args.sigma, args.drift, seeds, args.duration)
        r = rmse["per-frame"] / rmse["smoothed"]
        b = rmse["per-frame"] / rmse["BW auto"]
        worst["in-plane"] = min(worst["in-plane"], r[3], r[4])
        worst["rot"] = min(worst["rot"], *r[:3])
        print(f"| {case.name} | {case.num_frames} | {r[3]:.2f}, {r[4]:.2f} | {r[5]:.2f} | "
              f"{r[0]:.2f}, {r[1]:.2f}, {r[2]:.2f} | {min(b[3], b[4]):.2f} | {b[5]:.2f} | "
              f"{min(b[:3]):.2f} | {', '.join(f'{c:.2f}' for c in cover)} | "
              f"{np.nanmax(se):.3f} | {seeds} |", flush=True)
        cov_all.append(cover)
        se_all.append(se)
    cov_all, se_all = np.asarray(cov_all), np.asarray(se_all)
    inside = np.mean((cov_all >= 0.93) & (cov_all <= 0.97))
    # consistent with the band: within 2 SE of it
    near = np.mean((cov_all + 2 * se_all >= 0.93) & (cov_all - 2 * se_all <= 0.97))
    print(f"\nworst in-plane ratio {worst['in-plane']:.3f}, worst rotation ratio "
          f"{worst['rot']:.3f}; coverage: {100 * inside:.0f}% of DOF x case cells in "
          f"[0.93, 0.97] ({100 * near:.0f}% within 2 SE of it), "
          f"{100 * np.mean(cov_all < 0.93):.0f}% below, range "
          f"{cov_all.min():.3f}-{cov_all.max():.3f}; {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
