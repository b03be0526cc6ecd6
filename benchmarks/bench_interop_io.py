"""Trial files in and out at a real trial's size: read/write times and round-trip errors.

    python benchmarks/bench_interop_io.py [--frames 10000] [--markers 10] [--bodies 2]

Writes XMALab 2D points (2 cameras), XMALab rigid-body transformations (cm), Autoscoper `.tra`
files and a 1024 x 1024 XMALab undistortion LUT into a temporary folder, reads them back with
`diffpose.io` and prints seconds and the largest round-trip error. Only the public API is used.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

import diffpose as dp
from diffpose import io


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--markers", type=int, default=10)
    ap.add_argument("--bodies", type=int, default=2)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    t, n = args.frames, args.markers
    with tempfile.TemporaryDirectory() as tmp:
        px = {c: rng.uniform(0, 1024, (t, n, 2)) for c in (1, 2)}
        px[1][rng.random((t, n)) < 0.05] = np.nan
        names = [f"m{i:02d}" for i in range(n)]
        path = os.path.join(tmp, "pts.csv")
        _, tw = timed(lambda: io.write_xmalab_points(path, px, names, one_based=True,
                                                     y_up=True, image_height=1024))
        back, tr = timed(lambda: io.read_xmalab_points(path, 1, one_based=True, y_up=True,
                                                       image_height=1024))
        err = np.nanmax(np.abs(back.pixels - px[1]))
        print(f"XMALab 2D points, {t} frames x {n} markers x 2 cameras: write {tw:.2f} s, "
              f"read one camera {tr:.2f} s, max error {err:.1e} px")
        poses = {f"body{b}": dp.Pose.from_rotvec(rng.normal(0, 1, (t, 3)),
                                                 rng.uniform(-300, 300, (t, 3)))
                 for b in range(args.bodies)}
        ref = {k: np.asarray(p.as_matrix()) for k, p in poses.items()}
        for label, write, read in (
                ("XMALab transformations (cm)",
                 lambda p: io.write_xmalab_transforms(p, poses, units="cm"),
                 lambda p: io.read_xmalab_transforms(p, units="cm")),
                ("Autoscoper .tra (matrix)", lambda p: io.write_tra(p, poses),
                 lambda p: io.read_tra(p, names=list(poses))),
                ("Autoscoper .tra (xyzypr)", lambda p: io.write_tra(p, poses, layout="xyzypr"),
                 lambda p: io.read_tra(p, names=list(poses), layout="xyzypr"))):
            p = os.path.join(tmp, "poses.csv")
            _, tw = timed(lambda: write(p))  # noqa: B023 (called in this iteration)
            got, tr = timed(lambda: read(p))  # noqa: B023 (called in this iteration)
            err = max(float(np.abs(np.asarray(got[k].as_matrix()) - ref[k]).max())
                      for k in poses)
            print(f"{label}, {t} frames x {args.bodies} bodies: write {tw:.2f} s, read "
                  f"{tr:.2f} s, max matrix error {err:.1e}")
        h = w = 1024
        vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
        d = np.stack([uu - 511.5, vv - 511.5])
        r2 = (d ** 2).sum(0)
        maps = np.stack([uu, vv]) + d * 2e-7 * r2  # ~ 35 px pincushion at the corners
        lut = os.path.join(tmp, "cam_LUT.csv")
        with open(lut, "w") as f:
            for m in maps:
                f.write("\n".join(", ".join(f"{x:.9g}" for x in row) for row in m) + "\n")
        model, tr = timed(lambda: io.read_xmalab_undistortion(lut))
        q = rng.uniform(100, 900, (10000, 2))
        back, tu = timed(lambda: model.undistort(model.distort(q)))
        print(f"XMALab undistortion LUT 1024 x 1024: read {tr:.2f} s; distort + undistort "
              f"10000 points {tu:.2f} s, max error {np.abs(back - q).max():.1e} px")


if __name__ == "__main__":
    main()
