"""Every public function that takes a mask, with the mask as NumPy, JAX and read-only NumPy
(issue 10: a mask argument crashed on NumPy arrays). Each gives the same answer as the same
call with the hidden points set to NaN (or, where NaN is not a mask, as the NumPy mask)."""

import numpy as np
import pytest
from _arrays import KINDS, as_kind

import diffpose as dp


@pytest.fixture(scope="module")
def scene():
    g = dp.XrayGeometry.from_sid(1100.0, 0.2, (1000, 1000))
    body = dp.RigidBody(np.random.default_rng(1).uniform(-25, 25, (8, 3)))
    truth = dp.Pose.from_rotvec(np.array([0.3, -0.2, 0.9]), np.array([4.0, -6.0, 760.0]))
    clean = np.asarray(dp.project(g, truth.apply(body.markers_mm)))
    rng = np.random.default_rng(2)
    px = clean + rng.normal(0, 0.1, (6, 8, 2))
    mask = np.ones((6, 8), bool)
    mask[1, 2] = mask[3, 5] = mask[3, 6] = False
    return g, body, truth, px, mask


@pytest.mark.parametrize("kind", KINDS)
def test_solve_sequence_pose_initial_pose_masks(scene, kind):
    g, body, truth, px, mask = scene
    ref = dp.solve_sequence(body, np.where(mask[..., None], px, np.nan), g, sigma_px=0.1)
    fit = dp.solve_sequence(body, px, g, mask=as_kind(mask, kind), sigma_px=0.1)
    np.testing.assert_allclose(np.asarray(fit.pose.translation_mm),
                               np.asarray(ref.pose.translation_mm), atol=1e-9)
    np.testing.assert_array_equal(np.asarray(fit.num_visible), mask.sum(1))
    one = dp.solve_pose(body, px[3], g, mask=as_kind(mask[3], kind), sigma_px=0.1)
    np.testing.assert_allclose(np.asarray(one.pose.translation_mm),
                               np.asarray(ref.pose.translation_mm[3]), atol=1e-8)
    start = dp.initial_pose(body, px[3], g, mask=as_kind(mask[3], kind))
    start_ref = dp.initial_pose(body, np.where(mask[3][:, None], px[3], np.nan), g)
    np.testing.assert_allclose(np.asarray(start.translation_mm),
                               np.asarray(start_ref.translation_mm), atol=1e-8)


@pytest.mark.parametrize("kind", KINDS)
def test_residual_and_information_masks(scene, kind):
    g, body, truth, px, mask = scene
    m = as_kind(mask[3], kind)
    r = np.asarray(dp.ray_residuals(truth, body, px[3], g, mask=m))
    r_ref = np.asarray(dp.ray_residuals(truth, body, np.where(mask[3][:, None], px[3], np.nan),
                                        g))
    np.testing.assert_allclose(r, r_ref, atol=1e-12)
    assert np.all(r[~mask[3]] == 0)
    c = np.asarray(dp.crlb(body, truth, g, 0.1, mask=m))
    c_ref = np.asarray(dp.crlb(body, truth, g, 0.1, mask=mask[3]))
    np.testing.assert_allclose(c, c_ref, rtol=1e-12)
    full = np.asarray(dp.crlb(body, truth, g, 0.1))
    assert np.all(np.diag(c) >= np.diag(full) * (1 - 1e-12))  # fewer beads: less information
    fit = dp.solve_sequence(body, px, g, mask=mask, sigma_px=0.1)
    lin = dp.check_linearisation(fit, body, px, g, mask=as_kind(mask, kind))
    lin_ref = dp.check_linearisation(fit, body, px, g, mask=mask)
    np.testing.assert_array_equal(np.asarray(lin.status), np.asarray(lin_ref.status))


@pytest.mark.parametrize("kind", KINDS)
def test_calibrate_cage_masks(kind):
    cage, fid_px, ctl_px, geom = _cage_views()
    fm = np.ones(len(fid_px), bool)
    fm[[3, 17]] = False
    cm = np.ones(len(ctl_px), bool)
    cm[2] = False
    cal = dp.calibrate_cage(cage, fid_px, ctl_px, pixel_spacing_mm=0.2, shape=geom.shape,
                            fiducial_mask=as_kind(fm, kind), control_mask=as_kind(cm, kind))
    ref = dp.calibrate_cage(cage, np.where(fm[:, None], fid_px, np.nan),
                            np.where(cm[:, None], ctl_px, np.nan), pixel_spacing_mm=0.2,
                            shape=geom.shape)
    np.testing.assert_allclose(np.asarray(cal.geometry.source_mm),
                               np.asarray(ref.geometry.source_mm), atol=1e-6)
    assert abs(float(cal.geometry.sid_mm) - float(geom.sid_mm)) < 1e-3


def _cage_views():
    geom = dp.XrayGeometry.from_sid(1000.0, 0.2, (1000, 1000))
    u, v = np.meshgrid(np.linspace(-60, 60, 7), np.linspace(-60, 60, 7))
    fid = np.c_[u.ravel(), v.ravel(), np.full(u.size, 900.0)]
    ctl = np.c_[u.ravel()[::3] * 0.8, v.ravel()[::3] * 0.8, np.full(u.size, 700.0)[::3]]
    cage = dp.CalibrationCage(fid, ctl)
    return (cage, np.asarray(dp.project(geom, fid)), np.asarray(dp.project(geom, ctl)), geom)


@pytest.mark.parametrize("kind", KINDS)
def test_detect_blobs_mask(kind):
    img = np.full((200, 200), 100.0)
    yy, xx = np.mgrid[:200, :200]
    for (cx, cy) in ((50, 50), (150, 60), (100, 150)):
        img += 80.0 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 2.5**2))
    field = np.ones((200, 200), bool)
    field[:, 120:] = False  # hides the blob at (150, 60)
    blobs = np.asarray(dp.detect_blobs(img, 3.0, mask=as_kind(field, kind)))
    ref = np.asarray(dp.detect_blobs(img, 3.0, mask=field))
    np.testing.assert_allclose(blobs, ref)
    assert len(blobs) == 2 and np.all(blobs[:, 0] < 120)
