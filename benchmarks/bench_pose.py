"""Throughput, robustness and statistical efficiency: diffpose vs OpenCV solvePnP.

Scene: `--markers` beads uniform in a 50 mm cube about the body origin, uniformly random
orientations, translation x, y uniform in ±20 mm and z uniform in 700 ± 10 mm from the focus,
`from_sid(1000 mm, 0.2 mm, 1000×1000)`, isotropic Gaussian centroid noise `--sigma` px.

Methods, on the same frames:

- `diffpose.solve_sequence` (one batched call; the first call's wall time includes the
  compile, the timed calls reuse the compiled function); with `--optimistix` also with the
  optimistix final solve that traced calls use (`solver=default_solver()`);
- `cv2.solvePnP(flags=SOLVEPNP_SQPNP)` in a Python loop;
- `cv2.solvePnP(flags=SOLVEPNP_ITERATIVE)` in a Python loop.

With `from_sid` the camera frame of OpenCV equals diffpose's world frame (source at the
origin, z along the detector normal, u along x, v along y), so OpenCV's camera-from-object
`(rvec, tvec)` is diffpose's world-from-body pose.

A frame is *correct* when its rotation error is below 2° and its translation error below
5 mm. Efficiency per DOF is `sqrt(mean(err_k²) / mean(CRLB_kk))` over correct frames, the
CRLB evaluated at the true pose. Run `python benchmarks/bench_pose.py --help`.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import cv2  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from _scene import (  # noqa: E402
    DOF_DET,
    DOF_WORLD,
    bead_layout,
    camera_matrix,
    correct_mask,
    detector_block,
    efficiency,
    fmt_table,
    make_scene,
    pose_errors,
)

import diffpose as dp  # noqa: E402


def run_diffpose(scene, repeats, pass_sigma, solver=None):
    kw = dict(sigma_px=scene.sigma if pass_sigma else None, solver=solver)
    px = np.asarray(scene.pixels)
    t0 = time.perf_counter()
    fit = dp.solve_sequence(scene.body, jnp.asarray(px), scene.geometry, **kw)
    jax.block_until_ready(fit)
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fit = dp.solve_sequence(scene.body, jnp.asarray(px), scene.geometry, **kw)
        jax.block_until_ready(fit)
        times.append(time.perf_counter() - t0)
    q = np.asarray(fit.pose.quaternion_wxyz)
    t = np.asarray(fit.pose.translation_mm)
    return dict(q=q, t=t, first=first, times=times, failures=0, fit=fit)


def run_cv2(scene, flag, repeats):
    obj = np.ascontiguousarray(np.asarray(scene.body.markers_mm, np.float64))
    K = camera_matrix(scene.geometry)
    dist = np.zeros(5)
    px = np.ascontiguousarray(scene.pixels, np.float64)
    T = px.shape[0]
    times = []
    for _ in range(max(repeats, 1)):
        rv = np.full((T, 3), np.nan)
        tv = np.full((T, 3), np.nan)
        failures = 0
        t0 = time.perf_counter()
        for i in range(T):
            try:
                ok, r, tt = cv2.solvePnP(obj, px[i], K, dist, flags=flag)
                if ok:
                    rv[i] = r.ravel()
                    tv[i] = tt.ravel()
                else:
                    failures += 1
            except cv2.error:
                failures += 1
        times.append(time.perf_counter() - t0)
    pose = dp.Pose.from_rotvec(rv, tv)
    return dict(q=np.asarray(pose.quaternion_wxyz), t=np.asarray(pose.translation_mm),
                first=None, times=times, failures=failures)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--markers", type=int, default=8)
    ap.add_argument("--sigma", type=float, default=0.1, help="centroid noise SD, px")
    ap.add_argument("--seed", type=int, default=0, help="seed of the scene (layout: seed, "
                    "poses and noise: seed+1)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="timed repetitions per method (best is reported)")
    ap.add_argument("--estimate-sigma", action="store_true",
                    help="let diffpose estimate sigma instead of passing the true one")
    ap.add_argument("--optimistix", action="store_true",
                    help="also time the optimistix final solve (what traced calls use) as a "
                    "baseline in the same run")
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args(argv)

    markers = bead_layout(args.markers, 50.0, args.seed)
    scene = make_scene(markers, args.frames, args.sigma, seed=args.seed + 1, scene="bench")
    bound = np.asarray(dp.crlb(scene.body, scene.true_pose, scene.geometry, args.sigma))

    results = {
        "diffpose": run_diffpose(scene, args.repeats, not args.estimate_sigma),
    }
    if args.optimistix:
        from diffpose.estimate import default_solver

        results["diffpose, optimistix solve"] = run_diffpose(
            scene, args.repeats, not args.estimate_sigma, solver=default_solver())
    results |= {
        "cv2 SQPNP": run_cv2(scene, cv2.SOLVEPNP_SQPNP, args.repeats),
        "cv2 ITERATIVE": run_cv2(scene, cv2.SOLVEPNP_ITERATIVE, args.repeats),
    }

    T = args.frames
    fps = {k: T / min(r["times"]) for k, r in results.items()}
    summary_rows, eff_rows, rmse_rows = [], [], []
    for name, r in results.items():
        err, rot_deg, trans_mm = pose_errors(scene.true_pose, r["q"], r["t"])
        good = correct_mask(rot_deg, trans_mm)
        r["err"], r["good"] = err, good
        ratio = fps["diffpose"] / fps[name]
        summary_rows.append([
            name, f"{fps[name]:,.0f}", f"{min(r['times']):.3f}", f"{ratio:.2f}",
            f"{100 * good.mean():.3f}", f"{T - good.sum()}", f"{r['failures']}",
        ])
        e = efficiency(err, bound, good, scene.geometry)
        eff_rows.append([name, "world"] + [f"{x:.4f} ± {s:.4f}" for x, s in
                                           zip(e["world"], e["world_se"])])
        eff_rows.append([name, "detector"] + [f"{x:.4f} ± {s:.4f}" for x, s in
                                              zip(e["det"], e["det_se"])])
        rd = e["rmse_det"]
        rmse_rows.append([name] + [f"{np.degrees(x):.4f}" for x in rd[:3]]
                         + [f"{x:.4f}" for x in rd[3:]] + [f"{rd[5] / np.mean(rd[3:5]):.1f}"])
    big = detector_block(scene.geometry)
    cd = np.sqrt(np.mean(np.diagonal(np.einsum("ij,tjk,lk->til", big, bound, big), axis1=1,
                                     axis2=2), axis=0))
    rmse_rows.append(["sqrt(mean CRLB)"] + [f"{np.degrees(x):.4f}" for x in cd[:3]]
                     + [f"{x:.4f}" for x in cd[3:]] + [f"{cd[5] / np.mean(cd[3:5]):.1f}"])
    both = results["diffpose"]["good"] & results["cv2 ITERATIVE"]["good"]
    diff = np.abs(results["diffpose"]["err"][both] - results["cv2 ITERATIVE"]["err"][both])

    d = results["diffpose"]
    fit = d["fit"]
    status = np.asarray(fit.status)
    steps = np.asarray(fit.num_steps)
    steady = min(d["times"])
    dp_rows = [
        ["first call (compile + run), s", f"{d['first']:.2f}"],
        ["steady call, s", f"{steady:.3f}"],
        ["compile estimate (first - steady), s", f"{d['first'] - steady:.2f}"],
        ["status OK, %", f"{100 * np.mean(status == dp.Status.OK):.3f}"],
        ["status counts", ", ".join(f"{s.name}={int(np.sum(status == s))}" for s in dp.Status
                                    if np.sum(status == s))],
        ["num_steps max / mean", f"{steps.max()} / {steps.mean():.2f}"],
        ["sigma_px used", f"{float(fit.sigma_px):.4g}"],
        ["max abs diff vs cv2 ITERATIVE (both correct): rot deg / mm",
         f"{np.degrees(diff[:, :3].max()):.2e} / {diff[:, 3:].max():.2e}"],
    ]

    md = args.markdown
    print(f"# bench_pose: {T} frames, {args.markers} markers, sigma {args.sigma} px, seed "
          f"{args.seed}, repeats {args.repeats}")
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPU(s), "
          f"jax {jax.__version__} ({jax.devices()[0].platform}), opencv {cv2.__version__}, "
          f"diffpose {dp.__version__}\n")
    print(fmt_table(["method", "frames/s", "best time s", "diffpose speed-up", "correct %",
                     "wrong/failed frames", "cv2 exceptions / not ok"], summary_rows, md))
    print()
    print("Efficiency sqrt(mean err^2 / mean CRLB) over correct frames (± standard error):")
    print(fmt_table(["method", "axes"] + [f"{a}/{b}" for a, b in zip(DOF_WORLD, DOF_DET)],
                    eff_rows, md))
    print()
    print("RMSE over correct frames, detector axes (rotation deg, translation mm):")
    print(fmt_table(["method"] + list(DOF_DET) + ["t_out / t_in"], rmse_rows, md))
    print()
    print("diffpose details:")
    print(fmt_table(["quantity", "value"], dp_rows, md))



if __name__ == "__main__":
    main()
