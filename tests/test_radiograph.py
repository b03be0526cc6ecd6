"""diffpose.simulate radiograph renderer: bead physics, noise, detector effects, truth."""

import dataclasses

import cv2
import numpy as np
import pytest

import diffpose as dp
from diffpose.simulate import (
    BeadTruth,
    ImagingParams,
    Renderer,
    SceneBody,
    knee_flexion_sequence,
    render_frames,
)
from diffpose.simulate._distortion import DistortionMap, typical_intensifier

GEOM = dp.XrayGeometry.from_sid(1100.0, 0.2, (200, 240))
# Noise-free-friendly settings: flat background, no scatter, no PSF, no motion.
CLEAN = ImagingParams(background="flat", scatter_fraction=0.0, psf_sigma_px=0.0,
                      exposure_s=0.0, bit_depth=16, response="linear")


def single_bead(uv, depth=750.0, radius=0.5, geometry=GEOM, name="bead"):
    """A one-bead SceneBody whose centre projects to pixel `uv` at `depth` mm."""
    g = geometry
    pp = np.asarray(g.principal_point_px)
    f = np.asarray(g.focal_length_px())
    xyz = np.array([(uv[0] - pp[0]) / f[0] * depth, (uv[1] - pp[1]) / f[1] * depth, depth])
    return SceneBody(name, xyz[None], radius, dp.Pose.identity())


def centroid(weights, origin=(0, 0)):
    vv, uu = np.mgrid[0:weights.shape[0], 0:weights.shape[1]]
    w = weights / weights.sum()
    return np.array([(uu * w).sum() + origin[0], (vv * w).sum() + origin[1]])


def absorption(r: Renderer, k=0):
    """1 - I / I_background of the noise-free expected image (flat background only)."""
    e = r.expected(k).astype(np.float64)
    return 1.0 - e / r._gain


# --- bead physics ----------------------------------------------------------------------------

@pytest.mark.parametrize("radius", [0.4, 0.8, 1.6])
def test_integrated_attenuation_is_proportional_to_volume(radius):
    mu = 0.005  # weak: -ln(mean exp(-mu c)) = mu * mean(c) to 1e-3
    body = dataclasses.replace(single_bead((120.3, 99.7), radius=radius), mu_per_mm=mu)
    r = Renderer(GEOM, [body], CLEAN)
    att = -np.log(r.expected(0).astype(np.float64) / r._gain)
    depth = 750.0
    mm_per_px = depth / float(np.mean(np.asarray(GEOM.focal_length_px())))
    volume = att.sum() * mm_per_px ** 2 / mu
    np.testing.assert_allclose(volume, 4.0 / 3.0 * np.pi * radius ** 3, rtol=5e-3)


@pytest.mark.parametrize("radius_mm", [0.2, 0.3, 0.5, 0.8])  # 1.5, 2.2, 3.7, 5.9 px
def test_noise_free_centroid_is_projected_centre(radius_mm):
    rng = np.random.default_rng(3)
    params = dataclasses.replace(CLEAN, psf_sigma_px=0.5)
    errs = []
    for _ in range(12):
        uv = rng.uniform([40, 40], [200, 160])
        r = Renderer(GEOM, [single_bead(uv, radius=radius_mm)], params)
        w = absorption(r)
        errs.append(centroid(w) - r.truth["bead"].centres_px[0, 0])
        np.testing.assert_allclose(r.truth["bead"].centres_px[0, 0], uv, atol=1e-9)
    assert np.max(np.abs(errs)) < 0.01


def test_centroid_with_psf_and_saturating_tantalum():
    # The PSF and an opaque bead keep the shadow symmetric: the centroid stays exact.
    params = dataclasses.replace(CLEAN, psf_sigma_px=0.8)
    for uv in ((60.25, 70.6), (181.9, 150.45)):
        r = Renderer(GEOM, [single_bead(uv)], params)
        w = absorption(r)
        assert w.max() > 0.5  # high contrast tantalum bead
        np.testing.assert_allclose(centroid(w), uv, atol=0.01)


