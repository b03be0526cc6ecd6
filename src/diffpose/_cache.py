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


# XLA's newer CPU fusion emitters roughly double the compile time of diffpose's solvers on
# jax 0.10 (solve_sequence's first call 12.5-13.8 s with them, 7.9-8.8 s without; the smoother
# 12-14 s vs 9 s) while the compiled code ran as fast (2,001-frame solves within the noise
# of a shared 2-core machine): benchmarks/bench_compile.py
FAST_COMPILE_FLAG = "--xla_cpu_use_fusion_emitters=false"


def use_fast_cpu_compile() -> bool:
    """Turn XLA's CPU fusion emitters off for this process (see `FAST_COMPILE_FLAG`), unless
    `XLA_FLAGS` already says how to set them. Takes effect only before the process' first JAX
    computation (the `diffpose` command calls it first thing); returns whether the flag is
    set."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {FAST_COMPILE_FLAG}".strip()
    return FAST_COMPILE_FLAG in os.environ["XLA_FLAGS"]
