"""emcee posterior of one frame's pose: the whole `sample_posterior` call against emcee's floor.

The floor is emcee itself with a trivial vectorised NumPy log-probability
(`-0.5 * sum(x**2, axis=1)`, a few µs per call) on the same ensemble (32 walkers × 2,000 steps,
6 parameters), measured in the same process, with the same moves, so that it makes the same
number of log-probability calls and the same emcee bookkeeping:

- `stretch`: emcee's default `StretchMove` (two log-probability calls per step, each on half
  the ensemble: 4,000 calls);
- `default`: `sample_posterior`'s default, half `StretchMove`, half `LaplaceMove`
  (independence proposals from the Laplace approximation; one call per Laplace step).

Printed, each as a ratio to the floor measured next to it:

1. `first call`: the first `sample_posterior` of the process (after one warm `solve_pose`,
   whose own compile belongs to the solver), i.e. compiling the log-probability, the Laplace
   step and the half-ensemble executables, and the run;
2. `repeated`: `--repeats` further calls, each on a new frame of the same shape (new pixels,
   same beads and walkers), interleaved with the floor; per-pair ratios (their spread shows the
   machine's noise), the best-of ratio, the setup and sampling parts, and the number of XLA
   compilations during the repeated calls (0 when nothing is recompiled);
   every ratio is given for wall time and for the process's CPU time (all threads, JAX's
   worker included), which a shared, loaded machine disturbs far less than wall time;
3. `check_laplace`: `check_laplace` over `--laplace-frames` frames of a sequence against that
   many floors (`frames × best floor`).

Scene: 8 beads uniform in a 50 mm cube, a random orientation, 700 mm from the focus,
`from_sid(1000, 0.2, (1000, 1000))`, centroid noise `--sigma` px.

    python benchmarks/bench_posterior.py [--repeats 5] [--laplace-frames 100] [--sync-dispatch]

`--sync-dispatch` sets `jax_cpu_enable_async_dispatch = False` before JAX's CPU client is
made: computations then run inline on the calling thread instead of being handed to a worker
thread, which removes most of the per-call overhead of a tiny executable (a process-wide
setting; it cannot be changed once the backend exists, so the library does not set it).
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
import warnings

if "--sync-dispatch" in sys.argv:  # must precede the first JAX computation
    import jax

    jax.config.update("jax_cpu_enable_async_dispatch", False)

import emcee  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

import diffpose as dp  # noqa: E402
from diffpose.analysis import (  # noqa: E402
    LaplaceMove,
    ShortChainWarning,
    check_laplace,
    sample_posterior,  # noqa: E402
)


def _trivial(x):
    return -0.5 * np.sum(x * x, axis=1)


def floor(moves, nwalkers, nsteps, seed):
    start = np.random.default_rng(seed).standard_normal((nwalkers, 6))
    mv = None if moves == "stretch" else [(emcee.moves.StretchMove(), 0.5),
                                          (LaplaceMove(np.eye(6)), 0.5)]
    sampler = emcee.EnsembleSampler(nwalkers, 6, _trivial, vectorize=True, moves=mv)
    t0, c0 = time.perf_counter(), time.process_time()
    sampler.run_mcmc(start, nsteps)
    return time.perf_counter() - t0, time.process_time() - c0


def timed(fn, *args, **kwargs):
    """`fn(...)`, its wall time and its process CPU time (all threads, JAX's included)."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0, time.process_time() - c0


class _Compiles:
    def __init__(self):
        self.count = 0
        jax.monitoring.register_event_duration_secs_listener(self)

    def __call__(self, event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            self.count += 1


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--nwalkers", type=int, default=32)
    ap.add_argument("--nsteps", type=int, default=2000)
    ap.add_argument("--sigma", type=float, default=0.1)
    ap.add_argument("--laplace-frames", type=int, default=100,
                    help="frames for the check_laplace timing (0 skips it)")
    ap.add_argument("--sync-dispatch", action="store_true",
                    help="run JAX CPU computations inline (see the module docstring)")
    args = ap.parse_args(argv)

    rng = np.random.default_rng(0)
    body = dp.RigidBody(rng.uniform(-25, 25, (8, 3)))
    geometry = dp.XrayGeometry.from_sid(1000.0, 0.2, (1000, 1000))
    q = rng.normal(size=4)
    truth = dp.Pose(q / np.linalg.norm(q), np.array([5.0, -8.0, 700.0]))
    clean = np.asarray(dp.project(geometry, truth.apply(body.markers_mm)))
    num_frames = max(2 * args.repeats + 1, args.laplace_frames)
    frames = clean + rng.normal(0, args.sigma, (num_frames,) + clean.shape)
    kw = dict(sigma_px=args.sigma, nwalkers=args.nwalkers, nsteps=args.nsteps)
    compiles = _Compiles()
    warnings.simplefilter("ignore", ShortChainWarning)  # τ is printed instead

    print(f"# {platform.processor() or platform.machine()}, emcee {emcee.__version__}, "
          f"{args.nwalkers} walkers x {args.nsteps} steps, 6 parameters, "
          f"{'sync' if args.sync_dispatch else 'async'} CPU dispatch")
    dp.solve_pose(body, frames[0], geometry, sigma_px=args.sigma)  # the solver's own compile
    floor(None, args.nwalkers, args.nsteps, 0)  # emcee's imports and first-call costs
    f0, fc0 = floor(None, args.nwalkers, args.nsteps, 0)
    post, first, first_cpu = timed(sample_posterior, body, frames[0], geometry, **kw)
    print(f"first call: total {first:.3f} s (setup {post.setup_s:.3f} s, sampling "
          f"{post.sampling_s:.3f} s), floor {f0:.3f} s, ratio {first / f0:.2f}; CPU time "
          f"{first_cpu:.3f} s against {fc0:.3f} s, ratio {first_cpu / fc0:.2f}")

    configs = ("stretch", "default")
    floors = {k: [] for k in configs}
    floors_cpu = {k: [] for k in configs}
    total_cpu = {k: [] for k in configs}
    samp = {k: [] for k in configs}
    setup = {k: [] for k in configs}
    total = {k: [] for k in configs}
    tau = {k: [] for k in configs}
    before = compiles.count
    for r in range(args.repeats):
        for c, name in enumerate(configs):
            fw, fc = floor(name, args.nwalkers, args.nsteps, r)
            floors[name].append(fw)
            floors_cpu[name].append(fc)
            post, tw, tc = timed(sample_posterior, body, frames[1 + 2 * r + c], geometry,
                                 seed=r, moves="stretch" if name == "stretch" else None, **kw)
            total[name].append(tw)
            total_cpu[name].append(tc)
            samp[name].append(post.sampling_s)
            setup[name].append(post.setup_s)
            tau[name].append(float(np.max(post.autocorr_time)))
    recompiles = compiles.count - before
    print(f"repeated calls (each on a new frame, {args.repeats} pairs; XLA compilations during "
          f"them: {recompiles})")
    print(f"{'moves':<9}{'floor s':>9}{'setup s':>9}{'sampling s':>12}{'total s':>10}"
          f"{'ratio':>8}  {'pairs min/med/max':<20}{'CPU ratio':>10}  {'pairs min/med/max':<20}"
          f"{'tau_max':>8}")
    best = {}
    for name in configs:
        f, s, t = min(floors[name]), min(samp[name]), min(total[name])
        pairs = np.asarray(total[name]) / np.asarray(floors[name])
        cpu = np.asarray(total_cpu[name]) / np.asarray(floors_cpu[name])
        best[name] = f
        print(f"{name:<9}{f:>9.3f}{min(setup[name]):>9.3f}{s:>12.3f}{t:>10.3f}{t / f:>8.2f}  "
              f"{np.min(pairs):.2f}/{np.median(pairs):.2f}/{np.max(pairs):.2f}{'':<6}"
              f"{min(total_cpu[name]) / min(floors_cpu[name]):>10.2f}  "
              f"{np.min(cpu):.2f}/{np.median(cpu):.2f}/{np.max(cpu):.2f}{'':<6}"
              f"{np.median(tau[name]):>8.1f}")

    if args.laplace_frames > 0:
        n = args.laplace_frames
        fit = dp.solve_sequence(body, frames[:n], geometry, sigma_px=args.sigma)
        check_laplace(fit, body, frames[:n], geometry, [0], nwalkers=args.nwalkers,
                      nsteps=args.nsteps)  # the batched fit's frame slicing compiles once
        f_before = floor(None, args.nwalkers, args.nsteps, 1)
        _, t_check, c_check = timed(check_laplace, fit, body, frames[:n], geometry,
                                    np.arange(n), nwalkers=args.nwalkers, nsteps=args.nsteps)
        f_after = floor(None, args.nwalkers, args.nsteps, 2)
        f = min(f_before[0], f_after[0], best["default"])
        fc = min(f_before[1], f_after[1], min(floors_cpu["default"]))
        print(f"check_laplace over {n} frames: {t_check:.2f} s, {n} x floor = {n * f:.2f} s, "
              f"ratio {t_check / (n * f):.2f}; CPU time {c_check:.2f} s against {n * fc:.2f} s, "
              f"ratio {c_check / (n * fc):.2f}")


if __name__ == "__main__":
    main()
