"""Thesis §3.2.5 in simulation: the dynamic assessment of bias and precision.

The femur's eight beads are split into two 4-bead rigid bodies fixed to the same bone, so
their true relative motion is zero; the knee flexes 0–55–0° at 60°/s in a 30 fps flat-panel
cine (3 ms pulses: motion blur included). Both bodies are tracked from the rendered frames and
the motion of body A relative to body B is reported per DOF (translations along the detector
axes u, v and out of plane, rotations about them), as bias, SD and 95 % prediction interval
(1.96 SD), next to Table 3-2 (t_z and its row are the thesis' out-of-plane axis).

    python experiments/tracking_knee_dynamic.py [--trials 3] [--cycles 3] [--markdown]
"""

from __future__ import annotations

import argparse

import numpy as np

import diffpose as dp
from diffpose.simulate import ImagingParams, SceneBody, knee_anatomy, render_frames

THESIS = {  # Table 3-2: bias, SD (translations µm, rotations 1e-3 degrees)
    "bias": (0.0, -0.2, 0.2, 0.1, 0.0, 0.0),
    "sd": (14.5, 12.9, 433.3, 25.9, 27.0, 23.8),
}


def trial(seed: int, cycles: float, dose: float):
    seq = dp.simulate.knee_flexion_sequence(fps=30.0, cycles=cycles, seed=seed)
    m = np.asarray(seq.femur.markers_mm)
    order = np.argsort(m[:, 2])  # proximal-distal split: two well-spread 4-bead sets
    a = dp.RigidBody(m[np.sort(order[::2])], 0.5, name="femur_a")
    b = dp.RigidBody(m[np.sort(order[1::2])], 0.5, name="femur_b")
    anat = knee_anatomy()
    scene = [SceneBody.of(seq.femur, seq.femur_pose, anatomy=anat["femur"]),
             SceneBody.of(seq.tibia, seq.tibia_pose, anatomy=anat["tibia"])]
    frames, truth = render_frames(seq.geometry, scene,
                                  ImagingParams.flat_panel(photons_per_pixel=dose), seed,
                                  times_s=seq.times_s)
    femur_px = truth["femur"].centres_px
    idx_a, idx_b = np.sort(order[::2]), np.sort(order[1::2])
    clicks = {"femur_a": np.round(femur_px[0, idx_a]), "femur_b": np.round(femur_px[0, idx_b])}
    tr = dp.track(frames, [a, b], seq.geometry, clicks, times_s=seq.times_s)
    rel = dp.relative_pose(tr.poses["femur_b"], tr.poses["femur_a"])
    # A's frame is the femur frame for both bodies: the true relative pose is the identity.
    frame = np.asarray(seq.geometry.detector_frame())
    rb = np.asarray(tr.poses["femur_b"].rotation_matrix())
    t_world = np.einsum("tij,tj->ti", rb, np.asarray(rel.translation_mm))
    r_world = np.einsum("tij,tj->ti", rb, np.asarray(rel.rotvec))
    err = np.concatenate([t_world @ frame.T * 1e3, np.degrees(r_world @ frame.T) * 1e3], axis=1)
    ok = tr.tracked("femur_a") & tr.tracked("femur_b")
    for n in ("femur_a", "femur_b"):
        ok &= np.asarray(tr.fits[n].status) == dp.Status.OK
    pred = np.sqrt(np.asarray(tr.fits["femur_a"].std_detector(seq.geometry)["t_out"]) ** 2
                   + np.asarray(tr.fits["femur_b"].std_detector(seq.geometry)["t_out"]) ** 2)
    return err[ok], int(ok.size), float(np.nanmean(pred[ok]) * 1e3)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--cycles", type=float, default=3.0)
    ap.add_argument("--dose", type=float, default=4000.0, help="photons per pixel")
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args(argv)
    errs, total, preds = [], 0, []
    for s in range(args.trials):
        e, n, p = trial(s, args.cycles, args.dose)
        errs.append(e)
        total += n
        preds.append(p)
    e = np.concatenate(errs)
    bias, sd = e.mean(axis=0), e.std(axis=0, ddof=1)
    se = sd / np.sqrt(len(e))
    names = ("t_u (µm)", "t_v (µm)", "t_out (µm)", "R_u (1e-3°)", "R_v (1e-3°)",
             "R_out (1e-3°)")
    thesis_order = (0, 1, 2, 3, 4, 5)
    if args.markdown:
        print(f"{args.trials} trials, {len(e)} of {total} frames used (both bodies tracked, "
              f"status OK), {args.dose:g} photons/pixel; relative motion of two 4-bead bodies "
              f"on one femur; thesis Table 3-2 in brackets (its t_z = our out-of-plane)\n")
        print("| DOF | bias (± SE) | SD | 95 % PI | thesis bias | thesis SD | thesis 95 % PI |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for i, name in enumerate(names):
            j = thesis_order[i]
            print(f"| {name} | {bias[i]:.1f} ± {se[i]:.1f} | {sd[i]:.1f} | "
                  f"{1.96 * sd[i]:.1f} | {THESIS['bias'][j]} | {THESIS['sd'][j]} | "
                  f"{1.96 * THESIS['sd'][j]:.1f} |")
        print(f"\npredicted out-of-plane SD of the difference (mean of √(σ_A² + σ_B²)): "
              f"{np.mean(preds):.1f} µm")
    else:
        print(f"{len(e)} of {total} frames used")
        for i, name in enumerate(names):
            print(f"  {name:<14} bias {bias[i]:8.2f} ± {se[i]:.2f}   SD {sd[i]:8.2f}   "
                  f"95% PI {1.96 * sd[i]:8.2f}   (thesis bias {THESIS['bias'][i]}, SD "
                  f"{THESIS['sd'][i]})")
        print(f"  predicted out-of-plane SD of the difference: {np.mean(preds):.1f} µm")


if __name__ == "__main__":
    main()
