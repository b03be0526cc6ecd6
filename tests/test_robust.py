"""The robust scale and the calibrations' outlier rule (estimate/_robust.py)."""

import numpy as np
import pytest
from _arrays import KINDS, as_kind

from diffpose.estimate import outlier_flags, robust_sigma


def test_robust_sigma_is_the_normal_sd_and_ignores_a_minority_of_outliers():
    rng = np.random.default_rng(3)
    x = 2.5 * rng.standard_normal(200_000)
    # the MAD estimator's relative SE is ~1.17/sqrt(n) = 0.26 %; 1.5 % is > 5 SE
    assert robust_sigma(x) == pytest.approx(2.5, rel=0.015)
    x[:20_000] = 1e6  # 10 % gross outliers on one side move it by ~15 %, the plain SD 10^5-fold
    assert robust_sigma(x) == pytest.approx(1.15 * 2.5, rel=0.03)
    assert np.std(x) > 1e5


@pytest.mark.parametrize("kind", KINDS)
def test_robust_sigma_along_an_axis_keeps_dtype(kind):
    rows = np.array([[0.0, 1.0, 2.0, 3.0, 100.0], [5.0, 5.0, 5.0, 5.0, 5.0]], np.float32)
    out = robust_sigma(as_kind(rows, kind), axis=1)
    # row 0: median 2, |x - 2| = 2,1,0,1,98 -> MAD 1
    np.testing.assert_allclose(out, [1.4826, 0.0], rtol=1e-6)
    assert out.dtype == np.float32


def test_outlier_flags_threshold_and_non_finite_points():
    rng = np.random.default_rng(0)
    comps = 0.1 * rng.standard_normal((400, 2))
    dist = np.hypot(comps[:, 0], comps[:, 1])
    dist[[3, 7]] = [5.0, np.nan]
    comps[7] = np.nan  # an unseen point: no residual, never flagged, not in the scale
    flags, threshold = outlier_flags(dist, comps, sigma=0.1)
    assert threshold == pytest.approx(max(5 * robust_sigma(comps[np.isfinite(comps)]), 0.3))
    assert flags[3] and not flags[7] and flags.sum() == 1
    # the fit's own sigma sets the floor when the residuals are tiny; 1e-6 when both vanish
    assert outlier_flags(dist, 0 * comps, sigma=0.2)[1] == pytest.approx(0.6)
    assert outlier_flags(np.zeros(3), np.zeros((3, 2)), sigma=0.0)[1] == 1e-6