def test_magnified_radius_and_size():
    r = Renderer(GEOM, [single_bead((120, 100), radius=0.5)], CLEAN)
    expected_r = 0.5 * 1100.0 / 750.0 / 0.2
    np.testing.assert_allclose(r.truth["bead"].radius_px[0, 0], expected_r, rtol=1e-9)
    w = absorption(r)
    area = (w > 0).sum()  # pixels touched by the shadow disc
    assert np.pi * (expected_r - 1) ** 2 < area < np.pi * (expected_r + 1.5) ** 2


def test_overlapping_beads_multiply_transmission():
    a = single_bead((100.0, 100.0), name="a")
    b = single_bead((101.5, 100.0), name="b", depth=760.0)
    r_ab = Renderer(GEOM, [a, b], CLEAN)
    ta = 1 - absorption(Renderer(GEOM, [a], CLEAN))
    tb = 1 - absorption(Renderer(GEOM, [b], CLEAN))
    np.testing.assert_allclose(1 - absorption(r_ab), ta * tb, atol=1e-5)
    assert r_ab.truth["a"].overlapped[0, 0] and r_ab.truth["b"].overlapped[0, 0]


# --- detector response -------------------------------------------------------------------------

@pytest.mark.parametrize("polarity", ["bright", "dark"])
@pytest.mark.parametrize("response", ["linear", "log"])
def test_polarity(polarity, response):
    params = dataclasses.replace(CLEAN, polarity=polarity, response=response, bit_depth=12,
                                 electronic_noise=0.0, photons_per_pixel=1e6)
    frames, truth = render_frames(GEOM, [single_bead((120.0, 100.0))], params)
    img = frames[0].astype(float)
    bead, bg = img[100, 120], np.median(img)
    if polarity == "bright":
        assert bead > bg + 500
    else:
        assert bead < bg - 500


@pytest.mark.parametrize("bits", [8, 10, 12, 16])
def test_bit_depth_range(bits):
    params = ImagingParams(bit_depth=bits, exposure_s=0.0, background="texture", response="linear",
                           polarity="dark")
    frames, _ = render_frames(GEOM, [single_bead((120.0, 100.0))], params, seed=1)
    assert frames.dtype == (np.uint8 if bits == 8 else np.uint16)
    assert frames.shape == (1, 200, 240)
    full = 2 ** bits - 1
    assert frames.max() <= full
    assert frames.max() > 0.5 * full  # the range is used
    assert len(np.unique(frames)) > 20


@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("dose", [10.0, 100.0, 2000.0])
def test_noise_variance_follows_dose(dose, exact):
    sigma_e = 3.0
    params = dataclasses.replace(CLEAN, polarity="dark", photons_per_pixel=dose,
                                 electronic_noise=sigma_e, exact_poisson=exact)
    body = single_bead((20.0, 20.0))
    r = Renderer(GEOM, [body], params, seed=5)
    img = r.frame(0).astype(np.float64)[60:, 60:]  # away from the bead
    counts = img / params.digital_per_photon
    var = counts.var()
    expected = dose + sigma_e ** 2 + 1.0 / 12.0 / params.digital_per_photon ** 2
    n = counts.size
    se = expected * np.sqrt(2.0 / n)
    assert abs(var - expected) < 5 * se
    assert abs(counts.mean() - dose) < 5 * np.sqrt(expected / n)


def test_noise_is_seeded_and_independent_between_frames():
    pose = dp.Pose(np.tile([1.0, 0, 0, 0], (3, 1)), np.tile([0.0, 0.0, 750.0], (3, 1)))
    body = SceneBody("b", np.zeros((1, 3)), 0.5, pose)
    params = dataclasses.replace(CLEAN, polarity="dark")
    f1, _ = render_frames(GEOM, [body], params, seed=7)
    f2, _ = render_frames(GEOM, [body], params, seed=7)
    f3, _ = render_frames(GEOM, [body], params, seed=8)
    np.testing.assert_array_equal(f1, f2)
    assert not np.array_equal(f1, f3)
    a, b = (f1[i, :60, :60].ravel().astype(float) for i in (0, 1))  # away from the bead
    assert np.any(a != b) and abs(np.corrcoef(a, b)[0, 1]) < 0.05
    # Rendering a single frame out of order gives the same image.
    r = Renderer(GEOM, [body], params, seed=7)
    np.testing.assert_array_equal(r.frame(2), f1[2])


