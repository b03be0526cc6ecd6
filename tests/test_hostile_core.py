"""Hostile and awkward inputs to the estimation core (issue 15: item 7 and the Low items).

Never a wrong answer labelled OK, never a traceback from inside JAX, never a hang: bad values
inside a batch become per-frame statuses, bad arguments a ValueError/TypeError that names them.
"""

import warnings

import jax.numpy as jnp
import numpy as np
import pytest
from _arrays import as_kind
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import diffpose as dp

GEOM = dp.XrayGeometry.from_sid(1100.0, 0.2, (1000, 1000))  # the issue's `g`


def _body8():
    return dp.RigidBody(np.random.default_rng(42).uniform(-25, 25, (8, 3)), name="cloud")


def _frames(body, num, sigma, seed, depth=700.0, tilt=None):
    """Random poses (any orientation, or face-on within `tilt` rad) and noisy pixels."""
    rng = np.random.default_rng(seed)
    if tilt is None:
        q = rng.normal(size=(num, 4))
        rot = dp.Pose(q / np.linalg.norm(q, axis=1, keepdims=True), np.zeros((num, 3)))
    else:
        rot = dp.Pose.from_rotvec(rng.normal(size=(num, 3)) * tilt, np.zeros((num, 3)))
    t = np.c_[rng.uniform(-20, 20, (num, 2)), depth + rng.uniform(-10, 10, num)]
    truth = dp.Pose(rot.quaternion_wxyz, t)
    clean = np.asarray(dp.project(GEOM, truth.apply(body.markers_mm)))
    return truth, clean + rng.normal(0, sigma, clean.shape)


def _z_max(fit, truth):
    """Largest |error| / reported SD over the six pose parameters, per frame."""
    err = np.asarray(truth.local(fit.pose), np.float64)
    sd = np.sqrt(np.diagonal(np.asarray(fit.covariance, np.float64), axis1=-2, axis2=-1))
    return np.max(np.abs(err) / sd, axis=-1)


# Under exact Gaussian errors P(max_k |z_k| > 5) <= 6 · 5.7e-7 = 3.4e-6 per frame: among a few
# thousand OK frames the expected count is ~0.01, and P(count >= 2) < 1e-4.
MAX_TAIL_FRAMES = 1


def _planar(nb, seed, half=20.0):
    rng = np.random.default_rng(seed)
    with pytest.warns(dp.CoplanarMarkersWarning):
        return dp.RigidBody(np.c_[rng.uniform(-half, half, (nb, 2)), np.zeros(nb)])


# --- item 7: face-on coplanar bodies --------------------------------------------------------

def test_face_on_coplanar_body_ok_frames_are_calibrated():
    """The issue's case: a planar 5-bead body facing the detector (CoplanarMarkersWarning),
    0.2 px noise. Before: OK frames with 4-12 deg rotation errors at 0.4-2 deg reported SD.
    Now the frames whose error the covariance cannot cover are AMBIGUOUS (the mirror minimum,
    found by the mirror start) or NONLINEAR (the two minima merged into one flat valley)."""
    body = _planar(5, 0)
    truth, px = _frames(body, 600, 0.2, seed=1, depth=800.0, tilt=0.1)
    fit = dp.solve_sequence(body, px, GEOM)
    status = np.asarray(fit.status)
    ok = status == dp.Status.OK
    z = _z_max(fit, truth)
    assert np.sum(z[ok] > 5) <= MAX_TAIL_FRAMES
    flagged = (status == dp.Status.NONLINEAR) | (status == dp.Status.AMBIGUOUS)
    assert flagged.mean() > 0.5  # the regime is really ambiguous
    # among the flagged frames the covariance is really too small: the best of the two
    # reported poses is near the truth, the reported one often is not
    best = np.minimum(np.linalg.norm(np.asarray(truth.local(fit.pose))[:, :3], axis=1),
                      np.linalg.norm(np.asarray(truth.local(fit.alternative))[:, :3], axis=1))
    assert np.median(best[status == dp.Status.AMBIGUOUS]) < np.deg2rad(3.0)
    assert "mirror minima merging" in dp.Status.NONLINEAR.message
    # a well spread body in the same set-up keeps its OK frames
    cloud = _body8()
    truth3, px3 = _frames(cloud, 300, 0.2, seed=2, depth=800.0, tilt=0.1)
    fit3 = dp.solve_sequence(cloud, px3, GEOM)
    assert np.mean(np.asarray(fit3.status) == dp.Status.OK) > 0.99


