"""`diffpose solve` throughput: 10,000 frames x 2 bodies from files, warm.

Writes an XMALab 2D points CSV (10 markers, 0.1 px noise, 1% of points missing), two XMALab
rigid-body references and a MayaCam 2.0 file (world in cm), then times
`diffpose.pipeline.solve_points` from those files into an output folder (every output: diffpose
CSV, XMALab transforms and SDs, .tra, 6-DOF plots, kinematics, run.json) against a bare
`solve_sequence` of both bodies on the same pixels, both warm (compiled). Prints the times and
their ratio. Target (issue 11): <= 5 s.

    python benchmarks/bench_solve_points.py [--frames 10000] [--repeat 3] [--no-plots]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import diffpose as dp
from diffpose.calibrate import geometry_from_camera_matrix
from diffpose.io import write_xmalab_points, write_xmalab_reference
from diffpose.pipeline import solve_points

NAMES = {"jaw": [f"jaw{i}" for i in range(5)], "skull": [f"skull{i}" for i in range(5)]}


def scene(frames: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    k = np.array([[5500.0, 0, 510.0], [0, 5500.0, 490.0], [0, 0, 1.0]])
    geometry = geometry_from_camera_matrix(k, np.eye(3), np.zeros(3), (1000, 1000), None)
    t = np.arange(frames) / 250.0
    bodies, pixels = {}, []
    for j, name in enumerate(NAMES):
        body = dp.RigidBody(rng.normal(0, 18, (5, 3)), name=name)
        rv = np.stack([0.3 * np.sin(2 * np.pi * t + j), 0.2 * np.cos(np.pi * t), 0.1 + 0 * t], 1)
        tr = np.stack([10 * np.sin(t) + 30 * j - 15, 5 * np.cos(t), 600 + 4 * np.sin(3 * t)], 1)
        pose = dp.Pose.from_rotvec(rv, tr)
        world = jax.vmap(lambda p: p.apply(body.markers_mm))(pose)  # noqa: B023 (called in this iteration)
        px = np.asarray(dp.project(geometry, world)) + rng.normal(0, 0.1, (frames, 5, 2))
        px[rng.random((frames, 5)) < 0.01] = np.nan
        bodies[name] = body
        pixels.append(px)
    return k, geometry, bodies, np.concatenate(pixels, axis=1)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--cli", action="store_true",
                    help="also time the command `python -m diffpose solve` (a fresh process: "
                    "Python and JAX start-up, the compiled solver loaded from the on-disk cache)")
    args = ap.parse_args()
    k, geometry, bodies, px = scene(args.frames)
    d = Path(tempfile.mkdtemp(prefix="bench_solve_"))
    try:
        write_xmalab_points(d / "points.csv", px, NAMES["jaw"] + NAMES["skull"])
        for name, body in bodies.items():
            write_xmalab_reference(d / f"{name}_ref.csv", body, NAMES[name], units="cm")
        (d / "cam.txt").write_text(
            "image size\n1000,1000\n\ncamera matrix\n"
            + "\n".join(",".join(repr(float(x)) for x in r) for r in k)
            + "\n\nrotation\n1,0,0\n0,1,0\n0,0,1\n\ntranslation\n0\n0\n0\n")
        spec = {n: d / f"{n}_ref.csv" for n in bodies}

        def run_files():
            return solve_points(d / "points.csv", spec, d / "cam.txt", units="cm", fps=250,
                                moving="jaw", reference="skull", out_dir=d / "out",
                                plots=not args.no_plots)

        def run_bare():
            for j, (_name, body) in enumerate(bodies.items()):
                fit = dp.solve_sequence(body, px[:, 5 * j:5 * j + 5], geometry)
                fit.status.block_until_ready()

        t0 = time.perf_counter()
        run_files()
        cold = time.perf_counter() - t0
        run_bare()
        files_s, bare_s = [], []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            run_files()
            files_s.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            run_bare()
            bare_s.append(time.perf_counter() - t0)
        f, b = min(files_s), min(bare_s)
        cli_s = None
        if args.cli:
            import subprocess
            import sys

            cmd = [sys.executable, "-m", "diffpose", "solve", str(d / "points.csv"), "--body",
                   f"jaw={d / 'jaw_ref.csv'}", "--body", f"skull={d / 'skull_ref.csv'}",
                   "--calibration", str(d / "cam.txt"), "--units", "cm", "--fps", "250",
                   "--moving", "jaw", "--reference", "skull", "--out", str(d / "cli")]
            if args.no_plots:
                cmd.append("--no-plots")
            subprocess.run(cmd, check=True, capture_output=True)  # fills the compile cache
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            cli_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", "import diffpose"], check=True)
            import_s = time.perf_counter() - t0
        print(f"{args.frames} frames x 2 bodies (5 markers each), {jax.devices()[0].platform}")
        print(f"solve_points from files, all outputs: {f:.2f} s warm (first call {cold:.1f} s, "
              f"with compilation)")
        print(f"bare solve_sequence of both bodies:   {b:.2f} s warm")
        print(f"ratio solve_points / solve_sequence:  {f / b:.1f}x; target <= 5 s: "
              f"{'met' if f <= 5.0 else 'NOT met'}")
        if cli_s is not None:
            print(f"command `diffpose solve` (fresh process, warm cache): {cli_s:.2f} s, of "
                  f"which `import diffpose` alone {import_s:.2f} s")
    finally:
        shutil.rmtree(d, ignore_errors=True)


if __name__ == "__main__":
    main()