def test_circular_field_and_vignetting():
    params = dataclasses.replace(CLEAN, polarity="dark", field_radius_px=80.0,
                                 outside_level=0.0, vignetting=0.3, electronic_noise=0.0,
                                 photons_per_pixel=1e6)
    inside = single_bead((120.0, 100.0), name="in")
    outside = single_bead((5.0, 5.0), name="out")
    edge = single_bead((120.0 + 78.0, 100.0), name="edge")
    frames, truth = render_frames(GEOM, [inside, outside, edge], params)
    img = frames[0].astype(float)
    vv, uu = np.mgrid[0:200, 0:240]
    rho = np.hypot(uu - 119.5, vv - 99.5)
    assert np.all(img[rho > 81] == 0)
    assert truth["in"].visible[0, 0]
    assert not truth["out"].visible[0, 0]
    assert not truth["edge"].visible[0, 0]  # the disc crosses the field edge
    # Vignetting: the periphery of the field is darker by ~30% at the field radius.
    ring = img[(rho > 70) & (rho < 75)].mean()
    centre = img[(rho > 20) & (rho < 25) & (np.abs(uu - 120) > 10)].mean()
    expected = (1 - 0.3 * (72.5 / 80) ** 2) / (1 - 0.3 * (22.5 / 80) ** 2)
    np.testing.assert_allclose(ring / centre, expected, rtol=0.01)


# --- distortion --------------------------------------------------------------------------------

def test_distortion_round_trip_and_maps():
    model = typical_intensifier((200, 240), k1=0.05, k2=0.01, s_rad=0.02)
    assert isinstance(model, dp.IntensifierDistortion)
    dist = DistortionMap(model)
    np.testing.assert_allclose(dist.stretch, 1.06, atol=1e-9)  # 1 + k1 + k2 at the radius
    assert not dist.is_identity
    rng = np.random.default_rng(0)
    p = rng.uniform([0, 0], [240, 200], (500, 2))
    q = dist.distort(p)
    assert isinstance(q, np.ndarray)
    np.testing.assert_allclose(q, np.asarray(model.distort(p)), atol=1e-12)
    np.testing.assert_allclose(dist.undistort(q), p, atol=1e-8)
    # Pincushion pushes points outwards; S-distortion turns them.
    c = np.array(dist.centre_px)
    assert np.all(np.linalg.norm(q - c, axis=1) >= np.linalg.norm(p - c, axis=1) - 1e-12)
    mu, mv = dist.remap_maps((200, 240))
    assert mu.shape == (200, 240) and mu.dtype == np.float32 and not mu.flags.writeable
    assert dist.remap_maps((200, 240))[0] is mu  # cached per shape
    iq = np.array([[10, 20], [150, 100], [239, 199]])
    ideal = np.stack([mu[iq[:, 1], iq[:, 0]], mv[iq[:, 1], iq[:, 0]]], 1)
    np.testing.assert_allclose(dist.distort(ideal.astype(np.float64)), iq, atol=1e-3)
    with pytest.raises(ValueError, match="radius_px"):
        dp.IntensifierDistortion((0, 0), -1.0)
    with pytest.raises(ValueError, match="shape"):
        typical_intensifier((0, 10))


