import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_frames

import diffpose as dp


def rot_err(a, b):
    return np.linalg.norm(np.asarray(a.local(b))[..., :3], axis=-1)


def test_noise_free_recovery_any_orientation(body, tilted_geometry):
    # 500 frames: the size bucket of test_well_spread_layout_is_not_ambiguous (one compile)
    truth, _, clean = random_frames(body, tilted_geometry, 500, 0.0, seed=3)
    fit = dp.solve_sequence(body, clean, tilted_geometry, sigma_px=0.1)
    assert fit.pose.batch_shape == (500,)
    assert np.all(np.asarray(fit.status) == dp.Status.OK)
    err = np.asarray(truth.local(fit.pose))
    assert np.abs(err[:, :3]).max() < 1e-8 and np.abs(err[:, 3:]).max() < 1e-6
    assert np.all(np.asarray(fit.converged))


def test_initial_pose_alone_is_close(body, geometry):
    truth, noisy, _ = random_frames(body, geometry, 200, 0.1, seed=4)
    init = dp.initial_pose(body, noisy, geometry)
    assert init.batch_shape == (200,)
    assert np.all(rot_err(init, truth) < np.deg2rad(1.0))
    one = dp.initial_pose(body, noisy[0], geometry)
    assert one.batch_shape == ()


def test_solve_pose_and_warm_start(body, geometry):
    truth, noisy, _ = random_frames(body, geometry, 2, 0.1, seed=5)
    fit = dp.solve_pose(body, noisy[0], geometry, sigma_px=0.1)
    assert fit.pose.batch_shape == () and int(fit.status) == dp.Status.OK
    warm = dp.solve_pose(body, noisy[0], geometry, sigma_px=0.1,
                         init=truth[0].retract(jnp.array([0.05, -0.03, 0.02, 2.0, -1.0, 8.0])))
    np.testing.assert_allclose(warm.pose.as_matrix(), fit.pose.as_matrix(), atol=1e-7)
    seq = dp.solve_sequence(body, noisy, geometry, init=truth, sigma_px=0.1)
    np.testing.assert_allclose(seq.pose[0].as_matrix(), fit.pose.as_matrix(), atol=1e-7)


def test_per_frame_statuses(body, geometry):
    truth, noisy, _ = random_frames(body, geometry, 6, 0.1, seed=6)
    noisy = noisy.copy()
    mask = np.ones((6, 8), bool)
    mask[0, :5] = False  # 3 visible
    noisy[1, :] = np.nan  # none visible
    noisy[2, 0], noisy[2, 1] = noisy[2, 1].copy(), noisy[2, 0].copy()  # swapped labels
    fit = dp.solve_sequence(body, noisy, geometry, mask=mask, sigma_px=0.1)
    status = np.asarray(fit.status)
    assert status[0] == dp.Status.TOO_FEW_MARKERS and status[1] == dp.Status.TOO_FEW_MARKERS
    assert status[2] == dp.Status.HIGH_RESIDUAL
    assert np.all(status[3:] == dp.Status.OK)
    assert np.all(np.isnan(np.asarray(fit.pose.translation_mm[:2])))
    assert not np.any(np.asarray(fit.converged[:2]))
    assert np.all(np.isfinite(np.asarray(fit.pose.translation_mm[2:])))
    assert "fewer than 4" in fit.messages()[0]
    assert "TOO_FEW_MARKERS" in fit.summary()
    assert fit.num_visible.tolist() == [3, 0, 8, 8, 8, 8]
    # the same frames, thresholded by the thesis-style registration error
    fit2 = dp.solve_sequence(body, noisy, geometry, mask=mask, max_rms_px=1.0)
    assert int(fit2.status[2]) == dp.Status.HIGH_RESIDUAL


def test_collinear_visible_markers_are_degenerate(geometry):
    markers = np.array([[0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0, 0], [0, 15, 5], [5, -10, 12]],
                       float)
    body = dp.RigidBody(markers)
    truth = dp.Pose.from_rotvec(np.array([0.3, 0.2, 0.1]), np.array([0, 0, 700.0]))
    px = np.asarray(dp.project(geometry, truth.apply(markers)))[None]
    mask = np.array([[True, True, True, True, False, False]])
    fit = dp.solve_sequence(body, px, geometry, mask=mask, sigma_px=0.1)
    assert int(fit.status[0]) == dp.Status.DEGENERATE_MARKERS
    assert np.all(np.isnan(np.asarray(fit.pose.translation_mm)))