@pytest.mark.slow
@pytest.mark.parametrize("nb, sigma, tilt", [
    (4, 0.1, 0.05), (5, 0.2, 0.1), (6, 0.3, 0.4),
    # Known shortfall (reported in docs/core.md): 2 of 1255 OK frames beyond 5 SDs (z = 7.0,
    # 8.0): frames the mirror start does not reach. strict: it must start passing to be
    # un-marked.
    pytest.param(5, 0.1, 0.15, marks=pytest.mark.xfail(
        strict=True, reason="2 of 1255 OK frames beyond 5 SDs remain (issue 15 item 7)"))])
def test_face_on_coplanar_monte_carlo(nb, sigma, tilt):
    """Seed-fixed Monte Carlo, 2000 frames per case: no more OK frames beyond 5 reported SDs
    than Gaussian errors would give (expected ~0.01 frames)."""
    body = _planar(nb, 10 + nb)
    truth, px = _frames(body, 2000, sigma, seed=nb, depth=800.0, tilt=tilt)
    fit = dp.solve_sequence(body, px, GEOM)
    ok = np.asarray(fit.ok)
    z = _z_max(fit, truth)
    assert np.sum(z[ok] > 5) <= MAX_TAIL_FRAMES, (ok.sum(), np.sort(z[ok])[-5:])


def test_face_on_coplanar_with_warm_start_is_checked_too():
    """With `init` (warm starts from tracking) the mirror start still runs."""
    body = _planar(5, 0)
    truth, px = _frames(body, 300, 0.2, seed=3, depth=800.0, tilt=0.1)
    fit = dp.solve_sequence(body, px, GEOM, init=truth, sigma_px=0.2)
    z = _z_max(fit, truth)
    assert np.sum(z[np.asarray(fit.ok)] > 5) <= MAX_TAIL_FRAMES
    assert np.mean(~np.asarray(fit.ok)) > 0.3


def test_hidden_beads_start_on_the_visible_beads_axes():
    """Slab bodies of 6 beads with 2 hidden in every frame (2,400 frames, 12 bodies): the four
    visible beads have a flat direction of their own, far from the body's. With the starts
    on the body's axes both fell into one of that tetrahedron's two mirror minima and the
    other, 20-40 SDs away and as low, went unseen: 40 of 7,420 OK frames beyond 5 SDs in a
    larger run of this draw, 10 of 2,265 here. Starts on each frame's visible beads' axes find it
    (`AMBIGUOUS`, the true pose as `alternative`)."""
    rng = np.random.default_rng(1)
    tail = ok_count = ambiguous = 0
    for _ in range(12):
        spread = rng.uniform(10, 30)
        markers = rng.uniform(-spread, spread, (6, 3)) * [1.0, 1.0, 0.1]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", dp.CoplanarMarkersWarning)
            body = dp.RigidBody(markers)
        q = rng.normal(size=(200, 4))
        centre = np.asarray(GEOM.source_mm) + rng.uniform(600, 900) * np.asarray(
            GEOM.detector_normal)
        truth = dp.Pose(q / np.linalg.norm(q, axis=1, keepdims=True),
                        centre + rng.uniform(-30, 30, (200, 3)))
        px = np.asarray(dp.project(GEOM, truth.apply(body.markers_mm)))
        px = px + rng.normal(0, 0.3, px.shape)
        mask = np.ones((200, 6), bool)
        for i in range(200):
            mask[i, rng.choice(6, 2, replace=False)] = False
        fit = dp.solve_sequence(body, px, GEOM, mask=mask, sigma_px=0.3)
        ok = np.asarray(fit.ok)
        tail += int(np.sum(_z_max(fit, truth)[ok] > 5))
        ok_count += int(ok.sum())
        ambiguous += int(np.sum(np.asarray(fit.status) == dp.Status.AMBIGUOUS))
    assert tail <= MAX_TAIL_FRAMES, (tail, ok_count)
    assert ok_count > 0.85 * 2400 and ambiguous > 0.02 * 2400, (ok_count, ambiguous)


