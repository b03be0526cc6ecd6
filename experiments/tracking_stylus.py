"""Thesis §2.2.6 in simulation: the stylus localising targets on the static skull phantom,
tracked from a low-dose (0.1 mAs, 8-bit) 15 fps flat-panel cine.

Reports, per body, the failure rate (frames the loop could not track, the thesis' "tracking
failure") and the recovery statuses, and the RMS error of the stylus tip (the tracked pose
applied to the tip offset, against the true tip) per world axis (x, y in plane, z along the
beam), next to the thesis' 4 % failure rate and 2.1 mm RMS tip error (measured there against
an optical tracker, which adds its own error).

    python experiments/tracking_stylus.py [--seeds 3] [--targets 5] [--markdown]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

import diffpose as dp
from diffpose.simulate import ImagingParams, simulate_stylus_cine, stylus_sequence


def run(seed: int, targets: int, dose: float, median_px: int):
    seq = stylus_sequence(fps=15.0, num_targets=targets, seed=seed)
    params = ImagingParams.fluoroscopy()
    params = dataclasses.replace(params, photons_per_pixel=params.photons_per_pixel * dose)
    cine = simulate_stylus_cine(seq, params, seed=seed)
    bodies = {"stylus": seq.stylus.body, "skull": seq.skull}
    clicks = {n: np.round(cine.truth[n].centres_px[0]) for n in bodies}
    t0 = time.perf_counter()
    tp = dp.TrackingParams(detection=dp.DetectionParams(median_px=median_px))
    try:
        tr = dp.track(cine.frames, bodies, seq.geometry, clicks, times_s=cine.times_s,
                      params=tp)
    except ValueError as err:  # the first frame itself cannot be registered
        return dict(frames=cine.num_frames, err=np.zeros((0, 3)), status=str(err),
                    fail={n: 1.0 for n in bodies}, seconds=0.0, sd_out=np.nan)
    elapsed = time.perf_counter() - t0
    tip = seq.stylus.tip_world(tr.poses["stylus"])
    ok = tr.tracked("stylus") & np.all(np.isfinite(tip), axis=1)
    err = tip[ok] - seq.tip_world_mm[ok]
    status = {n: {s.name: int(np.sum(tr.status[n] == s)) for s in dp.TrackStatus
                  if np.any(tr.status[n] == s)} for n in bodies}
    fail = {n: float(np.mean(~tr.tracked(n))) for n in bodies}
    return dict(frames=cine.num_frames, err=err, fail=fail, status=status, seconds=elapsed,
                sd_out=float(np.nanmean(tr.fits["stylus"].std_detector(seq.geometry)["t_out"])))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--targets", type=int, default=5)
    ap.add_argument("--dose", type=float, default=1.0,
                    help="multiple of the 0.1 mAs preset's photon count (default 1)")
    ap.add_argument("--median", type=int, default=3, choices=(0, 3, 5),
                    help="DetectionParams.median_px (default 3: low-dose impulse noise)")
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args(argv)
    runs = [run(s, args.targets, args.dose, args.median) for s in range(args.seeds)]
    err = np.concatenate([r["err"] for r in runs])
    frames = sum(r["frames"] for r in runs)
    fail = {n: np.mean([r["fail"][n] for r in runs]) for n in ("stylus", "skull")}
    rms = np.sqrt(np.mean(err**2, axis=0)) if len(err) else np.full(3, np.nan)
    total = float(np.sqrt(np.mean(np.sum(err**2, axis=1)))) if len(err) else float("nan")
    if args.markdown:
        print(f"{args.seeds} seeds × {args.targets} targets, {frames} frames at 15 fps "
              f"({0.1 * args.dose:g} mAs equivalent, 8 bit, median prefilter "
              f"{args.median or 'off'})\n")
        print("| quantity | diffpose (simulation) | thesis §2.3.2–2.3.3 |")
        print("|---|---:|---:|")
        print(f"| stylus failure rate | {100 * fail['stylus']:.1f} % | ≈ 4 % |")
        print(f"| skull failure rate | {100 * fail['skull']:.1f} % | 0 % |")
        print(f"| tip RMS error x / y (in plane), mm | {rms[0]:.3f} / {rms[1]:.3f} | — |")
        print(f"| tip RMS error z (out of plane), mm | {rms[2]:.3f} | — |")
        print(f"| tip RMS error (3D), mm | {total:.3f} | 2.1 (vs optical tracker) |")
        print(f"| stylus out-of-plane SD predicted (mean), mm | "
              f"{np.mean([r['sd_out'] for r in runs]):.3f} | — |")
    else:
        print(f"{frames} frames; failure rate stylus {100 * fail['stylus']:.2f} %, skull "
              f"{100 * fail['skull']:.2f} %")
        print(f"tip RMS error (mm): x {rms[0]:.3f}, y {rms[1]:.3f}, z (out of plane) "
              f"{rms[2]:.3f}, 3D {total:.3f}")
        for i, r in enumerate(runs):
            print(f"  seed {i}: {r['frames']} frames, {r['seconds']:.1f} s, {r['status']}")


if __name__ == "__main__":
    main()
