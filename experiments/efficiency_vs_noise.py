"""Precision and statistical efficiency of `diffpose.solve_sequence` vs marker count and noise.

The thesis' Fig. 3-9 question (effect of the number of beads): for the first k = 4, 6, 8
beads of one fixed, seed-generated 8-bead layout in a 50 mm cube (chosen so that every prefix
of >= 4 beads is neither near-coplanar nor near-collinear: both singular-value ratios of the
centred layout >= 0.4), and centroid noise sigma in {0.05, 0.1, 0.2, 0.5} px, `--frames`
uniformly random orientations each, report per DOF on the detector axes (rotation about u, v,
out-of-plane; translation along in-plane u, in-plane v, out-of-plane):

- efficiency `sqrt(mean(err_k²) / mean(CRLB_kk))` over correct frames (CRLB at the true pose);
- RMSE (rotation in degrees, translation in mm) and the out-of-plane / in-plane translation
  RMSE ratio (the thesis finds out-of-plane 20-30x less precise);
- the success rate (rotation error < 2°, translation error < 5 mm), how many of the failing
  frames are wrong minima (Mahalanobis distance of the error under the CRLB beyond the
  chi2_6 1e-6 quantile; the rest are noise tails of the out-of-plane translation) and how
  many failing frames still got status OK; the fraction of frames with status OK.

Scenes (`--scene`): `bench` = SID 1000 mm, body at 700 mm; `knee` = SID 1100 mm, body at
750 mm; both 0.2 mm pixels, 1000x1000; x, y uniform in ±20 mm, depth ±10 mm.
The same poses are used for every (k, sigma) of a scene; the noise is drawn independently for
every cell, so each cell's efficiency is an independent estimate (its standard error is in
the "max SE" column, the largest over the six DOFs). Run with `--help` for the options.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from _scene import (  # noqa: E402
    DOF_DET,
    SCENES,
    correct_mask,
    efficiency,
    fmt_table,
    layout_quality,
    make_scene,
    pose_errors,
    well_spread_layout,
)

import diffpose as dp  # noqa: E402

CHI2_6_1E6 = 38.258  # chi2 quantile, 6 DOF, upper tail 1e-6


def run_config(markers, frames, sigma, seed, scene_name, noise_seed):
    scene = make_scene(markers, frames, sigma, seed=seed, scene=scene_name,
                       noise_seed=noise_seed)
    fit = dp.solve_sequence(scene.body, jnp.asarray(scene.pixels), scene.geometry,
                            sigma_px=jnp.asarray(sigma))
    jax.block_until_ready(fit)
    err, rot_deg, trans_mm = pose_errors(scene.true_pose, np.asarray(fit.pose.quaternion_wxyz),
                                         np.asarray(fit.pose.translation_mm))
    good = correct_mask(rot_deg, trans_mm)
    bound = np.asarray(dp.crlb(scene.body, scene.true_pose, scene.geometry, sigma))
    e = efficiency(err, bound, good, scene.geometry)
    # Mahalanobis distance of the error under the CRLB: a frame that fails the 2 deg / 5 mm
    # test with d2 below the chi2_6 upper-1e-6 quantile is a noise tail at the right minimum
    # (out-of-plane error > 5 mm at ~3-4 SD), not a wrong local minimum.
    with np.errstate(invalid="ignore"):
        d2 = np.einsum("ti,tij,tj->t", err, np.linalg.inv(bound), err)
        wrong_min = ~good & ~(d2 < CHI2_6_1E6)
    ok = np.asarray(fit.status) == dp.Status.OK
    return dict(good=good.mean(), ok=ok.mean(), n_bad=int((~good).sum()),
                n_wrong_min=int(wrong_min.sum()), n_bad_ok=int((~good & ok).sum()),
                statuses={s.name: int(np.sum(np.asarray(fit.status) == s)) for s in dp.Status},
                **e)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--markers", type=int, nargs="+", default=[4, 6, 8])
    ap.add_argument("--sigmas", type=float, nargs="+", default=[0.05, 0.1, 0.2, 0.5])
    ap.add_argument("--scene", choices=["bench", "knee", "both"], default="both")
    ap.add_argument("--seed", type=int, default=0,
                    help="layout search starts at this seed; poses/noise use seed+1")
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args(argv)

    layout, layout_seed = well_spread_layout(max(8, max(args.markers)), 50.0, args.seed,
                                             min_ratio=0.4)
    scenes = ["bench", "knee"] if args.scene == "both" else [args.scene]
    md = args.markdown

    print(f"# efficiency_vs_noise: {args.frames} frames per cell, layout seed {layout_seed}, "
          f"jax {jax.__version__} ({jax.devices()[0].platform}), diffpose {dp.__version__}")
    print("# layout (mm):")
    for i, p in enumerate(layout):
        print(f"#   bead {i}: ({p[0]:7.2f}, {p[1]:7.2f}, {p[2]:7.2f})")
    print("# singular-value ratios (s2/s1, s3/s1) of the first k beads: " + ", ".join(
        f"k={k}: ({a:.2f}, {b:.2f})" for k in args.markers
        for a, b in [layout_quality(layout[:k])]))
    print()

    eff_rows, rmse_rows, status_rows = [], [], []
    t_start = time.perf_counter()
    for sc in scenes:
        sid, dist = SCENES[sc][:2]
        for k in args.markers:
            for j, s in enumerate(args.sigmas):
                noise_seed = 1000 * (args.seed + 1) + 100 * scenes.index(sc) + 10 * k + j
                r = run_config(layout[:k], args.frames, s, args.seed + 1, sc, noise_seed)
                lab = [f"{sc} ({sid:.0f}/{dist:.0f})", str(k), f"{s:g}"]
                eff_rows.append(lab + [f"{100 * r['good']:.2f}",
                                       f"{r['n_bad']}/{r['n_wrong_min']}/{r['n_bad_ok']}",
                                       f"{100 * r['ok']:.2f}"]
                                + [f"{x:.3f}" for x in r["det"]]
                                + [f"{r['det_se'].max():.3f}"])
                rd = r["rmse_det"]
                cd = r["crlb_det"]
                rmse_rows.append(lab + [f"{np.degrees(x):.4f}" for x in rd[:3]]
                                 + [f"{x:.4f}" for x in rd[3:]]
                                 + [f"{rd[5] / np.mean(rd[3:5]):.1f}",
                                    f"{cd[5] / np.mean(cd[3:5]):.1f}"])
                bad = {n: c for n, c in r["statuses"].items() if c and n != "OK"}
                if bad:
                    status_rows.append(lab + [", ".join(f"{n}={c}" for n, c in bad.items())])
    elapsed = time.perf_counter() - t_start

    print("Success (correct %: rot err < 2 deg and trans err < 5 mm), status OK %, and "
          "efficiency sqrt(mean err^2 / mean CRLB) over correct frames, detector axes:")
    print("('not correct' = frames failing the test / of which wrong minima, i.e. error "
          "Mahalanobis d2 under the CRLB above the chi2_6 1e-6 quantile / of which status OK)")
    print(fmt_table(["scene (SID/depth mm)", "k", "sigma px", "correct %",
                     "not correct: all/wrong min/OK", "OK %"]
                    + [f"eff {d}" for d in DOF_DET] + ["max SE"], eff_rows, md))
    print()
    print("RMSE over correct frames (rotation deg, translation mm), detector axes:")
    print(fmt_table(["scene (SID/depth mm)", "k", "sigma px"]
                    + [f"{d}" for d in DOF_DET] + ["t_out/t_in", "CRLB t_out/t_in"],
                    rmse_rows, md))
    if status_rows:
        print()
        print("Frames not OK, by status:")
        print(fmt_table(["scene (SID/depth mm)", "k", "sigma px", "statuses"], status_rows,
                        md))
    print(f"\n# total wall time {elapsed:.1f} s")


if __name__ == "__main__":
    main()
