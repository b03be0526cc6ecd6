"""emcee posterior of one frame's pose: diffpose's log-probability against emcee's own floor.

The floor is emcee itself with a trivial vectorised NumPy log-probability
(`-0.5 * sum(x**2, axis=1)`) on the same ensemble (32 walkers × 2,000 steps, 6 parameters),
measured in the same process, with the same moves:

- `stretch`: emcee's default `StretchMove` (two log-probability calls per step, each on half
  the ensemble: 4,000 calls);
- `default`: `sample_posterior`'s default, half `StretchMove`, half `LaplaceMove`
  (independence proposals from the Laplace approximation; one call per Laplace step).

For each, `sampling` is emcee's run with our jitted JAX log-probability (`Posterior.sampling_s`)
and `total` the whole `sample_posterior` call (mode search, Laplace approximation, the
ahead-of-time compile of this frame's log-probability, the run, the diagnostics). Every timing
is the best of `--repeats` interleaved runs (the machine may be shared). Also printed: the
autocorrelation time, so that the cost per independent sample can be compared.

Scene: 8 beads uniform in a 50 mm cube, a random orientation, 700 mm from the focus,
`from_sid(1000, 0.2, (1000, 1000))`, centroid noise `--sigma` px.

    python benchmarks/bench_posterior.py [--repeats 3] [--sigma 0.1] [--sync-dispatch]

`--sync-dispatch` sets `jax_cpu_enable_async_dispatch = False` before JAX's CPU client is
made: computations then run inline on the calling thread instead of being handed to a worker
thread, which removes most of the per-call overhead of a tiny executable (a process-wide
setting; it cannot be changed once the backend exists).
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
import numpy as np  # noqa: E402

import diffpose as dp  # noqa: E402

try:  # the public name once the lead re-exports it
    from diffpose import sample_posterior
except ImportError:  # pragma: no cover - until then
    from diffpose.analysis._posterior import sample_posterior
from diffpose.analysis._posterior import LaplaceMove, ShortChainWarning  # noqa: E402


def _trivial(x):
    return -0.5 * np.sum(x * x, axis=1)


def floor(moves, nwalkers, nsteps, seed):
    start = np.random.default_rng(seed).standard_normal((nwalkers, 6))
    sampler = emcee.EnsembleSampler(nwalkers, 6, _trivial, vectorize=True, moves=moves)
    t0 = time.perf_counter()
    sampler.run_mcmc(start, nsteps)
    return time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--nwalkers", type=int, default=32)
    ap.add_argument("--nsteps", type=int, default=2000)
    ap.add_argument("--sigma", type=float, default=0.1)
    ap.add_argument("--sync-dispatch", action="store_true",
                    help="run JAX CPU computations inline (see the module docstring)")
    args = ap.parse_args(argv)

    rng = np.random.default_rng(0)
    body = dp.RigidBody(rng.uniform(-25, 25, (8, 3)))
    geometry = dp.XrayGeometry.from_sid(1000.0, 0.2, (1000, 1000))
    q = rng.normal(size=4)
    truth = dp.Pose(q / np.linalg.norm(q), np.array([5.0, -8.0, 700.0]))
    clean = np.asarray(dp.project(geometry, truth.apply(body.markers_mm)))
    frames = [clean + rng.normal(0, args.sigma, clean.shape) for _ in range(args.repeats + 1)]

    configs = {"stretch": "stretch", "default": None}
    floors = {k: [] for k in configs}
    samp = {k: [] for k in configs}
    total = {k: [] for k in configs}
    tau = {k: [] for k in configs}
    kw = dict(sigma_px=args.sigma, nwalkers=args.nwalkers, nsteps=args.nsteps)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ShortChainWarning)  # τ is printed instead
        sample_posterior(body, frames[-1], geometry, **kw)  # warm the per-shape jit caches
        for r in range(args.repeats):
            for name, mv in configs.items():
                floor_moves = None if mv == "stretch" else [
                    (emcee.moves.StretchMove(), 0.5), (LaplaceMove(np.eye(6)), 0.5)]
                floors[name].append(floor(floor_moves, args.nwalkers, args.nsteps, r))
                t0 = time.perf_counter()
                post = sample_posterior(body, frames[r], geometry, seed=r, moves=mv, **kw)
                total[name].append(time.perf_counter() - t0)
                samp[name].append(post.sampling_s)
                tau[name].append(float(np.max(post.autocorr_time)))

    print(f"# {platform.processor() or platform.machine()}, emcee {emcee.__version__}, "
          f"{args.nwalkers} walkers x {args.nsteps} steps, 6 parameters, best of "
          f"{args.repeats}, {'sync' if args.sync_dispatch else 'async'} CPU dispatch")
    print(f"{'moves':<9}{'floor s':>9}{'sampling s':>12}{'ratio':>8}{'total s':>10}"
          f"{'ratio':>8}{'tau_max':>9}{'s per 1k indep.':>17}")
    for name in configs:
        f, s, t = min(floors[name]), min(samp[name]), min(total[name])
        ta = float(np.median(tau[name]))
        indep = args.nwalkers * args.nsteps / ta
        print(f"{name:<9}{f:>9.3f}{s:>12.3f}{s / f:>8.2f}{t:>10.3f}{t / f:>8.2f}{ta:>9.1f}"
              f"{1000 * s / indep:>17.3f}")
    print(f"default sampling vs emcee's stretch floor: "
          f"{min(samp['default']) / min(floors['stretch']):.2f}x")


if __name__ == "__main__":
    main()