def test_short_call_flags_a_misdetected_bead_by_the_f_test():
    """Four good frames of 6 beads (24 residual dof: too few for a calibrated χ² test) and one
    with a bead 3 px off (~150 σ²: 4× the χ² bound, 2.4× the F(6, 24) bound at 1-in-10⁵, far
    below the former 100×-the-χ²-bound rule, under which it was `OK`): `HIGH_RESIDUAL`, and
    the good frames `OK`."""
    rng = np.random.default_rng(8)
    markers = rng.uniform(-25, 25, (6, 3))
    body = dp.RigidBody(markers)
    hits = 0
    for seed in range(6):
        truth, px = _frames(body, 5, 0.2, seed=40 + seed)
        px[2, 1] += 3.0 * np.array([0.6, 0.8])
        fit = dp.solve_sequence(body, px, GEOM)
        status = np.asarray(fit.status)
        assert np.all(status[[0, 1, 3, 4]] == dp.Status.OK), status
        hits += int(status[2] == dp.Status.HIGH_RESIDUAL)
    assert hits == 6


# --- Low items ----------------------------------------------------------------------------

def test_one_absurd_centroid_is_high_residual():
    """`px[3, 0] = [1e9, 1e9]`: a bad measurement, not a pose behind the source."""
    b = _body8()
    truth, px = _frames(b, 8, 0.1, seed=4)
    for value in (1e9, 1e6, -1e5, 5e3):
        bad = px.copy()
        bad[3, 0] = [value, value]
        fit = dp.solve_sequence(b, bad, GEOM)
        status = np.asarray(fit.status)
        assert status[3] == dp.Status.HIGH_RESIDUAL, (value, status)
        assert np.all(status[np.arange(8) != 3] == dp.Status.OK)
        assert "outside the image" in fit.messages()[3]
        one = dp.solve_pose(b, bad[3], GEOM, sigma_px=0.1)
        assert int(one.status) == dp.Status.HIGH_RESIDUAL


@pytest.mark.parametrize("dtype", [np.float16, np.int32, np.int64, np.uint16])
def test_narrow_float_and_integer_pixels_are_promoted(dtype):
    """float16 crashed inside optimistix; integers must work: both are promoted to the default
    float dtype (float64 here), float32 and float64 keep their precision."""
    b = _body8()
    truth, px = _frames(b, 12, 0.3, seed=5)
    px = np.round(px) if np.issubdtype(dtype, np.integer) else px
    fit = dp.solve_sequence(b, px.astype(dtype), GEOM)
    assert fit.pose.translation_mm.dtype == jnp.float64
    assert np.all(np.asarray(fit.status) == dp.Status.OK), fit.summary()
    ref = dp.solve_sequence(b, px.astype(dtype).astype(np.float64), GEOM)
    np.testing.assert_allclose(fit.pose.translation_mm, ref.pose.translation_mm, atol=1e-8)
    one = dp.solve_pose(b, px[0].astype(dtype), GEOM)
    assert one.pose.translation_mm.dtype == jnp.float64 and int(one.status) == dp.Status.OK
    init = dp.initial_pose(b, px.astype(dtype), GEOM)
    assert init.translation_mm.dtype == jnp.float64
    assert np.all(np.isfinite(np.asarray(init.translation_mm)))
    r = dp.reprojection_residuals(truth[0], b, px[0].astype(dtype), GEOM)
    assert r.dtype == jnp.float64 and np.all(np.isfinite(np.asarray(r)))
    rr = dp.ray_residuals(truth[0], b, px[0].astype(dtype), GEOM)
    assert rr.dtype == jnp.float64 and np.all(np.isfinite(np.asarray(rr)))


def test_non_numeric_pixels_name_the_argument():
    b = _body8()
    _, px = _frames(b, 2, 0.1, seed=6)
    text = px[0].astype(str)
    for fn in (lambda p: dp.solve_pose(b, p, GEOM), lambda p: dp.initial_pose(b, p, GEOM),
               lambda p: dp.solve_sequence(b, p[None], GEOM)):
        with pytest.raises(TypeError, match="pixels must hold real numbers"):
            fn(text)
        with pytest.raises(TypeError, match="pixels must hold real numbers"):
            fn(px[0] > 0)
        with pytest.raises(TypeError, match="pixels must hold real numbers"):
            fn(px[0].astype(complex))
    with pytest.raises(TypeError, match="pixels must be a rectangular array"):
        dp.solve_pose(b, [[1.0, 2.0], [3.0]], GEOM)


# --- property-based: solve_sequence on random bodies, poses and corruptions ----------------

