"""The tracking loop (thesis Fig. 2-3): accuracy, failure tests, recovery and bad input."""

import cv2
import numpy as np
import pytest

import diffpose as dp
from diffpose.images import TrackingParams, TrackStatus, track
from diffpose.simulate import ImagingParams, render_frames


@pytest.fixture(scope="module")
def knee():
    seq = dp.simulate.knee_flexion_sequence(fps=30, cycles=0.6, seed=4)
    frames, truth = render_frames(seq.geometry, seq, ImagingParams(),
                                  seed=7)
    clicks = {name: truth[name].centres_px[0] + np.random.default_rng(1).normal(0, 1.0, (8, 2))
              for name in truth}
    return seq, frames, truth, clicks


def _pose_errors(tr, seq, name):
    est = tr.poses[name]
    true = getattr(seq, f"{name}_pose")
    dt = np.asarray(est.translation_mm) - np.asarray(true.translation_mm)[: dt_len(est)]
    return dt


def dt_len(pose):
    return pose.translation_mm.shape[0]


def test_tracks_both_bones_at_the_bound(knee):
    seq, frames, truth, clicks = knee
    tr = track(frames, seq.bodies, seq.geometry, clicks, fps=seq.fps)
    assert set(tr.names) == {"femur", "tibia"}
    for name in tr.names:
        assert np.all(tr.status[name] == TrackStatus.TRACKED), tr.summary()
        fit = tr.fits[name]
        assert np.all(np.asarray(fit.status) == dp.Status.OK)
        # centroids: the measured ones agree with the truth
        vis = truth[name].visible & ~truth[name].overlapped
        e = np.where(vis[..., None], tr.centroids_px[name] - truth[name].centres_px, np.nan)
        assert np.sqrt(np.nanmean(e**2)) < 0.1
        # poses: errors are consistent with the reported covariance (detector frame)
        err = _pose_errors(tr, seq, name)
        cov = np.asarray(fit.covariance_detector(seq.geometry))[:, 3:, 3:]
        frame = np.asarray(seq.geometry.detector_frame())
        err_det = err @ frame.T
        z = err_det / np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
        assert np.sqrt(np.mean(z**2)) < 2.0
        assert np.all(np.abs(err_det[:, :2]) < 0.1)  # in plane: tens of micrometres
        assert np.all(np.abs(err_det[:, 2]) < 2.5)  # out of plane: the weak direction
    assert "100.00% tracked" in tr.summary()


def test_continues_past_bad_and_blank_frames(knee):
    seq, frames, truth, clicks = knee
    seq_frames = [f for f in frames]
    seq_frames[5] = np.zeros_like(frames[5])  # all black
    seq_frames[6] = np.full_like(frames[6], 4095)  # saturated
    seq_frames[7] = frames[7][:-1]  # wrong shape
    seq_frames[8] = frames[8].astype(np.complex64)  # wrong dtype
    tr = track(seq_frames, seq.bodies, seq.geometry, clicks, fps=seq.fps)
    for name in tr.names:
        st = tr.status[name]
        assert np.all(st[5:9] == TrackStatus.BAD_FRAME)
        assert np.all(st[9:] <= TrackStatus.REDETECTED)
        assert np.all(np.isnan(np.asarray(tr.poses[name].translation_mm)[5:9]))
        assert "bad frame" in tr.messages(name)[5]


def _hide(img, centres, radius):
    """Paint the beads over with a heavily smoothed copy of the frame (no bead left)."""
    level = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 8.0).astype(img.dtype)
    img = img.copy()
    for u, v in centres:
        r = radius + 3
        sl = (slice(max(int(v - r), 0), int(v + r) + 1), slice(max(int(u - r), 0),
                                                              int(u + r) + 1))
        img[sl] = level[sl]
    return img


