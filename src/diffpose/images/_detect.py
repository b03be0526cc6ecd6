"""Bead identification and measurement in radiographs (thesis §2.2.2, Figure 2-4).

Host-side NumPy/OpenCV code (not jit): detection is a data-dependent search whose cost is a few
OpenCV calls per search window.

For each marker, a square `s × s` search window centred on its predicted position is convolved
with an inverted Laplacian-of-Gaussian kernel (eqs. 5–6), binarised at
`gl_min + γ (gl_max − gl_min)` (eq. 7), split into 4-connected components, and every component
is measured (area, extent, mean intensity, intensity-weighted centroid on the original image,
eqs. 8–9). Components that fail the area and shape criteria are discarded and the rest ranked
by eq. 10. A blob claimed by two overlapping windows goes to the marker that ranks it higher;
the other marker takes its next candidate.

The default `method="tophat"` adds what real radiographs need (issue 12): the window's local
background is removed by a morphological top-hat before the LoG (bone edges, ramps and
cortical bone no longer merge with a bead into one component), components holding two
overlapping beads are split between their maxima, and the centroid is a least-squares fit of
a bead profile on a local plane (`_fit_centroids`). `method="thesis"` is the thesis' path.

Conventions: pixels `(u, v)` = (column, row), the centre of the top-left pixel is `(0, 0)`;
"bright" beads are brighter than their surroundings (flat-panel images displayed with
attenuation bright), "dark" beads darker (raw image-intensifier frames, MONOCHROME2 with
transmitted intensity).
"""

from __future__ import annotations

import math
from typing import cast

import cv2
import numpy as np
import numpy.typing as npt

from ..estimate import MAD_TO_SIGMA, robust_sigma

__all__ = ["DetectionParams", "Detections", "detect_markers", "detect_blobs", "log_kernel"]

from ._detect_params import DetectionParams, Detections
from ._filters import (
    _FIT_MARGIN,
    _as_image,
    _bright_tophat,
    _fit_centroids,
    _gather,
    _line_opening,
    _log_filter,
    _radii,
    _refine_centroids,
    log_kernel,
)

_SPLIT_SEP = 1.2
_FLOOR_FRAC = 0.15
_STAND_FRAC = 0.3
_SPLIT_FRAC = 0.3
_SPLIT_BLUR = 0.2
# two maxima are two beads only with a valley between them: the response on the segment
# dips below this fraction of the weaker one (a saturated or flat-topped bead larger than
# `radius_px` has several noise maxima on its plateau and no valley; its blurred noise is
# ~1 % of the level). Overlapping shadows 1.3-2.6 radii apart have shallow valleys:
# simulate_edge_cases' pairs are found 98.9 / 97.8 / 93.3 % at 0.98 / 0.95 / 0.85
_SPLIT_SADDLE = 0.95


def _saddle(resp, r0, c0, r1, c1) -> float:
    """Lowest response on the segment between two maxima (nearest pixels, ~2 samples/px)."""
    n = 2 * int(math.ceil(math.hypot(r1 - r0, c1 - c0))) + 1
    t = np.linspace(0.0, 1.0, n)
    rr = np.rint(r0 + t * (r1 - r0)).astype(np.int64)
    cc = np.rint(c0 + t * (c1 - c0)).astype(np.int64)
    return float(resp[rr, cc].min())


