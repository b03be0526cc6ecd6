"""End-to-end tracking throughput: 2 bodies × 8 beads on 1000 × 1000 frames (targets after
compilation on this 2-core CPU: issue 4 ≥ 200 frames/s, issue 13 ≥ 500).

Measured in one process, after a warm-up call that compiles everything:

- `track`: the library's loop (`diffpose.track`, final `solve_sequence` included);
- `track, no final solve`: the loop alone (prediction, detection, per-frame registration and
  failure tests);
- baseline `public-API loop`: the same loop written with the public per-frame calls a user
  would write first: `detect_markers` around the previous projection and `solve_pose` per
  body per frame (one compiled call each, with all its checks), no batching of bodies;
- `detection only`: `detect_markers` for both bodies at the true positions.

Frames are in memory (decoding is measured by `benchmarks/bench_io.py`). Prints frames/s and
ratios to the baseline; `--markdown` prints a table for docs/benchmarks.md.

    python benchmarks/bench_track.py [--frames 300] [--repeats 3] [--markdown]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import diffpose as dp
from diffpose.simulate import ImagingParams, simulate_knee_cine


def public_api_loop(frames, seq, clicks):
    """Baseline: per frame and body, detect around the last pose's projection, solve_pose."""
    g = seq.geometry
    poses = {}
    for name, body in seq.bodies.items():
        d = dp.detect_markers(frames[0], clicks[name], 3.7)
        poses[name] = dp.solve_pose(body, d.centroids_px, g).pose
    out = {name: [] for name in seq.bodies}
    for f in range(frames.shape[0]):
        for name, body in seq.bodies.items():
            pred = np.asarray(dp.project(g, poses[name].apply(body.markers_mm)))
            d = dp.detect_markers(frames[f], pred, 3.7)
            fit = dp.solve_pose(body, d.centroids_px, g, init=poses[name])
            if bool(fit.ok):
                poses[name] = fit.pose
            out[name].append(np.asarray(fit.pose.translation_mm))
    return out


def best_of(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args(argv)

    fps = 30.0
    cycles = args.frames / (fps * 56 / 30) if args.frames else 1
    seq = dp.simulate.knee_flexion_sequence(fps=fps, cycles=max(cycles, 0.1), seed=0)
    cine = simulate_knee_cine(seq, ImagingParams.flat_panel(), seed=0)
    frames = cine.frames[: args.frames]
    num = frames.shape[0]
    clicks = {n: np.round(cine.truth[n].centres_px[0]) for n in ("femur", "tibia")}
    bodies = seq.bodies

    # warm-up: compile every shape once
    t0 = time.perf_counter()
    dp.track(frames, bodies, seq.geometry, clicks, fps=fps)
    first = time.perf_counter() - t0
    public_api_loop(frames[:3], seq, clicks)

    t_track = best_of(lambda: dp.track(frames, bodies, seq.geometry, clicks, fps=fps),
                      args.repeats)
    p = dp.TrackingParams(final_solve=False)
    t_loop = best_of(lambda: dp.track(frames, bodies, seq.geometry, clicks, fps=fps, params=p),
                     args.repeats)
    t_base = best_of(lambda: public_api_loop(frames, seq, clicks), max(1, args.repeats - 1))

    def detect_all():
        for f in range(num):
            for n in ("femur", "tibia"):
                t = cine.truth[n]
                dp.detect_markers(frames[f], t.centres_px[f], t.radius_px[f])

    t_det = best_of(detect_all, args.repeats)
    tr = dp.track(frames, bodies, seq.geometry, clicks, fps=fps)
    tracked = min(float(np.mean(tr.tracked(n))) for n in tr.names)

    rows = [
        ("track (library loop + final solve_sequence)", t_track),
        ("track, no final solve", t_loop),
        ("baseline: public-API loop (detect_markers + solve_pose per body)", t_base),
        ("detection only (2 × 8 beads, true positions)", t_det),
    ]
    if args.markdown:
        print(f"{num} frames, 1000 × 1000, 2 bodies × 8 beads; first call (compile + run) "
              f"{first:.1f} s; tracked {100 * tracked:.2f} %\n")
        print("| what | frames/s | ms/frame | vs baseline |")
        print("|---|---:|---:|---:|")
        for name, t in rows:
            print(f"| {name} | {num / t:.0f} | {1e3 * t / num:.2f} | {t_base / t:.2f}× |")
    else:
        print(f"{num} frames 1000x1000, 2 bodies x 8 beads; first call {first:.1f} s; "
              f"tracked {100 * tracked:.2f} %")
        for name, t in rows:
            print(f"  {name:<66} {num / t:8.0f} frames/s  {1e3 * t / num:7.2f} ms/frame  "
                  f"{t_base / t:5.2f}x baseline")


if __name__ == "__main__":
    main()
