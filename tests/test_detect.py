"""Bead identification and measurement (thesis §2.2.2): kernel, accuracy, polarity, overlap,
full-frame mode and bad input."""

import numpy as np
import pytest

import diffpose as dp
from diffpose.images import DetectionParams, detect_blobs, detect_markers, log_kernel
from diffpose.simulate import ImagingParams, render_frames


def _matlab_log(size, sigma):
    """Matlab's fspecial('log', size, sigma), written out from its documentation."""
    half = (size - 1) / 2
    x, y = np.meshgrid(np.arange(-half, half + 1), np.arange(-half, half + 1))
    hg = np.exp(-(x**2 + y**2) / (2 * sigma**2))
    hg[hg < np.finfo(float).eps * hg.max()] = 0
    hg = hg / hg.sum()
    h = hg * (x**2 + y**2 - 2 * sigma**2) / sigma**4
    return h - h.sum() / h.size


@pytest.mark.parametrize("size,sigma", [(9, 2.2), (15, 2.2), (5, 0.5), (21, 3.0)])
def test_log_kernel_is_inverted_matlab_log(size, sigma):
    k = log_kernel(size, sigma)
    np.testing.assert_allclose(k, -_matlab_log(size, sigma), atol=1e-7)
    assert abs(k.sum()) < 1e-6
    assert k[size // 2, size // 2] == k.max() > 0  # inverted: a bright blob gives a peak
    np.testing.assert_allclose(log_kernel(size, sigma, inverted=False), -k)


def test_log_kernel_rejects_even_size():
    with pytest.raises(ValueError, match="odd"):
        log_kernel(8, 2.2)


@pytest.fixture(scope="module")
def knee_scene():
    return dp.simulate.knee_flexion_sequence(fps=30, cycles=0.25, seed=3)


def _errors(frames, truth, polarity="bright", every=1, jitter=1.5, centroid="refined"):
    rng = np.random.default_rng(0)
    errs = []
    params = DetectionParams(polarity=polarity, centroid=centroid)
    for f in range(0, frames.shape[0], every):
        for tt in truth.values():
            pred = tt.centres_px[f] + rng.normal(0.0, jitter, tt.centres_px[f].shape)
            d = detect_markers(frames[f], pred, tt.radius_px[f], params=params)
            e = np.where(tt.visible[f][:, None] & ~tt.overlapped[f][:, None],
                         d.centroids_px - tt.centres_px[f], np.nan)
            assert np.all(d.found[tt.visible[f] & ~tt.overlapped[f]])
            errs.append(e)
    return np.concatenate(errs)


def test_noise_free_centroids_are_exact_on_flat_background(knee_scene):
    params = ImagingParams(photons_per_pixel=1e9, electronic_noise=0.0, exposure_s=0.0,
                           background="flat", bit_depth=16)
    frames, truth = render_frames(knee_scene.geometry, knee_scene, params, seed=1)
    e = _errors(frames, truth, every=3)
    assert np.sqrt(np.nanmean(e**2)) < 0.01
    assert np.nanmax(np.abs(e)) < 0.03


@pytest.mark.parametrize("polarity,response", [("bright", "log"), ("dark", "linear")])
def test_centroid_error_at_clinical_dose(knee_scene, polarity, response):
    """1 mm Ta beads (≈ 3.7 px radius), textured anatomy, quantum + electronic noise at the
    flat panel's clinical default (4,000 photons a pixel), 3 ms motion blur: RMS < 0.1 px,
    and the refined centroid beats the thesis' component centroid."""
    params = ImagingParams(polarity=polarity, response=response)
    frames, truth = render_frames(knee_scene.geometry, knee_scene, params, seed=2)
    e = _errors(frames, truth, polarity=polarity)
    rms = np.sqrt(np.nanmean(e**2))
    assert rms < 0.1, rms
    e_c = _errors(frames, truth, polarity=polarity, centroid="component")
    assert np.sqrt(np.nanmean(e_c**2)) > rms


def test_wrong_polarity_finds_nothing_useful(knee_scene):
    params = ImagingParams(polarity="dark", response="linear")
    frames, truth = render_frames(knee_scene.geometry, knee_scene, params, seed=2)
    tt = truth["femur"]
    d = detect_markers(frames[0], tt.centres_px[0], tt.radius_px[0],
                       params=DetectionParams(polarity="bright"))
    err = np.linalg.norm(d.centroids_px - tt.centres_px[0], axis=1)
    assert not np.any(err < 0.5)


def _disc_image(centres, radius, shape=(120, 160), contrast=300.0, noise=0.0, seed=0):
    """Analytic partial-volume spheres (chord length, 5×5 supersampled) on a flat level."""
    rows, cols = shape
    ss = 5
    o = (np.arange(ss) + 0.5) / ss - 0.5
    yy, xx = np.mgrid[0:rows, 0:cols]
    img = np.full(shape, 1000.0)
    for u, v in centres:
        du = xx[:, :, None, None] + o[None, None, None, :] - u
        dv = yy[:, :, None, None] + o[None, None, :, None] - v
        chord = 2 * np.sqrt(np.clip(radius**2 - du**2 - dv**2, 0, None))
        img += contrast * chord.mean(axis=(2, 3)) / (2 * radius)
    img += np.random.default_rng(seed).normal(0.0, noise, shape) if noise else 0.0
    return img


def test_overlapping_windows_never_share_a_blob():
    centres = np.array([[60.3, 50.6], [68.8, 52.1], [110.0, 80.0]])
    img = _disc_image(centres, 2.5)
    # both predictions of the close pair lie nearer the first bead
    pred = np.array([[61.0, 51.0], [63.5, 51.5], [109.0, 79.0]])
    d = detect_markers(img, pred, 2.5)
    assert d.found.all()
    np.testing.assert_allclose(d.centroids_px, centres, atol=0.05)
    # two markers predicted on one single bead: one gets it, the other is not found
    d2 = detect_markers(_disc_image(centres[:1], 2.5), np.array([[60.0, 50.0], [61.0, 51.0]]),
                        2.5)
    assert d2.found.tolist().count(True) == 1
    assert d2.reason[~d2.found][0] == 4
    assert "taken" in d2.messages()[int(np.argmin(d2.found))]


def test_reasons_for_missing_markers():
    img = _disc_image([[40.0, 40.0]], 2.0, noise=2.0)
    pred = np.array([[40.0, 40.0], [np.nan, 3.0], [-200.0, 40.0], [120.0, 90.0]])
    d = detect_markers(img, pred, 2.0)
    assert d.found.tolist() == [True, False, False, False]
    assert d.reason[1] == 5 and d.reason[2] == 1
    assert d.reason[3] in (2, 3)
    assert np.all(np.isnan(d.centroids_px[1:]))
    assert d.num_found == 1


def test_area_criterion_rejects_large_blobs():
    img = _disc_image([[60.0, 60.0]], 9.0)
    d = detect_markers(img, np.array([[60.0, 60.0]]), 2.0)
    assert not d.found[0] and d.reason[0] == 3


def test_ranking_eq10():
    from diffpose.images._detect import _scores

    p = DetectionParams()
    dist = np.array([1.0, 3.0, 5.0])
    area = np.array([30.0, 20.0, 10.0])
    mean = np.array([900.0, 500.0, 700.0])
    # no history: distance (0.6) and area vs the expected area (0.2), renormalised
    s0 = _scores(dist, area, mean, np.nan, np.nan, 20.0, p)
    # (candidates 0 and 2 tie on area: both 10 from the expected 20)
    np.testing.assert_allclose(s0, np.array([0.6 + 0.2 * 0.25, 0.6 * 0.5 + 0.2, 0.2 * 0.25])
                               / 0.8)
    # history favours the second candidate on area and intensity: 0.3 + 0.2 + 0.2 beats 0.6
    s1 = _scores(dist, area, mean, 20.0, 520.0, 20.0, p)
    assert np.argmax(s1) == 1
    np.testing.assert_allclose(s1[1], 0.7)
    # ties share their rank
    s2 = _scores(np.array([2.0, 2.0]), np.array([5.0, 5.0]), np.array([1.0, 1.0]), np.nan,
                 np.nan, 5.0, p)
    np.testing.assert_allclose(s2, [0.5, 0.5])


def test_detect_blobs_full_frame_with_circular_field():
    geometry = dp.XrayGeometry.from_sid(1000.0, (0.3, 0.3), (400, 400))
    params = ImagingParams.image_intensifier((400, 400), photons_per_pixel=20000.0)
    rng = np.random.default_rng(5)
    pts = np.concatenate([rng.uniform(-25, 25, (12, 2)), rng.uniform(690, 710, (12, 1))], axis=1)
    body = dp.RigidBody(pts - pts.mean(0), 0.6, name="grid")
    frames, truth = render_frames(geometry, [(body, dp.Pose.from_rotvec(np.zeros(3),
                                                                        pts.mean(0)))],
                                  params, seed=0)
    tt = truth["grid"]
    rows, cols = frames.shape[1:]
    yy, xx = np.mgrid[0:rows, 0:cols]
    mask = (xx - (cols - 1) / 2) ** 2 + (yy - (rows - 1) / 2) ** 2 < (0.47 * min(rows, cols)) ** 2
    blobs = detect_blobs(frames[0], float(np.median(tt.radius_px)),
                         params=DetectionParams(polarity="dark"), mask=mask)
    vis = tt.visible[0] & ~tt.overlapped[0]
    d = np.linalg.norm(tt.centres_px[0][vis][:, None] - blobs[None], axis=2).min(axis=1)
    assert np.all(d < 0.5)
    assert len(blobs) <= vis.sum() + 3  # few false blobs on the textured field


def _faint_beads_among_bone_edges(seed, n=240, amp=30.0):
    """A field of noise (2 grey levels) crossed by dark cortical bands (40 grey levels) with 10
    faint dark beads (amplitude 30, σ 1.5 px) at least 14 px from any band."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:n, 0:n].astype(float)
    img = 150 + rng.normal(0, 2.0, (n, n))
    near = np.zeros((n, n), bool)
    for _ in range(10):
        a, c = rng.uniform(0, np.pi), rng.uniform(-100, 100)
        dist = np.abs((xx - n / 2) * np.cos(a) + (yy - n / 2) * np.sin(a) - c)
        img -= 40 * (dist < rng.uniform(1.5, 4))
        near |= dist < 14
    pts: list = []
    while len(pts) < 10:
        u, v = rng.uniform(20, n - 20, 2)
        if not near[int(v), int(u)] and all(np.hypot(u - a, v - b) > 20 for a, b in pts):
            pts.append((u, v))
            img -= amp * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 1.5**2))
    return np.clip(np.round(img), 1, 255).astype(np.uint8), np.array(pts)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_full_frame_threshold_ignores_the_blank_area_around_the_field(seed):
    """The detection threshold is a noise level of the image content: the same field inside a
    small or a large blank margin (an intensifier's circular field fills under half of its
    frame) gives the same blobs. A margin of exact zeros made the response's MAD 0 and the
    threshold fell back on its SD, which anatomy inflates: faint beads of the real XROMM
    video were lost (all 10 here, with the 240-px margin)."""
    field, pts = _faint_beads_among_bone_edges(seed)
    found = []
    for pad in (8, 240):
        img = np.zeros((field.shape[0] + 2 * pad,) * 2, np.uint8)
        img[pad:-pad, pad:-pad] = field
        assert np.mean(img == 0) > (0.8 if pad == 240 else 0.0)
        blobs = detect_blobs(img, 2.5, params=DetectionParams(polarity="dark")) - pad
        d = np.linalg.norm(pts[:, None] - blobs[None], axis=2).min(axis=1)
        assert np.all(d < 0.5), (pad, d)
        found.append(blobs[np.lexsort(blobs.T)])
    assert found[0].shape == found[1].shape
    np.testing.assert_allclose(found[0], found[1], atol=1e-9)


def _beads_on_hard_bands(seed, n=240, amp=40.0):
    """A noise field (2 grey levels) crossed by 5 hard-edged dark bands 3-8 px wide and 40 grey
    levels deep, with 10 dark beads (amplitude `amp`, σ 1.5 px) centred on a band."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:n, 0:n].astype(float)
    img = 150 + rng.normal(0, 2.0, (n, n))
    inside = np.zeros((n, n), bool)
    for _ in range(5):
        a, c, w = rng.uniform(0, np.pi), rng.uniform(-100, 100), rng.uniform(3, 8)
        dist = np.abs((xx - n / 2) * np.cos(a) + (yy - n / 2) * np.sin(a) - c)
        img -= 40 * (dist < w / 2)
        inside |= dist < w / 2 - 0.5
    pts: list = []
    while len(pts) < 10:
        u, v = rng.uniform(20, n - 20, 2)
        if inside[int(round(v)), int(round(u))] and all(np.hypot(u - a, v - b) > 20
                                                        for a, b in pts):
            pts.append((u, v))
            img -= amp * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 1.5**2))
    return np.clip(np.round(img), 1, 255).astype(np.uint8), np.array(pts)


