"""One pixel-to-pixel distortion interface for the image pipeline (`pixel_distortion`): a
`BrownConrady` (normalised camera coordinates, as OpenCV and MayaCam store it) given to
`track` or `find_bodies` is adapted with the geometry's camera matrix, never fed pixels."""

import re

import cv2
import numpy as np
import pytest

import diffpose as dp
from diffpose.geometry import camera_matrix


def _geometry():
    return dp.XrayGeometry.from_sid(1100.0, 0.4, (500, 500), principal_point_px=(240.0, 262.0))


@pytest.mark.parametrize("mirrored", [False, True])
def test_camera_matrix_reproduces_the_projection(mirrored):
    """`camera_matrix` is the `K` of `calibrate.geometry_to_camera_matrix` (OpenCV's, with a
    proper rotation: a mirrored read-out gets a negative `K[1,1]`) and with its `R, t`
    reproduces `project`."""
    g = _geometry()
    if mirrored:
        g = dp.XrayGeometry(g.source_mm, g.detector_origin_mm, g.detector_u, -g.detector_v,
                            g.pixel_spacing_mm, g.shape)
    k = camera_matrix(g)
    k_cv, rot, t = dp.calibrate.geometry_to_camera_matrix(g)
    np.testing.assert_array_equal(k, k_cv)
    assert (k[1, 1] < 0) == mirrored
    rng = np.random.default_rng(0)
    pts = np.asarray(g.source_mm) + rng.uniform(-60, 60, (20, 3)) + 800.0 * np.asarray(
        g.detector_normal)
    cam = pts @ rot.T + t
    uv = (cam @ k.T)[:, :2] / cam[:, 2:]
    np.testing.assert_allclose(uv, np.asarray(dp.project(g, pts)), atol=1e-9)


def test_brown_conrady_is_adapted_with_the_geometry_camera_matrix():
    g = _geometry()
    bc = dp.BrownConrady(k1=8.0, k2=-30.0, p1=0.01, p2=-0.02)
    model = dp.pixel_distortion(bc, g)
    assert isinstance(model, dp.BrownConradyPixels)
    k = camera_matrix(g)
    px = np.random.default_rng(1).uniform(0, 500, (50, 2))
    ref = cv2.undistortPoints(px.reshape(-1, 1, 2), k, np.zeros(5)).reshape(-1, 2)  # normalised
    want = cv2.projectPoints(np.c_[ref, np.ones(len(ref))], np.zeros(3), np.zeros(3), k,
                             np.asarray(bc.to_opencv()))[0].reshape(-1, 2)
    np.testing.assert_allclose(np.asarray(model.distort(px)), want, atol=1e-8)
    np.testing.assert_allclose(np.asarray(model.undistort(model.distort(px))), px, atol=1e-8)
    # pixel models pass through unchanged; None stays None
    inten = dp.IntensifierDistortion.identity((250.0, 250.0), 250.0)
    assert dp.pixel_distortion(inten, g) is inten
    assert dp.pixel_distortion(model, g) is model
    assert dp.pixel_distortion(None, g) is None


class _Normalised:
    coordinates = "normalised"

    def distort(self, x):
        return x

    def undistort(self, x):
        return x


@pytest.mark.parametrize("bad, words", [(object(), "distort(px)"), ("k1", "distort(px)"),
                                        (_Normalised(), "'normalised' coordinates")])
def test_models_that_are_not_pixel_to_pixel_are_refused(bad, words):
    seq = dp.simulate.knee_flexion_sequence(cycles=0.1, seed=0)
    frames = np.zeros((3,) + tuple(seq.geometry.shape), np.uint16)
    pattern = "track: .*" + re.escape(words)
    with pytest.raises(TypeError, match=pattern):
        dp.track(frames, {"femur": seq.femur}, seq.geometry, distortion=bad)
    with pytest.raises(TypeError, match="find_bodies: "):
        dp.find_bodies(frames[0], {"femur": seq.femur}, seq.geometry, distortion=bad)


class _RenderedBrownConrady(dp.BrownConradyPixels):
    """The renderer's interface (field centre and radius) on a pixel Brown–Conrady model."""

    centre_px: tuple = (250.0, 250.0)
    radius_px: float = 400.0


def test_track_with_an_opencv_lens_model():
    """A cine rendered through a Brown–Conrady lens (5-8 px at the field edge) and tracked
    with the bare `BrownConrady`: the same track as with the explicit pixel model, the poses
    right; without a model the beads are several pixels off and the poses are not."""
    g = _geometry()
    seq = dp.simulate.knee_flexion_sequence(cycles=0.25, seed=2)
    bc = dp.BrownConrady(k1=12.0, k2=0.0)
    rendered = _RenderedBrownConrady(bc, camera_matrix(g))
    params = dp.simulate.ImagingParams.flat_panel(distortion=rendered)
    cine = dp.simulate.simulate_knee_cine(seq, params, seed=2, geometry=g)
    ideal = {n: np.asarray(dp.project(g, cine.poses[n].apply(cine.bodies[n].markers_mm)))
             for n in cine.bodies}
    shift = np.linalg.norm(np.asarray(rendered.distort(ideal["femur"])) - ideal["femur"], axis=-1)
    assert shift.max() > 2.0
    clicks = {n: np.round(cine.truth[n].centres_px[0]) for n in ("femur", "tibia")}
    out = {}
    for label, dist in (("bare", bc), ("pixels", dp.pixel_distortion(bc, g)), ("none", None)):
        out[label] = dp.track(cine.frames, cine.bodies, g, clicks, times_s=cine.times_s,
                              distortion=dist)
    frame = np.asarray(g.detector_frame())
    for n in ("femur", "tibia"):
        t_bare = np.asarray(out["bare"].poses[n].translation_mm)
        np.testing.assert_allclose(t_bare, np.asarray(out["pixels"].poses[n].translation_mm),
                                   atol=1e-9)
        err = (t_bare - np.asarray(cine.poses[n].translation_mm)) @ frame.T
        rms = np.sqrt(np.nanmean(err**2, axis=0))
        assert np.all(rms[:2] < 0.1) and rms[2] < 1.5, rms
        raw = (np.asarray(out["none"].poses[n].translation_mm)
               - np.asarray(cine.poses[n].translation_mm)) @ frame.T
        assert np.sqrt(np.nanmean(raw**2)) > 3 * np.sqrt(np.nanmean(err**2)), n