def test_occlusions_and_recovery(knee):
    seq, frames, truth, clicks = knee
    frames = frames.copy()
    tt = truth["tibia"]
    # one tibia bead hidden for frames 3-6: tracked with 7 beads
    for f in range(3, 7):
        frames[f] = _hide(frames[f], tt.centres_px[f, :1], tt.radius_px[f, 0])
    # the whole tibia hidden in frames 10-11: lost, then found again
    for f in (10, 11):
        frames[f] = _hide(frames[f], tt.centres_px[f], tt.radius_px[f].max())
    tr = track(frames, seq.bodies, seq.geometry, clicks, fps=seq.fps)
    st = tr.status["tibia"]
    assert np.all(st[3:7] <= TrackStatus.REDETECTED)
    assert np.all(np.isnan(tr.centroids_px["tibia"][3:7, 0]))
    assert np.all(st[10:12] == TrackStatus.TOO_FEW_MARKERS)
    assert np.all(st[12:] <= TrackStatus.REDETECTED), tr.summary()
    assert np.all(tr.status["femur"] <= TrackStatus.REDETECTED)
    assert np.mean(st <= TrackStatus.REDETECTED) >= 0.9


@pytest.mark.parametrize("gap", [3, 6])
def test_recovers_after_a_jump(knee, gap):
    """Frames dropped from the cine: after the gap the extrapolated windows miss (the femur's
    beads jump by up to ~60 px for a 3-frame gap, ~120 px for 6); widened windows or
    full-frame re-matching to the body model find them again without user input."""
    seq, frames, truth, clicks = knee
    keep = np.r_[0:6, 6 + gap:frames.shape[0]]
    tr = track(frames[keep], seq.bodies, seq.geometry, clicks, fps=seq.fps)
    st = tr.status["femur"]
    assert np.any((st == TrackStatus.WIDENED) | (st == TrackStatus.REDETECTED))
    assert np.mean(st <= TrackStatus.REDETECTED) >= 0.85, tr.summary()
    assert np.all(st[-10:] <= TrackStatus.REDETECTED)
    assert np.all(tr.status["tibia"] <= TrackStatus.REDETECTED)
    for name in tr.names:
        ok = tr.status[name] <= TrackStatus.REDETECTED
        err = np.asarray(tr.poses[name].translation_mm) - np.asarray(
            getattr(seq, f"{name}_pose").translation_mm)[keep]
        assert np.all(np.abs(err[ok, :2]) < 0.2)


def test_excessive_motion_is_flagged(knee):
    seq, frames, truth, clicks = knee
    params = TrackingParams(max_speed_mm_s=1.0, motion_margin_mm=0.05,
                            full_frame_recovery=False)
    tr = track(frames[:8], seq.bodies, seq.geometry, clicks, fps=seq.fps, params=params)
    assert np.any(tr.status["femur"] == TrackStatus.EXCESSIVE_MOTION)


def test_bad_input(knee):
    seq, frames, truth, clicks = knee
    g = seq.geometry
    with pytest.raises(ValueError, match="8 markers but 7"):
        track(frames[:3], seq.bodies, g, {"femur": clicks["femur"][:7],
                                          "tibia": clicks["tibia"]})
    with pytest.raises(ValueError, match="no initial bead positions"):
        track(frames[:3], seq.bodies, g, {"femur": clicks["femur"]})
    few = clicks["femur"].copy()
    few[3:] = np.nan
    with pytest.raises(ValueError, match="at least 4"):
        track(frames[:3], seq.bodies, g, {"femur": few, "tibia": clicks["tibia"]})
    with pytest.raises(ValueError, match="first frame is not usable"):
        track(np.zeros((3, 50, 50)), seq.bodies, g, clicks)
    with pytest.raises(ValueError, match="could not be registered"):
        track(frames[:3], seq.bodies, g, {"femur": clicks["femur"][::-1].copy(),
                                          "tibia": clicks["tibia"]})
    with pytest.raises(TypeError, match="frames must be"):
        track(5, seq.bodies, g, clicks)
    with pytest.raises(ValueError, match="times_s or fps"):
        track(frames[:3], seq.bodies, g, clicks, fps=30, times_s=np.arange(3))
    with pytest.raises(ValueError, match="strictly increasing"):
        track(frames[:3], seq.bodies, g, clicks, times_s=np.zeros(3))
    with pytest.raises(ValueError, match="needs a name"):
        track(frames[:3], [dp.RigidBody(seq.femur.markers_mm)], g, clicks["femur"])
    with pytest.raises(ValueError, match="max_rms_px"):
        TrackingParams(max_rms_px=-1)


