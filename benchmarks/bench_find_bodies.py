"""Benchmark: automatic bead identification (`diffpose.find_bodies`) on simulated frames.

Scenes (issue 12 §2): knee (femur + tibia, 8 beads each), stylus (5) + skull (6), three
bodies of 5 beads; every body at a random orientation 700-800 mm from the source, 1-2 beads
hidden per body (≥ 4 stay), 20 clutter beads (0.4-0.8 mm) elsewhere, 1000 × 1000 flat-panel
frames (12 bits, texture background). Counts per body: correct (every reported bead within
1 px of its true blob, no hidden bead reported), wrong and confident (FOUND but not
correct), not confident (any other status). Times are per frame, detection included, of a
second call on the same frame (compilation excluded: a new shape bucket compiles once).
`sigma_px` is the calibrated centroid noise of these frames (tests' `SIGMA`). "symmetric":
the visible beads have a distance-preserving relabelling, so no image can identify them
(reported AMBIGUOUS).
"err px": RMS per axis of the correct matches' blob centroids against the true projections
(what `sigma_px` should be).
`--bones 4 --jpeg 75`: the hard case of docs/find_bodies.md (beads over cortical capsules,
8-bit JPEG frames). `--absent`: the scene's last body is left out of the image but still
looked for: for it "correct" means not FOUND, "wrong+conf" FOUND (on clutter).
`--presence-odds`: find_bodies' prior odds of each body being in the image (default 1, the
function's; `track`'s start uses 100).

    python benchmarks/bench_find_bodies.py [--frames 100] [--seed 0] [--sigma 0.05]
        [--no-size-evidence]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_find_bodies import GEOMETRY, SIGMA, bodies_of, check, make_scene  # noqa: E402

import diffpose as dp  # noqa: E402


def symmetric(markers, visible, tol_mm=0.5):
    """True when a non-identity relabelling of the visible beads keeps every pairwise
    distance (within `tol_mm`): then no image can tell the beads apart (e.g. the stylus'
    four coplanar square corners when its fifth ball is hidden)."""
    import itertools

    m = np.asarray(markers)[visible]
    d = np.linalg.norm(m[:, None] - m[None], axis=2)
    for p in itertools.permutations(range(len(m))):
        if list(p) != list(range(len(m))) and np.all(np.abs(d[np.ix_(p, p)] - d) < tol_mm):
            return True
    return False


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100, help="frames per scene kind")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenes", default="knee,stylus,three",
                    help="comma-separated scene kinds (knee, stylus, three)")
    ap.add_argument("--sigma", type=float, default=SIGMA,
                    help=f"sigma_px passed to find_bodies (default {SIGMA}, the tests'; the "
                         f"frames' measured centroid error is printed)")
    ap.add_argument("--bones", type=int, default=0,
                    help="cortical capsules crossing each frame (beads over bone edges)")
    ap.add_argument("--jpeg", type=int, default=0,
                    help="scale each frame to 8 bits and JPEG-compress it at this quality")
    ap.add_argument("--min-contrast", type=float, default=6.0,
                    help="find_bodies' detection threshold (robust SDs)")
    ap.add_argument("--no-size-evidence", action="store_true",
                    help="score labellings by geometry alone (find_bodies(size_evidence=False))")
    ap.add_argument("--absent", action="store_true",
                    help="leave each scene's last body out of the image, still looking for it")
    ap.add_argument("--presence-odds", type=float, default=1.0,
                    help="find_bodies(presence_odds=...)")
    args = ap.parse_args(argv)
    opts = dict(sigma_px=args.sigma, size_evidence=not args.no_size_evidence,
                min_contrast=args.min_contrast, presence_odds=args.presence_odds)

    def scene(kind, seed):
        if args.absent:  # the bodies make_scene would draw; the last one not rendered
            bodies = bodies_of(kind, np.random.default_rng(seed))
            img, _, truth = make_scene(kind, seed, bones=args.bones, bodies=bodies[:-1])
        else:
            img, bodies, truth = make_scene(kind, seed, bones=args.bones)
        if args.jpeg:
            import cv2

            grey = np.clip(img / max(float(img.max()), 1.0) * 255.0, 0, 255).astype(np.uint8)
            ok, buf = cv2.imencode(".jpg", grey, [cv2.IMWRITE_JPEG_QUALITY, args.jpeg])
            img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
        return img, bodies, truth

    dp.enable_compilation_cache()
    print(f"{'scene':8s} {'bodies':>6s} {'correct':>8s} {'wrong+conf':>10s} {'unsure':>7s} "
          f"{'of which symmetric':>18s} {'median s':>9s} {'p90 s':>7s} {'detect s':>9s} "
          f"{'err px':>8s}")
    for kind in args.scenes.split(","):
        img, bodies, _ = scene(kind, 10**6 + args.seed)
        dp.find_bodies(img, bodies, GEOMETRY, **opts)  # warm-up: compilation
        correct = wrong = total = inherent = 0
        times, det, errs = [], [], []
        failures = []
        for k in range(args.frames):
            seed = args.seed * 100_000 + k
            img, bodies, truth = scene(kind, seed)
            t0 = time.perf_counter()
            dp.detect_blobs(img, 0.5 * np.sqrt(1.1 * 2.0) / 0.2)
            det.append(time.perf_counter() - t0)
            matches = dp.find_bodies(img, bodies, GEOMETRY, **opts)
            # timed on a second call: a new shape bucket (blob count, hypotheses, family
            # size) compiles on its first call; a tracked trial's bodies keep theirs
            t0 = time.perf_counter()
            dp.find_bodies(img, bodies, GEOMETRY, **opts)
            times.append(time.perf_counter() - t0)
            for m in matches:
                c, w = check(m, truth) if m.name in truth else (not m.found, m.found)
                if c and m.found:
                    seen = np.all(np.isfinite(m.pixels), axis=1)
                    errs.append((m.pixels - truth[m.name][1])[seen])
                correct += c
                wrong += w
                total += 1
                if not c:
                    body = next(b for b in bodies if b.name == m.name)
                    sym = m.name in truth and symmetric(body.markers_mm, truth[m.name][2])
                    inherent += sym and not w
                    failures.append((not w, seed, m.name, m.status.name,
                                     "symmetric" if sym else "", m.message))
        t = np.array(times)
        e = np.concatenate(errs) if errs else np.full((1, 2), np.nan)
        print(f"{kind:8s} {total:6d} {correct / total:8.1%} {wrong / total:10.2%} "
              f"{(total - correct - wrong) / total:7.1%} {inherent / total:18.1%} "
              f"{np.median(t):9.3f} "
              f"{np.quantile(t, 0.9):7.3f} {np.median(det):9.3f} {np.sqrt(np.mean(e ** 2)):8.3f}")
        # wrong-and-confident ones first, then the first of the others
        for f in sorted(failures, key=lambda f: f[0])[:20]:
            print("   ", *f[1:])


if __name__ == "__main__":
    main()