def test_distorted_bead_lands_on_distorted_truth():
    dist = typical_intensifier((200, 240), k1=0.06, s_rad=0.03)
    params = dataclasses.replace(CLEAN, distortion=dist)
    uv = (200.3, 40.8)
    r = Renderer(GEOM, [single_bead(uv)], params)
    truth = r.truth["bead"].centres_px[0, 0]
    np.testing.assert_allclose(truth, dist.distort(np.array(uv)), atol=1e-9)
    assert np.linalg.norm(truth - uv) > 3.0  # visibly displaced
    # The distortion's Jacobian varies across the bead (a first-order weighting of its
    # halves): near the edge of a 6 % pincushion the centroid moves by ~0.02 px.
    np.testing.assert_allclose(centroid(absorption(r)), truth, atol=0.03)
    near_centre = Renderer(GEOM, [single_bead((130.2, 95.6))], params)
    np.testing.assert_allclose(centroid(absorption(near_centre)),
                               near_centre.truth["bead"].centres_px[0, 0], atol=0.01)


# --- motion blur -------------------------------------------------------------------------------

def test_motion_blur_elongates_along_velocity():
    # A bead moving along +u at 2 px per ms (in the image), exposure 3 ms: a 6 px streak.
    times = np.array([0.0, 0.01, 0.02])
    speed_mm_s = 2.0 * 0.2 / (1100 / 750) * 1000  # object mm/s for 2 px/ms on the detector
    t = np.stack([speed_mm_s * times, np.zeros(3), np.full(3, 750.0)], -1)
    pose = dp.Pose(np.tile([1.0, 0, 0, 0], (3, 1)), t)
    body = SceneBody("b", np.array([[0.0, 0.0, 0.0]]), 0.5, pose)
    still = dataclasses.replace(CLEAN, exposure_s=0.0)
    moving = dataclasses.replace(CLEAN, exposure_s=0.003)
    r0 = Renderer(GEOM, [body], still, times_s=times)
    r1 = Renderer(GEOM, [body], moving, times_s=times)
    assert r1._offsets.size >= 8
    for k in range(3):
        w0, w1 = absorption(r0, k), absorption(r1, k)
        np.testing.assert_allclose(w1.sum(), w0.sum(), rtol=5e-3)  # same total absorption
        c1 = centroid(w1)
        np.testing.assert_allclose(c1, r1.truth["b"].centres_px[k, 0], atol=0.01)
        vv, uu = np.mgrid[0:200, 0:240]
        var_u = ((uu - c1[0]) ** 2 * w1).sum() / w1.sum()
        var_v = ((vv - c1[1]) ** 2 * w1).sum() / w1.sum()
        var_u0 = ((uu - centroid(w0)[0]) ** 2 * w0).sum() / w0.sum()
        # streak of length L adds L²/12 to the variance along the motion only
        np.testing.assert_allclose(var_u - var_u0, 6.0 ** 2 / 12.0, rtol=0.05)
        np.testing.assert_allclose(var_v, var_u0, rtol=0.02)


def test_motion_blur_needs_times():
    pose = dp.Pose(np.tile([1.0, 0, 0, 0], (2, 1)), np.tile([0.0, 0, 750.0], (2, 1)))
    body = SceneBody("b", np.zeros((1, 3)), 0.5, pose)
    with pytest.raises(ValueError, match="times_s"):
        render_frames(GEOM, [body], ImagingParams())
    frames, _ = render_frames(GEOM, [body], dataclasses.replace(CLEAN, exposure_s=0.0))
    assert frames.shape == (2, 200, 240)


# --- scenes and truth --------------------------------------------------------------------------

def test_knee_sequence_frames_and_truth():
    seq = knee_flexion_sequence(cycles=0.1)
    frames, truth = render_frames(seq.geometry, seq, ImagingParams(), seed=0)
    assert frames.shape == (seq.num_frames, 1000, 1000) and frames.dtype == np.uint16
    assert set(truth) == {"femur", "tibia"}
    for name, px in (("femur", seq.femur_px_true), ("tibia", seq.tibia_px_true)):
        t = truth[name]
        assert isinstance(t, BeadTruth)
        np.testing.assert_allclose(t.centres_px, px, atol=1e-6)
        assert t.visible.shape == (seq.num_frames, 8) and t.visible.all()
        np.testing.assert_allclose(t.radius_px, 0.5 * 1100 / 750 / 0.2, rtol=0.05)
    # Beads are bright on the (bright-bone) background: the bead pixel beats its ring.
    img = frames[0].astype(float)
    for u, v in np.rint(truth["femur"].centres_px[0]).astype(int):
        ring = np.concatenate([img[v - 7, u - 7:u + 8], img[v + 7, u - 7:u + 8]])
        assert img[v, u] > np.median(ring)