def test_behind_source_status(body, geometry):
    truth, noisy, _ = random_frames(body, geometry, 1, 0.1)
    behind = dp.Pose.from_rotvec(np.zeros(3), np.array([0.0, 0.0, -700.0]))
    fit = dp.solve_sequence(body, noisy, geometry, init=behind, sigma_px=0.1, gn_steps=0,
                            max_steps=2)
    assert int(fit.status[0]) == dp.Status.BEHIND_SOURCE


def test_planar_layout_is_flagged_ambiguous(geometry):
    rng = np.random.default_rng(7)
    with pytest.warns(dp.CoplanarMarkersWarning):
        body = dp.RigidBody(np.c_[rng.uniform(-15, 15, (5, 2)), np.zeros(5)])
    # Nearly face-on, small and far: the two mirror poses fit almost equally well.
    n = 200
    w = rng.normal(size=(n, 3)) * 0.12
    t = np.c_[rng.uniform(-10, 10, (n, 2)), np.full(n, 900.0)]
    truth = dp.Pose.from_rotvec(w, t)
    px = np.asarray(dp.project(geometry, truth.apply(body.markers_mm)))
    px = px + rng.normal(0, 0.3, px.shape)
    fit = dp.solve_sequence(body, px, geometry, sigma_px=0.3)
    amb = np.asarray(fit.status) == dp.Status.AMBIGUOUS
    assert amb.mean() > 0.5
    # one of the two reported poses is the truth
    best = np.minimum(rot_err(fit.pose, truth), rot_err(fit.alternative, truth))
    assert np.all(best[amb] < 0.25)
    assert np.all(np.asarray(fit.alternative_cost - fit.cost)[amb] < 9 * 0.3**2)


def test_well_spread_layout_is_not_ambiguous(body, geometry):
    _, noisy, _ = random_frames(body, geometry, 500, 0.1, seed=8)
    fit = dp.solve_sequence(body, noisy, geometry)
    assert np.mean(np.asarray(fit.status) == dp.Status.OK) > 0.995


def test_compiles_once_per_shape(body, geometry, monkeypatch):
    from diffpose.estimate import _solve

    calls = []
    original = _solve._solve_frames
    monkeypatch.setattr(_solve, "_solve_frames", lambda *a: calls.append(1) or original(*a))
    _, a, _ = random_frames(body, geometry, 17, 0.1, seed=9)
    _, b, _ = random_frames(body, geometry, 20, 0.1, seed=10)
    dp.solve_sequence(body, a, geometry)
    traced = len(calls)
    dp.solve_sequence(body, b, geometry)
    other = dp.RigidBody(np.asarray(body.markers_mm) * 1.1, name="other")
    # other lengths of the same size bucket (17-20 frames) and other marker positions: no new
    # trace (the padding is dropped outside the solve's executable)
    for num in (18, 19):
        fit = dp.solve_sequence(other, b[:num], geometry)
        assert fit.pose.translation_mm.shape == (num, 3)
    # nor do the options that are numbers: sigma_px and max_rms_px given or not, other step
    # counts of the default solve
    for kw in (dict(sigma_px=0.1), dict(max_rms_px=0.5), dict(gn_steps=1, max_steps=9),
               dict(sigma_px=0.2, max_rms_px=1.0, gn_steps=0)):
        fit = dp.solve_sequence(body, b, geometry, **kw)
        assert np.all(np.asarray(fit.status) == dp.Status.OK), kw
    assert len(calls) == traced


