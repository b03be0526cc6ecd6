"""refine_calibration: Zhang start, agreement with OpenCV, 3D targets, bad input, covariance."""

import cv2
import numpy as np
import pytest

import diffpose as dp
from diffpose.calibrate import refine_calibration
from diffpose.geometry import BrownConrady, IntensifierDistortion

SHAPE = (480, 640)
K_TRUE = np.array([[800.0, 0.0, 322.0], [0.0, 805.0, 236.0], [0.0, 0.0, 1.0]])
D_TRUE = (-0.2, 0.05, 0.0, 0.0, 0.0)  # k1, k2, k3, p1, p2


def board(nx=9, ny=6, square_mm=25.0):
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny)), -1).reshape(-1, 2) * square_mm
    return np.column_stack([g, np.zeros(len(g))])


def camera_poses(obj, n_views, seed, k=K_TRUE, dist=D_TRUE, shape=SHAPE):
    """Camera-from-target `(R, t)` of views tilted 10-45° that keep the target in the image."""
    rng = np.random.default_rng(seed)
    centre = obj.mean(axis=0)
    out = []
    while len(out) < n_views:
        axis = rng.normal(size=3)
        axis[2] *= 0.3
        rvec = axis / np.linalg.norm(axis) * np.radians(rng.uniform(10, 45))
        r, _ = cv2.Rodrigues(rvec)
        t = np.array([rng.uniform(-150, 150), rng.uniform(-110, 110), rng.uniform(350, 600)]) \
            - r @ centre
        uv = project(obj, r, t, k, dist)
        if np.all(uv > 10) and np.all(uv < np.array(shape[::-1]) - 11):
            out.append((r, t))
    return out


def project(obj, r, t, k=K_TRUE, dist=D_TRUE):
    k1, k2, k3, p1, p2 = dist
    uv, _ = cv2.projectPoints(obj, cv2.Rodrigues(r)[0], t, k, np.array([k1, k2, p1, p2, k3]))
    return uv[:, 0]


def observe(obj, poses, sigma, seed):
    rng = np.random.default_rng(seed)
    clean = np.stack([project(obj, r, t) for r, t in poses])
    return clean + rng.normal(0.0, sigma, clean.shape)


@pytest.fixture(scope="module")
def planar_scene():
    obj = board()
    poses = camera_poses(obj, 20, seed=3)
    return obj, poses, observe(obj, poses, 0.2, seed=4)


@pytest.fixture(scope="module")
def planar_fit(planar_scene):
    obj, _, obs = planar_scene
    return refine_calibration(None, obj, obs, distortion=BrownConrady(), fixed=("k3",),
                              shape=SHAPE)


