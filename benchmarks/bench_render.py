"""Rendering speed of the radiograph simulator (ms per 1000 × 1000 frame) and bead contrast.

Scene: the knee flexion sequence (2 bodies × 8 one-millimetre beads, 1000 × 1000 pixels of
0.2 mm). Every configuration renders the same frames in this process; the table prints
ms/frame, frames/s and the ratio to the baseline, the noise draw alone (one standard-normal
1000 × 1000 float32 frame, the floor of any renderer with per-pixel noise).

The second table gives, per preset, each bead's contrast (|centre 3 × 3 mean − ring median|,
pixel values), the noise SD around it (from two noise realisations of the same frame) and
their ratio (CNR), medians over the 16 beads of frame 0, and the RMS error (px) of an
oracle-windowed reference centroid (quadratic background removed, intensity-weighted,
window centred on the truth) over 6 frames: how much the images themselves (noise,
anatomy, blur) limit centroiding.

    python benchmarks/bench_render.py [--frames 60] [--repeats 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import cv2
import numpy as np

from diffpose.simulate import knee_flexion_sequence

try:  # public names once the package re-exports them
    from diffpose.simulate import ImagingParams, Renderer
except ImportError:  # pragma: no cover - until simulate/__init__.py exports them
    from diffpose.simulate import ImagingParams, Renderer


def per_frame_ms(fn, frames: int, repeats: int) -> float:
    fn(0)  # warm caches (distortion maps, kernels)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(frames):
            fn(k)
        best = min(best, (time.perf_counter() - t0) / frames)
    return 1e3 * best


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    seq = knee_flexion_sequence(cycles=1)
    frames = min(args.frames, seq.num_frames)

    z = np.empty((1000, 1000), np.float32)
    baseline = per_frame_ms(lambda k: cv2.randn(z, 0.0, 1.0), frames, args.repeats)

    fp = ImagingParams.flat_panel()
    configs = {
        "flat panel (default: anatomy, blur 3 ms, log, 12 bit)": fp,
        "flat panel, 8 bit": dataclasses.replace(fp, bit_depth=8),
        "flat panel, no motion blur": dataclasses.replace(fp, exposure_s=0.0),
        "flat background, linear, no blur": dataclasses.replace(
            fp, background="flat", exposure_s=0.0, response="linear"),
        "intensifier (distortion, field, vignetting)": ImagingParams.image_intensifier(
            (1000, 1000)),
        "flat panel, exact Poisson": dataclasses.replace(fp, exact_poisson=True),
    }
    print(f"knee scene: {frames} frames of 1000 x 1000, 2 x 8 beads; cv2.getNumThreads() = "
          f"{cv2.getNumThreads()}")
    print(f"baseline (one N(0,1) noise frame): {baseline:.2f} ms")
    print(f"{'configuration':55s} {'ms/frame':>9s} {'frames/s':>9s} {'x baseline':>11s}")
    for name, params in configs.items():
        r = Renderer(seq.geometry, seq, params, seed=0)
        ms = per_frame_ms(r.frame, frames, args.repeats)
        print(f"{name:55s} {ms:9.2f} {1e3 / ms:9.1f} {ms / baseline:11.2f}")
        t0 = time.perf_counter()
        Renderer(seq.geometry, seq, params, seed=1)
        print(f"{'  (set-up of a new sequence, once)':55s} "
              f"{1e3 * (time.perf_counter() - t0):9.0f} ms")
    contrast_table()


def _reference_centroid(img, u, v, r):
    """Intensity-weighted centroid over a disc of 1.6 r around the true centre, after
    removing a quadratic background fitted to the ring beyond 1.8 r (an oracle-windowed
    reference, not a detector: it tells how much the image itself limits centroiding)."""
    iu, iv = int(round(u)), int(round(v))
    w = int(np.ceil(2.5 * r)) + 3
    p = img[iv - w:iv + w + 1, iu - w:iu + w + 1]
    yy, xx = np.mgrid[-w:w + 1, -w:w + 1].astype(float)
    ring = np.hypot(xx, yy) > 1.8 * r
    basis = np.stack([np.ones_like(xx), xx, yy, xx ** 2, yy ** 2, xx * yy], -1)
    coef = np.linalg.lstsq(basis[ring], p[ring], rcond=None)[0]
    wgt = np.clip(p - basis @ coef, 0, None) * (np.hypot(xx + iu - u, yy + iv - v) < 1.6 * r)
    return np.array([(xx * wgt).sum(), (yy * wgt).sum()]) / wgt.sum() + (iu, iv)


def bead_contrast(geometry, seq, params, frames=6):
    """Medians over the knee's beads of (contrast, noise SD, CNR) in frame 0 and the RMS
    reference-centroid error over `frames` frames."""
    a = Renderer(geometry, seq, params, seed=0)
    b = Renderer(geometry, seq, params, seed=1)
    sign = 1.0 if params.polarity == "bright" else -1.0
    fa, fb = a.frame(0).astype(float), b.frame(0).astype(float)
    out, errs = [], []
    for t in a.truth.values():
        for (u, v), r in zip(np.rint(t.centres_px[0]).astype(int), t.radius_px[0]):
            w = int(np.ceil(2.5 * r)) + 2
            patch = fa[v - w:v + w + 1, u - w:u + w + 1]
            yy, xx = np.mgrid[-w:w + 1, -w:w + 1]
            ring = patch[np.hypot(xx, yy) > 1.8 * r]
            contrast = abs(fa[v - 1:v + 2, u - 1:u + 2].mean() - np.median(ring))
            d = (fa - fb)[v - w:v + w + 1, u - w:u + w + 1][np.hypot(xx, yy) > 1.8 * r]
            sd = d.std() / np.sqrt(2.0)
            out.append((contrast, sd, contrast / sd if sd > 0 else np.inf))
    for k in range(min(frames, len(a))):
        img = sign * a.frame(k).astype(float)
        for t in a.truth.values():
            for (u, v), r, vis in zip(t.centres_px[k], t.radius_px[k], t.visible[k]):
                if vis:
                    errs.append(_reference_centroid(img, u, v, r) - (u, v))
    rms = float(np.sqrt(np.mean(np.sum(np.square(errs), axis=1))))
    return (*np.median(np.array(out), axis=0), rms)


def contrast_table():
    seq = knee_flexion_sequence(cycles=0.2)
    ii_geom = type(seq.geometry).from_sid(1100.0, 0.4, (500, 500))
    presets = {
        "flat panel (12 bit, 4000 photons)": (seq.geometry, ImagingParams.flat_panel()),
        "flat panel 8 bit": (seq.geometry, ImagingParams.flat_panel(bit_depth=8)),
        "flat panel, flat background": (seq.geometry,
                                        ImagingParams.flat_panel(background="flat")),
        "fluoroscopy (0.1 mAs, 130 photons, 8 bit)": (seq.geometry,
                                                       ImagingParams.fluoroscopy()),
        "intensifier (500 x 500 of 0.4 mm, 3.7 px beads)": (
            ii_geom, ImagingParams.image_intensifier((500, 500))),
    }
    print()
    print(f"{'preset (knee)':50s} {'contrast':>9s} {'noise SD':>9s} {'CNR':>6s} "
          f"{'ref. centroid RMS px':>21s}")
    for name, (geom, params) in presets.items():
        c, sd, cnr, rms = bead_contrast(geom, seq, params)
        print(f"{name:50s} {c:9.1f} {sd:9.2f} {cnr:6.1f} {rms:21.3f}")


if __name__ == "__main__":
    main()
