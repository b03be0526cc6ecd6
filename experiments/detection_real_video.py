"""Bead detection on real and simulated image-intensifier frames: the thesis method vs the
default (top-hat background removal + bead-profile fit), issue 12 §1.

Real data: the XROMM pig-feeding trial in `../shared/data/xromm_pig_trial01/` (two MJPEG
cameras, 25 frames of 1024², dark beads of ~2–3 px radius) with XMALab's 2D points as the
reference (±0.5–1 px). For every frame and every bead XMALab tracked, the detector is given a
prediction — XMALab's point in the previous frame ("previous"), or the same frame's point
offset by 3 px in a random direction ("offset 3 px") — and a bead counts as found when the
detection lies within 2 px of XMALab's point. "full frame" is `detect_blobs` with no
prediction (what `find_bodies` starts from): a point counts when a blob lies within 2 px.

Simulated: `diffpose.simulate.simulate_edge_cases` (bone edges crossing beads, beads on
cortical bone, overlapping pairs, clear beads; intensifier blur, glare, vignetting and
distortion; JPEG quality 60–95), predictions = truth offset by 0–3 px; found within 2 px of
the truth, centroid errors of the found beads.

Hard bands: `tests/test_detect.py::_beads_on_hard_bands` (5 hard-edged dark bands 3-8 px wide
and 40 grey levels deep through a 240² noise field, 10 beads as dark centred on them; 30
frames), predictions = truth + N(0, 1 px): `detect_markers` with and without its second look
(line openings) at windows whose components all failed the area/shape tests. Printed without
the real data too.

Run: `python experiments/detection_real_video.py` (about a minute); overlays of a few real
frames go to `experiments/output/detection_overlay_cam*.png` (green: XMALab, red: detected).
"""

from __future__ import annotations

import csv
import functools
import pathlib
import sys
import time

import cv2
import numpy as np

import diffpose as dp

DATA = pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "xromm_pig_trial01"
OUT = pathlib.Path(__file__).resolve().parent / "output"
METHODS = {"thesis": dp.DetectionParams(polarity="dark", method="thesis"),
           "tophat (default)": dp.DetectionParams(polarity="dark")}
RADIUS_PX = 2.5


def read_points(path):
    """XMALab 2D points CSV → (markers, {camera: (T, n, 2)}), NaN where untracked."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    values = np.array([[float(x) if x.strip() not in ("", "NaN", "nan") else np.nan
                        for x in r] for r in rows[1:]])
    markers = []
    for c in header:
        name = c.rsplit("_cam", 1)[0]
        if name not in markers:
            markers.append(name)
    out = {}
    for cam in (1, 2):
        cols = [(header.index(f"{m}_cam{cam}_X"), header.index(f"{m}_cam{cam}_Y"))
                for m in markers]
        out[cam] = np.stack([values[:, [a, b]] for a, b in cols], axis=1)
    return markers, out


def read_video(path):
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame[..., 0] if frame.ndim == 3 else frame)
    cap.release()
    return np.asarray(frames)


def predictions(ref, mode, rng):
    if mode == "previous":
        return np.concatenate([ref[:1], ref[:-1]], axis=0)
    a = rng.uniform(0, 2 * np.pi, ref.shape[:2])
    return ref + 3.0 * np.stack([np.cos(a), np.sin(a)], axis=-1)


def score_real(frames, ref, params, mode, seed=0):
    rng = np.random.default_rng(seed)
    pred = predictions(ref, mode, rng)
    hits, total, errs, dets, secs = 0, 0, [], [], 0.0
    for t in range(len(frames)):
        vis = np.all(np.isfinite(ref[t]), axis=1) & np.all(np.isfinite(pred[t]), axis=1)
        t0 = time.perf_counter()
        det = dp.detect_markers(frames[t], np.where(vis[:, None], pred[t], np.nan), RADIUS_PX,
                                params=params)
        secs += time.perf_counter() - t0
        e = np.linalg.norm(det.centroids_px - ref[t], axis=1)
        ok = vis & (e < 2.0)
        hits += int(ok.sum())
        total += int(vis.sum())
        errs.append(e[ok])
        dets.append(det.centroids_px)
    return (hits / total, total, float(np.median(np.concatenate(errs))), np.asarray(dets),
            1e3 * secs / len(frames))


def score_full_frame(frames, ref, params):
    """Full-frame detection (`detect_blobs`, no prediction: what `find_bodies` starts from):
    share of XMALab's points within 2 px of a blob, median blob count per frame."""
    hits = total = 0
    counts = []
    for t in range(len(frames)):
        blobs = dp.detect_blobs(frames[t], RADIUS_PX, params=params, max_blobs=200)
        counts.append(len(blobs))
        vis = np.all(np.isfinite(ref[t]), axis=1)
        if len(blobs):
            d = np.linalg.norm(ref[t][vis][:, None] - blobs[None], axis=2).min(axis=1)
            hits += int(np.count_nonzero(d < 2.0))
        total += int(vis.sum())
    return hits / total, total, float(np.median(counts))


def score_sim(cine, params, seed=1):
    rng = np.random.default_rng(seed)
    truth = cine.truth["bone"]
    kind = cine.extras["kind"]
    found, err, kinds = [], [], []
    for t in range(cine.num_frames):
        a = rng.uniform(0, 2 * np.pi, kind.size)
        d = rng.uniform(0, 3, kind.size)
        pred = truth.centres_px[t] + d[:, None] * np.stack([np.cos(a), np.sin(a)], axis=1)
        det = dp.detect_markers(cine.frames[t], pred, truth.radius_px[t], params=params)
        e = np.linalg.norm(det.centroids_px - truth.centres_px[t], axis=1)
        v = truth.visible[t]
        found.append((e < 2.0)[v])
        err.append(np.where(det.found, e, np.nan)[v])
        kinds.append(kind[v])
    return np.concatenate(found), np.concatenate(err), np.concatenate(kinds)