def test_beads_on_hard_bands_are_found_by_the_line_pass():
    """A bead sitting on a hard dark band as wide as itself merges with the band into one
    component that fails the area/shape tests (the disc top-hat keeps a band narrower than its
    disc): 13 of 300 such beads were found. The windows rejected that way are looked at again
    with the bands removed by line openings; beads away from bands keep their result."""
    from diffpose.images import _detect

    params = DetectionParams(polarity="dark")
    found = errs = 0
    err = []
    for seed in range(8):
        img, pts = _beads_on_hard_bands(seed)
        pred = pts + np.random.default_rng(seed).normal(0, 1.0, pts.shape)
        d = detect_markers(img, pred, 2.5, params=params)
        e = np.linalg.norm(d.centroids_px - pts, axis=1)
        found += int(np.sum(d.found & (e < 2.0)))
        errs += int(np.sum(d.found & (e >= 2.0)))
        err += list(e[d.found & (e < 2.0)])
        # the first pass alone loses them (reason 3: rejected by area/shape)
        first = _detect._candidates(img, -1.0, pred, np.full(len(pts), 2.5), params,
                                    second=False)
        assert np.mean(first[4] == 3) >= 0.7
    assert found >= 0.85 * 80, found
    assert errs <= 4, errs
    assert np.median(err) < 0.3, np.median(err)