def test_image_intensifier_cine_with_distortion_model():
    """Dark ~3.7 px beads on textured anatomy in a circular, distorted, vignetted field
    (simulated image intensifier): tracked with the distortion model, the poses are right;
    without it the pincushion puts them ~15 mm off along the beam."""
    seq = dp.simulate.knee_flexion_sequence(cycles=0.5, seed=1)
    cine = dp.simulate.simulate_knee_cine(seq, seed=1, intensifier=True)
    model = cine.params.distortion
    clicks = {n: np.round(cine.truth[n].centres_px[0]) for n in ("femur", "tibia")}
    params = TrackingParams(detection=dp.DetectionParams(polarity="dark"))
    errs = {}
    for label, dist in (("corrected", model), ("raw", None)):
        tr = track(cine.frames, cine.bodies, cine.geometry, clicks, times_s=cine.times_s,
                   params=params, distortion=dist)
        assert all(np.all(tr.status[n] <= TrackStatus.REDETECTED) for n in tr.names)
        frame = np.asarray(cine.geometry.detector_frame())
        errs[label] = {n: (np.asarray(tr.poses[n].translation_mm)
                           - np.asarray(cine.poses[n].translation_mm)) @ frame.T
                       for n in tr.names}
    for n in ("femur", "tibia"):
        rms = np.sqrt(np.mean(errs["corrected"][n] ** 2, axis=0))
        assert np.all(rms[:2] < 0.1) and rms[2] < 1.5, rms
        assert np.sqrt(np.mean(errs["raw"][n][:, 2] ** 2)) > 5.0


def test_recovers_a_body_that_comes_back_turned(knee):
    """The tibia is hidden for 5 frames and comes back turned by 90° about the beam axis
    (beyond the re-matching starts, ±30° about the beam from the last pose): it is found
    again by identification without a pose prior (`find_bodies`), not left lost."""
    seq, _, _, clicks = knee
    femur, tibia = seq.bodies["femur"], seq.bodies["tibia"]
    qf, tf = seq.femur_pose.quaternion_wxyz, seq.femur_pose.translation_mm
    qt = np.asarray(seq.tibia_pose.quaternion_wxyz).copy()
    tt = np.asarray(seq.tibia_pose.translation_mm).copy()
    axis = np.asarray(seq.geometry.detector_frame())[2]
    turn = dp.Pose.from_rotvec(axis * np.pi / 2, np.zeros(3))
    rt = np.asarray(turn.rotation_matrix())
    c_body = np.asarray(tibia.markers_mm).mean(0)
    for f in range(11, len(qt)):
        pose = dp.Pose(qt[f], tt[f])
        c = np.asarray(pose.apply(c_body))
        r = rt @ np.asarray(pose.rotation_matrix())
        new = dp.Pose.from_matrix(np.concatenate([r, (c - r @ c_body)[:, None]], axis=1))
        qt[f], tt[f] = np.asarray(new.quaternion_wxyz), np.asarray(new.translation_mm)
    poses_t = dp.Pose(qt, tt)
    scene = [(femur, dp.Pose(qf, tf)), (tibia, poses_t)]
    frames, truth = render_frames(seq.geometry, scene, ImagingParams(), seed=7,
                                  times_s=seq.times_s)
    # frames 6-10 without the tibia's beads (rendered without the body)
    alone, _ = render_frames(seq.geometry, scene[:1], ImagingParams(), seed=7,
                             times_s=seq.times_s)
    frames[6:11] = alone[6:11]
    tr = track(frames, seq.bodies, seq.geometry, clicks, fps=seq.fps)
    st = tr.status["tibia"]
    assert np.all(st[6:11] == TrackStatus.TOO_FEW_MARKERS)
    assert np.all(st[11:] <= TrackStatus.REDETECTED), tr.summary()
    assert st[11] == TrackStatus.REDETECTED
    err = np.asarray(tr.poses["tibia"].translation_mm) - tt
    ok = st <= TrackStatus.REDETECTED
    assert np.all(np.abs((err @ np.asarray(seq.geometry.detector_frame()).T)[ok, :2]) < 0.2)
    assert np.all(tr.status["femur"] <= TrackStatus.REDETECTED)


