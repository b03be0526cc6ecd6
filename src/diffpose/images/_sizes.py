"""Bead-size evidence for `find_bodies`: how much X-ray attenuation each blob holds, and how
well the blobs of a labelling agree with the sizes of the body's beads.

With four visible beads a labelling is checked by only two geometric degrees of freedom, and
among the ~10⁵ blob triples of a frame with clutter a few fit that well by chance. The beads
of one body are of known sizes and of one material; clutter (other objects, specks, bone
features) is not. Each blob's **integrated attenuation** is measured by aperture photometry:
the sum over a disc of the blob's excess over a background plane fitted to a ring around it
(one robust refit). It does not depend on blur and is, for a bead of radius `r` mm at depth
`z`, proportional to its volume times its projected area factor, `r³ / z²` (up to the
material). So `log A − 3 log r + 2 log z` is the same for every bead of a body, and a
labelling whose blobs scatter in it beyond the frame's measurement spread is penalised.

The attenuation of a blob is, by polarity:

- `"dark"` beads (transmitted intensity, as an image intensifier or a raw flat panel records
  it): `Σ log(background / pixel)` over the disc, Beer–Lambert's path integral, which does
  not depend on the local exposure (a bead behind bone is as "heavy" as one in soft tissue);
  gamma-encoded video only scales it. Not measurable (NaN) where pixels are ≤ 0.
- `"bright"` beads (a log-converted, attenuation-like display): `Σ (pixel − background)`.

Host-side NumPy, outside jit; pixels `(u, v)` = (column, row).
"""

from __future__ import annotations

import math

import numpy as np

from ._filters import _gather

# aperture and background ring, in detection radii
_APERTURE = 1.6
_RING = (2.2, 3.2)
# the spread of a body's size values: estimated per frame, within these bounds (log units);
# the lower bound guards against a spread estimated from a few lucky beads
SIZE_SD_BOUNDS = (0.03, 0.5)
# a bead's size value is an outlier (a touching neighbour, an edge inside the ring) with this
# probability: it then counts as a random blob of the frame, so one bad bead costs at most
# log(1 / OUTLIER) ≈ 2.3 of a labelling's score
OUTLIER = 0.1


