"""Whole-sequence smoothing (`dp.solve_smoothed`) vs per-frame solves and post-hoc filters, on
the thesis' dynamic knee protocol in simulation.

Protocol: `dp.simulate.knee_flexion_sequence` (30 fps, 0 -> 55° -> 0 flexion at 60°/s mean,
raised-cosine profile, `--cycles` cycles), medial-lateral single-plane view; femur and tibia
tracked separately with their first k beads (`body.subset(range(k))`), k in `--beads`
(default 4 6 8), Gaussian centroid noise sigma in `--sigmas` px (default 0.05 0.1 0.15 0.3:
"high-quality pulsed exposures" to "low-dose fluoroscopy"). Seed s uses its own bead layout
(`knee_phantom(p)`, p the s-th phantom seed, counting from 0, whose 4- and 6-bead prefixes are well
spread: smallest-to-largest principal extent >= `--min-spread`, default 0.2; the simulator
only enforces this for all 8 beads) and its own noise.

Methods, all evaluated the same way (error = `truth.local(estimate)`, each 3-block rotated
onto the detector axes: rot_u, rot_v, rot_out in degrees; t_u, t_v, t_out in mm):

- `per-frame`: `dp.solve_sequence` (noise level estimated);
- `BW 6 Hz`: per-frame poses low-pass filtered by a 2nd-order Butterworth run forwards and
  backwards (`scipy.signal.filtfilt`, zero phase), 6 Hz cut-off (XMALab's common choice);
- `BW oracle`: the same with the cut-off picked *per DOF, body and (k, sigma)* from a grid
  (1-14.5 Hz) by the lowest RMSE against the truth (pooled over seeds): unattainable in practice;
- `MA 5`: centred moving average over 5 frames (shrinking at the ends);
- `MA oracle`: the window (3-31 frames, odd) picked the same way as the oracle cut-off;
- `smoothed`: `dp.solve_smoothed(..., times_s=seq.times_s, init=per_frame_fit)`, automatic
  strength (`smoothing=None`);
- `smoothed, origin@knee`: the same call after moving the world origin to the body's mean
  per-frame position (the geometry's source and detector translated by `-c`, the poses back by
  `+c`). Physically identical, so it should equal `smoothed`; it does not, because the
  automatic strength selection is not translation invariant in floating point (see
  docs/smoothing_results.md), so this is the work-around's result.

The filters act on local linear coordinates of the per-frame poses: the translation, and the
rotation vector of `R_t R_ref^T` with `R_ref` the first frame's per-frame rotation.

Joint kinematics: flexion = `dp.cardan_angles(dp.relative_pose(tibia, femur), "xyz")[..., 0]`
from each method's two bodies. Lag at the fastest motion: frames whose true flexion speed is
>= 90 % of its maximum; `lag = -sum(e v) / sum(v^2)` (least-squares time shift of the estimate,
sub-frame, first order: `est(t) ~ true(t - lag)`), plus the mean signed error there; and the
mean signed error near the turning points (flexion fraction >= 0.97: maximum flexion).

Sharp-motion cases (k = 6, sigma = 0.15 px, the same seeds):

- `triangle`: `profile="triangle"` (constant 60°/s, abrupt velocity reversals);
- `step u` / `step out`: the femur's translation gets a 2 mm step along the detector's u axis
  / the beam, ramped linearly over 2 frames in the middle of the sequence; pixels are
  `dp.project(geometry, pose.apply(markers))` + noise;
- `sway out`: both bones move 10 mm along the beam with the flexion profile (the default
  sequence has a *constant* out-of-plane translation, which flatters any smoother).

`--markdown` prints markdown tables; the plot `smoothing_knee.png` goes to `--out` (default
experiments/output/).
`--quick`: 2 seeds, k = 6, sigma = 0.15 only. Run `python experiments/smoothing_knee.py --help`.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy import signal
from scipy.spatial.transform import Rotation

import diffpose as dp

DOFS = ("rot_u", "rot_v", "rot_out", "t_u", "t_v", "t_out")
UNITS = ("°", "°", "°", "mm", "mm", "mm")
SM_C = "smoothed, origin@knee"
METHODS = ("per-frame", "BW 6 Hz", "BW oracle", "MA 5", "MA oracle", "smoothed", SM_C)
FLEX_METHODS = ("per-frame", "BW 6 Hz", "MA 5", "smoothed", SM_C)
BW_GRID = np.r_[0.25, 0.5, 0.75, np.arange(1.0, 14.51, 0.5)]
MA_GRID = np.arange(3, 62, 2)
DEG = 180.0 / np.pi


# --- phantoms ---------------------------------------------------------------------------------
def spread(markers):
    sv = np.linalg.svd(markers - markers.mean(0), compute_uv=False)
    return sv[2] / sv[0]


def pick_phantoms(num, min_spread):
    """The first `num` phantom seeds (0, 1, ...) whose 4- and 6-bead prefixes are well spread
    (both bodies); one distinct phantom per experiment seed."""
    out = []
    for p in range(100_000):
        fem, tib = dp.simulate.knee_phantom(p)
        ratios = [spread(np.asarray(b.markers_mm[:k])) for b in (fem, tib) for k in (4, 6)]
        if min(ratios) >= min_spread:
            out.append((p, (fem, tib), ratios))
            if len(out) == num:
                return out
    raise RuntimeError("not enough phantoms found")


# --- pose coordinates and errors --------------------------------------------------------------
def _rot(q_wxyz):
    q = np.asarray(q_wxyz)
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], -1))


def _wxyz(rot):
    q = rot.as_quat()
    return np.concatenate([q[..., 3:], q[..., :3]], -1)


def to_coords(q, t, q_ref):
    """(T,6) local linear coordinates: rotvec of R_t R_ref^T (world) and the translation."""
    return np.concatenate([(_rot(q) * _rot(q_ref).inv()).as_rotvec(), np.asarray(t)], -1)


def from_coords(c, q_ref):
    return _wxyz(Rotation.from_rotvec(c[:, :3]) * _rot(q_ref)), c[:, 3:].copy()


def fill_nan(c):
    c = c.copy()
    x = np.arange(c.shape[0])
    for j in range(c.shape[1]):
        bad = ~np.isfinite(c[:, j])
        if bad.any() and (~bad).any():
            c[bad, j] = np.interp(x[bad], x[~bad], c[~bad, j])
    return c


def butter(c, fc, fps):
    b, a = signal.butter(2, fc / (0.5 * fps))
    return signal.filtfilt(b, a, c, axis=0)


def moving_average(c, w):
    h = w // 2
    cs = np.concatenate([np.zeros((1, c.shape[1])), np.cumsum(c, 0)])
    i = np.arange(c.shape[0])
    lo, hi = np.maximum(i - h, 0), np.minimum(i + h + 1, c.shape[0])
    return (cs[hi] - cs[lo]) / (hi - lo)[:, None]


def det_errors(truth, q, t, frame):
    """`truth.local(estimate)` (world rotvec of R_est R_trueᵀ, t_est - t_true) on the detector
    axes, rotation in degrees; `truth` = (quaternions, translations) as NumPy arrays."""
    qt, tt = truth
    rv = (_rot(q) * _rot(qt).inv()).as_rotvec()
    return np.concatenate([rv @ frame.T * DEG, (np.asarray(t) - tt) @ frame.T], -1)


def flexion(tib_q, tib_t, fem_q, fem_t):
    rel = dp.relative_pose(dp.Pose(jnp.asarray(tib_q), jnp.asarray(tib_t)),
                           dp.Pose(jnp.asarray(fem_q), jnp.asarray(fem_t)))
    return np.asarray(dp.cardan_angles(rel, "xyz")[..., 0]) * DEG


# --- one body of one sequence -----------------------------------------------------------------
def estimate_body(body, px, geometry, times, fps, truth):
    """All methods' poses (q, t) and errors for one body; oracle candidates kept as grids."""
    frame = np.asarray(geometry.detector_frame())
    fit0 = dp.solve_sequence(body, jnp.asarray(px), geometry)
    fs = dp.solve_smoothed(body, jnp.asarray(px), geometry, times_s=times, init=fit0)
    jax.block_until_ready(fs)
    q0, t0 = np.asarray(fit0.pose.quaternion_wxyz), np.asarray(fit0.pose.translation_mm)
    # the same data with the world origin at the body's mean per-frame position
    c = np.nanmean(t0, 0)
    gc = dp.XrayGeometry(geometry.source_mm - c, geometry.detector_origin_mm - c,
                         geometry.detector_u, geometry.detector_v, geometry.pixel_spacing_mm,
                         geometry.shape)
    fit0c = dp.solve_sequence(body, jnp.asarray(px), gc)
    fsc = dp.solve_smoothed(body, jnp.asarray(px), gc, times_s=times, init=fit0c)
    first = int(np.flatnonzero(np.isfinite(q0).all(-1))[0])  # reference: first solved frame
    q_ref = q0[first]
    coords = fill_nan(to_coords(q0, t0, q_ref))
    poses = {"per-frame": (q0, t0),
             "smoothed": (np.asarray(fs.pose.quaternion_wxyz),
                          np.asarray(fs.pose.translation_mm)),
             SM_C: (np.asarray(fsc.pose.quaternion_wxyz),
                    np.asarray(fsc.pose.translation_mm) + c)}
    poses["BW 6 Hz"] = from_coords(butter(coords, 6.0, fps), q_ref)
    poses["MA 5"] = from_coords(moving_average(coords, 5), q_ref)
    grids = {"BW oracle": [from_coords(butter(coords, f, fps), q_ref) for f in BW_GRID],
             "MA oracle": [from_coords(moving_average(coords, int(w)), q_ref) for w in MA_GRID]}
    truth_np = (np.asarray(truth.quaternion_wxyz), np.asarray(truth.translation_mm))
    errs = {m: det_errors(truth_np, *p, frame) for m, p in poses.items()}
    # the NumPy error must be diffpose's own `truth.local(estimate)`
    e_dp = np.asarray(truth.local(fit0.pose))
    e_dp = np.concatenate([e_dp[:, :3] @ frame.T * DEG, e_dp[:, 3:] @ frame.T], -1)
    ok = np.isfinite(e_dp).all(-1)
    assert np.allclose(errs["per-frame"][ok], e_dp[ok], atol=1e-9), "error definition mismatch"
    r_sm, r_smc = (np.sqrt(np.mean(errs[m] ** 2, 0)) for m in ("smoothed", SM_C))
    grid_errs = {m: np.stack([det_errors(truth_np, *p, frame) for p in g])
                 for m, g in grids.items()}
    info = dict(ok=float(np.mean(np.asarray(fit0.status) == dp.Status.OK)),
                ambiguous=int(np.sum(np.asarray(fit0.status) == dp.Status.AMBIGUOUS)),
                sm_converged=bool(np.all(np.asarray(fs.converged))),
                sm_steps=int(np.asarray(fs.num_steps)[0]), q=np.asarray(fs.smoothing),
                smc_converged=bool(np.all(np.asarray(fsc.converged))),
                smc_steps=int(np.asarray(fsc.num_steps)[0]), qc=np.asarray(fsc.smoothing),
                origin_diff=float(np.max(np.abs(np.log(r_sm / r_smc)))),
                sigma_hat=float(fit0.sigma_px))
    return poses, grids, errs, grid_errs, info