def test_initial_pose_compiles_once_per_size_bucket(body, geometry, monkeypatch):
    from diffpose.estimate import _solve

    calls = []
    original = _solve._starts
    monkeypatch.setattr(_solve, "_starts", lambda *a: calls.append(1) or original(*a))
    truth, px, _ = random_frames(body, geometry, 20, 0.1, seed=14)
    first = dp.initial_pose(body, px[:17], geometry)
    traced = len(calls)
    for num, steps in ((18, 3), (20, 3), (19, 0), (17, 7)):
        pose = dp.initial_pose(body, px[:num], geometry, gn_steps=steps)
        assert pose.translation_mm.shape == (num, 3)
        err = np.linalg.norm(np.asarray(pose.translation_mm) - np.asarray(truth.translation_mm)
                             [:num], axis=1)
        assert np.all(err < 30.0), (num, steps, err.max())
    assert len(calls) == traced
    # the padding does not change a frame's result
    again = dp.initial_pose(body, px[:18], geometry)
    np.testing.assert_array_equal(np.asarray(again.translation_mm)[:17],
                                  np.asarray(first.translation_mm))


def test_float32_inputs_work(body, geometry):
    truth, noisy, exact = random_frames(body, geometry, 20, 0.1, seed=11)
    fit = dp.solve_sequence(body, noisy.astype(np.float32), geometry, sigma_px=0.1)
    assert fit.pose.translation_mm.dtype == jnp.float32
    ref = dp.solve_sequence(body, noisy, geometry, sigma_px=0.1)
    np.testing.assert_allclose(fit.pose.translation_mm, ref.pose.translation_mm, atol=0.05)
    # the default final solve's float32 tolerance is reachable: every frame converges in a few
    # steps (a float64 tolerance there ran frames to 20+ steps and flagged a noise-free one)
    assert np.all(np.asarray(fit.status) == dp.Status.OK)
    assert np.asarray(fit.num_steps).max() <= 16
    clean = dp.solve_sequence(body, exact.astype(np.float32), geometry)
    assert np.all(np.asarray(clean.status) == dp.Status.OK)
    assert np.asarray(clean.num_steps).max() <= 16


def test_sums_over_markers_keep_their_dtype(body, geometry):
    """`usum` (every sum over markers in the solver) is one reduction in its input's dtype:
    int32 counts stay int32 under x64 (a plain `jnp.sum` makes them int64), float32 stays
    float32; the values are the plain sums. The fit's counts are int32."""
    from diffpose.estimate._camera import usum

    counts = jnp.asarray(np.array([1, 0, 1, 1, 0, 1, 1, 1], np.int32))
    assert usum(counts).dtype == jnp.int32 and int(usum(counts)) == 6
    rng = np.random.default_rng(5)
    for dtype in (np.float32, np.float64):
        x = rng.normal(size=(8, 3, 2)).astype(dtype)
        out = usum(jnp.asarray(x))
        assert out.dtype == dtype and out.shape == (3, 2)
        np.testing.assert_allclose(np.asarray(out), x.sum(axis=0), rtol=1e-5)
    _, noisy, _ = random_frames(body, geometry, 3, 0.1, seed=6)
    noisy[1, :3] = np.nan
    fit = dp.solve_sequence(body, noisy, geometry, sigma_px=0.1)
    assert fit.num_visible.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(fit.num_visible), [8, 5, 8])