def blob_attenuation(image, uv, radius_px: float, polarity: str) -> np.ndarray:
    """Log integrated attenuation `(k,)` of the blobs at `uv (k, 2)`; NaN where it cannot be
    measured (the aperture or ring leaves the image, another blob inside the aperture, a
    non-positive total, `"dark"` pixels ≤ 0)."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    k = len(uv)
    out = np.full(k, np.nan)
    ok = np.all(np.isfinite(uv), axis=1)
    if not np.any(ok) or not (radius_px > 0):
        return out
    img = np.asarray(image)
    rows, cols = img.shape
    r_ap, r_lo, r_hi = _APERTURE * radius_px, _RING[0] * radius_px, _RING[1] * radius_px
    half = int(math.ceil(r_hi)) + 1
    size = 2 * half + 1
    cu = np.rint(np.where(ok, uv[:, 0], 0.0)).astype(np.int64)
    cv = np.rint(np.where(ok, uv[:, 1], 0.0)).astype(np.int64)
    ok &= (cu - half >= 0) & (cv - half >= 0) & (cu + half < cols) & (cv + half < rows)
    if not np.any(ok):
        return out
    idx = np.flatnonzero(ok)
    p = _gather(img, cv[idx] - half, cu[idx] - half, size).astype(np.float64)
    off = np.arange(size, dtype=np.float64) - half
    dx = off[None, None, :] + (cu[idx] - uv[idx, 0])[:, None, None]
    dy = off[None, :, None] + (cv[idx] - uv[idx, 1])[:, None, None]
    d = np.hypot(dx, dy)
    ring = (d >= r_lo) & (d <= r_hi)
    aperture = d <= r_ap
    # other blobs: their discs leave the ring; one inside the aperture spoils the sum
    crowded = np.zeros(len(idx), bool)
    if k > 1:
        sep = np.hypot(uv[idx, None, 0] - uv[None, :, 0], uv[idx, None, 1] - uv[None, :, 1])
        sep[np.arange(len(idx)), idx] = np.inf
        sep = np.where(np.isfinite(sep), sep, np.inf)
        crowded = np.any(sep < r_ap + radius_px, axis=1)
        for q, o in zip(*np.nonzero(sep < r_hi + r_ap)):
            ring[q] &= np.hypot(dx[q] - (uv[o, 0] - uv[idx[q], 0]),
                                dy[q] - (uv[o, 1] - uv[idx[q], 1])) > r_ap
    bg = _background_plane(p, dx, dy, ring)
    if polarity == "dark":
        with np.errstate(divide="ignore", invalid="ignore"):
            term = np.log(bg / p)
        valid = np.all(~aperture | ((p > 0) & (bg > 0)), axis=(1, 2))
    else:
        term = p - bg
        valid = np.ones(len(idx), bool)
    with np.errstate(invalid="ignore"):
        total = np.sum(np.where(aperture, term, 0.0), axis=(1, 2))
    good = valid & ~crowded & np.isfinite(total) & (total > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        out[idx] = np.where(good, np.log(np.where(good, total, 1.0)), np.nan)
    return out


def _background_plane(p, dx, dy, ring):
    """`(k, P, P)` background planes fitted to each patch's ring pixels by least squares,
    refitted once without the pixels beyond 3 robust SDs (a bone edge or a speck in the
    ring)."""
    w = ring.astype(np.float64)
    bg = np.empty_like(p)
    k = len(p)
    # the ring's pixels (a superset common to all patches), for the robust spread
    cols = np.flatnonzero(np.any(ring.reshape(k, -1), axis=0))
    inring = ring.reshape(k, -1)[:, cols]
    for _ in range(2):
        s = [np.sum(w * a, axis=(1, 2)) for a in (np.ones_like(p), dx, dy, dx * dx, dx * dy,
                                                   dy * dy, p, p * dx, p * dy)]
        n, sx, sy, sxx, sxy, syy, sp, spx, spy = s
        a = np.stack([np.stack([n, sx, sy], -1), np.stack([sx, sxx, sxy], -1),
                      np.stack([sy, sxy, syy], -1)], -2)
        b = np.stack([sp, spx, spy], -1)
        a = a + 1e-9 * np.eye(3) * np.maximum(n, 1.0)[:, None, None]
        c = np.linalg.solve(a, b[..., None])[..., 0]
        bg = c[:, 0, None, None] + c[:, 1, None, None] * dx + c[:, 2, None, None] * dy
        res = (p - bg).reshape(k, -1)[:, cols]
        med = _masked_median(res, inring)
        mad = _masked_median(np.abs(res - med[:, None]), inring)
        keep = np.zeros((k, p[0].size), bool)
        keep[:, cols] = inring & (np.abs(res - med[:, None]) <= 3.0 * 1.4826 * mad[:, None]
                                  + 1e-12)
        w = keep.reshape(p.shape).astype(np.float64)
    return bg


def _masked_median(values, mask):
    """Row medians `(k,)` of `values (k, P)` over the pixels where `mask`; NaN for an empty
    row (one sort instead of a per-row `nanmedian`)."""
    count = np.count_nonzero(mask, axis=1)
    srt = np.sort(np.where(mask, values, np.inf), axis=1)
    rows = np.arange(len(values))
    lo = srt[rows, np.maximum((count - 1) // 2, 0)]
    hi = srt[rows, np.maximum(count // 2, 0)]
    return np.where(count > 0, 0.5 * (lo + hi), np.nan)


class SizeEvidence:
    """The size term of `find_bodies`' score for the blobs of one frame.

    `x (m,)`: each blob's log integrated attenuation (`blob_attenuation`, NaN = unknown). For
    a labelling, each bead's value corrected for its size and depth, `x − 3 log r + 2 log z`,
    should equal the body's common level (the median of the labelling's own beads) within
    the frame's spread `sd`; under the alternative ("random blobs of this frame") it follows
    the frame's blob-size distribution `g` (a kernel density of `x` at the spread). Per bead:
    `log((1 − ε) N(x_c; level, sd²(1 + 1/k)) + ε g(x)) − log g(x)`, `ε = OUTLIER`. Beads of
    unknown value, and labellings with fewer than two known values, add nothing.
    """

    def __init__(self, x, sd: float = SIZE_SD_BOUNDS[1]):
        self.x = np.asarray(x, np.float64)
        self.known = self.x[np.isfinite(self.x)]
        self.sd = float(sd)

    def _corrected(self, assign, depth_mm, radius_mm):
        a = np.asarray(assign)
        raw = np.where(a >= 0, self.x[np.maximum(a, 0)], np.nan)
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = raw - 3.0 * np.log(radius_mm) + 2.0 * np.log(np.where(
                np.asarray(depth_mm) > 0, depth_mm, np.nan))
        return raw, corr

    def calibrate(self, labellings) -> float:
        """Set `sd` from the best labelling of each body, `[(assign (n,), depth_mm (n,),
        radius_mm (n,)), ...]`: the pooled robust spread of their corrected values about each
        labelling's mean (1.4826 · median absolute deviation, corrected for the mean's
        share), clipped to `SIZE_SD_BOUNDS`; the upper bound when fewer than 4 values."""
        devs = []
        for assign, depth, radius in labellings:
            _, corr = self._corrected(np.asarray(assign)[None], np.asarray(depth)[None],
                                      radius)
            c = corr[0][np.isfinite(corr[0])]
            if len(c) >= 3:
                devs.append((c - c.mean()) * math.sqrt(len(c) / (len(c) - 1.0)))
        dev = np.concatenate(devs) if devs else np.zeros(0)
        lo, hi = SIZE_SD_BOUNDS
        self.sd = (float(np.clip(1.4826 * np.median(np.abs(dev)), lo, hi)) if len(dev) >= 4
                   else hi)
        return self.sd

    def density(self, x):
        """The frame's blob-size density `g` at `x` (a Gaussian kernel density of the known
        values, bandwidth `sd`)."""
        h = self.sd
        z = (np.asarray(x)[..., None] - self.known) / h
        return np.mean(np.exp(-0.5 * z * z), axis=-1) / (math.sqrt(2.0 * math.pi) * h)

    def __call__(self, assign, depth_mm, radius_mm) -> np.ndarray:
        """`(H,)` size log-likelihood ratios of the labellings `assign (H, n)` (blob per bead,
        -1 none) with per-bead depths `depth_mm (H, n)` and radii `radius_mm (n,)`."""
        assign = np.asarray(assign).reshape(-1, np.shape(assign)[-1])
        if not self.known.size or not assign.size:
            return np.zeros(len(assign))
        raw, corr = self._corrected(assign, np.asarray(depth_mm).reshape(assign.shape),
                                    radius_mm)
        known = np.isfinite(corr)
        k = np.count_nonzero(known, axis=1)
        use = known & (k >= 2)[:, None]
        level = np.zeros(len(assign))
        if np.any(k >= 2):
            with np.errstate(invalid="ignore"):
                level[k >= 2] = np.nanmedian(corr[k >= 2], axis=1)
        var = self.sd ** 2 * (1.0 + 1.0 / np.maximum(k, 1))[:, None]
        z = np.where(use, corr - level[:, None], 0.0)
        body = np.exp(-0.5 * z * z / var) / np.sqrt(2.0 * math.pi * var)
        g = self.density(np.where(use, raw, self.known[0]))
        llr = np.log((1.0 - OUTLIER) * body + OUTLIER * g) - np.log(g)
        return np.sum(np.where(use, llr, 0.0), axis=1)
