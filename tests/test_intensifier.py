"""Image-intensifier correction: grid fit, index assignment, points and images, bad input."""

import time

import numpy as np
import pytest

from diffpose.calibrate import (
    assign_grid_indices,
    fit_intensifier_distortion,
    undistort_image,
    undistort_points,
    undistortion_maps,
)
from diffpose.geometry import BrownConrady, IntensifierDistortion

TRUE = IntensifierDistortion([510.0, 490.0], 500.0, [0.06, 0.01], [0.03, -0.01])


def grid_scene(seed=0, sigma=0.05, n=21, spacing=10.0, field_px=470.0):
    """A 21×21 bead grid (10 mm) seen at ~4.4 px/mm, slightly rotated and tilted, distorted by
    `TRUE`; beads outside the circular field are not found (NaN)."""
    rng = np.random.default_rng(seed)
    ij = np.stack(np.meshgrid(np.arange(n) - n // 2, np.arange(n) - n // 2), -1).reshape(-1, 2)
    grid = ij * spacing
    a, s = np.radians(3.0), 4.4
    h = np.array([[s * np.cos(a), -s * np.sin(a), 505.0], [s * np.sin(a), s * np.cos(a), 495.0],
                  [1e-5, -2e-5, 1.0]])
    p = np.column_stack([grid, np.ones(len(grid))]) @ h.T
    ideal = p[:, :2] / p[:, 2:]
    rec = np.asarray(TRUE.distort(ideal)) + rng.normal(0, sigma, ideal.shape)
    rec[np.linalg.norm(rec - 500.0, axis=1) > field_px] = np.nan
    return grid, ij, rec, ideal


@pytest.fixture(scope="module")
def scene():
    return grid_scene()


@pytest.fixture(scope="module")
def fit(scene):
    grid, _, rec, _ = scene
    return fit_intensifier_distortion(rec, grid)


def test_fit_recovers_the_distortion_field(scene, fit):
    grid, _, rec, ideal = scene
    seen = np.isfinite(rec[:, 0])
    assert fit.converged and fit.used.sum() == seen.sum()
    assert fit.uncorrected_rms_px > 3.0  # several pixels of distortion before ...
    # ... and the noise level after: RMS distance = sqrt(2) sigma for sigma = 0.05 per axis
    assert fit.rms_px == pytest.approx(0.05 * np.sqrt(2), rel=0.1)
    assert fit.max_px < 5 * 0.05 * np.sqrt(2)
    assert fit.sigma_px == pytest.approx(0.05, rel=0.1)
    # the fitted map agrees with the true one over the seen field, up to the homography
    # (ideal pixels are defined up to it): compare corrected points with the grid's image
    und = undistort_points(fit.model, rec[seen])
    from diffpose.calibrate._linear import apply_homography, homography

    h, _ = homography(ideal[seen], und)
    assert np.sqrt(np.mean(np.sum((apply_homography(h, ideal[seen]) - und) ** 2, -1))) < 0.1
    # the field between and beyond the beads (to the field edge): true vs fitted undistortion
    # of clean points agrees to well under a pixel
    rng = np.random.default_rng(5)
    ang, rad = rng.uniform(0, 2 * np.pi, 500), 460 * np.sqrt(rng.uniform(0, 1, 500))
    pts = 500 + np.column_stack([rad * np.cos(ang), rad * np.sin(ang)])
    a = np.asarray(TRUE.undistort(pts))
    b = undistort_points(fit.model, pts)
    h2, _ = homography(a, b)
    assert np.max(np.linalg.norm(apply_homography(h2, a) - b, axis=1)) < 0.3
    rep = fit.report()
    assert "after correction  RMS" in rep and "outliers          none" in rep


def test_residual_standard_errors_are_calibrated(scene):
    """The reported SE of k1 matches the spread over 20 noise draws (within 40 %: the SE of a
    spread from 20 draws is 16 %, so a 2.5-SE tolerance)."""
    grid = scene[0]
    k1 = []
    se = []
    for seed in range(20):
        _, _, rec, _ = grid_scene(seed=100 + seed)
        f = fit_intensifier_distortion(rec, grid, centre_px=[510, 490], radius_px=500.0)
        k1.append(float(f.model.k[0]))
        se.append(f.standard_errors["k1"])
    ratio = np.sqrt(np.mean(np.square(se))) / np.std(k1, ddof=1)
    assert abs(ratio - 1) < 0.4
    assert abs(np.mean(k1) - 0.06) < 4 * np.std(k1) / np.sqrt(20)


def test_automatic_grid_indices(scene):
    grid, ij, rec, _ = scene
    seen = np.isfinite(rec[:, 0])
    idx = assign_grid_indices(rec[seen])
    np.testing.assert_array_equal(idx, ij[seen] - ij[seen][np.argmin(np.sum(
        (rec[seen] - rec[seen].mean(0)) ** 2, 1))])
    auto = fit_intensifier_distortion(rec, spacing_mm=10.0)
    assert auto.used.sum() == seen.sum()
    assert auto.rms_px == pytest.approx(0.05 * np.sqrt(2), rel=0.1)
    given = fit_intensifier_distortion(rec, spacing_mm=10.0, indices=ij)
    assert given.rms_px == pytest.approx(auto.rms_px, rel=1e-6)


def test_misdetected_beads_are_flagged_and_rejected(scene):
    grid, _, rec, _ = scene
    bad = rec.copy()
    seen = np.flatnonzero(np.isfinite(rec[:, 0]))
    bad[seen[10]] += [3.0, -2.0]
    bad[seen[200]] += [0.0, 1.5]
    f = fit_intensifier_distortion(bad, grid)
    assert f.outliers[seen[10]] and f.outliers[seen[200]] and f.outliers.sum() == 2
    assert not f.used[seen[10]]
    assert f.rms_px < 0.1
    f2 = fit_intensifier_distortion(bad, grid, reject_outliers=False)
    assert f2.outliers[seen[10]] and f2.used[seen[10]] and f2.rms_px > f.rms_px
    assert f"bead {seen[10]}" in f.report()


def test_undistort_points_round_trip_and_nan(fit):
    rng = np.random.default_rng(3)
    p = rng.uniform(100, 900, (50, 2))
    d = np.asarray(fit.model.distort(p))
    np.testing.assert_allclose(undistort_points(fit.model, d), p, atol=1e-9)
    out = undistort_points(fit.model, np.array([[np.nan, 3.0], [500.0, 500.0]]))
    assert np.all(np.isnan(out[0])) and np.all(np.isfinite(out[1]))
    with pytest.raises(TypeError, match="must be an IntensifierDistortion"):
        undistort_points(BrownConrady(0.1), p)
    with pytest.raises(ValueError, match=r"pixels must be \(..., 2\)"):
        undistort_points(fit.model, np.zeros((3, 3)))


def test_undistort_image_moves_a_bead_to_its_ideal_place():
    model = IntensifierDistortion([250.0, 240.0], 250.0, [0.08], [0.04])
    ideal = np.array([400.0, 120.0])
    rec = np.asarray(model.distort(ideal))
    v, u = np.mgrid[0:480, 0:500]
    img = np.exp(-((u - rec[0]) ** 2 + (v - rec[1]) ** 2) / (2 * 2.0**2))
    img = (1000 * img).astype(np.float32)
    out = undistort_image(model, img)
    assert out.shape == img.shape and out.dtype == img.dtype
    w = out / out.sum()
    centroid = np.array([np.sum(w * u), np.sum(w * v)])
    assert np.linalg.norm(centroid - ideal) < 0.1
    assert np.linalg.norm(rec - ideal) > 5.0
    # colour images and integer types work too
    rgb = np.repeat((img / 4).astype(np.uint8)[..., None], 3, axis=2)
    assert undistort_image(model, rgb).shape == rgb.shape


def test_maps_are_cached():
    model = IntensifierDistortion([500.0, 500.0], 500.0, [0.05], [0.02])
    img = np.random.default_rng(0).integers(0, 4096, (1000, 1000)).astype(np.uint16)
    m1 = undistortion_maps(model, img.shape)
    assert undistortion_maps(model, img.shape) is m1
    t = time.perf_counter()
    undistort_image(model, img)
    assert time.perf_counter() - t < 5.0  # a generous smoke bound; timings live in experiments


def test_bad_input_messages(scene):
    grid, ij, rec, _ = scene
    with pytest.raises(ValueError, match=r"grid_mm must be \(n, 2\)"):
        fit_intensifier_distortion(rec, grid[:-1])
    with pytest.raises(ValueError, match=r"pass grid_mm \(n, 2\), or spacing_mm"):
        fit_intensifier_distortion(rec)
    with pytest.raises(ValueError, match="not both"):
        fit_intensifier_distortion(rec, grid, spacing_mm=10.0)
    with pytest.raises(ValueError, match="grid_mm contains NaN"):
        g = grid.copy()
        g[0, 0] = np.nan
        fit_intensifier_distortion(rec, g)
    with pytest.raises(ValueError, match="more beads are needed"):
        fit_intensifier_distortion(rec[:6], grid[:6])
    with pytest.raises(ValueError, match="indices must be"):
        fit_intensifier_distortion(rec, spacing_mm=10.0, indices=ij.astype(float))
    with pytest.raises(ValueError, match="centroids_px must be"):
        fit_intensifier_distortion(rec[:, :1], grid)
    with pytest.raises(ValueError, match="collinear"):
        line = np.column_stack([np.arange(20) * 10.0, np.zeros(20)])
        fit_intensifier_distortion(line * 4 + 100, line)
    with pytest.raises(ValueError, match="NaN or inf"):
        assign_grid_indices(rec)
    with pytest.raises(ValueError, match="duplicated beads"):
        assign_grid_indices(np.zeros((6, 2)))
    with pytest.raises(ValueError, match="image must be"):
        undistort_image(TRUE, np.zeros(5))
