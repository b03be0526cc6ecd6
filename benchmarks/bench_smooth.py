"""Wall time of `diffpose.solve_smoothed` (automatic strength) vs sequence length.

Scene: `dp.simulate.knee_flexion_sequence` (30 fps, 0-55-0° flexion at 60°/s mean, the
thesis' dynamic knee protocol) stretched to `--frames` frames by the number of cycles; the
femur with its first `--beads` beads (`body.subset(range(k))`), Gaussian centroid noise
`--sigma` px. For each length:

- `fit0 = dp.solve_sequence(body, pixels, geometry)` (per-frame, noise level estimated),
  computed outside the smoothed timing; its own time (best of `--repeats` after a compile
  call) is printed for reference, per call and per frame;
- `dp.solve_smoothed(body, pixels, geometry, times_s=..., init=fit0)` (automatic strength,
  `smoothing=None`): the first call (compile + run) is timed separately, then the best of
  `--repeats` calls; `jax.block_until_ready` on the whole `PoseFit` every time;
- for reference, the same with the strength fixed (`smoothing=q`): (i) to the one the
  automatic call chose (the joint Gauss-Newton solve without the strength search), and (ii)
  to the automatic strength of the *first* (shortest) length, the same q for every length,
  which separates the solver's scaling from that of the strength selection;
- the automatic call again after moving the world origin to the body's mean per-frame
  position (geometry translated by `-c`; physically the same problem), the work-around for
  the translation dependence of the automatic strength (docs/smoothing_results.md).

The machine's load average is printed before and after (other jobs skew the timings).

Targets (issue 10): best time at 10,000 frames <= 1 s in the default mode; time(10k) / time(1k)
<= 12 (O(T) scaling).
Run `python benchmarks/bench_smooth.py --help`.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import numpy as np

import diffpose as dp

FRAMES_PER_CYCLE = 55  # 2 * 55° / (60°/s) * 30 fps


SMOOTH_KW = {}  # set from --prior-huber


def timed(fn, repeats):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return out, first, times


def run(frames, beads, sigma, seed, repeats, q_ref=None):
    cycles = (frames - 1) / FRAMES_PER_CYCLE
    seq = dp.simulate.knee_flexion_sequence(sigma_px=sigma, seed=seed, cycles=cycles)
    assert seq.num_frames == frames, (seq.num_frames, frames)
    body = seq.femur.subset(range(beads))
    px = np.asarray(seq.femur_px[:, :beads])
    g = seq.geometry
    fit0, seq_first, seq_times = timed(lambda: dp.solve_sequence(body, px, g), repeats)
    fit, sm_first, sm_times = timed(
        lambda: dp.solve_smoothed(body, px, g, times_s=seq.times_s, init=fit0, **SMOOTH_KW),
        repeats)
    q = np.asarray(fit.smoothing)
    _, fx_first, fx_times = timed(
        lambda: dp.solve_smoothed(body, px, g, times_s=seq.times_s, init=fit0, smoothing=q,
                                  **SMOOTH_KW),
        repeats)
    q_ref = q if q_ref is None else q_ref
    fit_ref, _, ref_times = timed(
        lambda: dp.solve_smoothed(body, px, g, times_s=seq.times_s, init=fit0, smoothing=q_ref,
                                 **SMOOTH_KW),
        repeats)
    c = np.nanmean(np.asarray(fit0.pose.translation_mm), 0)
    gc = dp.XrayGeometry(g.source_mm - c, g.detector_origin_mm - c, g.detector_u, g.detector_v,
                         g.pixel_spacing_mm, g.shape)
    fit0c = dp.solve_sequence(body, px, gc)
    fitc, _, c_times = timed(
        lambda: dp.solve_smoothed(body, px, gc, times_s=seq.times_s, init=fit0c, **SMOOTH_KW),
        repeats)
    truth = seq.femur_pose

    def rmse(pose, shift=0.0):
        e = np.asarray(truth.local(dp.Pose(pose.quaternion_wxyz, pose.translation_mm + shift)))
        e = np.concatenate([e[:, :3] * 180 / np.pi, e[:, 3:]], -1)
        return np.sqrt(np.mean(e**2, 0))

    return dict(c_best=min(c_times), c_steps=int(np.asarray(fitc.num_steps)[0]),
                c_converged=bool(np.all(np.asarray(fitc.converged))),
                rmse_pf=rmse(fit0.pose), rmse_sm=rmse(fit.pose), rmse_c=rmse(fitc.pose, c),
                ref_best=min(ref_times), ref_steps=int(np.asarray(fit_ref.num_steps)[0]),
                ref_converged=bool(np.all(np.asarray(fit_ref.converged))),
                frames=frames, seq_first=seq_first, seq_best=min(seq_times),
                sm_first=sm_first, sm_best=min(sm_times), sm_times=sm_times,
                fx_first=fx_first, fx_best=min(fx_times),
                steps=int(np.asarray(fit.num_steps)[0]),
                converged=bool(np.all(np.asarray(fit.converged))),
                statuses=fit.summary().splitlines()[1:], smoothing=q)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--beads", type=int, default=6)
    ap.add_argument("--sigma", type=float, default=0.15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--markdown", action="store_true", help="print a markdown table")
    ap.add_argument("--prior-huber", default="auto",
                    help="solve_smoothed prior_huber: auto (default), none (one Gaussian pass) "
                    "or a number")
    args = ap.parse_args(argv)
    if args.prior_huber != "auto":
        SMOOTH_KW["prior_huber"] = None if args.prior_huber == "none" else float(args.prior_huber)

    print(f"# bench_smooth: {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, jax {jax.__version__} ({jax.default_backend()}), "
          f"diffpose {dp.__version__}")
    print(f"# femur, {args.beads} beads, sigma {args.sigma} px, seed {args.seed}, "
          f"best of {args.repeats} after a compile call")
    print(f"# load average before: {os.getloadavg()}")
    rows = [run(args.frames[0], args.beads, args.sigma, args.seed, args.repeats)]
    for f in args.frames[1:]:
        rows.append(run(f, args.beads, args.sigma, args.seed, args.repeats,
                        q_ref=rows[0]["smoothing"]))
    print(f"# load average after: {os.getloadavg()}")
    hdr = ["frames", "solve_smoothed best s", "all timed s", "first call s (compile+run)",
           "same q fixed best s", "GN steps", "converged",
           f"q of {args.frames[0]:,} fixed best s", "its GN steps / converged",
           "origin@body best s", "its GN steps / converged", "solve_sequence best s",
           "solve_sequence µs/frame", "solve_sequence first call s"]
    lines = []
    if args.markdown:
        lines.append("| " + " | ".join(hdr) + " |")
        lines.append("|" + "---|" * len(hdr))
    for r in rows:
        vals = [f"{r['frames']:,}", f"{r['sm_best']:.3f}",
                " / ".join(f"{t:.3f}" for t in r["sm_times"]), f"{r['sm_first']:.1f}",
                f"{r['fx_best']:.3f}", str(r["steps"]), str(r["converged"]),
                f"{r['ref_best']:.3f}", f"{r['ref_steps']} / {r['ref_converged']}",
                f"{r['c_best']:.3f}", f"{r['c_steps']} / {r['c_converged']}",
                f"{r['seq_best']:.3f}", f"{1e6 * r['seq_best'] / r['frames']:.1f}",
                f"{r['seq_first']:.1f}"]
        if args.markdown:
            lines.append("| " + " | ".join(vals) + " |")
        else:
            lines.append(", ".join(f"{h}={v}" for h, v in zip(hdr, vals)))
    print("\n".join(lines))
    for r in rows:
        print(f"# {r['frames']} frames: smoothing q = "
              + ", ".join(f"{v:.3g}" for v in r["smoothing"]) + "; "
              + "; ".join(s.strip() for s in r["statuses"]))
    print("# RMSE vs truth (world axes = detector axes here; rot °, t mm): "
          "rot_x rot_y rot_z t_x t_y t_z")
    for r in rows:
        for name, key in (("per-frame", "rmse_pf"), ("smoothed", "rmse_sm"),
                          ("smoothed, origin@body", "rmse_c")):
            print(f"#   {r['frames']:>6} {name:<22} " + " ".join(f"{v:.4f}" for v in r[key]))
    by = {r["frames"]: r for r in rows}
    if 1000 in by and 10000 in by:
        t1, t10 = by[1000]["sm_best"], by[10000]["sm_best"]
        f1, f10 = by[1000]["fx_best"], by[10000]["fx_best"]
        print(f"time(10k) = {t10:.3f} s (target <= 1 s: {'met' if t10 <= 1 else 'MISSED'})")
        print(f"time(1k)  = {t1:.3f} s")
        print(f"ratio     = {t10 / t1:.1f} (target <= 12: "
              f"{'met' if t10 / t1 <= 12 else 'MISSED'}); same q fixed: {f10 / f1:.1f}; "
              f"q of {args.frames[0]:,} fixed: {by[10000]['ref_best'] / by[1000]['ref_best']:.1f}"
              f" ({by[10000]['ref_best']:.3f} s at 10k)")
        print(f"compile (first call - best): 1k {by[1000]['sm_first'] - t1:.1f} s, "
              f"10k {by[10000]['sm_first'] - t10:.1f} s")
        print(f"origin@body (work-around): 10k {by[10000]['c_best']:.3f} s, ratio "
              f"{by[10000]['c_best'] / by[1000]['c_best']:.1f}")
        print(f"num_steps: 1k {by[1000]['steps']}, 10k {by[10000]['steps']}")
        print(f"solve_sequence per frame: 1k {1e6 * by[1000]['seq_best'] / 1000:.1f} µs, "
              f"10k {1e6 * by[10000]['seq_best'] / 10000:.1f} µs")


if __name__ == "__main__":
    main()
