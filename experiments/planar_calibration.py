"""Planar multi-view calibration on simulated chessboards, against the truth and OpenCV.

    python experiments/planar_calibration.py            # full run (several minutes on 2 cores)
    python experiments/planar_calibration.py --trials 20 --mc 100   # quicker

1. Accuracy: for each camera (640×480 and 1280×960) and centroid noise level (0.2, 0.3,
   0.5 px), `--trials` independent data sets of 15 views of a 9×6 chessboard (tilts 10–45°,
   the board kept inside the image), Brown–Conrady k1 = -0.2, k2 = 0.05 (k3 fixed at 0, p1, p2
   free): `refine_calibration(None, ...)` (Zhang start) and `cv2.calibrateCamera` (flag
   CALIB_FIX_K3) on the same data. Prints the mean |error| against the truth, the fraction of
   data sets within the targets (focal 0.5 %, principal point 2 px, k1 0.01) and the largest
   difference between the two programs.
2. Covariance: `--mc` noise draws on one fixed set of views (640×480, 0.3 px); ratio of the
   reported standard error (σ̂ from the residuals) to the spread of the estimates.
3. Timing: one warm `refine_calibration` against one `cv2.calibrateCamera` on the same data
   (ratio), and `undistort_image` on a 1000×1000 frame against a bare `cv2.remap` with the same
   maps (ratio), measured in this process.
4. Intensifier: a 21×21 bead grid (10 mm) with pincushion + S-distortion, 0.05 px noise:
   residual distortion before and after correction.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from diffpose import BrownConrady, IntensifierDistortion, refine_calibration
from diffpose.calibrate import fit_intensifier_distortion, undistort_image, undistortion_maps

CAMERAS = {
    "640x480": (np.array([[800.0, 0, 322.0], [0, 805.0, 236.0], [0, 0, 1]]), (480, 640)),
    "1280x960": (np.array([[1600.0, 0, 644.0], [0, 1610.0, 472.0], [0, 0, 1]]), (960, 1280)),
}
DIST = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])  # OpenCV order k1, k2, p1, p2, k3
NAMES = ("focal_u_px", "focal_v_px", "principal_point_u_px", "principal_point_v_px", "k1", "k2")


def board(nx=9, ny=6, square_mm=25.0):
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny)), -1).reshape(-1, 2) * square_mm
    return np.column_stack([g, np.zeros(len(g))])


def views(obj, k, shape, n_views, rng):
    """Camera-from-target rotation vectors and translations, board inside the image."""
    scale = k[0, 0] / 800.0
    centre = obj.mean(axis=0)
    out = []
    while len(out) < n_views:
        axis = rng.normal(size=3)
        axis[2] *= 0.3
        rvec = axis / np.linalg.norm(axis) * np.radians(rng.uniform(10, 45))
        r, _ = cv2.Rodrigues(rvec)
        t = np.array([rng.uniform(-150, 150), rng.uniform(-110, 110),
                      rng.uniform(350, 600)]) - r @ centre
        uv, _ = cv2.projectPoints(obj, rvec, t, k, DIST)
        uv = uv[:, 0] / 1.0
        if np.all(uv > 10 * scale) and np.all(uv < np.array(shape[::-1]) - 11 * scale):
            out.append((rvec, t))
    return out


def observe(obj, k, poses, sigma, rng):
    clean = np.stack([cv2.projectPoints(obj, r, t, k, DIST)[0][:, 0] for r, t in poses])
    return clean + rng.normal(0.0, sigma, clean.shape)


def fit_both(obj, obs, shape):
    fit = refine_calibration(None, obj, obs, distortion=BrownConrady(), fixed=("k3",),
                             shape=shape)
    _, k_cv, d_cv, _, _ = cv2.calibrateCamera(
        [obj.astype(np.float32)] * len(obs), [o.astype(np.float32) for o in obs], shape[::-1],
        None, None, flags=cv2.CALIB_FIX_K3)
    ours = np.array([fit.values[n] for n in NAMES])
    cv = np.array([k_cv[0, 0], k_cv[1, 1], k_cv[0, 2], k_cv[1, 2], d_cv[0, 0], d_cv[0, 1]])
    return ours, cv, fit


def accuracy(trials: int):
    print("1. Accuracy against the truth (15 views, 9x6 board, k1 = -0.2, k2 = 0.05); "
          f"{trials} data sets per row")
    print(f"   {'camera':<9}{'noise':>6} | {'mean |err| f %':>14}{'pp px':>7}{'k1':>8} | "
          f"{'within targets: f':>18}{'pp':>6}{'k1':>6}{'all':>6} | {'max |ours-OpenCV|: f px':>24}"
          f"{'pp px':>8}{'k1':>9}")
    obj = board()
    for cam, (k, shape) in CAMERAS.items():
        truth = np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2], DIST[0], DIST[1]])
        for sigma in (0.2, 0.3, 0.5):
            rng = np.random.default_rng(int(sigma * 1000) + len(cam))
            errs, diffs = [], []
            for _ in range(trials):
                poses = views(obj, k, shape, 15, rng)
                obs = observe(obj, k, poses, sigma, rng)
                ours, cv, _ = fit_both(obj, obs, shape)
                errs.append(ours - truth)
                diffs.append(ours - cv)
            e, d = np.asarray(errs), np.abs(np.asarray(diffs))
            f_rel = np.abs(e[:, :2]) / truth[:2]
            pp = np.abs(e[:, 2:4])
            ok_f = np.all(f_rel < 0.005, axis=1)
            ok_pp = np.all(pp < 2.0, axis=1)
            ok_k1 = np.abs(e[:, 4]) < 0.01
            print(f"   {cam:<9}{sigma:>6.2f} | {100 * f_rel.mean():>14.3f}{pp.mean():>7.2f}"
                  f"{np.abs(e[:, 4]).mean():>8.4f} | {ok_f.mean():>18.0%}{ok_pp.mean():>6.0%}"
                  f"{ok_k1.mean():>6.0%}{(ok_f & ok_pp & ok_k1).mean():>6.0%} | "
                  f"{d[:, :2].max():>24.2e}{d[:, 2:4].max():>8.1e}{d[:, 4].max():>9.1e}")


def covariance(mc: int):
    k, shape = CAMERAS["640x480"]
    obj = board()
    rng = np.random.default_rng(2024)
    poses = views(obj, k, shape, 15, rng)
    est, se = [], []
    for _ in range(mc):
        obs = observe(obj, k, poses, 0.3, rng)
        fit = refine_calibration(None, obj, obs, distortion=BrownConrady(), fixed=("k3",),
                                 shape=shape)
        est.append([fit.values[n] for n in NAMES])
        se.append([fit.standard_errors[n] for n in NAMES])
    est, se = np.asarray(est), np.asarray(se)
    spread = est.std(axis=0, ddof=1)
    reported = np.sqrt(np.mean(se**2, axis=0))
    print(f"\n2. Covariance Monte Carlo ({mc} noise draws, 640x480, 15 views, 0.3 px); standard "
          f"error of a spread from {mc} draws: {100 / np.sqrt(2 * (mc - 1)):.1f} %")
    print(f"   {'parameter':<22}{'reported SE':>12}{'MC spread':>12}{'ratio':>8}")
    for n, a, b in zip(NAMES, reported, spread, strict=True):
        print(f"   {n:<22}{a:>12.4g}{b:>12.4g}{a / b:>8.3f}")


def timing():
    k, shape = CAMERAS["640x480"]
    obj = board()
    rng = np.random.default_rng(7)
    obs = observe(obj, k, views(obj, k, shape, 15, rng), 0.3, rng)
    fit_both(obj, obs, shape)  # compile
    t = time.perf_counter()
    for _ in range(3):
        refine_calibration(None, obj, obs, distortion=BrownConrady(), fixed=("k3",),
                           shape=shape)
    ours = (time.perf_counter() - t) / 3
    t = time.perf_counter()
    for _ in range(3):
        cv2.calibrateCamera([obj.astype(np.float32)] * len(obs),
                            [o.astype(np.float32) for o in obs], shape[::-1], None, None,
                            flags=cv2.CALIB_FIX_K3)
    cv = (time.perf_counter() - t) / 3
    print(f"\n3. Timing: refine_calibration {1e3 * ours:.0f} ms, cv2.calibrateCamera "
          f"{1e3 * cv:.0f} ms (ratio {ours / cv:.1f})")
    model = IntensifierDistortion([500.0, 500.0], 500.0, [0.05, 0.01], [0.03])
    img = np.random.default_rng(0).integers(0, 4096, (1000, 1000)).astype(np.uint16)
    t = time.perf_counter()
    m1, m2 = undistortion_maps(model, img.shape)
    first = time.perf_counter() - t
    reps = 50
    t = time.perf_counter()
    for _ in range(reps):
        undistort_image(model, img)
    ours = (time.perf_counter() - t) / reps
    t = time.perf_counter()
    for _ in range(reps):
        cv2.remap(img, m1, m2, cv2.INTER_LINEAR)
    bare = (time.perf_counter() - t) / reps
    print(f"   undistort_image 1000x1000 uint16: {1e3 * ours:.2f} ms per frame with cached maps "
          f"(bare cv2.remap {1e3 * bare:.2f} ms, ratio {ours / bare:.2f}); maps built once in "
          f"{1e3 * first:.0f} ms")


def intensifier():
    rng = np.random.default_rng(0)
    n = 21
    ij = np.stack(np.meshgrid(np.arange(n) - n // 2, np.arange(n) - n // 2), -1).reshape(-1, 2)
    grid = ij * 10.0
    a, s = np.radians(3.0), 4.4
    h = np.array([[s * np.cos(a), -s * np.sin(a), 505.0], [s * np.sin(a), s * np.cos(a), 495.0],
                  [1e-5, -2e-5, 1.0]])
    p = np.column_stack([grid, np.ones(len(grid))]) @ h.T
    true = IntensifierDistortion([510.0, 490.0], 500.0, [0.06, 0.01], [0.03, -0.01])
    rec = np.asarray(true.distort(p[:, :2] / p[:, 2:])) + rng.normal(0, 0.05, (len(grid), 2))
    rec[np.linalg.norm(rec - 500.0, axis=1) > 470] = np.nan
    fit = fit_intensifier_distortion(rec, spacing_mm=10.0)
    print("\n4. Intensifier grid (21x21 beads, 10 mm, field radius 470 px, 0.05 px noise, "
          "indices assigned automatically)")
    print("   " + fit.report().replace("\n", "\n   "))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--mc", type=int, default=200)
    args = ap.parse_args()
    accuracy(args.trials)
    covariance(args.mc)
    timing()
    intensifier()


if __name__ == "__main__":
    main()