@pytest.mark.parametrize("image,match", [
    (np.zeros((10, 10, 3)), "greyscale"),
    (np.zeros(10), "2D"),
    (np.zeros((10, 10), bool), "dtype"),
    (np.zeros((2, 2)), "too small"),
])
def test_bad_images(image, match):
    with pytest.raises(ValueError, match=match):
        detect_markers(image, np.zeros((1, 2)), 2.0)


def test_bad_arguments():
    img = np.zeros((30, 30))
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        detect_markers(img, np.zeros(2), 2.0)
    with pytest.raises(ValueError, match="radius_px"):
        detect_markers(img, np.zeros((2, 2)), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="positive"):
        detect_markers(img, np.zeros((2, 2)), -1.0)
    with pytest.raises(ValueError, match="polarity"):
        DetectionParams(polarity="white")
    with pytest.raises(ValueError, match="sum to 1"):
        DetectionParams(w_dist=0.9)
    with pytest.raises(ValueError, match="gamma"):
        DetectionParams(gamma=1.5)
    # a blank (constant) image: nothing found, no error
    d = detect_markers(np.full((40, 40), 7, np.uint16), np.array([[20.0, 20.0]]), 2.0)
    assert not d.found[0]


@pytest.mark.parametrize("size", [13, 17, 25])
def test_separable_log_filter_equals_the_kernel(size):
    import cv2

    from diffpose.images._detect import _log_filter

    img = np.random.default_rng(size).normal(1000.0, 100.0, (70, 90)).astype(np.float32)
    direct = cv2.filter2D(img, cv2.CV_32F, log_kernel(size, 2.2),
                          borderType=cv2.BORDER_REPLICATE)
    np.testing.assert_allclose(_log_filter(img, size, 2.2), direct, atol=2e-3)


