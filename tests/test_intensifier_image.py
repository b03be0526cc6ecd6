"""Image-intensifier distortion fitted from a grid radiograph (detection → lattice → fit)."""

import numpy as np
import pytest

import diffpose as dp
from diffpose.simulate import simulate_grid_image


def test_fit_intensifier_from_grid_image():
    cine = simulate_grid_image(seed=0)
    img = cine.frames[0]
    t = cine.truth["grid"]
    rows, cols = img.shape
    yy, xx = np.mgrid[0:rows, 0:cols]
    mask = (xx - (cols - 1) / 2) ** 2 + (yy - (rows - 1) / 2) ** 2 < (
        0.95 * cine.params.field_radius_px) ** 2
    fit = dp.calibrate.fit_intensifier_from_image(img, 10.0, float(np.median(t.radius_px[0])),
                                                  field_mask=mask)
    assert int(np.sum(fit.used)) > 150
    assert float(fit.uncorrected_rms_px) > 0.5 and float(fit.rms_px) < 0.15, fit.report()
    # the fitted model maps the true distorted centres onto a regular grid: compare the
    # corrected truth with the simulator's ideal (undistorted) centres up to a similarity
    vis = t.visible[0] & ~t.overlapped[0]
    corr = np.asarray(dp.undistort_points(fit.model, t.centres_px[0][vis]))
    ideal = np.asarray(cine.extras["ideal_px"]).reshape(-1, 2)[vis]
    a = np.column_stack([ideal, np.ones(len(ideal))])
    coef, *_ = np.linalg.lstsq(a, corr, rcond=None)
    resid = corr - a @ coef
    assert np.sqrt(np.mean(resid**2)) < 0.15


def test_fit_intensifier_from_image_errors():
    with pytest.raises(ValueError, match="beads found"):
        dp.calibrate.fit_intensifier_from_image(np.random.default_rng(0).normal(100, 1, (64, 64)),
                                                10.0, 1.5)
