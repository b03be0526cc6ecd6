"""Calibration errors vs joint pose + geometry refinement (`refine_jointly`) on a knee sequence.

Thesis §3.4: small calibration errors become pose errors, above all along the beam. Protocol:
`dp.simulate.knee_flexion_sequence` (30 fps, 0 -> 55° -> 0 flexion, `--cycles` cycles,
medial-lateral view, SID 1100 mm, 0.2 mm pixels, knee ~750 mm from the source), the femur's
8 beads, Gaussian centroid noise `--sigma` px (default 0.1), `--seeds` noise draws.

The poses are solved with a *wrong* geometry (the "calibration"), perturbed from the truth by

- `SID +5 mm`: detector 5 mm further from the source (principal point held);
- `pp +2 px`: principal point moved 2 px along u;
- `tilt 0.5°`: detector axes turned 0.5° about the detector u axis, about the focal spot
  (the calibration's `rotation_x_rad`; principal point and SID held);
- `tilt 0.5° (centre)`: the detector plane turned 0.5° about its own centre line, source
  fixed (the same rotation plus a ~48 px principal-point shift);
- `tilt 0.5° (centre), corr. prior`: the same, with the prior covariance that a cage
  calibration would have: the diagonal one plus (0.5°)² along this tilt's direction in the
  parameters (rotation and principal point together);
- `combined`: SID, principal point and tilt (about the focal spot) together;
- `cage calibration`: a realistic one: `dp.calibrate_cage` on a simulated radiograph of the
  two-plane cage (fiducial plate 850 mm from the source, the same noise, its own seed), and
  that `Calibration`, with its full covariance, as the prior;
- `none`: the true geometry (baseline).

Methods: `per-frame` = `dp.solve_sequence(femur, pixels, wrong, sigma_px=sigma)`; `joint` =
`refine_jointly(wrong, femur, pixels, prior=GeometryPrior.from_sd(wrong, source 2 mm, rotation
0.5°, principal point 2 px, SID 5 mm), sigma_px=sigma, init=per-frame)`: the prior is centred on
the wrong geometry with SDs of the size of the errors (except for `cage calibration`).

Errors against the truth over all frames and seeds: the femur origin's translation error on
the true detector axes: `t_out` = along the beam (mean over all frames and seeds = bias; the RMS
over seeds of each sequence's mean = "seq. bias RMS", the error common to a whole sequence;
and the RMS), in-plane = RMS of the (u, v) error length; rotation = RMS angle of
`R_true^T R_est` (deg); and the geometry's errors (RMS over seeds: SID mm, principal point
distance px, detector normal angle deg). The posterior SDs printed below the table are the
means of `JointFit.standard_errors` (compare them with the SID error RMS).
`--markdown` prints a markdown table. Run `python experiments/joint_refinement.py --help`.
"""

from __future__ import annotations

import argparse
import platform
import time

import jax
import numpy as np

import diffpose as dp
from diffpose import GeometryPrior, refine_jointly

DEG = np.pi / 180.0


def rotated(geometry, rotvec, centre):
    """`geometry` with its detector turned by `rotvec` (world frame) about the point `centre`."""
    rot = np.asarray(dp.Pose.from_rotvec(np.asarray(rotvec, float), np.zeros(3)).rotation_matrix())
    c = np.asarray(centre, float)
    return dp.XrayGeometry(np.asarray(geometry.source_mm), c + rot @ (np.asarray(
        geometry.detector_origin_mm) - c), rot @ np.asarray(geometry.detector_u),
        rot @ np.asarray(geometry.detector_v), np.asarray(geometry.pixel_spacing_mm),
        geometry.shape)


