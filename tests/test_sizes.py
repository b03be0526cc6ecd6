"""Bead-size evidence of find_bodies: integrated attenuation by aperture photometry
(`images/_sizes.py`) and its log-likelihood ratio for labellings."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import diffpose as dp
from diffpose import simulate as sim
from diffpose.images._sizes import OUTLIER, SIZE_SD_BOUNDS, SizeEvidence, blob_attenuation

GEOMETRY = dp.XrayGeometry.from_sid(1100.0, 0.2, (400, 400))
UV = np.array([[80, 80], [200, 90], [320, 100], [90, 300], [210, 310], [300, 200]], float)
DEPTH = np.array([650.0, 700.0, 750.0, 800.0, 850.0, 760.0])
RADIUS = np.array([0.5, 0.5, 0.5, 0.5, 0.5, 0.7])
RADIUS_PX = 0.5 * 1.5 / 0.2


def _frame(**imaging):
    pts = np.stack([(UV[:, 0] - 199.5) * 0.2 * DEPTH / 1100.0,
                    (UV[:, 1] - 199.5) * 0.2 * DEPTH / 1100.0, DEPTH], axis=1)
    body = sim.SceneBody("beads", pts, RADIUS, dp.Pose(np.array([1.0, 0, 0, 0]), np.zeros(3)))
    params = sim.ImagingParams(**({"exposure_s": 0.0, "background": "texture"} | imaging))
    frames, _ = sim.render_frames(GEOMETRY, [body], params, 3)
    return frames[0], np.asarray(dp.project(GEOMETRY, pts))


@pytest.mark.parametrize("imaging", [
    dict(),  # flat panel: log response, bright beads
    dict(polarity="dark", response="linear", vignetting=0.3),  # intensifier: raw, dark
])
def test_equal_beads_agree_at_any_depth_and_exposure(imaging):
    """Five 1 mm beads 650-850 mm from the source: `log A + 2 log z` agrees within 0.05
    (their projected areas differ by 70%), in both polarities, the dark one under 30%
    vignetting (the local exposure cancels in the log ratio); a 1.4 mm bead stands out."""
    image, px = _frame(**imaging)
    x = blob_attenuation(image, px, RADIUS_PX, imaging.get("polarity", "bright"))
    corrected = x + 2.0 * np.log(DEPTH)
    level = corrected[:5].mean()
    assert np.all(np.abs(corrected[:5] - level) < 0.05), corrected - level
    # 3 log(1.4) = 1.0 for a thin bead; the flat top of a thick tantalum bead makes it 0.8
    assert corrected[5] - level > 0.6


def test_array_types_and_unmeasurable_blobs():
    image, px = _frame()
    ref = blob_attenuation(image, px, RADIUS_PX, "bright")
    assert np.all(np.isfinite(ref))
    ro = image.copy()
    ro.setflags(write=False)
    for img, uv in ((jnp.asarray(image), jnp.asarray(px)), (ro, px), (image.astype(float),
                                                                      px.tolist())):
        np.testing.assert_allclose(blob_attenuation(img, uv, RADIUS_PX, "bright"), ref)
    # off the image, NaN, a second blob inside the aperture: NaN, the others unchanged
    uv = np.concatenate([px, [[3.0, 200.0], [np.nan, 5.0], px[0] + [4.0, 0.0]]])
    x = blob_attenuation(image, uv, RADIUS_PX, "bright")
    assert np.all(np.isnan(x[[0, 6, 7, 8]]))
    np.testing.assert_allclose(x[1:6], ref[1:], rtol=1e-6)
    # dark polarity on an image with zeros under the aperture: not measurable
    dark = np.zeros_like(image)
    assert np.all(np.isnan(blob_attenuation(dark, px, RADIUS_PX, "dark")))
    assert blob_attenuation(image, np.zeros((0, 2)), RADIUS_PX, "bright").shape == (0,)


def test_size_evidence_scores_consistent_labellings_higher():
    rng = np.random.default_rng(0)
    beads = 10.0 + rng.normal(0, 0.02, 8)
    clutter = rng.uniform(9.0, 11.5, 30)
    x = np.concatenate([beads, clutter])
    ev = SizeEvidence(x)
    depth = np.full((1, 4), 750.0)
    radius = np.full(4, 0.5)
    true = np.array([[0, 1, 2, 3]])
    assert ev.calibrate([(true[0], depth[0], radius)]) == SIZE_SD_BOUNDS[0]
    rival = np.array([[0, 1, 8 + int(np.argmax(clutter)), 8 + int(np.argmin(clutter))]])
    s_true, s_rival = ev(true, depth, radius)[0], ev(np.concatenate([rival]), depth, radius)[0]
    assert s_true > 0 > s_rival
    # a bead far off the level costs at most log(1 / OUTLIER) against a random blob of the
    # frame, plus what a consistent bead would have added
    assert s_true - s_rival < 2 * (math.log(1.0 / OUTLIER) + s_true / 4 + 1.0)
    # depths enter as z²: the same blobs claimed 10% deeper for two beads no longer agree
    skew = depth.copy()
    skew[0, 2:] *= 1.1
    assert ev(true, skew, radius)[0] < s_true
    # unknown values add nothing; fewer than two known values: nothing
    none = SizeEvidence(np.full(38, np.nan))
    assert none(true, depth, radius)[0] == 0.0
    assert none.calibrate([(true[0], depth[0], radius)]) == SIZE_SD_BOUNDS[1]
    one = x.copy()
    one[[1, 2, 3]] = np.nan
    assert SizeEvidence(one)(true, depth, radius)[0] == 0.0
    assert ev(np.full((1, 4), -1), depth, radius)[0] == 0.0