def test_planar_zhang_start_matches_opencv_and_truth(planar_scene, planar_fit):
    obj, poses, obs = planar_scene
    fit = planar_fit
    assert bool(fit.converged)
    rms, k_cv, d_cv, _, _ = cv2.calibrateCamera(
        [obj.astype(np.float32)] * len(obs), [o.astype(np.float32) for o in obs],
        SHAPE[::-1], None, None, flags=cv2.CALIB_FIX_K3)
    v = fit.values
    # the same maximum-likelihood problem: OpenCV's answer to its own tolerance
    np.testing.assert_allclose(fit.camera_matrix(), k_cv, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose([v["k1"], v["k2"], v["p1"], v["p2"]],
                               d_cv.ravel()[:4], atol=1e-5)
    assert abs(float(fit.rms_px) - rms) < 1e-6
    # against the truth: within 4 standard errors, and the focal length and k1 targets (0.5 %,
    # 0.01), which are >= 3 and >= 2.5 standard errors wide here (20 views, 0.2 px); the
    # principal point's standard error is ~1 px at this noise level, so "within 2 px" is a
    # 2-sigma statement (measured rates: experiments/planar_calibration.py).
    se = fit.standard_errors
    truth = {"focal_u_px": 800.0, "focal_v_px": 805.0, "principal_point_u_px": 322.0,
             "principal_point_v_px": 236.0, "k1": -0.2, "k2": 0.05, "p1": 0.0, "p2": 0.0}
    for name, t in truth.items():
        assert abs(v[name] - t) < 4 * se[name], name
    assert abs(v["focal_u_px"] / 800.0 - 1) < 0.005
    assert abs(v["focal_v_px"] / 805.0 - 1) < 0.005
    assert abs(v["k1"] + 0.2) < 0.01
    assert 3 * se["focal_u_px"] < 4.0 and 2.5 * se["k1"] < 0.01
    assert se["k3"] == 0.0 and abs(v["k3"]) == 0.0
    # noise level recovered with the right degrees of freedom
    assert abs(float(fit.sigma_px) / 0.2 - 1) < 0.1
    # the poses: camera-from-target, since geometry=None puts the world in the camera frame
    r0, t0 = poses[0]
    np.testing.assert_allclose(np.asarray(fit.poses[0].rotation_matrix()), r0, atol=5e-3)
    np.testing.assert_allclose(np.asarray(fit.poses.translation_mm[0]), t0, rtol=0.01)
    g = fit.geometry
    assert g.shape == SHAPE
    np.testing.assert_allclose(np.asarray(g.source_mm), 0.0, atol=1e-12)
    np.testing.assert_allclose(float(g.sid_mm), v["focal_u_px"], rtol=1e-12)  # du = 1
    report = fit.report()
    assert "focal_u_px" in report and "k3                0 (fixed)" in report
    assert "outliers          none" in report


def test_residuals_are_distorted_projection_minus_observation(planar_scene, planar_fit):
    obj, _, obs = planar_scene
    fit = planar_fit
    world = np.asarray(fit.poses.apply(obj))
    ideal = np.asarray(dp.project(fit.geometry, world))
    k = fit.camera_matrix()
    pred = np.asarray(fit.distortion.distort_projection(ideal, k.diagonal()[:2], k[:2, 2]))
    np.testing.assert_allclose(np.asarray(fit.residuals_px), pred - obs, atol=1e-6)
    und = np.asarray(fit.distortion.undistort_pixels(obs, k.diagonal()[:2], k[:2, 2]))
    assert np.sqrt(np.mean(np.sum((und - ideal) ** 2, -1))) < 0.6


def test_known_geometry_start_with_a_3d_target_and_fixed_aspect():
    """A cube target, an X-ray geometry start off by 2% in SID, square pixels held."""
    rng = np.random.default_rng(7)
    cube = np.array([[x, y, z] for x in (0, 40, 80) for y in (0, 40, 80) for z in (0, 40, 80)],
                    float)
    geom = dp.XrayGeometry.from_sid(1000.0, 0.2, (1000, 1000), principal_point_px=(510, 493))
    poses = [dp.Pose.from_rotvec(rng.normal(0, 0.4, 3), np.array([0, 0, 650.0]) +
                                 rng.uniform(-30, 30, 3) - 40) for _ in range(5)]
    obs = np.stack([np.asarray(dp.project(geom, p.apply(cube))) for p in poses])
    obs = obs + rng.normal(0, 0.1, obs.shape)
    start = dp.XrayGeometry.from_sid(1020.0, 0.2, (1000, 1000), principal_point_px=(500, 500))
    fit = refine_calibration(start, cube, obs, fixed=("aspect",))
    v = fit.values
    assert abs(v["focal_u_px"] - 5000.0) < 4 * fit.standard_errors["focal_u_px"]
    assert v["focal_u_px"] == pytest.approx(v["focal_v_px"], rel=1e-12)
    se = fit.standard_errors
    assert abs(v["principal_point_u_px"] - 510) < 4 * se["principal_point_u_px"]
    assert abs(v["principal_point_v_px"] - 493) < 4 * se["principal_point_v_px"]
    assert abs(float(fit.sigma_px) / 0.1 - 1) < 0.2
    np.testing.assert_allclose(np.asarray(fit.geometry.pixel_spacing_mm), [0.2, 0.2], rtol=1e-9)
    assert abs(float(fit.geometry.sid_mm) - 1000.0) < 4 * 0.2 * se["focal_u_px"]
    assert "(aspect fixed)" in fit.report()
    # only the principal point free: focal held at the start
    fit2 = refine_calibration(start, cube, obs, free=("principal_point",))
    assert fit2.values["focal_u_px"] == pytest.approx(5100.0, rel=1e-12)
    assert fit2.standard_errors["focal_u_px"] == 0.0


@pytest.mark.slow
def test_intensifier_model_in_the_joint_fit():
    """Pixel-space intensifier distortion jointly with the intrinsics, from a cube target."""
    rng = np.random.default_rng(11)
    cube = np.array([[x, y, z] for x in range(0, 101, 25) for y in range(0, 101, 25)
                     for z in (0, 50, 100)], float)
    geom = dp.XrayGeometry.from_sid(1000.0, 0.3, (800, 800))
    true = IntensifierDistortion([405.0, 395.0], 400.0, [0.04], [0.02])
    poses = [dp.Pose.from_rotvec(rng.normal(0, 0.3, 3), np.array([-50, -50, 600.0]) +
                                 rng.uniform(-20, 20, 3)) for _ in range(4)]
    ideal = np.stack([np.asarray(dp.project(geom, p.apply(cube))) for p in poses])
    obs = np.asarray(true.distort(ideal)) + rng.normal(0, 0.1, ideal.shape)
    start = IntensifierDistortion.identity([405.0, 395.0], 400.0, 1, 1)
    fit = refine_calibration(geom, cube, obs, distortion=start, fixed=("centre", "aspect"))
    v, se = fit.values, fit.standard_errors
    assert fit.parameter_names[-4:] == ("centre_u_px", "centre_v_px", "k1", "s1")
    assert abs(float(fit.sigma_px) / 0.1 - 1) < 0.2
    assert abs(v["k1"] - 0.04) < 4 * se["k1"] and abs(v["s1"] - 0.02) < 4 * se["s1"]
    assert abs(v["focal_u_px"] - 1000 / 0.3) < 4 * se["focal_u_px"]
    assert se["centre_u_px"] == 0.0 and v["centre_u_px"] == 405.0


def test_swapped_and_duplicated_markers_are_flagged(planar_scene):
    obj, _, obs = planar_scene
    bad = obs.copy()
    bad[2, [10, 11]] = bad[2, [11, 10]]  # swapped neighbours in view 2
    bad[5, 30] = bad[5, 31]  # duplicated marker in view 5
    fit = refine_calibration(None, obj, bad, distortion=BrownConrady(), fixed=("k3",),
                             shape=SHAPE)
    flagged = {tuple(x) for x in np.argwhere(np.asarray(fit.outliers))}
    assert {(2, 10), (2, 11), (5, 30)} <= flagged
    assert len(flagged) <= 5
    assert "view 2 point 10" in fit.report()
    clean = refine_calibration(None, obj, bad, distortion=BrownConrady(), fixed=("k3",),
                               shape=SHAPE, reject_outliers=True)
    assert not bool(np.asarray(clean.used)[2, 10]) and not bool(np.asarray(clean.used)[5, 30])
    assert float(clean.rms_px) < 0.5
    assert abs(clean.values["k1"] + 0.2) < 0.01
    assert "rejected" in clean.report()


def test_nan_pixels_are_unseen_and_ragged_views(planar_scene):
    obj, _, obs = planar_scene
    part = obs.copy()
    part[0, :20] = np.nan
    mask = np.ones(part.shape[:2], bool)
    mask[1, :10] = False
    fit = refine_calibration(None, obj, part, distortion=BrownConrady(), fixed=("k3",),
                             shape=SHAPE, mask=mask)
    assert not np.any(np.asarray(fit.visible)[0, :20]) and not np.any(
        np.asarray(fit.visible)[1, :10])
    assert np.all(np.isnan(np.asarray(fit.residuals_px)[0, :20]))
    assert abs(fit.values["k1"] + 0.2) < 0.015
    # the same data as ragged lists
    tg = [obj[20:]] + [obj] * (len(obs) - 1)
    ob = [obs[0, 20:]] + list(obs[1:])
    fit2 = refine_calibration(None, tg, ob, distortion=BrownConrady(), fixed=("k3",),
                              shape=SHAPE)
    assert fit2.values["focal_u_px"] == pytest.approx(
        refine_calibration(None, obj, np.where(np.arange(54)[None, :, None] < 20 *
                                               (np.arange(len(obs)) == 0)[:, None, None],
                                               np.nan, obs),
                           distortion=BrownConrady(), fixed=("k3",),
                           shape=SHAPE).values["focal_u_px"], rel=1e-8)


def test_bad_input_messages(planar_scene):
    obj, _, obs = planar_scene
    with pytest.raises(ValueError, match="pass shape"):
        refine_calibration(None, obj, obs)
    with pytest.raises(ValueError, match="needs planar targets"):
        cube = np.random.default_rng(0).uniform(0, 50, (54, 3))
        refine_calibration(None, cube, obs, shape=SHAPE)
    with pytest.raises(ValueError, match="one view of a planar target"):
        refine_calibration(None, obj, obs[:1], shape=SHAPE)
    with pytest.raises(ValueError, match="view 1 has 53 observed points for 54"):
        refine_calibration(None, obj, [obs[0], obs[1][:-1]], shape=SHAPE)
    with pytest.raises(ValueError, match="target points of view 0 contain NaN"):
        t = obj.copy()
        t[3, 0] = np.nan
        refine_calibration(None, t, obs, shape=SHAPE)
    with pytest.raises(ValueError, match="view 3 has 3 seen points"):
        o = obs.copy()
        o[3, 3:] = np.nan
        refine_calibration(None, obj, o, shape=SHAPE)
    with pytest.raises(ValueError, match="unknown parameter 'k4'"):
        refine_calibration(None, obj, obs, distortion=BrownConrady(), fixed=("k4",),
                           shape=SHAPE)
    with pytest.raises(ValueError, match="more points are needed than parameters"):
        small = board(2, 2)
        poses = camera_poses(small, 2, seed=1)
        o = np.stack([project(small, r, t) for r, t in poses])
        refine_calibration(None, small, o, distortion=BrownConrady(), shape=SHAPE)
    with pytest.raises(ValueError, match="planes are all parallel to the image"):
        r = np.eye(3)
        flat = np.stack([project(obj, r, np.array([-100.0, -60, z])) for z in (400, 450, 500)])
        refine_calibration(None, obj, flat, shape=SHAPE)
    with pytest.raises(ValueError, match="parallel in every view"):
        r, _ = cv2.Rodrigues(np.array([0.4, 0.2, 0.0]))
        same = np.stack([project(obj, r, np.array([x, -60, 450.0])) for x in (-120, -100, -80)])
        refine_calibration(None, obj, same, shape=SHAPE)
    with pytest.raises(TypeError, match="distortion must be None"):
        refine_calibration(None, obj, obs, distortion=(0.1, 0.0), shape=SHAPE)
    with pytest.raises(ValueError, match="observations must be"):
        refine_calibration(None, obj, obs[..., :1], shape=SHAPE)


def test_undetermined_parameters_are_named():
    """A frontal-parallel plane seen at two depths with the principal point known still leaves
    k1, k2 and k3 nearly collinear with the focal length — at least say which."""
    obj = board()
    geom = dp.XrayGeometry.from_sid(800.0, 1.0, SHAPE)
    poses = [dp.Pose.from_rotvec(np.zeros(3), np.array([-100.0, -60, z])) for z in (400, 500)]
    obs = np.stack([np.asarray(dp.project(geom, p.apply(obj))) for p in poses])
    with pytest.raises(ValueError, match="do not determine all parameters"):
        refine_calibration(geom, obj, obs, distortion=BrownConrady(), fixed=("principal_point",))


@pytest.mark.slow
def test_covariance_matches_monte_carlo_spread():
    """Seed-fixed Monte Carlo: 200 noise draws on fixed views; the reported standard errors
    (σ̂ from the residuals) match the spread of the estimates within 15 % (the standard error
    of a spread from 200 draws is 5 %, so this is a 3-SE tolerance)."""
    obj = board(8, 6, 25.0)
    poses = camera_poses(obj, 10, seed=21)
    names = ("focal_u_px", "focal_v_px", "principal_point_u_px", "principal_point_v_px", "k1",
             "k2")
    est, sds = [], []
    for trial in range(200):
        obs = observe(obj, poses, 0.3, seed=1000 + trial)
        fit = refine_calibration(None, obj, obs, distortion=BrownConrady(),
                                 fixed=("k3", "p1", "p2"), shape=SHAPE)
        assert bool(fit.converged)
        est.append([fit.values[n] for n in names])
        sds.append([fit.standard_errors[n] for n in names])
    est, sds = np.asarray(est), np.asarray(sds)
    spread = est.std(axis=0, ddof=1)
    reported = np.sqrt(np.mean(sds**2, axis=0))
    ratio = reported / spread
    assert np.all(np.abs(ratio - 1) < 0.15), dict(zip(names, ratio, strict=True))
    # and the estimates are unbiased to within 4 standard errors of the mean
    truth = np.array([800.0, 805.0, 322.0, 236.0, -0.2, 0.05])
    assert np.all(np.abs(est.mean(axis=0) - truth) < 4 * spread / np.sqrt(len(est)))


def test_cage_views_from_a_cage_calibration_start():
    """The X-ray workflow: calibrate_cage on one view starts the multi-view refinement of three
    views of the same two-plane cage; `in_target_frame(0)` puts the result in that cage frame."""
    from diffpose.calibrate import CalibrationCage, calibrate_cage

    g = np.stack(np.meshgrid(np.arange(5), np.arange(5)), -1).reshape(-1, 2) * 20.0 - 40.0
    c = np.stack(np.meshgrid(np.arange(3), np.arange(3)), -1).reshape(-1, 2) * 30.0 - 30.0
    cage = CalibrationCage(np.column_stack([g, np.zeros(25)]),
                           np.column_stack([c, np.full(9, -80.0)]))
    truth = dp.XrayGeometry.from_sid(1000.0, 0.2, (1000, 1000), principal_point_px=(505, 497))
    rng = np.random.default_rng(5)
    poses = [dp.Pose.from_rotvec(rng.normal(0, 0.15, 3), np.array([0.0, 0.0, 700.0]) +
                                 rng.uniform(-20, 20, 3)) for _ in range(3)]
    pts = np.asarray(cage.points_mm)
    obs = np.stack([np.asarray(dp.project(truth, p.apply(pts))) for p in poses])
    obs = obs + rng.normal(0, 0.1, obs.shape)
    start = calibrate_cage(cage, obs[0, :25], obs[0, 25:], pixel_spacing_mm=0.2,
                           shape=(1000, 1000))
    fit = refine_calibration(start.geometry, cage, obs, fixed=("aspect",))
    se = fit.standard_errors
    assert abs(fit.values["focal_u_px"] - 5000.0) < 4 * se["focal_u_px"]
    assert se["focal_u_px"] < start.standard_errors[8] / 0.2  # three views beat one
    geom0, poses0 = fit.in_target_frame(0)
    np.testing.assert_allclose(np.asarray(poses0[0].as_matrix()), np.eye(4), atol=1e-9)
    for i in range(3):
        a = np.asarray(dp.project(geom0, poses0[i].apply(pts)))
        b = np.asarray(dp.project(fit.geometry, fit.poses[i].apply(pts)))
        np.testing.assert_allclose(a, b, atol=1e-8)
    # geometry in the cage frame of view 0 = the truth seen from that cage frame
    src = np.asarray(poses[0].inverse().apply(truth.source_mm))
    assert np.linalg.norm(np.asarray(geom0.source_mm) - src) < 4 * 0.2 * se["focal_u_px"]
    with pytest.raises(ValueError, match="view must be in 0..2"):
        fit.in_target_frame(3)