def overlay(frame, ref, det, path, box):
    """Crop `box = (u0, v0, size)` of a frame, 4× enlarged, XMALab (green) vs detections
    (red crosses)."""
    u0, v0, size = box
    crop = frame[v0:v0 + size, u0:u0 + size]
    z = 4
    img = cv2.cvtColor(cv2.resize(crop, None, fx=z, fy=z, interpolation=cv2.INTER_NEAREST),
                       cv2.COLOR_GRAY2BGR)

    def at(uv):  # pixel centre (u, v) → enlarged image coordinates
        return int(round((uv[0] - u0 + 0.5) * z - 0.5)), int(round((uv[1] - v0 + 0.5) * z - 0.5))

    for uv in ref:
        if np.all(np.isfinite(uv)):
            cv2.circle(img, at(uv), 4 * z, (0, 200, 0), 1, cv2.LINE_AA)
    for uv in det:
        if np.all(np.isfinite(uv)):
            x, y = at(uv)
            cv2.line(img, (x - 6, y), (x + 6, y), (0, 0, 255), 1)
            cv2.line(img, (x, y - 6), (x, y + 6), (0, 0, 255), 1)
    cv2.imwrite(str(path), img)


def score_hard_bands(frames=30):
    """(found within 2 px, wrong blob, centroid errors of the found) over `frames` frames of
    beads on hard bands, `detect_markers` with (`second=True`) and without its second look."""
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
    from test_detect import _beads_on_hard_bands

    from diffpose.images import _detect

    params = dp.DetectionParams(polarity="dark")
    out = {}
    real = _detect._candidates
    for second in (False, True):
        # the first pass alone: detect_markers' candidates without the second look
        _detect._candidates = functools.partial(real, second=second)
        try:
            found = wrong = total = 0
            err = []
            for seed in range(frames):
                img, pts = _beads_on_hard_bands(seed)
                pred = pts + np.random.default_rng(seed).normal(0, 1.0, pts.shape)
                d = dp.detect_markers(img, pred, RADIUS_PX, params=params)
                e = np.linalg.norm(d.centroids_px - pts, axis=1)
                found += int(np.sum(d.found & (e < 2.0)))
                wrong += int(np.sum(d.found & (e >= 2.0)))
                total += len(pts)
                err += list(e[d.found & (e < 2.0)])
        finally:
            _detect._candidates = real
        out[second] = (found, wrong, total, np.asarray(err))
    return out


def print_hard_bands():
    print("Beads on hard bands (tests' _beads_on_hard_bands, 30 frames, prediction + N(0, 1 px))")
    for second, (found, wrong, total, err) in score_hard_bands().items():
        label = "with the second look" if second else "first pass only"
        errs = (f"centroid error median {np.median(err):.3f}, 90th pct "
                f"{np.percentile(err, 90):.3f}, 99th pct {np.percentile(err, 99):.3f} px"
                if err.size >= 20 else "")
        print(f"  {label:<22} found {found:3d} of {total}, wrong blob {wrong:2d}   {errs}")


def main():
    if not DATA.is_dir():
        print(f"no data at {DATA}: the real-video rows are skipped")
        print_hard_bands()
        return
    OUT.mkdir(exist_ok=True)
    markers, ref = read_points(DATA / "trial01_2dpts.csv")
    print("Real XROMM video (found within 2 px of XMALab's point; median distance of those)")
    for cam in (1, 2):
        frames = read_video(DATA / f"20061229susD_Trial01_cam{cam}_reduced.avi")
        for mode in ("previous", "offset 3 px"):
            for label, params in METHODS.items():
                rate, total, med, dets, ms = score_real(frames, ref[cam], params, mode)
                print(f"  cam{cam}  {mode:<12} {label:<17} {100 * rate:6.2f}% of {total:4d}"
                      f"   median {med:.2f} px   {ms:.1f} ms/frame")
                if mode == "previous" and label.startswith("tophat"):
                    r = ref[cam][12]
                    ok = np.all(np.isfinite(r), axis=1)
                    c = np.nanmean(r[ok], axis=0)
                    size = 320
                    u0 = int(np.clip(c[0] - size / 2, 0, frames.shape[2] - size))
                    v0 = int(np.clip(c[1] - size / 2, 0, frames.shape[1] - size))
                    overlay(frames[12], r, dets[12], OUT / f"detection_overlay_cam{cam}.png",
                            (u0, v0, size))
        rate, total, nblobs = score_full_frame(frames, ref[cam], METHODS["tophat (default)"])
        print(f"  cam{cam}  full frame   tophat (default)  {100 * rate:6.2f}% of {total:4d}"
              f"   median {nblobs:.0f} blobs per frame")
    cine = dp.simulate.simulate_edge_cases(30, seed=0)
    print("Simulated edge-heavy set (simulate_edge_cases, 30 frames, JPEG q 60–95)")
    for label, params in METHODS.items():
        found, err, kinds = score_sim(cine, params)
        print(f"  {label:<17} found {100 * found.mean():6.2f}% of {found.size}")
        for k in ("edge", "cortical", "clear", "overlap"):
            s = kinds == k
            e = err[s & found]
            print(f"    {k:<9} found {100 * found[s].mean():6.2f}% of {s.sum():4d}   centroid "
                  f"error median {np.median(e):.3f} px, 99th pct {np.percentile(e, 99):.3f} px")
        s = (kinds != "overlap") & found
        print(f"    all but overlap: median {np.median(err[s]):.3f} px, 99th pct "
              f"{np.percentile(err[s], 99):.3f} px")
    print_hard_bands()


if __name__ == "__main__":
    main()