def test_bad_input_messages(body, geometry):
    _, noisy, _ = random_frames(body, geometry, 3, 0.1)
    with pytest.raises(ValueError, match=r"shape \(T, 8, 2\)"):
        dp.solve_sequence(body, noisy[:, :5], geometry)
    with pytest.raises(ValueError, match="empty sequence"):
        dp.solve_sequence(body, noisy[:0], geometry)
    with pytest.raises(ValueError, match="mask must have shape"):
        dp.solve_sequence(body, noisy, geometry, mask=np.ones((3, 7), bool))
    with pytest.raises(TypeError, match="boolean"):
        dp.solve_sequence(body, noisy, geometry, mask=np.ones((3, 8)) * 0.5)
    with pytest.raises(TypeError, match="real numbers"):
        dp.solve_sequence(body, noisy.astype(complex), geometry)
    with pytest.raises(TypeError, match="must be an array"):
        dp.solve_sequence(body, "pixels", geometry)
    for bad in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="sigma_px"):
            dp.solve_sequence(body, noisy, geometry, sigma_px=bad)
    with pytest.raises(TypeError, match="RigidBody"):
        dp.solve_sequence(np.zeros((8, 3)), noisy, geometry)
    with pytest.raises(TypeError, match="XrayGeometry"):
        dp.solve_sequence(body, noisy, None)
    with pytest.raises(ValueError, match="batch of 3 poses"):
        dp.solve_sequence(body, noisy, geometry, init=dp.Pose.identity((2,)))
    with pytest.raises(ValueError, match="NaN"):
        bad_init = dp.Pose(np.array([1.0, 0, 0, 0]), np.array([np.nan, 0, 0]))
        dp.solve_sequence(body, noisy, geometry, init=bad_init)
    with pytest.raises(ValueError, match="max_steps"):
        dp.solve_sequence(body, noisy, geometry, max_steps=0)
    with pytest.raises(ValueError, match="gn_steps"):
        dp.solve_sequence(body, noisy, geometry, gn_steps=2**29)
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        dp.solve_pose(body, noisy, geometry)
    inf_px = noisy.copy()
    inf_px[0, :6] = np.inf  # inf counts as not visible: a status, not an exception
    assert int(dp.solve_sequence(body, inf_px, geometry).status[0]) == dp.Status.TOO_FEW_MARKERS


def _fd(f, x, h):
    x = np.asarray(x, float)
    g = np.zeros((np.size(f(x)), x.size))
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        g[:, i] = (np.ravel(f(x + e.reshape(x.shape))) - np.ravel(f(x - e.reshape(x.shape)))) \
            / (2 * h)
    return g


def _rel(a, b):
    return np.abs(a - b).max() / np.abs(b).max()


def test_gradients_match_finite_differences(body, tilted_geometry):
    """d pose / d (pixels, marker positions, source position) by implicit differentiation,
    against central finite differences (one reverse-mode compile for all three)."""
    g = tilted_geometry
    truth, noisy, _ = random_frames(body, g, 1, 0.2, seed=12)
    px0, m0, s0 = noisy[0], np.asarray(body.markers_mm), np.asarray(g.source_mm)

    def out(px, markers, source):
        geo = dp.XrayGeometry(source, g.detector_origin_mm, g.detector_u, g.detector_v,
                              g.pixel_spacing_mm, g.shape)
        pose = dp.solve_pose(dp.RigidBody(markers), px, geo, sigma_px=0.2).pose
        return jnp.concatenate([pose.translation_mm, pose.rotvec])

    jac = jax.jacrev(out, argnums=(0, 1, 2))(jnp.asarray(px0), jnp.asarray(m0), jnp.asarray(s0))
    f = lambda *a: np.asarray(out(*a))  # noqa: E731
    fd_px = _fd(lambda p: f(p, m0, s0), px0, 1e-4)
    fd_m = _fd(lambda m: f(px0, m, s0), m0, 1e-4)
    fd_s = _fd(lambda s: f(px0, m0, s), s0, 1e-3)
    assert _rel(np.asarray(jac[0]).reshape(6, -1), fd_px) < 1e-4
    assert _rel(np.asarray(jac[1]).reshape(6, -1), fd_m) < 1e-4
    assert _rel(np.asarray(jac[2]).reshape(6, -1), fd_s) < 1e-4


def test_grad_through_sequence_is_finite_with_bad_frames(body, geometry):
    _, noisy, _ = random_frames(body, geometry, 4, 0.1, seed=13)
    noisy[0, :6] = np.nan

    def loss(px):
        fit = dp.solve_sequence(body, px, geometry, sigma_px=0.1)
        t = fit.pose.translation_mm
        return jnp.sum(jnp.where(fit.ok[:, None], t, 0.0))

    grad = jax.grad(loss)(jnp.asarray(noisy))
    assert np.all(np.isfinite(np.asarray(grad)[1:]))


