"""Read throughput and memory of `diffpose.io.read_radiographs` on a synthetic cine.

For each transfer syntax the script writes a `(T, H, W)` uint16 cine with `write_dicom` into a
temporary folder and measures, in the same process:

* lazy iteration (`for frame in r.frames`): frames/s and peak traced memory as a fraction of
  the whole cine (should be about one frame);
* `np.asarray(r.frames)`: frames/s and peak memory / cine size (should be about 1.0: the cine
  is allocated once and filled frame by frame);
* the baseline `pydicom.dcmread(path).pixel_array` (eager: file bytes + array), whose
  throughput and peak memory the lazy numbers are divided by.

Times are measured untraced; peak memory is measured in a second run of each step with
`tracemalloc` (NumPy and Python buffers are traced; a decoder's internal C scratch memory is
not). Run, e.g.:

    python benchmarks/bench_io.py                    # 300 frames of 1000 x 1000 (600 MB cine)
    python benchmarks/bench_io.py --frames 60 --syntax explicit rle
"""

from __future__ import annotations

import argparse
import gc
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pydicom

from diffpose.io import read_radiographs, write_dicom


def synthetic_cine(n, rows, cols, seed=0):
    """Smooth moving blobs + Poisson-like noise, 12-bit, like a fluoroscopy cine."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:rows, 0:cols].astype(np.float32)
    r2 = ((u - cols / 2) / (0.3 * cols)) ** 2 + ((v - rows / 2) / (0.3 * rows)) ** 2
    base = 1500 + 800 * np.exp(-r2)
    out = np.empty((n, rows, cols), np.uint16)
    for t in range(n):
        cu, cv = cols * (0.3 + 0.4 * t / max(n - 1, 1)), rows * 0.5
        bead = 1200 * np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * 6.0**2))
        noise = rng.normal(0, 25, (rows, cols)).astype(np.float32)
        out[t] = np.clip(base - bead + noise, 0, 4095).astype(np.uint16)
    return out


def _warm(nbytes):
    """Touch and free a buffer of the cine's size: on this machine the first touch of a
    fresh large allocation costs ~1.5 s for 572 MiB, which would otherwise be charged to
    whichever step allocates first, not to decoding."""
    np.ones(nbytes, np.uint8)


def _timed(fn, warm_bytes=0):
    gc.collect()
    if warm_bytes:
        _warm(warm_bytes)
    t0 = time.perf_counter()
    result = fn()
    return result, time.perf_counter() - t0


def _peak(fn):
    """Peak traced memory of `fn()` (a separate run: tracing slows large allocations)."""
    gc.collect()
    tracemalloc.start()
    try:
        fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak


def bench(path, n, cine_bytes):
    def iterate():
        r = read_radiographs(path)
        total = 0
        for frame in r.frames:
            total += int(frame[0, 0])
        return total

    def to_array():
        return np.asarray(read_radiographs(path).frames)

    def baseline():
        return pydicom.dcmread(path).pixel_array

    _, t_it = _timed(iterate)
    arr, t_arr = _timed(to_array, cine_bytes)
    ref, t_ref = _timed(baseline, 2 * cine_bytes)
    if not np.array_equal(arr.reshape(ref.shape), ref):
        raise SystemExit(f"{path}: lazy frames differ from pydicom's pixel_array")
    del arr, ref
    p_it, p_arr, p_ref = _peak(iterate), _peak(to_array), _peak(baseline)
    return {
        "iter fps": n / t_it,
        "asarray fps": n / t_arr,
        "pydicom fps": n / t_ref,
        "iter peak/cine": p_it / cine_bytes,
        "asarray peak/cine": p_arr / cine_bytes,
        "pydicom peak/cine": p_ref / cine_bytes,
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--rows", type=int, default=1000)
    parser.add_argument("--cols", type=int, default=1000)
    parser.add_argument("--syntax", nargs="+", default=["explicit", "rle", "jpeg-ls-lossless"])
    args = parser.parse_args()
    cine = synthetic_cine(args.frames, args.rows, args.cols)
    print(f"cine: {args.frames} x {args.rows} x {args.cols} uint16 = {cine.nbytes / 2**20:.0f} MiB")
    header = (
        f"{'syntax':>18} {'MiB':>6} {'write s':>8} {'iter fps':>9} {'asarray':>8} {'pydicom':>8} "
        f"{'iter/pyd':>8} {'mem iter':>8} {'mem arr':>8} {'mem pyd':>8}"
    )
    print(header)
    with tempfile.TemporaryDirectory() as tmp:
        for syntax in args.syntax:
            path = Path(tmp) / f"{syntax}.dcm"
            t0 = time.perf_counter()
            write_dicom(
                path, cine, pixel_spacing_mm=(0.2, 0.2), frame_time_s=1 / 30, transfer_syntax=syntax
            )
            t_write = time.perf_counter() - t0
            m = bench(path, args.frames, cine.nbytes)
            print(
                f"{syntax:>18} {path.stat().st_size / 2**20:6.0f} {t_write:8.1f} "
                f"{m['iter fps']:9.1f} "
                f"{m['asarray fps']:8.1f} {m['pydicom fps']:8.1f} "
                f"{m['iter fps'] / m['pydicom fps']:8.2f} {m['iter peak/cine']:8.3f} "
                f"{m['asarray peak/cine']:8.3f} {m['pydicom peak/cine']:8.3f}"
            )
            path.unlink()
    print("fps = frames/s; iter/pyd = lazy iteration throughput / pydicom pixel_array (same run);")
    print("mem = peak traced memory / cine size (1.0 = the decoded cine once).")


if __name__ == "__main__":
    main()
