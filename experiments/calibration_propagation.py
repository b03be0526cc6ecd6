"""How much of the out-of-plane error comes from centroid noise, how much from the calibration?

Protocol: `dp.simulate.knee_flexion_sequence` (30 fps, 0 -> 55° -> 0 flexion, `--cycles`
cycles, centroid noise `--sigma` px), medial-lateral single-plane view: the knee's
medial-lateral axis (the joint's `t_x`) lies along the beam. The geometry comes from a cage
calibration: `dp.calibrate_cage` on one simulated radiograph of the two-plane cage (10 x 10
fiducial beads 10 mm apart 850 mm from the source, 6 x 5 control beads 100 mm closer, the same
noise, as in experiments/joint_refinement.py), whose `Calibration.covariance` (9 parameters:
source, detector rotation, principal point, SID) is the calibration's uncertainty.

For the tibia's and the femur's world poses (detector axes: rot_u, rot_v, rot_out deg; t_u,
t_v, t_out mm) and for the joint (femur relative to tibia: flexion, ab/adduction,
internal/external rotation deg, then t_x medial-lateral = out-of-plane, t_y anterior, t_z
proximal mm), the SD of each DOF:

- `noise, lin.`: `propagate_calibration` / `propagate_relative`'s centroid-noise part
  (`σ² (JᵀJ)⁻¹`, the CRLB) at the true poses;
- `noise, MC`: `--noise-draws` noisy copies of the sequence solved with the true geometry,
  SD of the error against the truth;
- `calib., lin.`: the linearised calibration part `D Σ_θ Dᵀ` (implicit-function sensitivities);
- `calib., MC`: `monte_carlo_calibration`, `--draws` geometries drawn from the calibration's
  covariance, noise-free centroids re-solved with each;
- `total, MC`: noise and a drawn geometry together (one draw per noisy copy), against the
  truth; compare with `total, lin.` = noise + calibration;
- `calib. share`: the calibration's fraction of the total variance (linearised).

All values are medians over frames. `--calibration spec` replaces the cage calibration by the
independent SDs of a scanner specification (`GeometryPrior.from_sd`: source 2 mm, detector
rotation 0.5°, principal point 2 px, SID 5 mm). `--quick` uses one cycle and fewer draws.
Run `python experiments/calibration_propagation.py --help`.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import diffpose as dp
from diffpose import monte_carlo_calibration, propagate_calibration, propagate_relative
from diffpose.analysis import draw_geometries

WORLD = ("rot_u", "rot_v", "rot_out", "t_u", "t_v", "t_out")
JOINT = ("flexion", "ab/ad", "int/ext", "t_x (ML, out)", "t_y (AP)", "t_z (PD)")


def cage_calibration(truth: dp.XrayGeometry, sigma_px: float, seed: int) -> dp.Calibration:
    grid = dp.CalibrationCage.two_plane_grid()
    shift = np.array([0.0, 0.0, 850.0])
    cage = dp.CalibrationCage(np.asarray(grid.fiducial_mm) + shift,
                              np.asarray(grid.control_mm) + shift)
    rng = np.random.default_rng(1000 + seed)
    noisy = [np.asarray(dp.project(truth, pts)) + rng.normal(0, sigma_px, (len(pts), 2))
             for pts in (np.asarray(cage.fiducial_mm), np.asarray(cage.control_mm))]
    return dp.calibrate_cage(cage, *noisy, pixel_spacing_mm=np.asarray(truth.pixel_spacing_mm),
                             shape=truth.shape)


def world_errors(truth: dp.Pose, est: dp.Pose, geometry) -> np.ndarray:
    e = np.asarray(truth.local(est))
    f = np.asarray(geometry.detector_frame())
    return np.concatenate([e[..., :3] @ f.T, e[..., 3:] @ f.T], axis=-1)


def joint_dofs(tibia: dp.Pose, femur: dp.Pose) -> np.ndarray:
    rel = dp.relative_pose(tibia, femur)
    return np.concatenate([np.asarray(dp.cardan_angles(rel, "xyz")),
                           np.asarray(rel.translation_mm)], axis=-1)


def med_sd(err):
    """Median over frames of the per-frame SD over draws, `err (K, T, 6)`."""
    return np.nanmedian(np.nanstd(err, axis=0), axis=0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cycles", type=float, default=3)
    ap.add_argument("--sigma", type=float, default=0.1)
    ap.add_argument("--draws", type=int, default=200)
    ap.add_argument("--noise-draws", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--calibration", choices=("cage", "spec"), default="cage",
                    help="cage: a simulated cage calibration's covariance; spec: independent "
                         "SDs of a scanner specification (GeometryPrior.from_sd defaults: "
                         "source 2 mm, detector rotation 0.5 deg, principal point 2 px, SID 5 mm)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        args.cycles, args.draws, args.noise_draws = 1, 60, 60
    t0 = time.perf_counter()

    seq = dp.simulate.knee_flexion_sequence(cycles=args.cycles, sigma_px=args.sigma,
                                            seed=args.seed)
    g = seq.geometry
    cal = (cage_calibration(g, args.sigma, args.seed) if args.calibration == "cage"
           else dp.GeometryPrior.from_sd(g))
    nt = seq.num_frames
    print(f"knee sequence: {nt} frames, sigma {args.sigma} px; {args.calibration} calibration "
          "SDs: "
          + ", ".join(f"{n} {s:.3g}" for n, s in zip(cal.parameter_names,
                                                      np.sqrt(np.diag(np.asarray(
                                                          cal.covariance))))))

    # --- linearised ------------------------------------------------------------------------
    lin = {}
    for name in ("tibia", "femur"):
        lin[name] = propagate_calibration(seq.bodies[name], seq.poses[name], g, cal,
                                          sigma_px=args.sigma,
                                          pixels=seq.pixels[name])
    lin["joint"] = propagate_relative(seq.tibia, seq.tibia_pose, seq.femur, seq.femur_pose, g,
                                      cal, sigma_px=args.sigma,
                                      reference_pixels=seq.tibia_px,
                                      moving_pixels=seq.femur_px)

    # --- Monte Carlo: calibration alone (noise-free centroids, drawn geometries) -------------
    rng = np.random.default_rng(args.seed + 2)
    clean = {name: np.where(np.isfinite(seq.pixels[name]), getattr(seq, f"{name}_px_true"),
                            np.nan) for name in ("tibia", "femur")}  # outside: not visible
    mc = monte_carlo_calibration(seq.tibia, clean["tibia"], g, cal, sigma_px=args.sigma,
                                 num_draws=args.draws, seed=args.seed + 1,
                                 moving_body=seq.femur, moving_pixels=clean["femur"])
    cal_mc = {"tibia": mc["pose_errors"], "femur": mc["moving_pose_errors"],
              "joint": mc["joint_errors"]}

    # --- Monte Carlo: noise alone, and noise + calibration together --------------------------
    m = args.noise_draws
    noisy = {name: clean[name][None] + rng.normal(0, args.sigma, (m,) + clean[name].shape)
             for name in clean}
    fits = {name: dp.solve_sequence(seq.bodies[name], noisy[name].reshape(m * nt, -1, 2), g,
                                    sigma_px=args.sigma) for name in noisy}
    truth_rep = {name: dp.Pose(np.tile(np.asarray(seq.poses[name].quaternion_wxyz), (m, 1)),
                               np.tile(np.asarray(seq.poses[name].translation_mm), (m, 1)))
                 for name in noisy}
    noise_mc = {name: world_errors(truth_rep[name], fits[name].pose, g).reshape(m, nt, 6)
                for name in noisy}
    noise_mc["joint"] = (joint_dofs(fits["tibia"].pose, fits["femur"].pose).reshape(m, nt, 6)
                         - seq.true_dofs[None])

    geoms = draw_geometries(g, cal, m, seed=args.seed + 3)
    tot = {"tibia": [], "femur": [], "joint": []}
    for k, gk in enumerate(geoms):
        ft = dp.solve_sequence(seq.tibia, noisy["tibia"][k], gk, sigma_px=args.sigma)
        ff = dp.solve_sequence(seq.femur, noisy["femur"][k], gk, sigma_px=args.sigma)
        tot["tibia"].append(world_errors(seq.tibia_pose, ft.pose, g))
        tot["femur"].append(world_errors(seq.femur_pose, ff.pose, g))
        tot["joint"].append(joint_dofs(ft.pose, ff.pose) - seq.true_dofs)
    tot = {k: np.stack(v) for k, v in tot.items()}

    # --- tables ------------------------------------------------------------------------------
    for name, labels in (("tibia", WORLD), ("femur", WORLD), ("joint", JOINT)):
        b = lin[name]
        sd = b.std()
        share = np.nanmedian(b.calibration_fraction(), axis=0)
        cols = {
            "noise, lin.": np.nanmedian(sd["noise"], 0), "noise, MC": med_sd(noise_mc[name]),
            "calib., lin.": np.nanmedian(sd["calibration"], 0),
            "calib., MC": med_sd(cal_mc[name]),
            "total, lin.": np.nanmedian(sd["total"], 0),
            "total, MC": np.nanmedian(np.sqrt(np.nanmean(tot[name] ** 2, axis=0)), 0),
        }
        title = {"tibia": "tibia world pose", "femur": "femur world pose",
                 "joint": "joint (femur relative to tibia)"}[name]
        print(f"\n### {title} (deg / mm; median over frames)\n")
        print("| DOF | " + " | ".join(cols) + " | calib. share |")
        print("|---|" + "---:|" * (len(cols) + 1))
        for k, lab in enumerate(labels):
            f = np.degrees(1.0) if k < 3 else 1.0
            print(f"| {lab} | " + " | ".join(f"{v[k] * f:.4f}" for v in cols.values())
                  + f" | {100 * share[k]:.1f} % |")
    print(f"\n({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
