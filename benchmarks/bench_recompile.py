"""What a second call costs when it changes only what should not compile again.

One process, the persistent compilation cache off, `dp.use_fast_cpu_compile()` (as the
`diffpose` command sets it). A first call of each function on a 51-frame knee
(`motion_case("knee", fps=250, duration_s=0.2, num_beads=6)`) compiles; every later call
changes one thing that is a value, not a shape bucket:

- `solve_sequence`: another length of the same size bucket (53 frames: both pad to 56),
  `sigma_px` given after an estimated one, `max_rms_px` given, other `gn_steps`/`max_steps`;
- `initial_pose`: other lengths of its bucket and other `gn_steps`;
- `solve_smoothed`: another length of its bucket.

Prints each call's wall time and its ratio to the first call of the same function (ratios in
one process, as the machine is shared). Before 2026-12-24 each of the `solve_sequence` and
`initial_pose` rows compiled the whole solve again (a ratio near 1).

Run: `python benchmarks/bench_recompile.py`.
"""

from __future__ import annotations

import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import diffpose as dp  # noqa: E402


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    jax.block_until_ready(jax.tree_util.tree_leaves(out))
    return time.perf_counter() - t0


def main():
    dp.use_fast_cpu_compile()
    case = dp.simulate.motion_case("knee", fps=250, duration_s=0.24, num_beads=6)
    px = np.asarray(dp.simulate.noisy_pixels(case, 0.15, seed=1))
    body, geo, times = case.body, case.geometry, np.asarray(case.times_s)
    rows = []

    def row(name, fn, first=None):
        t = _timed(fn)
        rows.append((name, t, None if first is None else t / first))
        return t

    first = row("solve_sequence, 51 frames, sigma estimated (first call)",
                lambda: dp.solve_sequence(body, px[:51], geo))
    row("  53 frames (same bucket)", lambda: dp.solve_sequence(body, px[:53], geo), first)
    row("  51 frames, sigma_px=0.15", lambda: dp.solve_sequence(body, px[:51], geo,
                                                                 sigma_px=0.15), first)
    row("  51 frames, max_rms_px=1.0", lambda: dp.solve_sequence(body, px[:51], geo,
                                                                  max_rms_px=1.0), first)
    row("  51 frames, gn_steps=1, max_steps=20",
        lambda: dp.solve_sequence(body, px[:51], geo, gn_steps=1, max_steps=20), first)
    first = row("initial_pose, 51 frames (first call)",
                lambda: dp.initial_pose(body, px[:51], geo))
    row("  54 frames (same bucket)", lambda: dp.initial_pose(body, px[:54], geo), first)
    row("  51 frames, gn_steps=6", lambda: dp.initial_pose(body, px[:51], geo, gn_steps=6),
        first)
    first = row("solve_smoothed, 51 frames (first call)",
                lambda: dp.solve_smoothed(body, px[:51], geo, times_s=times[:51],
                                          sigma_px=0.15).pose)
    row("  53 frames (same bucket)",
        lambda: dp.solve_smoothed(body, px[:53], geo, times_s=times[:53],
                                  sigma_px=0.15).pose, first)
    print(f"{'call':58s} {'wall s':>8s} {'/ first':>8s}")
    for name, t, ratio in rows:
        print(f"{name:58s} {t:8.2f} {'' if ratio is None else f'{ratio:8.3f}':>8s}")


if __name__ == "__main__":
    main()