def cases(truth: dp.XrayGeometry):
    """`{name: (wrong geometry, extra prior covariance or None)}`."""
    rows, cols = truth.shape
    sid = float(truth.sid_mm)
    spacing = np.asarray(truth.pixel_spacing_mm)
    pp = np.asarray(truth.principal_point_px)
    tilt = np.array([0.5 * DEG, 0.0, 0.0])  # about world x = the detector u axis
    centre_px = np.array([(cols - 1) / 2, (rows - 1) / 2])
    centre = (np.asarray(truth.detector_origin_mm) + centre_px[0] * spacing[0]
              * np.asarray(truth.detector_u) + centre_px[1] * spacing[1] * np.asarray(
                  truth.detector_v))
    sid5 = dp.XrayGeometry.from_sid(sid + 5.0, spacing, truth.shape, principal_point_px=pp)
    pp2 = dp.XrayGeometry.from_sid(sid, spacing, truth.shape, principal_point_px=pp + [2.0, 0])
    both = dp.XrayGeometry.from_sid(sid + 5.0, spacing, truth.shape,
                                    principal_point_px=pp + [2.0, 0])
    source = np.asarray(truth.source_mm)
    about_centre = rotated(truth, tilt, centre)
    # A tilt about the detector centre in the calibration's parameters (source, rotation,
    # principal point, SID): the rotation plus a principal-point shift of SID·tan(0.5°)/du.
    # A cage calibration's covariance carries this correlation; add it to the prior.
    direction = np.concatenate([np.zeros(3), tilt, np.asarray(
        about_centre.principal_point_px) - pp, [float(about_centre.sid_mm) - sid]])
    return {
        "none": (truth, None),
        "SID +5 mm": (sid5, None),
        "pp +2 px": (pp2, None),
        "tilt 0.5°": (rotated(truth, tilt, source), None),
        "tilt 0.5° (centre)": (about_centre, None),
        "tilt 0.5° (centre), corr. prior": (about_centre, np.outer(direction, direction)),
        "combined": (rotated(both, tilt, source), None),
        "cage calibration": (None, None),  # per seed, see `cage_calibration`
    }


def cage_calibration(truth: dp.XrayGeometry, sigma_px: float, seed: int) -> dp.Calibration:
    """`dp.calibrate_cage` of one simulated radiograph of the two-plane cage (10 x 10 fiducial
    beads 10 mm apart, 6 x 5 control beads 100 mm towards the source), fiducial plate 850 mm
    from the source, centroid noise `sigma_px`."""
    grid = dp.CalibrationCage.two_plane_grid()
    shift = np.array([0.0, 0.0, 850.0])
    cage = dp.CalibrationCage(np.asarray(grid.fiducial_mm) + shift,
                              np.asarray(grid.control_mm) + shift)
    rng = np.random.default_rng(1000 + seed)
    noisy = [np.asarray(dp.project(truth, pts)) + rng.normal(0, sigma_px, (len(pts), 2))
             for pts in (np.asarray(cage.fiducial_mm), np.asarray(cage.control_mm))]
    return dp.calibrate_cage(cage, *noisy, pixel_spacing_mm=np.asarray(truth.pixel_spacing_mm),
                             shape=truth.shape)


def pose_errors(truth: dp.Pose, est: dp.Pose, frame):
    dt = np.asarray(est.translation_mm - truth.translation_mm) @ np.asarray(frame).T
    rel = np.asarray(truth.rotation_matrix()).swapaxes(-1, -2) @ np.asarray(est.rotation_matrix())
    ang = np.arccos(np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1, 1))
    return dt, ang


def geometry_errors(g: dp.XrayGeometry, truth: dp.XrayGeometry):
    n = np.asarray(g.detector_normal)
    nt = np.asarray(truth.detector_normal)
    return (float(g.sid_mm - truth.sid_mm),
            float(np.linalg.norm(np.asarray(g.principal_point_px - truth.principal_point_px))),
            float(np.degrees(np.arccos(np.clip(n @ nt, -1, 1)))))