def test_occluder_hides_beads():
    pose = dp.Pose.identity()
    body = dp.RigidBody(np.array([[0, 0, 750.0], [10, 0, 750], [0, 10, 750], [5, 5, 760]]),
                        0.5, name="b")
    ball = SceneBody("ball", np.array([[0.0, 0.0, 500.0]]), 3.0, pose, mu_per_mm=1.0,
                     occluder=True)
    params = dataclasses.replace(CLEAN, polarity="dark", electronic_noise=0.0)
    frames, truth = render_frames(GEOM, [(body, pose), ball], params)
    np.testing.assert_array_equal(truth["b"].visible[0], [False, True, True, True])
    assert truth["ball"].visible[0, 0]


def test_bad_inputs():
    with pytest.raises(ValueError, match="polarity"):
        ImagingParams(polarity="white")
    with pytest.raises(ValueError, match="bit_depth"):
        ImagingParams(bit_depth=14)
    with pytest.raises(ValueError, match="photons_per_pixel"):
        ImagingParams(photons_per_pixel=0.0)
    with pytest.raises(ValueError, match="supersample"):
        ImagingParams(supersample=0)
    with pytest.raises(TypeError, match="geometry"):
        render_frames("geometry", [single_bead((1, 1))])
    with pytest.raises(TypeError, match="scene"):
        render_frames(GEOM, [])
    a, b = single_bead((10, 10)), single_bead((50, 50))
    with pytest.raises(ValueError, match="unique"):
        render_frames(GEOM, [a, b], CLEAN)
    with pytest.raises(IndexError):
        Renderer(GEOM, [a], CLEAN).frame(3)
    with pytest.raises(ValueError, match="markers_mm"):
        SceneBody("x", np.zeros((2, 2)), 0.5, dp.Pose.identity())
    with pytest.raises(ValueError, match="radius_mm"):
        SceneBody("x", np.zeros((1, 3)), -1.0, dp.Pose.identity())
    with pytest.raises(TypeError, match="Pose"):
        SceneBody("x", np.zeros((1, 3)), 0.5, "pose")
    pose2 = dp.Pose(np.tile([1.0, 0, 0, 0], (2, 1)), np.tile([0.0, 0, 750.0], (2, 1)))
    moving = SceneBody("m", np.zeros((1, 3)), 0.5, pose2)
    with pytest.raises(ValueError, match="increase"):
        render_frames(GEOM, [moving], ImagingParams(), times_s=[0.1, 0.1])
    with pytest.raises(ValueError, match="times_s"):
        render_frames(GEOM, [moving], ImagingParams(), times_s=[0.0, 0.1, 0.2])
    pose3 = dp.Pose(np.tile([1.0, 0, 0, 0], (3, 1)), np.tile([0.0, 0, 750.0], (3, 1)))
    with pytest.raises(ValueError, match="same number of frames"):
        render_frames(GEOM, [moving, SceneBody("n", np.zeros((1, 3)), 0.5, pose3)], CLEAN)


def test_single_pair_and_float32_geometry():
    geom32 = dp.XrayGeometry(np.zeros(3, np.float32), np.array([-23.9, -19.9, 1100], np.float32),
                             np.array([1, 0, 0], np.float32), np.array([0, 1, 0], np.float32),
                             np.array([0.2, 0.2], np.float32), (200, 240))
    body = dp.RigidBody(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10.0]]), 0.5,
                        name="b")
    pose = dp.Pose.from_rotvec(np.zeros(3), np.array([0.0, 0.0, 750.0]))
    frames, truth = render_frames(geom32, (body, pose), CLEAN)
    assert frames.shape == (1, 200, 240) and truth["b"].visible.all()
    np.testing.assert_allclose(truth["b"].centres_px[0],
                               np.asarray(dp.project(geom32, pose.apply(body.markers_mm))),
                               atol=1e-3)


