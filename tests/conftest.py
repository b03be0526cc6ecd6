import os

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import diffpose as dp  # noqa: E402

# As the `diffpose` command does: XLA's CPU fusion emitters off, which cuts the compile time
# that dominates this suite by ~35% (importing diffpose runs no JAX computation, so the flag
# is still read when the backend starts)
dp.use_fast_cpu_compile()

# JAX's persistent compilation cache is off in the tests: with jax 0.10 its reads and writes
# crashed xdist workers (segfault / abort inside compilation_cache.put/get_executable) when
# several threads compile at once (the threaded Dask batch tests). DIFFPOSE_TEST_CACHE=1 turns
# it on for a run, with the cache inside the checkout (ignored by git).
if os.environ.get("DIFFPOSE_TEST_CACHE", "") in ("", "0"):
    os.environ["DIFFPOSE_NO_CACHE"] = "1"  # the CLI and batch runners honour it too
else:
    os.environ.setdefault("DIFFPOSE_CACHE_DIR", os.path.join(os.path.dirname(os.path.abspath(
        __file__)), os.pardir, ".xla-cache"))
    try:
        dp.enable_compilation_cache()
    except OSError:
        pass


def random_quaternions(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


@pytest.fixture
def geometry():
    return dp.XrayGeometry.from_sid(1000.0, 0.2, (1000, 1000))


@pytest.fixture
def tilted_geometry():
    """A detector tilted by ~10° about two axes with the source off the principal axis."""
    rot = np.asarray(dp.Pose.from_rotvec(np.array([0.15, -0.12, 0.05]), np.zeros(3))
                     .rotation_matrix())
    u, v = rot[:, 0], rot[:, 1]
    n = rot[:, 2]
    source = np.array([12.0, -8.0, -30.0])
    centre = source + 1050.0 * n + 4.0 * u - 6.0 * v
    origin = centre - 0.2 * 511.5 * u - 0.2 * 383.5 * v
    return dp.XrayGeometry(source, origin, u, v, np.array([0.2, 0.2]), (768, 1024))


@pytest.fixture
def body():
    rng = np.random.default_rng(42)
    return dp.RigidBody(rng.uniform(-25, 25, (8, 3)), 0.5, name="cloud")


def random_frames(body, geometry, n, sigma, seed=0, depth=700.0):
    """Random orientations, body at `depth` mm along the detector normal from the source."""
    rng = np.random.default_rng(seed)
    q = random_quaternions(rng, n)
    centre = np.asarray(geometry.source_mm) + depth * np.asarray(geometry.detector_normal)
    t = centre + rng.uniform(-20, 20, (n, 3)) * np.array([1, 1, 0.5])
    truth = dp.Pose(q, t)
    clean = np.asarray(dp.project(geometry, truth.apply(body.markers_mm)))
    return truth, clean + rng.normal(0, sigma, clean.shape), clean


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drop JAX's compiled executables and traces after each test module.

    A long-lived xdist worker otherwise accumulates thousands of executables (6–7 GB by the end
    of the suite), and with jax 0.10 workers that had compiled that much segfaulted or aborted
    inside XLA's compiler (`backend_compile_and_load`) on a later, unrelated compile. Modules
    rarely share shapes, so little is recompiled."""
    yield
    import gc

    jax.clear_caches()
    gc.collect()