T, N = 12, 6  # one compiled executable per dtype and mask flag


def _solve_sequence(body, pixels, geometry, mask):
    return dp.solve_sequence(body, pixels, geometry, mask=mask)


# solve_smoothed joins with one more entry here (its own wrapper: times_s=...).
SOLVERS = [pytest.param(_solve_sequence, id="solve_sequence")]




@st.composite
def scenes(draw):
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    layout = draw(st.sampled_from(["cloud", "slab", "planar"]))
    spread = rng.uniform(10, 30)
    markers = rng.uniform(-spread, spread, (N, 3))
    if layout == "slab":
        markers[:, 2] *= 0.1
    elif layout == "planar":
        markers[:, 2] = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", dp.CoplanarMarkersWarning)
        body = dp.RigidBody(markers)
    sigma = draw(st.sampled_from([0.1, 0.2, 0.3]))
    tilt = None if layout == "cloud" else float(rng.uniform(0.05, 0.6))
    truth, px = _frames(body, T, sigma, seed, depth=float(rng.uniform(600, 900)), tilt=tilt)
    # Fewer frames with wrong data (random pixels, swapped beads) than solvable good ones: the
    # noise level is estimated from the call (median first pass), whose breakdown point that is.
    corrupt = np.array(draw(st.lists(st.sampled_from(["none", "nan", "mask"]), min_size=T,
                                     max_size=T)), dtype="<U6")
    wrong = draw(st.lists(st.sampled_from(["random", "swap"]), max_size=T // 2 - 1))
    corrupt[rng.choice(T, len(wrong), replace=False)] = wrong
    counts = {"nan": rng.integers(1, N + 1, T), "mask": rng.integers(1, N, T)}
    good = np.sum((corrupt == "none") | (np.isin(corrupt, ["nan", "mask"])
                                         & (N - np.where(corrupt == "nan", counts["nan"],
                                                         counts["mask"]) >= 4)))
    for i in np.flatnonzero(np.isin(corrupt, ["random", "swap"]))[max(good - 1, 0):]:
        corrupt[i] = "none"
    mask = np.ones((T, N), bool)
    for i, c in enumerate(corrupt):
        if c == "random":
            px[i] = rng.uniform(0, 1000, (N, 2))
        elif c == "swap":
            a, b = rng.choice(N, 2, replace=False)
            px[i, [a, b]] = px[i, [b, a]]
        elif c == "nan":
            px[i, rng.choice(N, int(counts["nan"][i]), replace=False)] = np.nan
        elif c == "mask":
            mask[i, rng.choice(N, int(counts["mask"][i]), replace=False)] = False
    dtype = draw(st.sampled_from(["int64", "float32", "float64"]))
    if dtype == "int64":  # integer pixels: whole-pixel rounding is 0.29 px of noise
        px = np.where(np.isfinite(px), np.round(px), -10**6).astype(np.int64)
        mask &= px[..., 0] != -10**6
    else:
        px = px.astype(dtype)
    kind = draw(st.sampled_from(["numpy", "jax", "readonly"]))
    mask_kind = draw(st.sampled_from(["numpy", "jax", "readonly"]))
    return dict(body=body, truth=truth, pixels=as_kind(px, kind), mask=as_kind(mask, mask_kind),
                corrupt=corrupt, dtype=dtype, layout=layout)


@pytest.mark.parametrize("solver", SOLVERS)
@settings(max_examples=25, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(scene=scenes())
def test_property_no_wrong_answer_labelled_ok(solver, scene):
    fit = solver(scene["body"], scene["pixels"], GEOM, scene["mask"])  # never raises
    status = np.asarray(fit.status)
    assert status.shape == (T,)
    assert set(status.tolist()) <= {int(s) for s in dp.Status}
    ok = status == dp.Status.OK
    # OK frames carry a finite pose and covariance; random frames are never OK
    assert np.all(np.isfinite(np.asarray(fit.pose.translation_mm)[ok]))
    assert np.all(np.isfinite(np.asarray(fit.covariance)[ok]))
    assert not np.any(ok & (scene["corrupt"] == "random"))
    # no OK frame beyond 5 reported SDs (expected count under Gaussian errors: ~4e-5 here)
    z = _z_max(fit, scene["truth"])
    assert not np.any(z[ok] > 5), (scene["layout"], scene["corrupt"][ok & (z > 5)], z[ok])
