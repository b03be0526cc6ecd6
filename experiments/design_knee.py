"""Designed vs random vs hand-made 8-bead layouts for the knee view (issue 6, part 6).

Set-up: the simulated medial-lateral knee view (`dp.simulate.knee_flexion_sequence`: SID
1100 mm, 0.2 mm pixels, femur ~750 mm from the source, flexion about the beam), `--poses`
femur poses through 0-55° flexion, centroid noise `--sigma` px. Bead region: the simulator's
distal-femur region in the femur's anatomical frame (x medial-lateral = along the beam at 0°,
y anterior, z proximal): x in [-25, 25], y in [-20, 20], z in [-5, 45] mm; every pair at least
5 mm apart.

Layouts compared (all 8 beads), by the out-of-plane SD of the femur origin (mean over the
poses): the Cramér–Rao bound, and the Monte Carlo RMSE of `solve_sequence` (started at the
truth; `--trials` noisy repeats of every pose; ± its standard error):

- `random`: uniform in the region, rejection-sampled for the 5 mm separation (`--random`
  layouts): beads placed without planning;
- `phantom`: `dp.simulate.knee_phantom(p)` femurs (random, but rejected unless well spread in
  all three directions and 8 mm apart);
- `hand: box corners`: the 8 corners of the region, inset 2 mm (the textbook well-conditioned
  layout);
- `hand: staggered`: two squares in the y-z plane at x = ±23 mm, the second turned by 45°, so
  no two beads line up along the beam;
- `designed`: `design_markers` from each random layout (mean objective);
- `designed (worst)`: the same from the first random layout with `objective="worst"`.

Then the issue's target case: nearly planar starts (z within ±1 mm of 0, x and y uniform)
in a ±20 mm box, 5 mm separation, `--starts` seeds: bound gain and Monte Carlo gain.

Run: `python experiments/design_knee.py` (about 5-8 minutes on 2 cores; `--quick`: fewer
layouts and trials). Prints markdown tables; writes experiments/output/design_knee.png (bound
and Monte Carlo per layout) and design_knee_layout.png (the best design, `plot_design`).
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np

import diffpose as dp
from diffpose.analysis import design_markers, monte_carlo_sd, out_of_plane_sd, verify_design
from diffpose.plots import plot_design

LO = np.array([-25.0, -20.0, -5.0])
HI = np.array([25.0, 20.0, 45.0])
SEP = 5.0


def random_layout(rng, lo, hi, n=8, sep=SEP):
    while True:
        x = rng.uniform(lo, hi, (n, 3))
        d = np.linalg.norm(x[:, None] - x[None], axis=-1)[np.triu_indices(n, 1)]
        if d.min() >= sep:
            return x


def box_corners(lo, hi, inset=2.0):
    a, b = lo + inset, hi - inset
    return np.array([[x, y, z] for x in (a[0], b[0]) for y in (a[1], b[1]) for z in (a[2], b[2])])


def staggered(lo, hi, inset=2.0):
    c = (lo + hi) / 2
    hy, hz = (hi[1] - lo[1]) / 2 - inset, (hi[2] - lo[2]) / 2 - inset
    near = [[lo[0] + inset, c[1] + sy * hy, c[2] + sz * hz] for sy in (-1, 1) for sz in (-1, 1)]
    # The far square turned by 45° and shrunk to stay inside the region.
    r = min(hy, hz)
    far = [[hi[0] - inset, c[1] + r * np.cos(a), c[2] + r * np.sin(a)]
           for a in np.radians([0, 90, 180, 270])]
    return np.array(near + far)


def body_of(x, name):
    with warnings.catch_warnings():  # near-planar starts are evaluated as they are
        warnings.simplefilter("ignore", dp.CoplanarMarkersWarning)
        return dp.RigidBody(x, 0.5, name=name)


def overlaps(x, poses, g, radius=0.5, factor=1.5):
    px = np.asarray(dp.project(g, poses.apply(x)))
    depth = np.asarray(dp.depth_mm(g, poses.apply(x)))
    r = radius * float(np.mean(np.asarray(g.focal_length_px()))) / depth
    i, j = np.triu_indices(x.shape[0], 1)
    d = np.linalg.norm(px[:, i] - px[:, j], axis=-1)
    return int(np.sum(d < factor * (r[:, i] + r[:, j])))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sigma", type=float, default=0.1)
    ap.add_argument("--poses", type=int, default=12)
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--random", type=int, default=10, help="random layouts (and designs)")
    ap.add_argument("--starts", type=int, default=5, help="nearly planar starts (target case)")
    ap.add_argument("--iterations", type=int, default=600)
    ap.add_argument("--quick", action="store_true", help="3 random, 2 starts, 60 trials")
    ap.add_argument("--out", default="experiments/output")
    args = ap.parse_args()
    if args.quick:
        args.random, args.starts, args.trials = 3, 2, 60
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    seq = dp.simulate.knee_flexion_sequence(cycles=1, sigma_px=0.0)
    idx = np.unique(np.linspace(0, seq.num_frames // 2, args.poses).round().astype(int))
    poses, g = seq.femur_pose[idx], seq.geometry
    sigma = args.sigma

    rows = []  # (group, label, bound mean, bound worst, mc rmse, mc se, overlaps, dmin)

    def evaluate(group, label, x, seed):
        b = np.asarray(out_of_plane_sd(x, poses, g, sigma))
        mc = monte_carlo_sd(body_of(x, label), poses, g, sigma, trials=args.trials, seed=seed)
        d = np.linalg.norm(x[:, None] - x[None], axis=-1)[np.triu_indices(8, 1)]
        rows.append((group, label, b.mean(), b.max(), mc.rmse[5], mc.standard_error[5],
                     overlaps(x, poses, g), d.min(), mc.num_failed))

    rng = np.random.default_rng(2024)
    randoms = [random_layout(rng, LO, HI) for _ in range(args.random)]
    for k, x in enumerate(randoms):
        evaluate("random", f"random {k}", x, seed=k)
    for p in range(min(5, args.random)):
        evaluate("phantom", f"knee_phantom({p})", np.asarray(dp.simulate.knee_phantom(p)[0]
                                                             .markers_mm), seed=50 + p)
    evaluate("hand", "hand: box corners", box_corners(LO, HI), seed=80)
    evaluate("hand", "hand: staggered", staggered(LO, HI), seed=81)
    designs = []
    for k, x in enumerate(randoms):
        d = design_markers(x, g, poses, box_mm=(LO, HI), min_separation_mm=SEP, sigma_px=sigma,
                           iterations=args.iterations)
        designs.append(d)
        evaluate("designed", f"designed from random {k}", d.markers_mm, seed=k)
    dw = design_markers(randoms[0], g, poses, box_mm=(LO, HI), min_separation_mm=SEP,
                        sigma_px=sigma, objective="worst", iterations=args.iterations)
    evaluate("designed (worst)", "designed (worst) from random 0", dw.markers_mm, seed=0)

    print(f"# 8-bead layouts for the knee view (femur), sigma = {sigma} px, {len(idx)} poses "
          f"0-55° flexion, {args.trials} Monte Carlo trials per pose\n")
    print("Out-of-plane SD of the femur origin (µm): bound = Cramér-Rao, mean and worst over "
          "the poses; MC = RMSE of solve_sequence (mean over poses) ± SE.\n")
    print("| layout | bound mean | bound worst | MC RMSE | overlaps | min dist (mm) |\n"
          "|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[1]} | {r[2] * 1e3:.1f} | {r[3] * 1e3:.1f} | {r[4] * 1e3:.1f} ± "
              f"{r[5] * 1e3:.1f} | {r[6]} | {r[7]:.1f} |" + (f" ({r[8]} failed)" if r[8] else ""))
    print("\n| group | layouts | bound mean (µm), mean ± SD over layouts | MC RMSE (µm) |\n"
          "|---|---|---|---|")
    groups = list(dict.fromkeys(r[0] for r in rows))
    for grp in groups:
        sel = [r for r in rows if r[0] == grp]
        b = np.array([r[2] for r in sel]) * 1e3
        m = np.array([r[4] for r in sel]) * 1e3
        print(f"| {grp} | {len(sel)} | {b.mean():.1f} ± {b.std():.1f} | {m.mean():.1f} ± "
              f"{m.std():.1f} |")
    rnd = np.array([r[4] for r in rows if r[0] == "random"])
    des = np.array([r[4] for r in rows if r[0] == "designed"])
    hand = min(r[4] for r in rows if r[0] == "hand")
    print(f"\nMC: designed vs its random start: out-of-plane RMSE lower by "
          f"{100 * np.mean(1 - des / rnd):.1f}% on average (range "
          f"{100 * np.min(1 - des / rnd):.1f}-{100 * np.max(1 - des / rnd):.1f}%); best "
          f"design vs best hand layout: {100 * (1 - des.min() / hand):.1f}% lower.\n")

    # The target: nearly planar start, ±20 mm box, 5 mm separation.
    print("## Target case: nearly planar start, ±20 mm box, 5 mm separation\n")
    print("| start seed | bound before → after (µm) | bound gain | MC before → after (µm) | "
          "MC gain ± SE | repair shift (mm) |\n|---|---|---|---|---|---|")
    box = (np.full(3, -20.0), np.full(3, 20.0))
    for s in range(args.starts):
        r = np.random.default_rng(s)
        x0 = r.uniform(-20, 20, (8, 3))
        x0[:, 2] = r.uniform(-1, 1, 8)
        d = design_markers(x0, g, poses, box_mm=box, min_separation_mm=SEP, sigma_px=sigma,
                           iterations=args.iterations)
        c = verify_design(d, g, poses, trials=args.trials, seed=200 + s)
        print(f"| {s} | {d.mean_sd_before_mm * 1e3:.1f} → {d.mean_sd_after_mm * 1e3:.1f} | "
              f"{100 * d.gain:.1f}% | {c.before.rmse[5] * 1e3:.1f} → {c.after.rmse[5] * 1e3:.1f} "
              f"| {100 * c.gain:.1f} ± {100 * c.gain_standard_error:.1f}% | "
              f"{d.repair_shift_mm:.3g} |")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4))
    colours = {g_: f"C{i}" for i, g_ in enumerate(groups)}
    for i, r in enumerate(rows):
        ax.bar(i, r[2] * 1e3, color=colours[r[0]], alpha=0.5)
        ax.errorbar(i, r[4] * 1e3, yerr=2 * r[5] * 1e3, fmt="ko", ms=3)
    from matplotlib.patches import Patch

    ax.legend(handles=[Patch(color=colours[grp], alpha=0.5, label=grp) for grp in groups],
              fontsize=7)
    ax.set_xticks(range(len(rows)))
    ax.set_xticklabels([r[1].replace("designed (worst) from ", "worst, ")
                        .replace("designed from ", "des. ") for r in rows], rotation=70,
                       fontsize=7)
    ax.set_ylabel("out-of-plane SD (µm)")
    ax.set_title(f"knee view, 8 beads, sigma = {sigma} px: bars = bound, dots = Monte Carlo "
                 "(± 2 SE)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "design_knee.png", dpi=120)
    best = designs[int(np.argmin([d.mean_sd_after_mm for d in designs]))]
    plot_design(best, path=out / "design_knee_layout.png")
    np.savetxt(out / "design_knee_best.csv", best.markers_mm, delimiter=",",
               header="x_mm,y_mm,z_mm", comments="", fmt="%.4f")
    print(f"\nbest design (bound {best.mean_sd_after_mm * 1e3:.1f} µm):\n"
          + "\n".join(f"  {x:7.2f} {y:7.2f} {z:7.2f}" for x, y, z in best.markers_mm))
    print(f"\nwrote {out}/design_knee.png, design_knee_layout.png, design_knee_best.csv; "
          f"{time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
