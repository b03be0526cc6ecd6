"""Opt-in persistent cache of compiled XLA executables.

A sequence solve compiles once per input-size bucket (seconds on a CPU). With the cache on,
that cost is paid once per machine: later processes load the executable from disk. The
`diffpose` command turns it on; library users call `enable_compilation_cache()` themselves
(diffpose never writes to disk on import).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax


def enable_compilation_cache(path=None) -> Path:
    """Store compiled executables under `path` (default: `$DIFFPOSE_CACHE_DIR`, else
    `~/.cache/diffpose/xla`). Returns the folder used."""
    folder = Path(path or os.environ.get("DIFFPOSE_CACHE_DIR")
                  or Path.home() / ".cache" / "diffpose" / "xla").expanduser()
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return folder


# Two XLA settings that cut the compile time of diffpose's solvers on jax 0.10's CPU backend at
# the same run time and the same numbers (benchmarks/bench_compile.py):
# - the newer CPU fusion emitters off: solve_sequence's first call 12.5-13.8 s with them,
#   7.9-8.8 s without; the smoother 12-14 s vs 9 s; 2,001-frame solves equally fast;
# - LLVM's optimisation level 1 instead of 2: a little more (solve_sequence's first call
#   8.4-9.6 s vs 9.1-9.9 s in four alternating pairs on 2026-12-23, i.e. 0.90-1.0x), 10,001-frame
#   solves equally fast, and the tracking step converges to the same optimum (cost equal to 16
#   digits). Level 0 would compile in 0.58x but runs 2.5-3.7x slower and computes the cost
#   ~1000 ulp off (the tracking step then stops at a gradient of 1.6e-7 instead of 4e-13 of
#   |J| |r|): not used.
FAST_COMPILE_FLAGS = {"xla_cpu_use_fusion_emitters": "--xla_cpu_use_fusion_emitters=false",
                      "xla_backend_optimization_level": "--xla_backend_optimization_level=1"}


def use_fast_cpu_compile() -> bool:
    """Set XLA's CPU fusion emitters off and LLVM's optimisation level to 1 for this process
    (see `FAST_COMPILE_FLAGS`), each unless `XLA_FLAGS` already says how to set it. Takes
    effect only before the process' first JAX computation (the `diffpose` command calls it
    first thing); returns whether both are set as this function sets them."""
    flags = os.environ.get("XLA_FLAGS", "")
    for name, flag in FAST_COMPILE_FLAGS.items():
        if name not in flags:
            flags = f"{flags} {flag}".strip()
    os.environ["XLA_FLAGS"] = flags
    return all(flag in flags.split() for flag in FAST_COMPILE_FLAGS.values())