def test_clicked_start_needs_no_initial_pose_and_falls_back_to_it(knee, monkeypatch):
    """The clicked first frame starts from OpenCV's SQPnP (no `initial_pose` executable to
    compile); where SQPnP fails, from `initial_pose`: the same track either way."""
    from diffpose.images import _tracker

    seq, frames, _, clicks = knee
    frames = frames[:12]
    ref = track(frames, seq.bodies, seq.geometry, clicks, fps=seq.fps)

    def no_initial_pose(*args, **kwargs):
        raise AssertionError("initial_pose called for clicked beads")

    with monkeypatch.context() as m:
        m.setattr(_tracker, "initial_pose", no_initial_pose)
        tr = track(frames, seq.bodies, seq.geometry, clicks, fps=seq.fps)
    calls = []
    real = _tracker.initial_pose

    def counted(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    def failing_pnp(*args, **kwargs):
        raise cv2.error("no pose")

    with monkeypatch.context() as m:
        m.setattr(_tracker, "initial_pose", counted)
        m.setattr(_tracker.cv2, "solvePnP", failing_pnp)
        fallback = track(frames, seq.bodies, seq.geometry, clicks, fps=seq.fps)
    assert calls
    # wrong SQPnP starts (three times as far from the source; behind it): the registration
    # from them leaves the clicks unfitted, so initial_pose's fit is taken instead of
    # dropping clicks or refusing the first frame
    real_start = _tracker._Tracker._pnp_start
    src = np.asarray(seq.geometry.source_mm)

    def wrong_start(self, st, ideal, use):
        q, t = real_start(self, st, ideal, use)
        return q, src + 3.0 * (t - src)

    with monkeypatch.context() as m:
        m.setattr(_tracker._Tracker, "_pnp_start", wrong_start)
        m.setattr(_tracker, "initial_pose", counted)
        calls.clear()
        wrong = track(frames, seq.bodies, seq.geometry, clicks, fps=seq.fps)
    assert calls
    for other in (tr, fallback, wrong):
        for name in ref.names:
            np.testing.assert_array_equal(other.status[name], ref.status[name])
            np.testing.assert_allclose(np.asarray(other.poses[name].translation_mm),
                                       np.asarray(ref.poses[name].translation_mm), atol=1e-6)
            np.testing.assert_allclose(other.centroids_px[name], ref.centroids_px[name],
                                       atol=1e-9)


@pytest.mark.parametrize("mirror", [False, True])
def test_sqpnp_start_recovers_the_pose_in_any_detector_frame(mirror):
    """The clicked start's SQPnP pose (`_Tracker._pnp_start`) is the true pose from exact
    pixels, with the detector read out mirrored too (`geometry_to_camera_matrix`'s proper
    rotation with a negative focal length)."""
    from diffpose.images._tracker import _BodyState, _Tracker

    rng = np.random.default_rng(3)
    rot = np.asarray(dp.Pose.from_rotvec(rng.normal(0, 0.4, 3), np.zeros(3)).rotation_matrix())
    u, v, n = rot[:, 0], rot[:, 1], -rot[:, 2] if mirror else rot[:, 2]
    source = -900.0 * n
    geometry = dp.XrayGeometry(source, source + 1100.0 * n - 100.0 * u - 80.0 * v, u, v,
                               np.array([0.2, 0.2]), (1000, 1000))
    assert (np.linalg.det(np.asarray(geometry.detector_frame())) < 0) == mirror
    body = dp.RigidBody(rng.uniform(-30, 30, (6, 3)))
    truth = dp.Pose.from_rotvec(np.array([0.3, -0.2, 0.5]), np.array([5.0, -3.0, 0.0]))
    px = np.asarray(dp.project(geometry, truth.apply(body.markers_mm)))
    tracker = _Tracker({"b": body}, geometry, TrackingParams(), None, None)
    q, t = tracker._pnp_start(_BodyState("b", body, 1, 0), px, np.ones(6, bool))
    np.testing.assert_allclose(np.abs(q @ np.asarray(truth.quaternion_wxyz)), 1.0, atol=1e-8)
    np.testing.assert_allclose(t, np.asarray(truth.translation_mm), atol=1e-6)