def run(args):
    rows = []
    extra = {}
    for name in cases(dp.simulate.knee_flexion_sequence(cycles=1).geometry):
        acc = {m: {"dt": [], "ang": [], "geo": []} for m in ("per-frame", "joint")}
        post = []
        for seed in range(args.seeds):
            seq = dp.simulate.knee_flexion_sequence(cycles=args.cycles, sigma_px=args.sigma,
                                                    seed=seed)
            truth = seq.geometry
            wrong, corr = cases(truth)[name]
            frame = truth.detector_frame()
            if wrong is None:  # the cage calibration is the prior, with its own covariance
                prior = cage_calibration(truth, args.sigma, seed)
                wrong = prior.geometry
            else:
                prior = GeometryPrior.from_sd(wrong, source_mm=2.0, rotation_rad=0.5 * DEG,
                                              principal_point_px=2.0, sid_mm=5.0)
            if corr is not None:
                prior = GeometryPrior(wrong, prior.covariance + corr, prior.parameter_names)
            per = dp.solve_sequence(seq.femur, seq.femur_px, wrong, sigma_px=args.sigma)
            t0 = time.perf_counter()
            fit = refine_jointly(wrong, seq.femur, seq.femur_px, prior=prior,
                                 sigma_px=args.sigma, init=per)
            elapsed = time.perf_counter() - t0
            if not (bool(fit.converged) and fit.posterior_finite):
                raise RuntimeError(f"{name}, seed {seed}: refine_jointly did not converge:\n"
                                   f"{fit.report()}")
            for method, pose, g in (("per-frame", per.pose, wrong),
                                    ("joint", fit.poses.pose, fit.geometry)):
                dt, ang = pose_errors(seq.femur_pose, pose, frame)
                acc[method]["dt"].append(dt)
                acc[method]["ang"].append(ang)
                acc[method]["geo"].append(geometry_errors(g, truth))
            sd = dict(zip(fit.parameter_names, np.asarray(fit.standard_errors)))
            post.append((sd["sid_mm"], sd["principal_point_u_px"], fit.data_share(), elapsed,
                         seq.num_frames, fit.prior_conflict()[0], fit.prior_consistent))
        for method, a in acc.items():
            dt = np.concatenate(a["dt"])
            ang = np.concatenate(a["ang"])
            seq_bias = np.array([np.mean(d[:, 2]) for d in a["dt"]])
            geo = np.sqrt(np.mean(np.asarray(a["geo"]) ** 2, axis=0))
            rows.append((name, method, float(np.mean(dt[:, 2])),
                         float(np.sqrt(np.mean(seq_bias**2))),
                         float(np.sqrt(np.mean(dt[:, 2] ** 2))),
                         float(np.sqrt(np.mean(np.sum(dt[:, :2] ** 2, -1)))),
                         float(np.degrees(np.sqrt(np.mean(ang**2)))), *geo))
        extra[name] = post
    return rows, extra


def table(rows, markdown: bool) -> str:
    head = ("case", "method", "t_out bias mm", "seq. bias RMS mm", "t_out RMS mm",
            "in-plane RMS mm", "rot RMS deg", "SID err RMS mm", "pp err RMS px",
            "tilt err RMS deg")
    def fmt(r):
        return (r[0], r[1]) + tuple(f"{x:.3f}" for x in r[2:])
    if markdown:
        out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        out += ["| " + " | ".join(fmt(r)) + " |" for r in rows]
    else:
        w = (32, 11) + (17,) * (len(head) - 2)
        out = ["".join(h.ljust(k) for h, k in zip(head, w))]
        out += ["".join(c.ljust(k) for c, k in zip(fmt(r), w)) for r in rows]
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10, help="noise draws per case (default 10)")
    ap.add_argument("--cycles", type=float, default=3, help="flexion cycles (default 3)")
    ap.add_argument("--sigma", type=float, default=0.1, help="centroid noise, px (default 0.1)")
    ap.add_argument("--markdown", action="store_true", help="print markdown tables")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows, extra = run(args)
    print(table(rows, args.markdown))
    print()
    head = ("case", "post. SD SID mm", "post. SD pp_u px", "data share pp_u, pp_v, SID",
            "data share rot_x", "conflict statistic", "flagged", "ms per call")
    out = []
    for name, post in extra.items():
        share = np.mean([p[2] for p in post], axis=0)
        out.append((name, f"{np.mean([p[0] for p in post]):.2f}",
                    f"{np.mean([p[1] for p in post]):.2f}",
                    ", ".join(f"{x:.2f}" for x in share[6:]), f"{share[3]:.2f}",
                    f"{np.mean([p[5] for p in post]):.3g}",
                    f"{sum(p[6] is False for p in post)}/{len(post)}",
                    f"{1e3 * np.median([p[3] for p in post]):.0f}"))
    if args.markdown:
        print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
        print("\n".join("| " + " | ".join(r) + " |" for r in out))
    else:
        print("  ".join(head))
        print("\n".join("  ".join(r) for r in out))
    print(f"\nposterior SDs and data shares (1 - var_post/var_prior) are means over seeds; "
          f"with the diagonal priors, source and the other rotations have data share 0 "
          f"(gauge); conflict = JointFit.prior_conflict() (chi2 with 3-5 dof here), flagged = "
          f"prior_consistent False; {extra['none'][0][4]} frames per sequence\n"
          f"{args.seeds} seeds, sigma {args.sigma} px, {args.cycles} cycles; jax "
          f"{jax.__version__} on {platform.processor() or platform.machine()}; total "
          f"{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