def test_image_intensifier_preset_is_dark_on_texture_in_circle():
    shape = (480, 480)
    geom = dp.XrayGeometry.from_sid(1000.0, 0.45, shape)
    params = ImagingParams.image_intensifier(shape, exposure_s=0.0)
    body = single_bead((300.0, 200.0), depth=800.0, geometry=geom, radius=0.6)
    frames, truth = render_frames(geom, [body], params, seed=2)
    img = frames[0].astype(float)
    u, v = np.rint(truth["bead"].centres_px[0, 0]).astype(int)
    assert img[v, u] < np.median(img[v - 8:v + 9, u - 8:u + 9])  # dark bead
    assert img[0, 0] == 0 and frames.dtype == np.uint16 and frames.max() <= 1023
    assert 2.0 <= 2 * truth["bead"].radius_px[0, 0] <= 4.0  # a 2-4 px bead
    # textured background: strong local variation inside the field
    patch = cv2.GaussianBlur(img[200:280, 200:280], (0, 0), 1.0)
    assert patch.std() > 3.0


def test_low_counts_follow_poisson_skew():
    # Below 30 photons a pixel the default draws exact Poisson counts: third central moment λ
    # (a Gaussian would give 0). 160k pixels: SE of the third moment ≈ 0.8.
    geom = dp.XrayGeometry.from_sid(1100.0, 0.2, (400, 400))
    lam = 10.0
    params = dataclasses.replace(CLEAN, polarity="dark", photons_per_pixel=lam,
                                 electronic_noise=1.0)
    r = Renderer(geom, [single_bead((5.0, 5.0), geometry=geom)], params, seed=11)
    counts = r.frame(0).astype(np.float64)[20:, 20:] / params.digital_per_photon
    x = counts - counts.mean()
    assert abs((x ** 3).mean() - lam) < 4.0
    assert abs((x ** 2).mean() - (lam + 1.0)) < 0.2


def test_anatomy_moves_with_its_body():
    # A body translating in-plane by 4 px per frame carries its bone capsule with it.
    from diffpose.simulate import Capsule
    geom = dp.XrayGeometry.from_sid(1100.0, 0.2, (160, 200))
    step_mm = 4 * 0.2 * 750 / 1100
    t = np.stack([np.arange(3) * step_mm, np.zeros(3), np.full(3, 750.0)], -1)
    pose = dp.Pose(np.tile([1.0, 0, 0, 0], (3, 1)), t)
    bone = Capsule((0.0, -30.0, 0.0), (0.0, 30.0, 0.0), 6.0, 0.06, 4.0, 0.03)
    body = SceneBody("b", np.array([[0.0, 0.0, 0.0], [5.0, 20, 0], [-5, -20, 3]]), 0.5,
                     pose, anatomy=(bone,), mu_per_mm=0.0)
    params = dataclasses.replace(CLEAN, background="anatomy", background_strength=0.0,
                                 texture_sd=0.0)
    r = Renderer(geom, [body], params, times_s=np.arange(3) * 0.1)
    e0, e2 = (r.expected(k).astype(np.float64) for k in (0, 2))
    assert e0.min() < 0.7 * e0.max()  # the bone is there
    np.testing.assert_allclose(e2[20:140, 40:180], e0[20:140, 32:172], rtol=0.01)


def test_sub_exposure_poses_follow_constant_angular_velocity():
    from diffpose.simulate._scene import _so3_exp, _sub_exposure_poses
    omega = np.array([0.3, -1.2, 0.8])  # rad/s, body frame
    vel = np.array([10.0, -5.0, 2.0])  # mm/s
    times = np.array([0.0, 0.04, 0.09, 0.12])  # uneven sampling
    rot0 = _so3_exp(np.array([0.2, 0.1, -0.4]))
    rot = np.stack([rot0 @ _so3_exp(omega * t) for t in times])
    trans = np.array([1.0, 2.0, 700.0]) + vel * times[:, None]
    offsets = np.array([-0.004, -0.001, 0.0, 0.002, 0.005])
    r, t = _sub_exposure_poses(rot, trans, times, offsets)
    for k, tk in enumerate(times):
        for j, d in enumerate(offsets):
            np.testing.assert_allclose(r[k, j], rot0 @ _so3_exp(omega * (tk + d)), atol=1e-12)
            np.testing.assert_allclose(t[k, j], trans[k] + vel * d, atol=1e-9)


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(k1=st.floats(-0.1, 0.1), k2=st.floats(-0.05, 0.05), s=st.floats(-0.1, 0.1),
       seed=st.integers(0, 2 ** 16))