# --- scenarios --------------------------------------------------------------------------------
def make_sequence(seed, sigma, phantom, cycles, profile="smooth"):
    return dp.simulate.knee_flexion_sequence(sigma_px=sigma, seed=seed, cycles=cycles,
                                             phantom=phantom, profile=profile)


def custom_pixels(seq, femur_pose, tibia_pose, sigma, seed):
    rng = np.random.default_rng(10_000 + seed)
    g = seq.geometry
    out = {}
    for name, body, pose in (("femur", seq.femur, femur_pose), ("tibia", seq.tibia, tibia_pose)):
        clean = np.asarray(dp.project(g, pose.apply(body.markers_mm)))
        out[name] = clean + sigma * rng.standard_normal(clean.shape)
    return out


def shifted(pose: dp.Pose, offset_world):
    return dp.Pose(pose.quaternion_wxyz, pose.translation_mm + jnp.asarray(offset_world))


def run_case(seq, pixels, truths, k, fps):
    """Both bodies with their first k beads. Returns per-body results and flexion series."""
    res = {}
    for name in ("femur", "tibia"):
        body = seq.bodies[name].subset(range(k))
        res[name] = estimate_body(body, pixels[name][:, :k], seq.geometry, seq.times_s, fps,
                                  truths[name])
    return res