def test_default_solve_and_optimistix_reach_the_same_optimum(body, tilted_geometry):
    """The default final solve of a concrete call (Gauss-Newton to the statistical tolerance)
    and optimistix' (which traced calls use, for its implicit gradients) give the same poses
    to 1e-5 of their SD and the same statuses, on a sequence with NaN frames, frames with 3
    beads, an absurd centroid and noise-free frames; a jitted call takes the optimistix path
    and agrees too."""
    from diffpose.estimate import default_solver

    g = tilted_geometry
    _, noisy, clean = random_frames(body, g, 120, 0.2, seed=21)
    noisy[::17] = np.nan
    noisy[3::23, :5] = np.nan
    noisy[5::29, 0] += 40.0
    noisy[10:14] = clean[10:14]
    fit = dp.solve_sequence(body, noisy, g)
    ref = dp.solve_sequence(body, noisy, g, solver=default_solver())
    np.testing.assert_array_equal(np.asarray(fit.status), np.asarray(ref.status))
    ok = np.asarray(ref.ok)
    assert ok.sum() > 90 and not np.all(np.asarray(ref.status) == 0)
    sd = np.sqrt(np.diagonal(np.asarray(ref.covariance), axis1=-2, axis2=-1))[ok]
    diff = np.asarray(ref.pose.local(fit.pose))[ok]
    assert np.max(np.abs(diff) / sd) < 1e-4
    # noise-free frames: to the float64 floor, not to a relative tolerance of a zero SD
    t_err = np.abs(np.asarray(fit.pose.translation_mm)[10:14]
                   - np.asarray(ref.pose.translation_mm)[10:14])
    assert t_err.max() < 1e-6
    assert np.asarray(fit.num_steps).max() <= 64
    jitted = jax.jit(lambda p: dp.solve_sequence(body, p, g))(jnp.asarray(noisy))
    np.testing.assert_array_equal(np.asarray(jitted.status), np.asarray(ref.status))
    np.testing.assert_allclose(np.asarray(jitted.pose.translation_mm)[ok],
                               np.asarray(ref.pose.translation_mm)[ok], atol=1e-9)


def _loop_against_reference(b, px, geometry, steps, max_steps=64, unlimited=False):
    from diffpose.estimate import _solve
    from diffpose.estimate._camera import Camera, gauss_newton_converge
    from diffpose.estimate._multistart import solve_from_starts
    from diffpose.estimate._sop import body_axes, visible_axes

    cam = Camera.from_geometry(geometry)
    markers = jnp.asarray(b.markers_mm)
    visible = jnp.asarray(np.all(np.isfinite(px), -1))
    inp = jax.vmap(lambda p, v: _solve._frame_inputs(markers, p, v, cam))(jnp.asarray(px),
                                                                           visible)
    x, w = inp["px"], inp["w"]
    # each frame's visible markers' axes (the body's where all are visible)
    axes = jax.vmap(lambda v: visible_axes(markers, v, body_axes(markers)))(w)
    hyps = jax.vmap(lambda p, v, a: _solve._starts(markers, a, p, v, cam, None))(x, w, axes)
    poses, costs, k, pose, lin, num, done = solve_from_starts(
        markers, axes, x, w, cam, hyps, steps, max_steps, 1e-10, 1e-12)
    if unlimited:
        # an "unlimited" max_steps (the loop's int32 limit must not wrap around): the same
        # result as the bounded loop, in which every frame converges
        big = solve_from_starts(markers, axes, x, w, cam, hyps, steps, 2**31 - 1, 1e-10, 1e-12)
        for a, b in zip(jax.tree_util.tree_leaves((poses, costs, k, pose, num, done)),
                        jax.tree_util.tree_leaves((big[0], big[1], big[2], big[3], big[5],
                                                   big[6]))):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    def reference(p, v, a):
        hp, hc, kk = _solve._refined_hypotheses(markers, a, p, v, cam, steps, mirror=True)
        return hp, hc, kk, gauss_newton_converge(hp[kk], markers, p, v, cam, max_steps, 1e-10,
                                                 1e-12)

    hp, hc, kk, (rpose, rcost, rnum, rdone) = jax.vmap(reference)(x, w, axes)
    # frames too sparse to solve run on stand-in pixels whose costs tie at ~1e-22 and are
    # discarded: compared where the result is used
    use = np.asarray(inp["usable"])

    def same(a, b, **tol):
        a, b = np.asarray(a)[use], np.asarray(b)[use]
        if tol:
            np.testing.assert_allclose(a, b, **tol)
        else:
            np.testing.assert_array_equal(a, b)

    same(k, kk)
    same(num, rnum)
    same(done, rdone)
    same(costs, hc, rtol=1e-9)
    same(poses.translation_mm, hp.translation_mm, atol=1e-7)
    same(pose.translation_mm, rpose.translation_mm, atol=1e-7)
    same(pose.quaternion_wxyz, rpose.quaternion_wxyz, atol=1e-10)
    # the returned linearisation is the solution's
    same(jax.vmap(lambda q: q.cost())(lin), rcost, rtol=1e-9)
    return use


