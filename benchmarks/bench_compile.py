"""First-call (compile) and warm run time with and without the fast-compile XLA settings.

The flags are process-wide and read when JAX's backend starts, so each measurement runs in a
fresh child process (`--child`), alternating the two settings `--repeats` times:
- `default`: `XLA_FLAGS` as given (jax 0.10's CPU fusion emitters on, LLVM level 2);
- `fast`: `--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=1` (what
  `dp.use_fast_cpu_compile()` sets, as the `diffpose` command and the test suite do:
  `diffpose/_cache.py`).

Each child, with the persistent compilation cache off: `dp.solve_sequence` and
`dp.solve_smoothed` on a 51-frame knee (`motion_case("knee", fps=250, duration_s=0.2)`) —
first calls, i.e. compile + run — then both on a 2,001-frame knee (one warm-up call, then the
timed one). Prints per setting the best of the repeats and the ratios fast / default.

Run: `python benchmarks/bench_compile.py [--repeats 2]`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

FLAGS = ("--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=1")


def child():
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import diffpose as dp

    out = {}
    small = dp.simulate.motion_case("knee", fps=250, duration_s=0.2, num_beads=6)
    px = dp.simulate.noisy_pixels(small, 0.15, seed=1)
    t0 = time.perf_counter()
    fit = jax.block_until_ready(dp.solve_sequence(small.body, px, small.geometry))
    out["solve_sequence first call s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(dp.solve_smoothed(small.body, px, small.geometry,
                                            times_s=small.times_s, init=fit))
    out["solve_smoothed first call s"] = time.perf_counter() - t0
    big = dp.simulate.motion_case("knee", fps=250, duration_s=8, num_beads=6)
    pxb = dp.simulate.noisy_pixels(big, 0.15, seed=1)
    jax.block_until_ready(dp.solve_sequence(big.body, pxb, big.geometry))
    t0 = time.perf_counter()
    fb = jax.block_until_ready(dp.solve_sequence(big.body, pxb, big.geometry))
    out["solve_sequence 2,001 frames warm s"] = time.perf_counter() - t0
    jax.block_until_ready(dp.solve_smoothed(big.body, pxb, big.geometry, times_s=big.times_s,
                                            init=fb))
    t0 = time.perf_counter()
    sb = jax.block_until_ready(dp.solve_smoothed(big.body, pxb, big.geometry,
                                                 times_s=big.times_s, init=fb))
    out["solve_smoothed 2,001 frames warm s"] = time.perf_counter() - t0
    err = np.asarray(sb.pose.translation_mm) - np.asarray(big.poses.translation_mm)
    out["smoothed mean |error| mm"] = float(np.abs(err).mean())
    print(json.dumps(out))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child()
    base = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if f not in FLAGS)
    settings = {"default": base, "fast": " ".join([base, *FLAGS]).strip()}
    runs = {k: [] for k in settings}
    print(f"# bench_compile: {os.cpu_count()} CPUs; load average before {os.getloadavg()}")
    for _ in range(args.repeats):
        for name, flags in settings.items():
            env = dict(os.environ, XLA_FLAGS=flags, DIFFPOSE_NO_CACHE="1")
            res = subprocess.run([sys.executable, __file__, "--child"], env=env, check=True,
                                 capture_output=True, text=True)
            runs[name].append(json.loads(res.stdout.strip().splitlines()[-1]))
    print(f"# load average after {os.getloadavg()}")
    keys = list(runs["default"][0])
    print("| measure | default (best) | fast (best) | fast / default |")
    print("|---|---|---|---|")
    for k in keys:
        d = min(r[k] for r in runs["default"])
        f = min(r[k] for r in runs["fast"])
        print(f"| {k} | {d:.4g} | {f:.4g} | {f / d:.2f} |")


if __name__ == "__main__":
    main()