def test_distortion_round_trip_property(k1, k2, s, seed):
    # points within the normalising radius, where the model is monotonic for these ranges
    model = dp.IntensifierDistortion((255.5, 191.5), 256.0, k=(k1, k2), s=(0.0, s))
    dist = DistortionMap(model)
    rng = np.random.default_rng(seed)
    ang, rad = rng.uniform(0, 2 * np.pi, 64), 230.0 * np.sqrt(rng.uniform(0, 1, 64))
    p = np.array(dist.centre_px) + rad[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    np.testing.assert_allclose(dist.undistort(dist.distort(p)), p, atol=1e-7)
    np.testing.assert_allclose(dist.distort(dist.undistort(p)), p, atol=1e-7)
    # the renderer's fixed-point inverse agrees with the model's own Newton inverse
    np.testing.assert_allclose(dist.undistort(p), np.asarray(model.undistort(p)), atol=1e-7)


class _NumpyIntensifier:
    """A user's own pixel-to-pixel model (NumPy, not a diffpose class): pincushion `k1`, `k2`
    and S-distortion `θ = s ρ²` about `centre_px`, normalised by `radius_px`."""

    coordinates = "pixels"

    def __init__(self, centre_px, radius_px, k1, k2, s):
        self.centre_px, self.radius_px = np.asarray(centre_px, float), float(radius_px)
        self.k1, self.k2, self.s = k1, k2, s

    def distort(self, px):
        d = np.asarray(px, float) - self.centre_px
        rho2 = np.sum(d * d, -1) / self.radius_px ** 2
        scale, phi = 1 + self.k1 * rho2 + self.k2 * rho2 ** 2, self.s * rho2
        a, b = scale * np.cos(phi), scale * np.sin(phi)
        return self.centre_px + np.stack([a * d[..., 0] - b * d[..., 1],
                                          b * d[..., 0] + a * d[..., 1]], -1)

    def undistort(self, px):
        raise AttributeError("no closed-form inverse")  # the renderer iterates on distort


def test_any_pixel_distortion_model_renders_the_same():
    # The renderer takes any pixel-to-pixel model: a user's own NumPy model of the same map
    # renders the same frame and truth as diffpose.IntensifierDistortion.
    model = typical_intensifier((200, 240), k1=0.05, k2=0.01, s_rad=0.03)
    mine = _NumpyIntensifier(np.asarray(model.centre_px), float(model.radius_px), 0.05, 0.01,
                             0.03)
    p = np.random.default_rng(1).uniform([10, 10], [230, 190], (50, 2))
    np.testing.assert_allclose(np.asarray(model.distort(p)), mine.distort(p), atol=1e-9)
    scene = [single_bead((200.3, 40.8), name="a"), single_bead((90.2, 120.6), name="b")]
    base = dataclasses.replace(CLEAN, background="texture", polarity="dark")
    r1 = Renderer(GEOM, scene, dataclasses.replace(base, distortion=mine))
    r2 = Renderer(GEOM, scene, dataclasses.replace(base, distortion=model))
    for name in ("a", "b"):
        np.testing.assert_allclose(r2.truth[name].centres_px, r1.truth[name].centres_px,
                                   atol=1e-8)
    e1, e2 = r1.expected(0).astype(float), r2.expected(0).astype(float)
    np.testing.assert_allclose(e2, e1, rtol=1e-5)
    with pytest.raises(TypeError, match="distortion"):
        ImagingParams(distortion="pincushion")