def test_beads_larger_than_radius_px_are_measured_whole():
    """A flat-topped (saturated) bead up to 1.6x the given radius_px: its plateau has several
    noise maxima but no valley between them, so it must not be split into parts (which moved
    one stylus ball's centroid by 3.9 px and lost the body in find_bodies)."""
    geometry = dp.XrayGeometry.from_sid(1100.0, 0.2, (400, 400))
    rng = np.random.default_rng(3)
    grid = np.stack(np.meshgrid(np.linspace(-20, 20, 4), np.linspace(-20, 20, 4)), -1)
    pts = np.concatenate([grid.reshape(-1, 2) + rng.uniform(-1, 1, (16, 2)),
                          rng.uniform(740, 760, (16, 1))], axis=1)
    body = dp.RigidBody(pts - pts.mean(0), 1.59 / 2, name="balls")
    frames, truth = render_frames(geometry, [(body, dp.Pose.from_rotvec(np.zeros(3),
                                                                        pts.mean(0)))],
                                  ImagingParams(background="texture", exposure_s=0.0), seed=1)
    tt = truth["balls"]
    r_true = float(np.median(tt.radius_px))
    # measured: at r/1.6 0.05-0.14 px (the refinement's background ring lies on the bead:
    # find_bodies detects each bead size at its own radius), at r/1.3 and r ≤ 0.06 px
    for radius, tol in ((r_true / 1.6, 0.25), (r_true / 1.3, 0.1), (r_true, 0.1)):
        blobs = detect_blobs(frames[0], radius)
        assert len(blobs) == len(pts)
        d = np.linalg.norm(tt.centres_px[0][:, None] - blobs[None], axis=2).min(axis=1)
        assert np.all(d < tol), (radius, np.round(d, 3))


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("polarity", ["dark", "bright"])
@pytest.mark.parametrize("median_px", [0, 3])
def test_integer_images_are_filtered_as_integers_with_the_float_result(dtype, polarity,
                                                                       median_px):
    """uint8/uint16 images take the median and the top-hat's opening on the integers (dark
    beads as `max − x`); the bright image, its residual and every detection are exactly those
    of the same image given as float32."""
    from diffpose.images._filters import _bright_tophat

    img, pts = _beads_on_hard_bands(4)
    if polarity == "bright":
        img = 255 - img
    img = img.astype(dtype) * (1 if dtype == np.uint8 else 173)  # uint16: up to ~44,000
    sign = -1.0 if polarity == "dark" else 1.0
    for radius in (0, 2, 5):
        b_int, r_int = _bright_tophat(img, sign, median_px, radius)
        b_flt, r_flt = _bright_tophat(img.astype(np.float32), sign, median_px, radius)
        assert b_int.dtype == r_int.dtype == np.float32
        np.testing.assert_array_equal(b_int, b_flt)
        np.testing.assert_array_equal(r_int, r_flt)
    params = DetectionParams(polarity=polarity, median_px=median_px)
    pred = pts + np.random.default_rng(1).normal(0.0, 1.0, pts.shape)
    a = detect_markers(img, pred, 2.5, params=params)
    b = detect_markers(img.astype(np.float32), pred, 2.5, params=params)
    assert a.num_found >= 5
    for field in ("centroids_px", "found", "area_px", "mean_intensity", "score", "reason"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    np.testing.assert_array_equal(detect_blobs(img, 2.5, params=params),
                                  detect_blobs(img.astype(np.float32), 2.5, params=params))


@pytest.mark.parametrize("ksize", [9, 17])
def test_log_on_the_window_cores_equals_the_log_of_the_whole_mosaic(ksize):
    """`_window_group` filters only each window's core (the window and the kernel's reach)
    cut out of the mosaic; inside the windows that is the same numbers as the whole mosaic's
    LoG."""
    from diffpose.images._detect import _cores, _log_filter

    k, s, m = 5, 21, ksize // 2 + 7
    big = s + 2 * m
    mosaic = np.random.default_rng(ksize).normal(100.0, 20.0, (big, k * big)).astype(np.float32)
    whole = _log_filter(mosaic, ksize, 2.2).reshape(big, k, big)[m:m + s, :, m:m + s]
    hk = ksize // 2
    core = s + 2 * hk
    part = _log_filter(_cores(mosaic, k, big, m - hk, core), ksize, 2.2)
    part = part.reshape(core, k, core)[hk:hk + s, :, hk:hk + s]
    np.testing.assert_array_equal(part, whole)


def test_integer_images_as_views_read_only_and_jax_arrays_give_the_same_detections():
    """The integer path hands the caller's array to OpenCV without a float copy: strided and
    Fortran-ordered views, read-only arrays and JAX arrays must give the same blobs."""
    import jax.numpy as jnp

    dark, pts = _beads_on_hard_bands(2)
    for polarity, img in (("dark", dark), ("bright", 255 - dark)):
        params = DetectionParams(polarity=polarity)
        ref = detect_blobs(img, 2.5, params=params)
        ref_d = detect_markers(img, pts, 2.5, params=params)
        wide = np.zeros((img.shape[0], 2 * img.shape[1]), np.uint8)
        wide[:, ::2] = img
        ro = img.copy()
        ro.setflags(write=False)
        for im in (wide[:, ::2], np.asfortranarray(img), ro, jnp.asarray(img)):
            np.testing.assert_array_equal(detect_blobs(im, 2.5, params=params), ref)
            d = detect_markers(im, pts, 2.5, params=params)
            np.testing.assert_array_equal(d.centroids_px, ref_d.centroids_px)
        assert ref_d.num_found >= 5 and len(ref) >= 5