def _split_components(num, labels, stats, resp, radii_px, s: int):
    """Split thresholded components that hold several beads (overlapping shadows).

    `resp (rows, cols)` is the LoG response on the mosaic (−inf off the windows),
    `radii_px (k,)` the bead radius of each window (windows are `s + 1` columns apart). A
    component with more than one local maximum of the response, each at least 30 % of the
    component's highest, at least `max(1.2 r, 2.5)` px from a stronger one and with a valley
    between them (the response on the joining segment below 95 % of the weaker), is divided
    between its maxima (each pixel to the nearest); the parts become components of their
    own. Returns `(num, labels, stats)` as `cv2.connectedComponentsWithStats` does.
    """
    finite = np.where(np.isfinite(resp), resp, np.float32(-1e30)).astype(np.float32)
    dil = cv2.dilate(finite, np.ones((3, 3), np.uint8))
    pr, pc = np.nonzero((finite >= dil) & (labels > 0))
    if pr.size < 2:
        return num, labels, stats
    lab = labels[pr, pc]
    val = finite[pr, pc]
    order = np.lexsort((-val, lab))
    pr, pc, lab, val = pr[order], pc[order], lab[order], val[order]
    starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    ends = np.r_[starts[1:], lab.size]
    multi = np.nonzero(ends - starts > 1)[0]
    if multi.size == 0:
        return num, labels, stats
    labels = labels.copy()
    nxt = num
    changed = False
    for g in multi:
        a, b = starts[g], ends[g]
        r = float(radii_px[pc[a] // (s + 1)])
        sep2 = max(_SPLIT_SEP * r, 2.5) ** 2
        kept = [a]
        for q in range(a + 1, b):
            if val[q] < _SPLIT_FRAC * val[a]:
                break
            if all((pr[q] - pr[j]) ** 2 + (pc[q] - pc[j]) ** 2 >= sep2
                   and _saddle(finite, pr[j], pc[j], pr[q], pc[q]) < _SPLIT_SADDLE * val[q]
                   for j in kept):
                kept.append(q)
        if len(kept) < 2:
            continue
        c = lab[a]
        x0, y0, w0, h0 = (int(v) for v in stats[c, :4])
        sub = labels[y0:y0 + h0, x0:x0 + w0]
        yy, xx = np.nonzero(sub == c)
        d2 = np.stack([(yy + y0 - pr[j]) ** 2 + (xx + x0 - pc[j]) ** 2 for j in kept])
        near = d2.argmin(axis=0)
        for q in range(1, len(kept)):
            sel = near == q
            sub[yy[sel], xx[sel]] = nxt
            nxt += 1
        changed = True
    if not changed:
        return num, labels, stats
    fr, fc = np.nonzero(labels > 0)
    fl = labels[fr, fc]
    lo_c = np.full(nxt, np.iinfo(np.int64).max)
    lo_r = lo_c.copy()
    hi_c = np.full(nxt, -1)
    hi_r = hi_c.copy()
    np.minimum.at(lo_c, fl, fc)
    np.minimum.at(lo_r, fl, fr)
    np.maximum.at(hi_c, fl, fc)
    np.maximum.at(hi_r, fl, fr)
    area = np.bincount(fl, minlength=nxt)
    stats = np.zeros((nxt, 5), np.int64)
    stats[1:] = np.stack([lo_c[1:], lo_r[1:], hi_c[1:] - lo_c[1:] + 1, hi_r[1:] - lo_r[1:] + 1,
                          area[1:]], axis=1)
    return nxt, labels, stats


def _window_mosaic(img, sign, r0, c0, size: int, median_px: int, tophat_px: int = 0):
    """Square `size` patches of `img` with top-left corners `(r0, c0)` (indices clipped at the
    border, i.e. replicated), laid side by side in one mosaic `(size, k · size)`: the beads
    made bright (`sign`), median-filtered when `median_px`, as float32, and its top-hat
    residual by a disc of `tophat_px` (the same array when 0): `(bright, residual)`
    (`_bright_tophat`: integer images are filtered as integers)."""
    mosaic = np.empty((size, r0.shape[0], size), img.dtype)
    _gather(img, r0, c0, size, out=mosaic.transpose(1, 0, 2))
    mosaic = mosaic.reshape(size, -1)
    return _bright_tophat(mosaic, sign, median_px, tophat_px)


def _cores(mosaic, k: int, big: int, off: int, size: int):
    """The `size²` squares at offset `off` of the `k` windows of a `(big, k · big)` mosaic,
    laid side by side in a `(size, k · size)` mosaic of their own."""
    return np.ascontiguousarray(
        mosaic.reshape(big, k, big)[off:off + size, :, off:off + size].reshape(size, -1))


def _row_median(a):
    """`np.median(a, axis=1)`; for an odd row length the middle element by one partition
    (the same number, half the time)."""
    n = a.shape[1]
    if n % 2 == 0:
        return np.median(a, axis=1)
    return np.partition(a, n // 2, axis=1)[:, n // 2]


def _noise_floor(resp, min_snr: float):
    """Per row of `resp (k, p)`: its median plus `min_snr` robust SDs (`robust_sigma`, taken
    about the same median)."""
    med = _row_median(resp)
    mad = MAD_TO_SIGMA * _row_median(np.abs(resp - med[:, None]))
    return med + min_snr * np.maximum(mad, 1e-12)


def _window_group(img, sign, centres, radii, params: DetectionParams, s: int, ksize: int,
                  lines: int = 0):
    """Candidates of `k` windows of side `s` that share one kernel size, in one pass.

    The windows (with a kernel-sized margin of real image context; indices clipped at the image
    border, i.e. replicated) are laid side by side in one mosaic, so the LoG filter and the
    connected-component labelling are one OpenCV call each for all windows. Pixels of a
    window that fall outside the image never become foreground.

    Returns `(owner, u, v, area, mean, reason)`: per candidate the window index, component
    centroid (eqs. 8–9), area and mean intensity (original polarity); per window a reason
    code (0 some candidate, 1 outside, 2 no component, 3 all rejected).

    `lines > 0` (the second pass of `_candidates`): after the top-hat, what line segments of
    `lines` px fit under in some direction is removed too (`_line_opening`: a hard band as
    wide as a bead, which the disc does not remove and which merges with a bead sitting on it
    into one component that fails the area and shape tests), and the components' centroids
    are weighted by that residual instead of the window's intensities.
    """
    rows, cols = img.shape
    k = centres.shape[0]
    th = params.tophat_for(float(radii.max()))
    m = ksize // 2 + 2 * th + lines  # context for the LoG and for the openings
    half = s // 2
    big = s + 2 * m
    c0 = np.rint(centres[:, 0]).astype(np.int64) - half
    r0 = np.rint(centres[:, 1]).astype(np.int64) - half
    off = np.arange(-m, s + m)
    cc = c0[:, None] + off[None, :]
    rr = r0[:, None] + off[None, :]
    mosaic, residual = _window_mosaic(img, sign, r0 - m, c0 - m, big, params.median_px, th)
    patches = mosaic.reshape(big, k, big).transpose(1, 0, 2)
    # the LoG and the blur below run on the windows' cores only (the window and the kernel's
    # reach: 45 % of the mosaic for the knee's beads); every pixel kept sees the same
    # neighbours as in the whole mosaic, so the responses are the same numbers
    hk = ksize // 2
    core = s + 2 * hk

    def in_core(a):
        return _cores(a, k, big, m - hk, core)

    def window(a):
        return a.reshape(core, k, core).transpose(1, 0, 2)[:, hk:hk + s, hk:hk + s]

    if lines:
        # the significance floor stays that of the first pass (the window with its bands):
        # the band-free residual's own noise level is so low that the bands' digitised
        # edges and crossings would pass it
        first = window(_log_filter(in_core(residual), ksize, params.log_sigma_px))
        residual = residual - _line_opening(residual, lines)
    res_core = in_core(residual)
    resp = window(_log_filter(res_core, ksize, params.log_sigma_px))
    if th:
        # maxima that separate overlapping beads: the residual smoothed at the bead's own
        # scale (the LoG's σ is tuned for larger beads and merges close pairs)
        sharp = window(cv2.GaussianBlur(res_core, (0, 0),
                                        max(_SPLIT_BLUR * float(radii.max()), 0.6),
                                        borderType=cv2.BORDER_REPLICATE))
    win = patches[:, m:m + s, m:m + s]
    inside = (((rr[:, m:m + s] >= 0) & (rr[:, m:m + s] < rows))[:, :, None]
              & ((cc[:, m:m + s] >= 0) & (cc[:, m:m + s] < cols))[:, None, :])
    reason = np.zeros(k, np.int32)
    reason[~inside.reshape(k, -1).any(axis=1)] = 1
    masked = np.where(inside, resp, -np.inf).reshape(k, -1)
    peak = masked.argmax(axis=1)
    gl_max = masked[np.arange(k), peak]
    pi, pj = np.divmod(peak, s)
    # eq. 7: gl_min within about the magnified cross-section centred on gl_max
    a = np.maximum(np.ceil(radii).astype(np.int64), 1)
    amax = int(a.max())
    o = np.arange(-amax, amax + 1)
    ii = pi[:, None] + o[None, :]
    jj = pj[:, None] + o[None, :]
    near = ((np.abs(o)[None, :] <= a[:, None]) & (ii >= 0) & (ii < s))[:, :, None] & (
        (np.abs(o)[None, :] <= a[:, None]) & (jj >= 0) & (jj < s))[:, None, :]
    loc = resp[np.arange(k)[:, None, None], np.clip(ii, 0, s - 1)[:, :, None],
               np.clip(jj, 0, s - 1)[:, None, :]]
    loc_in = inside[np.arange(k)[:, None, None], np.clip(ii, 0, s - 1)[:, :, None],
                    np.clip(jj, 0, s - 1)[:, None, :]]
    gl_min = np.where(near & loc_in, loc, np.inf).reshape(k, -1).min(axis=1)
    valid = np.isfinite(gl_max) & np.isfinite(gl_min) & (gl_max > gl_min)
    thres = np.where(valid, gl_min + params.gamma * (np.where(valid, gl_max, 0.0)
                                                     - np.where(valid, gl_min, 0.0)), np.inf)
    binary = inside & (resp > thres[:, None, None])
    # one zero column after each window keeps components from joining across windows
    lay = np.zeros((s, k, s + 1), np.uint8)
    lay[:, :, :s] = binary.transpose(1, 0, 2)
    num, labels, stats, _ = cv2.connectedComponentsWithStats(lay.reshape(s, -1),
                                                            connectivity=4, ltype=cv2.CV_32S)
    empty = (np.empty(0, np.int64),) + (np.empty(0),) * 4
    if num <= 1:
        reason[reason == 0] = 2
        return empty + (reason,)
    rv = np.full((s, k, s + 1), -np.inf, np.float32)
    rv[:, :, :s] = resp.transpose(1, 0, 2)
    if th:  # two overlapping beads: one component, two maxima
        sv = np.full((s, k, s + 1), -np.inf, np.float32)
        sv[:, :, :s] = sharp.transpose(1, 0, 2)
        num, labels, stats = _split_components(num, labels, stats, sv.reshape(s, -1), radii, s)
    # the sums below run over the components' pixels only (label 0, the background, is not
    # used): the same additions in the same order as over the whole mosaic
    flat = cast("npt.NDArray[np.int32]", labels).ravel()  # CV_32S labels
    fg = np.flatnonzero(flat)
    lab = flat[fg]
    owner = (stats[1:, 0] // (s + 1)).astype(np.int64)  # each component's window
    vals = np.zeros((s, k, s + 1), np.float32)
    vals[:, :, :s] = win.transpose(1, 0, 2)
    vals = vals.ravel()[fg]
    if lines:  # centroid weights: the bead above the band, not the band
        wv = np.zeros((s, k, s + 1), np.float32)
        wv[:, :, :s] = residual.reshape(big, k, big)[m:m + s, :, m:m + s]
        wv = wv.ravel()[fg]
        # a bead stands above the band by a good part of its whole contrast in the window;
        # the cap that the openings leave of a large blob (a dome with a top narrower than
        # the segments) or of a band's digitised edge is a small part of what it sits on
        base = np.median(win.reshape(k, -1), axis=1)
        top_line = np.full(num, -np.inf, np.float32)
        np.maximum.at(top_line, lab, wv)
        top_raw = np.full(num, -np.inf, np.float32)
        np.maximum.at(top_raw, lab, vals)
        stands = top_line[1:] >= _STAND_FRAC * (top_raw[1:] - base[owner])
    else:
        wv = vals
        stands = True
    # significance: a component's peak LoG response must stand `min_snr` robust SDs above the
    # window's typical response (pure noise or smooth anatomy otherwise yields "beads")
    peak_resp = np.full(num, -np.inf, np.float32)
    np.maximum.at(peak_resp, lab, rv.ravel()[fg])
    # (pixels outside the image count as 0, the zero-sum kernel's response to a flat level)
    floor = _noise_floor(np.where(inside, first if lines else resp, 0.0).reshape(k, -1),
                         params.min_snr)
    if lines:
        floor = np.maximum(_noise_floor(np.where(inside, resp, 0.0).reshape(k, -1),
                                        params.min_snr), _FLOOR_FRAC * floor)
    mins = np.full(num, np.inf, np.float32)
    np.minimum.at(mins, lab, wv)
    wts = (wv - mins[lab]).astype(np.float64)
    # image coordinates of the components' pixels
    row, col = np.divmod(fg, k * (s + 1))
    owner_px, col_in = np.divmod(col, s + 1)
    gu = (c0[owner_px] + col_in).astype(np.float64)
    gv = (r0[owner_px] + row).astype(np.float64)
    sw = np.bincount(lab, wts, num)[1:]
    su = np.bincount(lab, wts * gu, num)[1:]
    sv = np.bincount(lab, wts * gv, num)[1:]
    smean = np.bincount(lab, vals, num)[1:]
    x, y, w, h, area = (stats[1:, q].astype(np.float64) for q in range(5))
    left = c0[owner] + (x - owner * (s + 1))
    top = r0[owner] + y
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(sw > 0, su / sw, left + 0.5 * (w - 1))
        v = np.where(sw > 0, sv / sw, top + 0.5 * (h - 1))
    blob_r = radii[owner] + 0.5 * params.log_sigma_px
    a_ref = np.pi * blob_r * blob_r
    ext = np.maximum.reduce([u - left, left + w - 1 - u, v - top, top + h - 1 - v])
    keep = ((area >= params.min_area_ratio * a_ref) & (area <= params.max_area_ratio * a_ref)
            & (ext <= blob_r + params.shape_margin_px) & (peak_resp[1:] > floor[owner])
            & stands)
    has_comp = np.zeros(k, bool)
    has_comp[owner] = True
    has_keep = np.zeros(k, bool)
    has_keep[owner[keep]] = True
    reason[(reason == 0) & ~has_comp] = 2
    reason[(reason == 0) & has_comp & ~has_keep] = 3
    return (owner[keep], u[keep], v[keep], area[keep], sign * smean[keep] / area[keep], reason)


def _line_length(radius_px: float) -> int:
    """Length (px, odd) of the line segments of the second pass: longer than a bead of
    `radius_px` is wide with its blur (so that no segment fits under the bead alone)."""
    return 2 * math.ceil(1.5 * radius_px + 2.0) + 1


def _fit_lined(img, sign, uv, radii, params: DetectionParams):
    """`_fit_centroids` for candidates of the second pass: the bead profile fitted on the
    image without the band (top-hat, then `_line_opening` removed), where the fit's local
    plane cannot follow a band's two edges. One mosaic of tiles around the beads."""
    k = uv.shape[0]
    if k == 0:
        return uv
    r_max = float(radii.max())
    th = params.tophat_for(r_max)
    lines = _line_length(r_max)
    half = int(math.ceil(r_max + _FIT_MARGIN)) + 2 * th + lines + 2
    big = 2 * half + 1
    cu = np.rint(uv[:, 0]).astype(np.int64)
    cv = np.rint(uv[:, 1]).astype(np.int64)
    _, residual = _window_mosaic(img, sign, cv - half, cu - half, big, params.median_px, th)
    residual = residual - _line_opening(residual, lines)
    at = np.stack([uv[:, 0] - cu + half + np.arange(k) * big, uv[:, 1] - cv + half], axis=1)
    fit = _fit_centroids(residual, 1.0, at, radii, split=True)
    return uv + (fit - at)


def _candidates(img, sign, centres, radii, params: DetectionParams, window_px=None,
                second: bool = True):
    """Candidates of all windows (grouped by window and kernel size).

    A window whose components all failed the area/shape/significance tests (reason 3) is
    looked at a second time with the line openings of `_window_group(lines=...)` (method
    "tophat" only): a bead on a hard band as wide as itself. Windows found in the first pass
    keep its result exactly. Returns `(owner, uv, area, mean, reason, lined)`, `lined` True
    for the candidates of the second pass."""
    k = centres.shape[0]
    # beads of similar size (within 30%) share one window and kernel size (those of the
    # largest): one mosaic, one filter and one labelling call per group
    order = np.argsort(radii, kind="stable")
    groups, start = [], 0
    for q in range(1, k + 1):
        if q == k or radii[order[q]] > 1.3 * radii[order[start]]:
            groups.append(order[start:q])
            start = q
    reason = np.zeros(k, np.int32)
    parts = []
    for sel in groups:
        r_max = float(radii[sel].max())
        s = params.window_for(r_max) if window_px is None else int(window_px) | 1
        s = min(s, 2 * max(img.shape) + 1)  # larger windows only cost memory
        ksize = params.kernel_size_for(r_max)
        *cand, why = _window_group(img, sign, centres[sel], radii[sel], params, s, ksize)
        reason[sel] = why
        cand[0] = sel[cand[0]]
        parts.append(cand + [np.zeros(len(cand[0]), bool)])
        again = sel[why == 3] if second and params.method == "tophat" else sel[:0]
        if again.size:
            *cand, why = _window_group(img, sign, centres[again], radii[again], params, s,
                                       ksize, lines=_line_length(r_max))
            reason[again] = np.where(why == 0, 0, reason[again])
            cand[0] = again[cand[0]]
            parts.append(cand + [np.ones(len(cand[0]), bool)])
    owner, u, v, area, mean, lined = (np.concatenate([p[q] for p in parts]) for q in range(6))
    return owner, np.stack([u, v], axis=1), area, mean, reason, lined


def _ordinal(values: np.ndarray) -> np.ndarray:
    """Rank score in [0, 1]: 1 for the smallest value, 0 for the largest; tied values share
    their average rank."""
    k = values.shape[0]
    if k == 1:
        return np.ones(1)
    uniq, inv = np.unique(values, return_inverse=True)
    counts = np.bincount(inv)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    avg = first + (counts - 1) / 2.0
    return 1.0 - avg[inv] / (k - 1.0)


def _scores(dist, area, mean, prev_area, prev_mean, expected_area, params):
    """Eq. 10 for one window's candidates: weighted ordinal ranks of the distance to the
    prediction and of the similarity of area and mean intensity to the previous frame's."""
    w_d, w_i, w_a = params.w_dist, params.w_intensity, params.w_area
    ref_area = prev_area if np.isfinite(prev_area) else expected_area
    total = w_d * _ordinal(dist) + w_a * _ordinal(np.abs(area - ref_area))
    if np.isfinite(prev_mean):
        total = total + w_i * _ordinal(np.abs(mean - prev_mean))
    else:  # no previous intensity: renormalise the remaining weights
        total = total / max(w_d + w_a, 1e-12)
    return total


def detect_markers(image, predicted_px, radius_px, *, params: DetectionParams | None = None,
                   previous_area_px=None, previous_intensity=None,
                   window_px: int | None = None) -> Detections:
    """Identify and measure each marker near its predicted position (thesis §2.2.2).

    Arguments:
        image: `(H, W)` greyscale radiograph, integer or float.
        predicted_px: `(n, 2)` predicted `(u, v)` of each marker (pixels, top-left pixel
            centre at `(0, 0)`); a non-finite row means "no prediction" (not found, reason 5).
        radius_px: projected (magnified) bead radius in pixels, scalar or `(n,)`:
            `radius_mm · SID / source-to-bead distance / pixel spacing`.
        params: `DetectionParams` (thesis Table 2-1 defaults).
        previous_area_px, previous_intensity: `(n,)` area and mean intensity of each marker's
            blob in the previous frame (eq. 10's similarity ranks); NaN or None: not known
            (the area rank then compares with the expected blob area, the intensity rank is
            dropped).
        window_px: override of `params.window_px` for this call (e.g. a widened search).

    Returns:
        `Detections` in the order of `predicted_px`. No blob is assigned to two markers.
    """
    params = DetectionParams() if params is None else params
    img = _as_image(image)
    pred = np.asarray(predicted_px, dtype=np.float64)
    if pred.ndim != 2 or pred.shape[-1] != 2:
        raise ValueError(f"detect_markers: predicted_px must have shape (n, 2); got "
                         f"{pred.shape}.")
    n = pred.shape[0]
    radii = _radii(radius_px, n, img.shape)
    if window_px is not None:
        if not (np.isfinite(window_px) and int(window_px) == window_px and window_px >= 5):
            raise ValueError(f"detect_markers: window_px must be an integer ≥ 5; got "
                             f"{window_px!r}.")
        # a window larger than the image only costs memory: the image fits in one this size
        window_px = min(int(window_px), 2 * max(img.shape) + 1)
    prev_a = np.full(n, np.nan) if previous_area_px is None else np.asarray(
        previous_area_px, np.float64).reshape(n)
    prev_i = np.full(n, np.nan) if previous_intensity is None else np.asarray(
        previous_intensity, np.float64).reshape(n)
    sign = -1.0 if params.polarity == "dark" else 1.0

    finite = np.all(np.isfinite(pred), axis=1)
    reason = np.full(n, 5, np.int32)
    # a prediction whose window cannot reach the image is "outside" without being looked at
    # (and without casting absurd coordinates to pixel indices)
    rows, cols = img.shape
    reach = np.array([(params.window_for(r) if window_px is None else window_px) / 2.0 + 1.0
                      for r in radii])
    with np.errstate(invalid="ignore"):
        far = finite & ((pred[:, 0] < -reach) | (pred[:, 0] > cols - 1 + reach)
                        | (pred[:, 1] < -reach) | (pred[:, 1] > rows - 1 + reach))
    reason[far] = 1
    finite &= ~far
    ncand = np.zeros(n, np.int32)
    cent = np.full((n, 2), np.nan)
    area = np.full(n, np.nan)
    mean = np.full(n, np.nan)
    score = np.full(n, np.nan)
    done = np.zeros(n, bool)
    lined = np.zeros(n, bool)
    idx = np.nonzero(finite)[0]
    if idx.size:
        owner_a, uv, c_area, c_mean, why, c_lined = _candidates(img, sign, pred[idx],
                                                                radii[idx], params, window_px)
        reason[idx] = why
        owner_a = idx[owner_a]
        np.add.at(ncand, owner_a, 1)
    else:
        owner_a = np.empty(0, np.int64)
        c_lined = np.zeros(0, bool)
    if owner_a.size:
        if params.centroid == "refined":
            th = np.array([params.tophat_for(r) for r in radii[owner_a]])
            for t in np.unique(th):  # one disc size per call
                sel = th == t
                uv[sel] = _refine_centroids(img, sign, uv[sel], radii[owner_a][sel],
                                            params.refine_steps, params.median_px, int(t),
                                            split=params.method == "tophat")
        dist = np.hypot(uv[:, 0] - pred[owner_a, 0], uv[:, 1] - pred[owner_a, 1])
        if np.any(c_lined):
            # the line pass looks for a bead on a band at its prediction: its candidates far
            # from it are mostly the bands' crossings and digitised edges
            near = ~c_lined | (dist <= 2.0 * radii[owner_a] + 1.0)
            owner_a, uv, c_area, c_mean, c_lined, dist = (
                x[near] for x in (owner_a, uv, c_area, c_mean, c_lined, dist))
            ncand = np.bincount(owner_a, minlength=n).astype(np.int32)
            reason[(ncand == 0) & (reason == 0)] = 3
        sc = np.ones(owner_a.size)  # a window's only candidate ranks first on every count
        for m in np.nonzero(ncand > 1)[0]:
            sel = owner_a == m
            blob_r = radii[m] + 0.5 * params.log_sigma_px
            sc[sel] = _scores(dist[sel], c_area[sel], c_mean[sel], prev_a[m], prev_i[m],
                              math.pi * blob_r * blob_r, params)
        # Greedy assignment by score: a blob seen by two overlapping windows goes to the
        # marker that ranks it higher (ties: the nearer prediction); the other marker takes
        # its next candidate.
        taken: list[tuple[float, float, float]] = []
        for k in np.lexsort((dist, -sc)):
            m = owner_a[k]
            if done[m]:
                continue
            u, v = uv[k]
            if any((u - tu) ** 2 + (v - tv) ** 2 < tr * tr for tu, tv, tr in taken):
                continue
            done[m] = True
            lined[m] = c_lined[k]
            cent[m] = (u, v)
            area[m], mean[m], score[m] = c_area[k], c_mean[k], sc[k]
            taken.append((u, v, float(max(radii[m], 1.0))))
    if params.centroid == "fit" and np.any(done):
        # the profile fit for the chosen blobs only (the ranking above used the component
        # centroids; the fit moves a centroid by a fraction of a pixel)
        sel = np.nonzero(done)[0]
        fitted = _fit_centroids(img, sign, cent[sel], radii[sel], median_px=params.median_px,
                                split=params.method == "tophat")
        band = lined[sel]
        fitted[band] = _fit_lined(img, sign, cent[sel][band], radii[sel][band], params)
        cent[sel] = fitted
    reason[(~done) & (reason == 0)] = 4
    return Detections(centroids_px=cent, found=done, area_px=area, mean_intensity=mean,
                      score=score, num_candidates=ncand, reason=reason)


def detect_blobs(image, radius_px: float, *, params: DetectionParams | None = None,
                 min_contrast: float = 6.0, max_blobs: int = 200, mask=None) -> np.ndarray:
    """Full-frame mode: every bead-like blob in the image, for initialisation and recovery.

    The whole image is filtered with the same inverted LoG; local maxima of the response that
    stand `min_contrast` robust standard deviations (1.4826 · MAD of the response) above its
    median are measured with the windowed module (area, shape, centroid) around themselves.

    Arguments:
        image: `(H, W)` greyscale radiograph.
        radius_px: projected bead radius, pixels (one value for all beads).
        params: `DetectionParams` (polarity, kernel, criteria).
        min_contrast: detection threshold in robust SDs of the LoG response.
        max_blobs: keep at most this many, strongest first.
        mask: optional `(H, W)` bool, True where to search (e.g. inside the circular field).

    Returns:
        `(k, 2)` blob centroids `(u, v)`, strongest response first.
    """
    return _detect_scored(image, radius_px, params=params, min_contrast=min_contrast,
                          max_blobs=max_blobs, mask=mask)[0]


def _detect_scored(image, radius_px, *, params=None, min_contrast=6.0, max_blobs=200,
                   mask=None):
    """`detect_blobs`, and each blob's peak LoG response in robust SDs above the median."""
    params = DetectionParams() if params is None else params
    img = _as_image(image)
    radius = float(_radii(radius_px, 1, img.shape)[0])
    sign = -1.0 if params.polarity == "dark" else 1.0
    ksize = params.kernel_size_for(radius)
    _, residual = _bright_tophat(img, sign, params.median_px, params.tophat_for(radius))
    resp = _log_filter(residual, ksize, params.log_sigma_px)
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != img.shape:
            raise ValueError(f"detect_blobs: mask shape {mask.shape} differs from the image's "
                             f"{img.shape}.")
        # keep the field edge (a step in intensity) from looking like a blob
        inner = cv2.erode(mask.astype(np.uint8), np.ones((ksize, ksize), np.uint8)) > 0
    else:
        inner = None
    sample = resp[::4, ::4] if inner is None else resp[inner][::16]
    if sample.size == 0:
        return np.zeros((0, 2)), np.zeros(0)
    # A response of exactly 0 is an image flat over the whole kernel: the blank area outside an
    # intensifier's circular field (half of the real XROMM frames) or a saturated one. It says
    # nothing about the noise; counted, it drove the MAD to 0 and the SD (inflated by the
    # anatomy) set the threshold, which lost the faintest beads of the real video.
    informative = sample[sample != 0]
    if informative.size >= max(64, sample.size // 20):
        sample = informative
    med = float(np.median(sample))
    mad = float(robust_sigma(sample))
    if not mad > 0:
        mad = float(np.std(sample)) or 1.0
    size = 2 * int(math.ceil(max(radius, 1.0))) + 1
    dil = cv2.dilate(resp, np.ones((size, size), np.uint8))
    peaks = (resp >= dil) & (resp > med + min_contrast * mad)
    if inner is not None:
        peaks &= inner
    vv, uu = np.nonzero(peaks)
    if uu.size == 0:
        return np.zeros((0, 2)), np.zeros(0)
    # strongest first; drop peaks within 2 radii of a stronger one, then measure all at once
    order = np.argsort(-resp[vv, uu], kind="stable")
    pts = np.stack([uu[order], vv[order]], axis=1).astype(np.float64)
    keep: list[int] = []
    cell = max(2.0 * radius, 1.0)
    grid: dict = {}
    for q, (u0, v0) in enumerate(pts):
        gx, gy = int(u0 // cell), int(v0 // cell)
        near = [grid.get((gx + dx, gy + dy), ()) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]
        if any((u0 - pts[j, 0]) ** 2 + (v0 - pts[j, 1]) ** 2 < cell * cell
               for lst in near for j in lst):
            continue
        grid.setdefault((gx, gy), []).append(q)
        keep.append(q)
        if len(keep) >= 4 * max_blobs:
            break
    pts = pts[keep]
    contrast = (resp[pts[:, 1].astype(int), pts[:, 0].astype(int)] - med) / mad
    win = max(2 * int(math.ceil(2.5 * radius + params.log_sigma_px)) + 1, 9)
    owner, uv, _, _, _, _ = _candidates(img, sign, pts, np.full(len(pts), radius), params,
                                        window_px=win, second=False)
    if owner.size == 0:
        return np.zeros((0, 2)), np.zeros(0)
    # per peak, its candidate nearest the peak; then drop duplicates (strongest peak first)
    d = np.hypot(uv[:, 0] - pts[owner, 0], uv[:, 1] - pts[owner, 1])
    best = {}
    for q in np.lexsort((d, owner)):
        best.setdefault(int(owner[q]), q)
    found: list[tuple[float, float]] = []
    strength: list[float] = []
    for peak in sorted(best):
        u, v = uv[best[peak]]
        if any((u - a) ** 2 + (v - b) ** 2 < radius * radius for a, b in found):
            continue
        found.append((float(u), float(v)))
        strength.append(float(contrast[peak]))
        if len(found) >= max_blobs:
            break
    uv = np.asarray(found, dtype=np.float64).reshape(-1, 2)
    if params.centroid == "refined":
        uv = _refine_centroids(img, sign, uv, np.full(len(uv), radius), params.refine_steps,
                               params.median_px, params.tophat_for(radius),
                               split=params.method == "tophat")
    if params.centroid == "fit":
        uv = _fit_centroids(img, sign, uv, np.full(len(uv), radius),
                            median_px=params.median_px, split=params.method == "tophat")

    return uv, np.asarray(strength, np.float64)
