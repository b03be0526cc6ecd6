"""Error budget of single-plane pose precision on the simulated knee view (thesis §3.3.3, §3.4).

What it measures: the Cramér–Rao SD per DOF on the detector axes (rot_u, rot_v, rot_out; t_u,
t_v in-plane, t_out out-of-plane = along the beam) of one bone's pose, mean over the poses of a
0-55° flexion (`dp.simulate.knee_flexion_sequence`, medial-lateral view: SID 1100 mm, 0.2 mm
pixels, knee ~750 mm from the source), against five levers, one at a time:

- bead count 4-8 (mean over up to 20 bead subsets, and over `--phantoms` random phantoms
  `dp.simulate.knee_phantom(p)`): the thesis' 8 -> 6 -> 4 beads;
- layout spread (the bead set scaled about its centroid);
- source-object distance 500-1000 mm (magnification 2.2-1.1);
- view: the bone turned about the image's vertical axis (0 = medial-lateral, 90° = AP);
- centroid noise sigma 0.05-0.3 px (linear, as a check).

Then a Monte Carlo check with the actual solver (`solve_sequence`, started at the truth, noisy
pixels of the true poses) at 8, 6 and 4 beads: RMSE per DOF against the bound.

Run: `python experiments/error_budget.py` (about 3-5 minutes on 2 cores; `--quick` for a
smaller run). Prints markdown tables; writes experiments/output/error_budget.png.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

import diffpose as dp
from diffpose.analysis import bead_subsets, error_budget, monte_carlo_sd
from diffpose.plots import plot_error_budget

DOFS = ("rot_u", "rot_v", "rot_out", "t_u", "t_v", "t_out")


def fmt_row(label, sd):
    cells = [f"{math.degrees(x) * 1e3:.1f}" if n.startswith("rot") else f"{x * 1e3:.1f}"
             for n, x in zip(DOFS, sd, strict=True)]
    return f"| {label} | " + " | ".join(cells) + " |"


HEAD = ("| {} | rot_u (mdeg) | rot_v (mdeg) | rot_out (mdeg) | t_u (µm) | t_v (µm) | "
        "t_out (µm) |\n|---|---|---|---|---|---|---|")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sigma", type=float, default=0.1, help="centroid noise, px (0.1)")
    ap.add_argument("--phantoms", type=int, default=5, help="random phantoms (5)")
    ap.add_argument("--poses", type=int, default=12, help="poses over 0-55° flexion (12)")
    ap.add_argument("--trials", type=int, default=200, help="Monte Carlo trials per pose (200)")
    ap.add_argument("--bone", choices=("femur", "tibia"), default="femur")
    ap.add_argument("--quick", action="store_true", help="2 phantoms, 6 poses, 60 trials")
    ap.add_argument("--out", default="experiments/output")
    args = ap.parse_args()
    if args.quick:
        args.phantoms, args.poses, args.trials = 2, 6, 60
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()

    budgets = []
    per_phantom = []
    for p in range(args.phantoms):
        phantom = dp.simulate.knee_phantom(p)
        seq = dp.simulate.knee_flexion_sequence(cycles=1, sigma_px=0.0, phantom=phantom)
        idx = np.unique(np.linspace(0, seq.num_frames // 2, args.poses).round().astype(int))
        body = seq.bodies[args.bone]
        poses = seq.poses[args.bone][idx]
        g = seq.geometry
        b = error_budget(body, poses, g, args.sigma, bead_counts=[4, 5, 6, 7, 8],
                         spreads=[0.5, 0.75, 1.0, 1.5, 2.0],
                         depths_mm=[500.0, 600.0, 750.0, 900.0, 1000.0],
                         view_angles_rad=np.radians([0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0]),
                         sigmas_px=[0.05, 0.1, 0.2, 0.3], seed=p)
        budgets.append(b)
        per_phantom.append((body, poses, g))

    print(f"# Error budget, knee view ({args.bone}), sigma = {args.sigma} px, "
          f"{args.phantoms} phantoms x {len(per_phantom[0][1])} poses (0-55° flexion); "
          "Cramér-Rao SD, mean over poses and phantoms\n")
    mean_sweeps = {}
    for name in budgets[0].sweeps:
        values = budgets[0][name].values
        sd = np.mean([b[name].sd for b in budgets], axis=0)
        mean_sweeps[name] = (values, sd)
        print(HEAD.format(name))
        for v, row in zip(values, sd, strict=True):
            label = f"{math.degrees(v):.0f}°" if name == "view_rad" else f"{v:g}"
            print(fmt_row(label, row))
        print()

    counts, sd_counts = mean_sweeps["bead_count"]
    r48 = sd_counts[0] / sd_counts[-1]
    d48 = sd_counts[0] - sd_counts[-1]
    print("## 8 -> 4 beads (bound)\n")
    print("| DOF | 8 beads | 4 beads | ratio 4/8 | increase |\n|---|---|---|---|---|")
    for i, n in enumerate(DOFS):
        unit, k = ("mdeg", math.degrees(1) * 1e3) if n.startswith("rot") else ("µm", 1e3)
        print(f"| {n} | {sd_counts[-1, i] * k:.1f} {unit} | {sd_counts[0, i] * k:.1f} {unit} | "
              f"{r48[i]:.2f} | {d48[i] * k:.1f} {unit} |")
    spread_4 = np.mean([b["bead_count"].sd_spread[0] for b in budgets], axis=0)
    print(f"\nSD over the 4-bead subsets of the t_out bound: {spread_4[5] * 1e3:.1f} µm "
          "(which 4 beads matters).\n")

    # Monte Carlo at 8, 6 and 4 beads, first phantom, 3 subsets each for 6 and 4.
    body, poses, g = per_phantom[0]
    print(f"## Monte Carlo check (phantom 0, {args.trials} trials x {len(poses)} poses, "
          "solve_sequence started at the truth)\n")
    print("| beads (subset) | DOF | bound | Monte Carlo RMSE ± SE |\n|---|---|---|---|")
    mc_points = []
    for k in (8, 6, 4):
        subsets = [np.arange(8)] if k == 8 else list(bead_subsets(8, k, 3, seed=11))
        for s, sub in enumerate(subsets):
            part = body.subset(sub) if k < 8 else body
            mc = monte_carlo_sd(part, poses, g, args.sigma, trials=args.trials, seed=100 + s)
            bound = mc.bound.mean(0)
            mc_points.append((k, mc.rmse))
            for i in (3, 4, 5):
                print(f"| {k} ({','.join(map(str, sub))}) | {DOFS[i]} | "
                      f"{bound[i] * 1e3:.1f} µm | {mc.rmse[i] * 1e3:.1f} ± "
                      f"{mc.standard_error[i] * 1e3:.1f} µm |")
            if mc.num_failed:
                print(f"| | ({mc.num_failed} frames not OK, left out) | | |")

    mc_by_k = {}
    for k, r in mc_points:
        mc_by_k.setdefault(k, []).append(r)
    ks = sorted(mc_by_k)
    budget0 = budgets[0]
    fig = plot_error_budget(budget0, monte_carlo={"bead_count": (
        np.array(ks, float), np.array([np.mean(mc_by_k[k], axis=0) for k in ks]))})
    fig.savefig(out / "error_budget.png", dpi=120)
    print(f"\nwrote {out / 'error_budget.png'} (phantom 0; circles: Monte Carlo); "
          f"{time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