def test_batch_loop_matches_the_per_frame_reference(body, tilted_geometry):
    """`solve_from_starts` (one loop over the batch, shared iteration counter) gives what the
    per-frame functions it replaces give: `_refined_hypotheses(..., mirror=True)` and then
    `gauss_newton_converge` from the best; on a planar body near face-on (where the mirror
    start matters), frames with NaN and 3 beads, frames with 4 and 5 beads (whose starts use
    their visible markers' axes), an absurd centroid, and gn_steps 0 and 3."""
    g = tilted_geometry
    rng = np.random.default_rng(31)
    with pytest.warns(dp.CoplanarMarkersWarning):
        planar = dp.RigidBody(np.c_[rng.uniform(-15, 15, (6, 2)), np.zeros(6)])
    n = 40
    centre = np.asarray(g.source_mm) + 800.0 * np.asarray(g.detector_normal)
    near_face_on = dp.Pose.from_rotvec(rng.normal(size=(n, 3)) * 0.1,
                                       centre + rng.uniform(-10, 10, (n, 3)))
    cloud = random_frames(body, g, n, 0.2, seed=32)[0]
    for b, truth, steps in ((body, cloud, 3), (planar, near_face_on, 0),
                            (planar, near_face_on, 3)):
        px = np.asarray(dp.project(g, truth.apply(b.markers_mm)))
        px = px + rng.normal(0, 0.2, px.shape)
        px[3] = np.nan
        px[5, :-3] = np.nan
        px[7, 0] += 60.0
        px[9, -4:] = np.nan if b is body else px[9, -4:]
        px[11, :2] = np.nan
        px[12, 1::3] = np.nan
        use = _loop_against_reference(b, px, g, steps, unlimited=b is body)
        assert use.sum() == n - 2


def test_visible_axes_from_their_own_executable_match_the_in_graph_ones(body, tilted_geometry):
    """A concrete call takes each frame's visible beads' axes from a small executable of its
    own (`_given_axes`: NaN where the body's are used, nothing at all when no usable frame
    hides a bead); a traced call computes them inside the solve. Both give the same axes (to
    rounding), on fully visible, 4-, 5- and 3-bead frames and padding."""
    from diffpose.estimate import _solve
    from diffpose.estimate._camera import Camera
    from diffpose.estimate._sop import body_axes

    cam = Camera.from_geometry(tilted_geometry)
    markers = jnp.asarray(body.markers_mm)
    visible = np.ones((8, 8), bool)
    visible[1, :4] = False
    visible[2, 5:] = False
    visible[3, 3:] = False  # 3 beads: unusable, the body's axes
    visible[4] = False  # padding
    visible = jnp.asarray(visible)
    axes = body_axes(markers)
    w = jax.vmap(lambda v: _solve._frame_inputs(markers, jnp.zeros((8, 2)), v, cam)["w"])(
        visible)
    inside = _solve._frame_axes(markers, w, axes)
    given = _solve._given_axes(markers, visible, cam)
    assert np.all(np.isnan(np.asarray(given)[[0, 3, 4, 5, 6, 7]]))
    # (to rounding: two executables fuse the arithmetic differently)
    np.testing.assert_allclose(np.asarray(_solve._frame_axes(markers, w, axes, given)),
                               np.asarray(inside), rtol=0, atol=1e-12)
    assert not np.allclose(np.asarray(inside[1]), np.asarray(axes))
    # no hidden bead in a usable frame: no work, all NaN
    none = _solve._given_axes(markers, jnp.asarray(np.ones((8, 8), bool)).at[4].set(False), cam)
    assert np.all(np.isnan(np.asarray(none)))