# --- main -------------------------------------------------------------------------------------
def fmt(x, nd=4):
    if not np.isfinite(x):
        return "nan"
    if abs(x) >= 100:
        return f"{x:.0f}"
    if abs(x) >= 10:
        return f"{x:.1f}"
    return f"{x:.{nd}f}" if abs(x) < 1 else f"{x:.2f}" if nd > 2 else f"{x:.{nd}f}"


def table(header, rows, markdown):
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
    else:
        w = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
        lines = ["  ".join(h.ljust(w[i]) for i, h in enumerate(header))]
        lines += ["  ".join(c.ljust(w[i]) for i, c in enumerate(r)) for r in rows]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--beads", type=int, nargs="+", default=[4, 6, 8])
    ap.add_argument("--sigmas", type=float, nargs="+", default=[0.05, 0.1, 0.15, 0.3])
    ap.add_argument("--cycles", type=float, default=3)
    ap.add_argument("--min-spread", type=float, default=0.2,
                    help="minimum smallest/largest principal extent of the 4/6-bead prefixes")
    ap.add_argument("--out", type=Path, default=Path("experiments/output"))
    ap.add_argument("--markdown", action="store_true")
    ap.add_argument("--quick", action="store_true", help="2 seeds, k = 6, sigma = 0.15")
    ap.add_argument("--no-extra", action="store_true", help="skip the sharp-motion cases")
    args = ap.parse_args(argv)
    if args.quick:
        args.seeds, args.beads, args.sigmas = 2, [6], [0.15]
    key_k, key_sigma = 6, 0.15
    t_start = time.perf_counter()
    md = args.markdown
    print(f"# smoothing_knee: {platform.processor() or platform.machine()}, {os.cpu_count()} "
          f"CPUs, jax {jax.__version__} ({jax.default_backend()}), diffpose {dp.__version__}")
    print(f"# seeds {args.seeds}, beads {args.beads}, sigmas {args.sigmas}, cycles "
          f"{args.cycles}, 30 fps, 55° at 60°/s mean")

    phantoms = pick_phantoms(args.seeds, args.min_spread)
    print(f"# phantom seeds {[p for p, _, _ in phantoms]}; min spread ratio of the 4-bead "
          f"prefixes {min(min(r[0], r[2]) for _, _, r in phantoms):.2f}, 6-bead "
          f"{min(min(r[1], r[3]) for _, _, r in phantoms):.2f}")

    # results[(k, sigma)][body] = dict(errs: {method: [arrays]}, grid: {method: [arrays]}, ...)
    results = {}
    flex = {}
    infos = {}
    keep_plot = None
    for k in args.beads:
        for sigma in args.sigmas:
            acc = {b: {"errs": {m: [] for m in METHODS if "oracle" not in m},
                       "grid": {"BW oracle": [], "MA oracle": []}} for b in ("femur", "tibia")}
            fl = {"true": [], "speed": [], "frac": [], **{m: [] for m in METHODS}}
            inf = []
            for s, (_p, ph, _) in enumerate(phantoms):
                seq = make_sequence(s, sigma, ph, args.cycles)
                truths = seq.poses
                res = run_case(seq, seq.pixels, truths, k, seq.fps)
                for b in ("femur", "tibia"):
                    _, _, errs, gerrs, info = res[b]
                    for m, e in errs.items():
                        acc[b]["errs"][m].append(e)
                    for m, e in gerrs.items():
                        acc[b]["grid"][m].append(e)
                    inf.append(info)
                fl_true = seq.true_dofs[:, 0] * DEG
                fl["true"].append(fl_true)
                fl["speed"].append(np.gradient(fl_true, seq.times_s))
                fl["frac"].append(fl_true / fl_true.max())
                for m in FLEX_METHODS:
                    fl[m].append(flexion(*res["tibia"][0][m], *res["femur"][0][m]))
                if k == key_k and sigma == key_sigma and s == 0:
                    keep_plot = (seq, res)
            results[(k, sigma)] = acc
            flex[(k, sigma)] = fl
            infos[(k, sigma)] = inf
            print(f"# k={k} sigma={sigma}: done at {time.perf_counter() - t_start:.0f} s")

    # --- aggregate: RMSE per DOF (pooled over seeds and frames) ---
    rmse = {}
    oracle_choice = {}
    for key, acc in results.items():
        for b, a in acc.items():
            r = {m: np.sqrt(np.mean(np.concatenate(v) ** 2, 0)) for m, v in a["errs"].items()}
            for m, grid in (("BW oracle", BW_GRID), ("MA oracle", MA_GRID)):
                g = np.concatenate(a["grid"][m], axis=1)  # (G, T*seeds, 6)
                msq = np.mean(g**2, axis=1)  # (G, 6)
                idx = np.argmin(msq, axis=0)
                r[m] = np.sqrt(msq[idx, np.arange(6)])
                oracle_choice[(key, b, m)] = grid[idx]
            rmse[(key, b)] = r

    out = []
    key = (key_k, key_sigma)
    # Table 1: the key configuration, all methods
    if key in results:
        for b in ("femur", "tibia"):
            rows = []
            base = rmse[(key, b)]["per-frame"]
            for m in METHODS:
                r = rmse[(key, b)][m]
                rows.append([m] + [fmt(x) for x in r] + [fmt(x, 2) for x in base / r])
            hdr = ["method"] + [f"{d} ({u})" for d, u in zip(DOFS, UNITS)] + [
                f"÷ {d}" for d in DOFS]
            out.append(f"\n### {b}, {key_k} beads, σ = {key_sigma} px: RMSE per DOF and "
                       f"per-frame RMSE / method RMSE (÷)\n")
            out.append(table(hdr, rows, md))
            ch = {m: oracle_choice[(key, b, m)] for m in ("BW oracle", "MA oracle")}
            out.append(f"\noracle cut-offs (Hz) per DOF: {list(map(float, ch['BW oracle']))}; "
                       f"oracle MA windows (frames): {list(map(int, ch['MA oracle']))}")

    # Table 2: grid, per-frame RMSE and ratios for smoothed / BW 6 Hz / BW oracle
    for m in ("smoothed", SM_C, "BW 6 Hz", "BW oracle", "MA 5"):
        rows = []
        for b in ("femur", "tibia"):
            for k in args.beads:
                for sigma in args.sigmas:
                    r = rmse[((k, sigma), b)]
                    rows.append([b, str(k), f"{sigma}"] + [fmt(x, 2) for x in
                                                           r["per-frame"] / r[m]])
        out.append(f"\n### per-frame RMSE / {m} RMSE (> 1: better than per-frame)\n")
        out.append(table(["body", "beads", "σ px"] + list(DOFS), rows, md))
    rows = []
    for b in ("femur", "tibia"):
        for k in args.beads:
            for sigma in args.sigmas:
                r = rmse[((k, sigma), b)]
                rows.append([b, str(k), f"{sigma}"] + [fmt(x) for x in r["per-frame"]] + [
                    fmt(x) for x in r["smoothed"]])
    out.append("\n### RMSE: per-frame (first 6) and smoothed (last 6); rotation °, "
               "translation mm\n")
    out.append(table(["body", "beads", "σ px"] + [f"pf {d}" for d in DOFS] + [
        f"sm {d}" for d in DOFS], rows, md))

    # Table 3: flexion
    rows = []
    for (k, sigma), fl in flex.items():
        true = np.concatenate(fl["true"])
        speed = np.concatenate(fl["speed"])
        frac = np.concatenate(fl["frac"])
        fast = np.abs(speed) >= 0.9 * np.abs(speed).max()
        top = frac >= 0.97
        for m in FLEX_METHODS:
            e = np.concatenate(fl[m]) - true
            lag = -np.sum(e[fast] * speed[fast]) / np.sum(speed[fast] ** 2)
            # signed error along the motion direction at the fastest frames
            along = np.mean(e[fast] * np.sign(speed[fast]))
            rows.append([str(k), f"{sigma}", m, fmt(np.sqrt(np.mean(e**2))),
                         f"{1000 * lag:+.2f}", f"{along:+.4f}", f"{np.mean(e[top]):+.4f}",
                         fmt(np.max(np.abs(e)))])
    out.append("\n### flexion (femur relative to tibia): RMSE °, lag at peak speed (ms, "
               "+ = estimate behind), mean signed error along the motion at peak speed °, "
               "mean signed error at maximum flexion ° (− = undershoot), max |error| °\n")
    out.append(table(["beads", "σ px", "method", "RMSE °", "lag ms", "err @ speed °",
                      "err @ peak °", "max |err| °"], rows, md))

    # statuses
    rows = []
    for (k, sigma), inf in infos.items():
        rows.append([str(k), f"{sigma}", f"{100 * np.mean([i['ok'] for i in inf]):.1f}",
                     str(sum(i["ambiguous"] for i in inf)),
                     f"{sum(i['sm_converged'] for i in inf)}/{len(inf)}",
                     f"{np.mean([i['sm_steps'] for i in inf]):.1f}",
                     f"{np.median([i['sigma_hat'] for i in inf]):.4f}",
                     f"{sum(i['smc_converged'] for i in inf)}/{len(inf)}",
                     f"{np.mean([i['smc_steps'] for i in inf]):.1f}",
                     str(sum(i["origin_diff"] > np.log(1.05) for i in inf))])
    out.append("\n### statuses (both bodies, all seeds); last column: fits whose smoothed "
               "RMSE differs by > 5 % in some DOF between the two world origins\n")
    out.append(table(["beads", "σ px", "per-frame OK %", "AMBIGUOUS frames",
                      "smoothed converged", "mean GN steps", "median σ̂ px",
                      "origin@knee converged", "its mean GN steps", "RMSE differs > 5 %"],
                     rows, md))
    qs = np.array([i["q"] for inf in infos.values() for i in inf])
    qcs = np.array([i["qc"] for inf in infos.values() for i in inf])
    out.append("\nmedian automatic q per DOF (rad²/s³, mm²/s³), default origin: "
               + ", ".join(f"{d} {v:.3g}" for d, v in zip(DOFS, np.median(qs, 0)))
               + "; origin@knee: " + ", ".join(f"{d} {v:.3g}" for d, v in
                                               zip(DOFS, np.median(qcs, 0)))
               + "; smallest q_t_v / q_t_out, default origin: "
               + f"{qs[:, 4].min():.3g} / {qs[:, 5].min():.3g}, origin@knee: "
               + f"{qcs[:, 4].min():.3g} / {qcs[:, 5].min():.3g}")

    # --- sharp-motion cases ---
    sharp_plot = None
    if not args.no_extra:
        rows = []
        k, sigma = key_k, key_sigma
        cases = ("triangle", "step u", "step out", "sway out")
        for case in cases:
            per = {m: [] for m in METHODS if "oracle" not in m}
            win_all = {m: [] for m in per}
            whole = {m: [] for m in per}
            for s, (_p, ph, _) in enumerate(phantoms):
                if case == "triangle":
                    seq = make_sequence(s, sigma, ph, args.cycles, profile="triangle")
                    truths, pixels = seq.poses, seq.pixels
                    ev = np.flatnonzero(np.abs(np.diff(np.sign(np.diff(seq.true_dofs[:, 0]))))
                                        > 0) + 1
                    dof = 2
                    fl_true = seq.true_dofs[:, 0] * DEG
                else:
                    seq = make_sequence(s, 0.0, ph, args.cycles)
                    T = seq.num_frames
                    fem, tib = seq.femur_pose, seq.tibia_pose
                    if case.startswith("step"):
                        e0 = T // 2
                        ramp = np.clip((np.arange(T) - e0) / 2.0, 0.0, 1.0)
                        axis = np.array([1.0, 0, 0]) if case == "step u" else np.array(
                            [0, 0, 1.0])
                        fem = shifted(fem, 2.0 * ramp[:, None] * axis)
                        ev = np.array([e0 + 1])
                        dof = 3 if case == "step u" else 5
                    else:
                        frac = seq.true_dofs[:, 0] / seq.true_dofs[:, 0].max()
                        off = 10.0 * frac[:, None] * np.array([0, 0, 1.0])
                        fem, tib = shifted(fem, off), shifted(tib, off)
                        ev = np.flatnonzero(np.abs(np.diff(np.sign(np.diff(frac)))) > 0) + 1
                        dof = 5
                    truths = {"femur": fem, "tibia": tib}
                    pixels = custom_pixels(seq, fem, tib, sigma, s)
                res = run_case(seq, pixels, truths, k, seq.fps)
                near = np.zeros(seq.num_frames, bool)
                for e in ev:
                    near[max(e - 3, 0):e + 4] = True
                for m in per:
                    if case == "triangle":
                        err = flexion(*res["tibia"][0][m], *res["femur"][0][m]) - fl_true
                    else:
                        err = res["femur"][2][m][:, dof]
                    per[m].append(np.max(np.abs(err[near])))
                    win_all[m].append(err[near])
                    whole[m].append(err)
                if s == 0 and case == "step out":
                    sharp_plot = (seq, truths, res, dof, ev)
            what = {"triangle": "flexion °", "step u": "femur t_u mm",
                    "step out": "femur t_out mm", "sway out": "femur t_out mm"}[case]
            for m in per:
                rows.append([case, what, m, fmt(np.mean(per[m])),
                             fmt(np.mean(per["per-frame"]) / np.mean(per[m]), 2),
                             fmt(np.sqrt(np.mean(np.concatenate(win_all[m]) ** 2))),
                             fmt(np.sqrt(np.mean(np.concatenate(whole[m]) ** 2)))])
        out.append(f"\n### sharp motion ({key_k} beads, σ = {key_sigma} px): peak |error| "
                   "within ±3 frames of each event (velocity reversal / step / turning point), "
                   "mean over seeds; RMSE near the events and over the whole sequence\n")
        out.append(table(["case", "quantity", "method", "peak |err| near event",
                          "per-frame / method", "RMSE near event", "RMSE whole"], rows, md))

    print("\n".join(out))

    # --- plot ---
    if keep_plot is not None:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        seq, res = keep_plot
        args.out.mkdir(parents=True, exist_ok=True)
        nrow = 3 if sharp_plot is not None else 2
        fig, ax = plt.subplots(nrow, 1, figsize=(9, 3.2 * nrow), sharex=False)
        t = seq.times_s
        frame = np.asarray(seq.geometry.detector_frame())
        true_out = np.asarray(seq.femur_pose.translation_mm) @ frame[2]
        ax[0].plot(t, true_out, "k-", lw=2, label="truth")
        sty = {"per-frame": ("tab:gray", "."), "BW 6 Hz": ("tab:blue", "-"),
               "MA 5": ("tab:green", "-"), "smoothed": ("tab:red", "-"),
               SM_C: ("tab:purple", "--")}
        for m in ("per-frame", "BW 6 Hz", "smoothed", SM_C):
            c, ls = sty[m]
            ax[0].plot(t, res["femur"][0][m][1] @ frame[2], ls, color=c, lw=1.2, ms=3, label=m)
        ax[0].set_ylabel("femur out-of-plane t (mm)")
        ax[0].set_title(f"femur, {key_k} beads, σ = {key_sigma} px, seed 0")
        ax[0].legend(ncol=5, fontsize=8)
        fl_true = seq.true_dofs[:, 0] * DEG
        for m in FLEX_METHODS:
            c, ls = sty[m]
            ax[1].plot(t, flexion(*res["tibia"][0][m], *res["femur"][0][m]) - fl_true, ls,
                       color=c, lw=1.0, ms=3, label=m)
        ax2 = ax[1].twinx()
        ax2.plot(t, fl_true, color="k", lw=0.6, alpha=0.3)
        ax2.set_ylabel("true flexion (°)", color="0.5")
        ax[1].axhline(0, color="k", lw=0.5)
        ax[1].set_ylabel("flexion error (°)")
        ax[1].legend(ncol=5, fontsize=8)
        ax[1].set_xlabel("time (s)")
        if sharp_plot is not None:
            seq2, truths2, res2, dof, ev = sharp_plot
            t2 = seq2.times_s
            sl = slice(max(ev[0] - 25, 0), ev[0] + 25)
            ax[2].plot(t2[sl], (np.asarray(truths2["femur"].translation_mm) @ frame[2])[sl],
                       "k-", lw=2, label="truth")
            for m in ("per-frame", "BW 6 Hz", "smoothed", SM_C):
                c, ls = sty[m]
                ax[2].plot(t2[sl], (res2["femur"][0][m][1] @ frame[2])[sl], ls, color=c,
                           lw=1.2, ms=3, label=m)
            ax[2].set_ylabel("femur out-of-plane t (mm)")
            ax[2].set_title("sharp motion: 2 mm out-of-plane step over 2 frames (seed 0)")
            ax[2].set_xlabel("time (s)")
            ax[2].legend(ncol=5, fontsize=8)
        fig.tight_layout()
        name = args.out / "smoothing_knee.png"
        fig.savefig(name, dpi=120)
        print(f"\n# wrote {name}")
    print(f"# total {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
