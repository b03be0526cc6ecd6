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

import dataclasses
import math

import cv2
import numpy as np

__all__ = ["DetectionParams", "Detections", "detect_markers", "detect_blobs", "log_kernel"]

_REASONS = ("found", "outside image", "no candidate", "rejected by area/shape",
            "taken by another marker", "invalid prediction")


@dataclasses.dataclass(frozen=True)
class DetectionParams:
    """Parameters of the marker identification and measurement module (thesis Table 2-1).

    Attributes:
        window_px: side `s` of the square search window, pixels; `None` → `2·ceil(4·r) + 1`
            with `r` the projected bead radius (at least 15).
        log_sigma_px: σ of the inverted LoG kernel (eqs. 5–6), pixels (Table 2-1: 2.2).
        kernel_scale: the kernel side is `2·ceil(kernel_scale · max(r, σ)) + 1` pixels:
            proportional to the magnified bead radius as in the thesis (never smaller than the
            kernel's own σ would allow).
        gamma: threshold scale γ of eq. 7 (Table 2-1: 0.5).
        w_dist, w_intensity, w_area: ranking weights of eq. 10 (Table 2-1: 0.6, 0.2, 0.2).
        polarity: "bright" or "dark" beads.
        min_area_ratio, max_area_ratio: the area criterion. A component's area must lie in
            `[min_area_ratio · A, max_area_ratio · A]` with `A = π (r + σ/2)²`, the area of the
            LoG-thresholded blob of a bead of radius `r` (a 4-px bead's blob is wider than the
            bead because the kernel smooths it).
        shape_margin_px: the shape criterion. Every outermost pixel of a component must lie
            within `r + σ/2 + shape_margin_px` of its centroid (the thesis' "no farther than
            the magnified radius", widened by the kernel's blur).
        centroid: "fit" (the default of method "tophat") — a least-squares fit of a bead
            profile (a generalised Gaussian spot `A exp(−(ρ²/2s²)^β)` of free amplitude, width
            and flatness on a local plane) to the
            original image over a disc of radius `r + 3`, started from the component's
            centroid; unlike moments it is not pulled by a bone edge or a background slope
            crossing the bead, which the plane absorbs (a bead whose fit fails or wanders
            more than `r + 1` keeps its component centroid). "refined" (the default of method
            "thesis") — the intensity-weighted centroid of eqs. 8–9 computed
            over a disc of radius `r + 1` around the component, with the local background
            (median of a ring around the bead) subtracted, iterated `refine_steps` times; or
            "component" — eqs. 8–9 over the component's pixels with the intensities of the
            original image (after subtracting the component's minimum so the weights are
            non-negative for either polarity).
        refine_steps: iterations of the "refined" centroid.
        min_snr: a significance criterion the thesis does not have: a component's peak LoG
            response must exceed the window's median response by `min_snr` robust SDs
            (1.4826 · MAD), so that a window with no bead (occluded, out of the field) returns
            nothing instead of a noise blob. 0 turns it off.
        median_px: 3 or 5: a median prefilter of the search windows (and of the centroid
            patches) against impulse noise — saturated or dead pixels, the log of zero
            photon counts in very low-dose frames; 0 (default): none, as in the thesis.
        method: "tophat" (default) or "thesis". "thesis" filters the raw search window with
            the LoG (eqs. 5–7), as the thesis does; next to a strong intensity step (a bright
            bone edge in an image-intensifier frame) the step's LoG ridge is thresholded
            together with the bead and the merged component fails the area/shape criteria.
            "tophat" first removes the local background with a morphological top-hat (the
            window minus its grey opening by a disc of radius `tophat_radius_px`, in the
            beads' polarity): structures wider than the disc — edges, ramps, vignetting,
            cortical bone — are left out exactly for any slope, a bead (narrower than the disc)
            is kept whole; the LoG, eq. 7, the criteria and the refined centroid then work on
            that residual.
        tophat_radius_px: radius of the top-hat's disc, pixels; `None` → `ceil(r + 1.5)` with
            `r` the projected bead radius (the blurred bead must not fit inside it).
    """

    window_px: int | None = None
    log_sigma_px: float = 2.2
    kernel_scale: float = 2.0
    gamma: float = 0.5
    w_dist: float = 0.6
    w_intensity: float = 0.2
    w_area: float = 0.2
    polarity: str = "bright"
    min_area_ratio: float = 0.15
    max_area_ratio: float = 3.0
    shape_margin_px: float = 1.5
    centroid: str | None = None
    refine_steps: int = 2
    min_snr: float = 5.0
    median_px: int = 0
    method: str = "tophat"
    tophat_radius_px: float | None = None

    def __post_init__(self):
        if self.method not in ("tophat", "thesis"):
            raise ValueError(f"DetectionParams: method must be 'tophat' or 'thesis'; got "
                             f"{self.method!r}.")
        if self.tophat_radius_px is not None and not (np.isfinite(self.tophat_radius_px)
                                                      and 1 <= self.tophat_radius_px <= 256):
            raise ValueError(f"DetectionParams: tophat_radius_px must lie in [1, 256] or be "
                             f"None; got {self.tophat_radius_px!r}.")
        if self.polarity not in ("bright", "dark"):
            raise ValueError(f"DetectionParams: polarity must be 'bright' or 'dark'; got "
                             f"{self.polarity!r}.")
        if self.centroid is None:  # the method's own: the thesis' moments, or the fit
            object.__setattr__(self, "centroid", "refined" if self.method == "thesis" else "fit")
        if self.centroid not in ("refined", "component", "fit"):
            raise ValueError(f"DetectionParams: centroid must be 'fit', 'refined' or "
                             f"'component'; got {self.centroid!r}.")
        if self.window_px is not None and (int(self.window_px) != self.window_px
                                           or self.window_px < 5):
            raise ValueError(f"DetectionParams: window_px must be an integer ≥ 5; got "
                             f"{self.window_px!r}.")
        for name in ("log_sigma_px", "kernel_scale", "max_area_ratio"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"DetectionParams: {name} must be positive; got {v!r}.")
        if not 0.0 < self.gamma < 1.0:
            raise ValueError(f"DetectionParams: gamma must lie in (0, 1); got {self.gamma!r}.")
        ws = (self.w_dist, self.w_intensity, self.w_area)
        if min(ws) < 0 or not math.isclose(sum(ws), 1.0, rel_tol=1e-9, abs_tol=1e-9):
            raise ValueError(f"DetectionParams: the ranking weights must be non-negative and "
                             f"sum to 1; got {ws}.")
        if not 0 <= self.min_area_ratio < self.max_area_ratio:
            raise ValueError("DetectionParams: need 0 ≤ min_area_ratio < max_area_ratio.")
        if self.median_px not in (0, 3, 5):
            raise ValueError(f"DetectionParams: median_px must be 0, 3 or 5; got "
                             f"{self.median_px!r}.")
        if not (np.isfinite(self.min_snr) and self.min_snr >= 0):
            raise ValueError("DetectionParams: min_snr must be ≥ 0.")
        if not self.shape_margin_px >= 0:
            raise ValueError("DetectionParams: shape_margin_px must be ≥ 0.")
        if int(self.refine_steps) != self.refine_steps or self.refine_steps < 0:
            raise ValueError("DetectionParams: refine_steps must be a non-negative integer.")

    def window_for(self, radius_px: float) -> int:
        if self.window_px is not None:
            return int(self.window_px) | 1
        return max(15, 2 * math.ceil(4.0 * radius_px) + 1)

    def kernel_size_for(self, radius_px: float) -> int:
        return 2 * math.ceil(self.kernel_scale * max(radius_px, self.log_sigma_px)) + 1

    def tophat_for(self, radius_px: float) -> int:
        """Radius (px) of the top-hat's disc for beads of `radius_px`; 0 for the thesis
        method (no background removal)."""
        if self.method == "thesis":
            return 0
        if self.tophat_radius_px is not None:
            return int(math.ceil(self.tophat_radius_px))
        return max(int(math.ceil(radius_px + 1.5)), 2)


@dataclasses.dataclass(frozen=True)
class Detections:
    """Result of `detect_markers` for one image, in the order of the predicted markers.

    Attributes:
        centroids_px: `(n, 2)` measured `(u, v)`; NaN where the marker was not found.
        found: `(n,)` bool.
        area_px: `(n,)` area of the chosen component (pixels); NaN where not found.
        mean_intensity: `(n,)` mean original-image intensity over the component.
        score: `(n,)` the eq. 10 total rank of the chosen component (0–1).
        num_candidates: `(n,)` components that passed the area and shape criteria.
        reason: `(n,)` int code: 0 found, 1 window outside the image, 2 no component,
            3 all components rejected by the area/shape criteria, 4 its only blobs were taken
            by a marker that ranked them higher, 5 the prediction was not finite.
    """

    centroids_px: np.ndarray
    found: np.ndarray
    area_px: np.ndarray
    mean_intensity: np.ndarray
    score: np.ndarray
    num_candidates: np.ndarray
    reason: np.ndarray

    @property
    def num_found(self) -> int:
        return int(np.count_nonzero(self.found))

    def messages(self) -> list[str]:
        return [_REASONS[int(r)] for r in self.reason]


_KERNELS: dict = {}


def log_kernel(size: int, sigma: float, *, inverted: bool = True) -> np.ndarray:
    """The `size × size` Laplacian of Gaussian of Matlab's `fspecial('log', size, sigma)`.

    Eqs. 5–6: `h_g = exp(−(i² + j²)/(2σ²))`, normalised to unit sum, times
    `(i² + j² − 2σ²)/σ⁴`, and shifted to zero sum (as Matlab does; the thesis' constant
    `2πσ⁶` only scales the response, which eq. 7's relative threshold ignores). Inverted
    (negated) by default, so that a bright blob gives a positive peak.
    """
    key = (int(size), float(sigma), bool(inverted))
    k = _KERNELS.get(key)
    if k is not None:
        return k
    if size < 3 or size % 2 == 0:
        raise ValueError(f"log_kernel: size must be odd and ≥ 3; got {size}.")
    half = size // 2
    j, i = np.meshgrid(np.arange(-half, half + 1), np.arange(-half, half + 1))
    r2 = (i * i + j * j).astype(np.float64)
    hg = np.exp(-r2 / (2.0 * sigma * sigma))
    hg[hg < np.finfo(float).eps * hg.max()] = 0.0
    hg /= hg.sum()
    h = hg * (r2 - 2.0 * sigma * sigma) / sigma**4
    h -= h.mean()
    if inverted:
        h = -h
    k = h.astype(np.float32)
    _KERNELS[key] = k
    return k


_SEPARABLE: dict = {}


def _log_filter(img: np.ndarray, size: int, sigma: float) -> np.ndarray:
    """`img` (float32) correlated with `log_kernel(size, sigma)`, border replicated.

    Small kernels go to `cv2.filter2D`; from 13 × 13 on (where OpenCV switches to a DFT that
    is slow on small images) the kernel is applied as the sum of its separable parts —
    `−(x² g ⊗ g + g ⊗ y² g − 2σ² g ⊗ g) / (σ⁴ Σg) + c · box`, exactly the same kernel up to
    Matlab's `eps` truncation of the Gaussian, which only matters beyond ~8.5σ.
    """
    if size <= 11:
        return cv2.filter2D(img, cv2.CV_32F, log_kernel(size, sigma),
                            borderType=cv2.BORDER_REPLICATE)
    key = (int(size), float(sigma))
    parts = _SEPARABLE.get(key)
    if parts is None:
        half = size // 2
        x = np.arange(-half, half + 1, dtype=np.float64)
        g = np.exp(-x * x / (2.0 * sigma * sigma))
        norm = float(np.outer(g, g).sum()) * sigma**4
        full = np.outer(g, g) * (x[:, None] ** 2 + x[None, :] ** 2 - 2 * sigma * sigma) / norm
        c = float(full.mean())  # Matlab's zero-sum shift (inverted below)
        gs = (g / np.sqrt(norm)).astype(np.float32)
        x2g = (x * x * g / np.sqrt(norm)).astype(np.float32)
        parts = (gs, x2g, np.float32(2.0 * sigma * sigma), np.float32(c))
        _SEPARABLE[key] = parts
    gs, x2g, two_s2, c = parts
    b = cv2.BORDER_REPLICATE
    out = cv2.sepFilter2D(img, cv2.CV_32F, x2g, gs, borderType=b)
    out += cv2.sepFilter2D(img, cv2.CV_32F, gs, x2g, borderType=b)
    out -= two_s2 * cv2.sepFilter2D(img, cv2.CV_32F, gs, gs, borderType=b)
    out -= c * cv2.boxFilter(img, cv2.CV_32F, (size, size), normalize=False, borderType=b)
    np.negative(out, out=out)  # inverted LoG
    return out


_DISCS: dict = {}


def _tophat(img: np.ndarray, radius: int) -> np.ndarray:
    """`img` (float32, beads bright) minus its grey opening by a disc of `radius` px: what
    is narrower than the disc (beads) stays, the background (edges, ramps: anything the disc
    fits under) becomes ~0. An opening's reach is `2·radius` px: callers keep that margin of
    real context around what they use."""
    if radius <= 0:
        return img
    se = _DISCS.get(radius)
    if se is None:
        se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        _DISCS[radius] = se
    opened = cv2.morphologyEx(img, cv2.MORPH_OPEN, se, borderType=cv2.BORDER_REPLICATE)
    return img - opened


def _as_image(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[-1] in (3, 4):
        raise ValueError(f"detect_markers: expected a greyscale image (H, W); got shape "
                         f"{img.shape} (colour: convert to grey first).")
    if img.ndim != 2:
        raise ValueError(f"detect_markers: expected a 2D image (H, W); got shape {img.shape}.")
    if img.shape[0] < 3 or img.shape[1] < 3:
        raise ValueError(f"detect_markers: image too small: {img.shape}.")
    if img.dtype == bool or not (np.issubdtype(img.dtype, np.integer)
                                 or np.issubdtype(img.dtype, np.floating)):
        raise ValueError(f"detect_markers: image dtype must be integer or float; got "
                         f"{img.dtype}.")
    return img


def _radii(radius_px, n: int, shape=None) -> np.ndarray:
    r = np.asarray(radius_px, dtype=np.float64)
    if r.ndim == 0:
        r = np.full(n, float(r))
    if r.shape != (n,):
        raise ValueError(f"detect_markers: radius_px must be a scalar or have shape ({n},); "
                         f"got {r.shape}.")
    if not np.all(np.isfinite(r) & (r > 0)):
        raise ValueError("detect_markers: radius_px must be positive and finite.")
    # windows and kernels grow with the radius (memory and time with its square): a bead
    # wider than a quarter of the image is an error upstream, not something to search for
    if shape is not None and r.size and r.max() > min(shape) / 4.0:
        raise ValueError(f"detect_markers: radius_px {r.max():.4g} is implausible for a "
                         f"{shape[1]} × {shape[0]} image (at most a quarter of the smaller "
                         f"side, {min(shape) / 4.0:g} px).")
    return r


def _gather(img, r0, c0, size: int) -> np.ndarray:
    """`(k, size, size)` patches with top-left corners `(r0, c0)`; indices outside the image
    are clipped (the border pixel is repeated). Interior patches are plain slices."""
    rows, cols = img.shape
    k = r0.shape[0]
    out = np.empty((k, size, size), img.dtype)
    interior = (r0 >= 0) & (c0 >= 0) & (r0 + size <= rows) & (c0 + size <= cols)
    for q in range(k):
        if interior[q]:
            out[q] = img[r0[q]:r0[q] + size, c0[q]:c0[q] + size]
        else:
            rr = np.clip(np.arange(r0[q], r0[q] + size), 0, rows - 1)
            cc = np.clip(np.arange(c0[q], c0[q] + size), 0, cols - 1)
            out[q] = img[rr[:, None], cc[None, :]]
    return out


def _own_pixels(uv: np.ndarray, du: np.ndarray, dv: np.ndarray, reach: float,
                radius: np.ndarray) -> np.ndarray:
    """`(k, P)` bool: the patch pixels (offsets `du, dv` from each bead's `uv`) nearer to that
    bead than to any other bead of `uv` within `reach` px (Voronoi cells), so that the
    centroid of one of two overlapping beads is not pulled onto the other. Candidates closer
    than 0.9 radii are the same blob seen from two windows (a window's border can shift a
    component's centroid) and do not split (split pairs are ≥ 1.2 radii apart)."""
    k = uv.shape[0]
    own = np.ones(du.shape, bool)
    if k < 2:
        return own
    d = np.hypot(uv[:, None, 0] - uv[None, :, 0], uv[:, None, 1] - uv[None, :, 1])
    near = (d > np.maximum(0.9 * radius, 1.0)[:, None]) & (d < reach)
    for q, o in zip(*np.nonzero(near)):
        ox, oy = uv[o, 0] - uv[q, 0], uv[o, 1] - uv[q, 1]
        # nearer to the other bead: (du − ox)² + (dv − oy)² < du² + dv²
        own[q] &= 2.0 * (du[q] * ox + dv[q] * oy) <= ox * ox + oy * oy
    return own


def _refine_centroids(img, sign: float, uv: np.ndarray, radius: np.ndarray, steps: int,
                      median_px: int = 0, tophat_px: int = 0, split: bool = False):
    """Background-subtracted intensity-weighted centroids (eqs. 8–9), all beads at once.

    For each `(u, v)` the weights are the intensities (times `sign`: −1 for dark beads) minus a
    plane fitted to the ring `r + 2 … r + 4` around the bead (the anatomy's local level and
    slope), clipped at zero, over the disc of radius `r + 1`. Iterated `steps` times; a bead
    whose update is not finite or moves by more than `r + 1` keeps its previous value.
    With `tophat_px` > 0 the intensities are those of the top-hat residual (`_tophat`), so
    that the ring sees no bone edge and the plane is a small correction. With `split`, each
    bead uses only the pixels nearer to it than to the other beads of `uv` (`_own_pixels`).
    """
    k = uv.shape[0]
    if k == 0 or steps == 0:
        return uv
    rows, cols = img.shape
    h = int(math.ceil(float(radius.max()) + 4.0))
    off = np.arange(-h, h + 1)
    rin2 = ((radius + 1.0) ** 2)[:, None]
    ring_lo = ((radius + 2.0) ** 2)[:, None]
    ring_hi = ((radius + 4.0) ** 2)[:, None]
    uv = uv.copy()
    for _ in range(steps):
        cu = np.rint(uv[:, 0]).astype(np.int64)
        cv = np.rint(uv[:, 1]).astype(np.int64)
        jj = cu[:, None] + off[None, :]  # (k, P) columns
        ii = cv[:, None] + off[None, :]  # (k, P) rows
        inside = ((jj >= 0) & (jj < cols))[:, None, :] & ((ii >= 0) & (ii < rows))[:, :, None]
        if tophat_px:
            e = 2 * tophat_px
            big = off.size + 2 * e
            patch = _gather(img, cv - h - e, cu - h - e, big).astype(np.float32)
            if sign < 0:
                np.negative(patch, out=patch)
            if median_px:
                patch = np.stack([cv2.medianBlur(q, median_px) for q in patch])
            mos = np.ascontiguousarray(patch.transpose(1, 0, 2).reshape(big, k * big))
            patch = _tophat(mos, tophat_px).reshape(big, k, big).transpose(1, 0, 2)
            patch = patch[:, e:e + off.size, e:e + off.size].astype(np.float64).reshape(k, -1)
        else:
            patch = _gather(img, cv - h, cu - h, off.size).astype(np.float32)
            if median_px:
                patch = np.stack([cv2.medianBlur(q, median_px) for q in patch])
            patch = patch.astype(np.float64).reshape(k, -1)
            if sign < 0:
                np.negative(patch, out=patch)
        du = np.broadcast_to((jj - uv[:, 0:1])[:, None, :], (k, off.size, off.size)).reshape(k, -1)
        dv = np.broadcast_to((ii - uv[:, 1:2])[:, :, None], (k, off.size, off.size)).reshape(k, -1)
        inside = inside.reshape(k, -1)
        if split:
            inside = inside & _own_pixels(uv, du, dv, 2.0 * float(radius.max()) + 8.0, radius)
        d2 = du * du + dv * dv
        ring = ((d2 >= ring_lo) & (d2 <= ring_hi) & inside).astype(np.float64)
        disc = (d2 <= rin2) & inside
        # plane fit over the ring: normal equations of [1, du, dv], solved by Cramer's rule
        rdu, rdv = ring * du, ring * dv
        s0, s1, s2 = ring.sum(1), rdu.sum(1), rdv.sum(1)
        s11, s12, s22 = (rdu * du).sum(1), (rdu * dv).sum(1), (rdv * dv).sum(1)
        b0, b1, b2 = (ring * patch).sum(1), (rdu * patch).sum(1), (rdv * patch).sum(1)
        c00 = s11 * s22 - s12 * s12
        c01 = s12 * s2 - s1 * s22
        c02 = s1 * s12 - s11 * s2
        det = s0 * c00 + s1 * c01 + s2 * c02
        ok = np.abs(det) > 1e-9 * np.maximum(s0, 1.0) ** 3
        with np.errstate(invalid="ignore", divide="ignore"):
            inv = np.where(ok, 1.0 / det, 0.0)
            a0 = (c00 * b0 + c01 * b1 + c02 * b2) * inv
            a1 = (c01 * b0 + (s0 * s22 - s2 * s2) * b1 + (s1 * s2 - s0 * s12) * b2) * inv
            a2 = (c02 * b0 + (s1 * s2 - s0 * s12) * b1 + (s0 * s11 - s1 * s1) * b2) * inv
        bg = a0[:, None] + a1[:, None] * du + a2[:, None] * dv
        w = np.where(disc, np.maximum(patch - bg, 0.0), 0.0)
        sw = w.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            nu = uv[:, 0] + (w * du).sum(axis=1) / sw
            nv = uv[:, 1] + (w * dv).sum(axis=1) / sw
        move = np.hypot(nu - uv[:, 0], nv - uv[:, 1])
        good = ok & (sw > 0) & np.isfinite(move) & (move <= radius + 1.0)
        uv[good, 0], uv[good, 1] = nu[good], nv[good]
    return uv


def _fit_centroids(img, sign: float, uv: np.ndarray, radius: np.ndarray, iters: int = 12,
                   median_px: int = 0, split: bool = True):
    """Bead-profile fits, all beads at once (vectorised Levenberg–Marquardt in NumPy).

    Model over the disc of radius `r + 3` around each start `(u₀, v₀)` (intensities times
    `sign`, so that beads are positive): `a₀ + a₁ x + a₂ y + A exp(−q^β)`, `q = ((x − c_x)² +
    (y − c_y)²) / (2 s²)`, with `x, y` the offsets from the start: a generalised Gaussian whose
    exponent `β ∈ [0.5, 4.5]` lets the spot take the flat-topped shape of a blurred sphere's
    shadow (a plain Gaussian, β = 1, fits 3–4 px beads badly and loses precision). The plane
    takes up the local background including a bone edge's slope; the centre `(c_x, c_y)` is
    the estimate. A
    bead whose fit is not finite, has `A ≤ 0`, a width outside `[0.3, 2 r + 2]` or a centre
    more than `r + 1` from the start keeps its start. With `split`, each bead is fitted on
    the pixels nearer to it than to the other beads of `uv` (`_own_pixels`).
    """
    k = uv.shape[0]
    if k == 0:
        return uv
    rows, cols = img.shape
    h = int(math.ceil(float(radius.max()) + _FIT_MARGIN))
    off = np.arange(-h, h + 1)
    cu = np.rint(uv[:, 0]).astype(np.int64)
    cv = np.rint(uv[:, 1]).astype(np.int64)
    patch = _gather(img, cv - h, cu - h, off.size).astype(np.float32)
    if median_px:
        patch = np.stack([cv2.medianBlur(q, median_px) for q in patch])
    # only the pixels of the largest disc (the square's corners never take part)
    oy, ox = np.meshgrid(off, off, indexing="ij")
    keep = (ox * ox + oy * oy).ravel() <= (h + 0.5) ** 2
    oy, ox = oy.ravel()[keep], ox.ravel()[keep]
    z = sign * patch.reshape(k, -1)[:, keep].astype(np.float64)
    jj = cu[:, None] + ox[None, :]
    ii = cv[:, None] + oy[None, :]
    inside = (jj >= 0) & (jj < cols) & (ii >= 0) & (ii < rows)
    x = jj - uv[:, 0:1]
    y = ii - uv[:, 1:2]
    use = (x * x + y * y <= ((radius + _FIT_MARGIN) ** 2)[:, None]) & inside
    if split:
        use &= _own_pixels(uv, x, y, 2.0 * float(radius.max()) + 8.0, radius)
    w = use.astype(np.float64)
    ring = w * (x * x + y * y >= ((radius + 1.5) ** 2)[:, None])
    with np.errstate(invalid="ignore", divide="ignore"):
        a0 = (ring * z).sum(1) / np.maximum(ring.sum(1), 1.0)
    peak = np.where(w * (x * x + y * y <= ((radius + 0.5) ** 2)[:, None]) > 0, z, -np.inf)
    p = np.zeros((k, 8))
    p[:, 0] = a0
    p[:, 3] = np.maximum(peak.max(1) - a0, 1e-6)
    p[:, 6] = np.log(np.maximum(radius / 1.5, 0.5))
    p[:, 7] = 0.3

    def resid_jac(p):
        s2 = np.exp(2.0 * p[:, 6])[:, None]
        beta = np.exp(p[:, 7:8])
        dx, dy = x - p[:, 4:5], y - p[:, 5:6]
        q = np.maximum(0.5 * (dx * dx + dy * dy) / s2, 1e-12)
        qb = q ** beta
        g = np.exp(-qb)
        ag = p[:, 3:4] * g
        r = w * (p[:, 0:1] + p[:, 1:2] * x + p[:, 2:3] * y + ag - z)
        dq = w * ag * beta * qb / q  # −∂(A g)/∂q, masked
        jac = np.empty((k, 8, x.shape[1]))  # parameter-major: fast batched products
        jac[:, 0] = w
        jac[:, 1] = w * x
        jac[:, 2] = w * y
        jac[:, 3] = w * g
        jac[:, 4] = dq * dx / s2
        jac[:, 5] = dq * dy / s2
        jac[:, 6] = dq * 2.0 * q
        jac[:, 7] = -w * ag * qb * np.log(q) * beta
        return r, jac

    lam = np.full(k, 1e-3)
    r, jac = resid_jac(p)
    cost = (r * r).sum(1)
    eye = np.eye(8)
    for _ in range(iters):
        jtj = jac @ jac.transpose(0, 2, 1)  # batched BLAS (einsum is ~50× slower here)
        g = (jac @ r[:, :, None])[:, :, 0]
        a = jtj + lam[:, None, None] * (np.diagonal(jtj, axis1=1, axis2=2)[:, :, None] * eye
                                        + 1e-12 * eye)
        with np.errstate(all="ignore"):
            try:
                step = np.linalg.solve(a, -g[:, :, None])[:, :, 0]
            except np.linalg.LinAlgError:
                break
        step = np.where(np.isfinite(step), step, 0.0)
        pn = p + step
        pn[:, 6] = np.clip(pn[:, 6], -3.0, 4.0)
        pn[:, 7] = np.clip(pn[:, 7], -0.7, 1.5)
        rn, jn = resid_jac(pn)
        cn = (rn * rn).sum(1)
        better = np.isfinite(cn) & (cn < cost)
        p = np.where(better[:, None], pn, p)
        r = np.where(better[:, None], rn, r)
        jac = np.where(better[:, None, None], jn, jac)
        cost = np.where(better, cn, cost)
        lam = np.where(better, lam * 0.3, lam * 10.0)
        if not np.any(better & (np.hypot(step[:, 4], step[:, 5]) > 1e-3)):
            break  # no centre moved: converged (or stuck) everywhere
    s = np.exp(p[:, 6])
    move = np.hypot(p[:, 4], p[:, 5])
    good = (np.all(np.isfinite(p), axis=1) & (p[:, 3] > 0) & (s >= 0.3)
            & (s <= 2.0 * radius + 2.0) & (move <= radius + 1.0))
    out = uv.copy()
    out[good] += p[good, 4:6]
    return out


_FIT_MARGIN = 3.0
_SPLIT_SEP = 1.2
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


def _window_group(img, sign, centres, radii, params: DetectionParams, s: int, ksize: int):
    """Candidates of `k` windows of side `s` that share one kernel size, in one pass.

    The windows (with a kernel-sized margin of real image context; indices clipped at the image
    border, i.e. replicated) are laid side by side in one mosaic, so the LoG filter and the
    connected-component labelling are one OpenCV call each for all windows. Pixels of a
    window that fall outside the image never become foreground.

    Returns `(owner, u, v, area, mean, reason)`: per candidate the window index, component
    centroid (eqs. 8–9), area and mean intensity (original polarity); per window a reason
    code (0 some candidate, 1 outside, 2 no component, 3 all rejected).
    """
    rows, cols = img.shape
    k = centres.shape[0]
    th = params.tophat_for(float(radii.max()))
    m = ksize // 2 + 2 * th  # context for the LoG and for the top-hat's opening
    half = s // 2
    big = s + 2 * m
    c0 = np.rint(centres[:, 0]).astype(np.int64) - half
    r0 = np.rint(centres[:, 1]).astype(np.int64) - half
    off = np.arange(-m, s + m)
    cc = c0[:, None] + off[None, :]
    rr = r0[:, None] + off[None, :]
    patches = _gather(img, r0 - m, c0 - m, big).astype(np.float32)
    if sign < 0:
        np.negative(patches, out=patches)
    mosaic = np.ascontiguousarray(patches.transpose(1, 0, 2).reshape(big, k * big))
    if params.median_px:
        mosaic = cv2.medianBlur(mosaic, params.median_px)
        patches = np.ascontiguousarray(mosaic.reshape(big, k, big).transpose(1, 0, 2))
    residual = _tophat(mosaic, th)
    resp = _log_filter(residual, ksize, params.log_sigma_px)
    resp = resp.reshape(big, k, big).transpose(1, 0, 2)[:, m:m + s, m:m + s]
    if th:
        # maxima that separate overlapping beads: the residual smoothed at the bead's own
        # scale (the LoG's σ is tuned for larger beads and merges close pairs)
        sharp = cv2.GaussianBlur(residual, (0, 0), max(_SPLIT_BLUR * float(radii.max()), 0.6),
                                 borderType=cv2.BORDER_REPLICATE)
        sharp = sharp.reshape(big, k, big).transpose(1, 0, 2)[:, m:m + s, m:m + s]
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
    flat = labels.ravel()
    vals = np.zeros((s, k, s + 1), np.float32)
    vals[:, :, :s] = win.transpose(1, 0, 2)
    vals = vals.ravel()
    # significance: a component's peak LoG response must stand `min_snr` robust SDs above the
    # window's typical response (pure noise or smooth anatomy otherwise yields "beads")
    peak_resp = np.full(num, -np.inf, np.float32)
    np.maximum.at(peak_resp, flat, rv.ravel())
    # (pixels outside the image count as 0, the zero-sum kernel's response to a flat level)
    rflat = np.where(inside, resp, 0.0).reshape(k, -1)
    med = np.median(rflat, axis=1)
    mad = 1.4826 * np.median(np.abs(rflat - med[:, None]), axis=1)
    floor = med + params.min_snr * np.maximum(mad, 1e-12)
    mins = np.full(num, np.inf, np.float32)
    np.minimum.at(mins, flat, vals)
    wts = (vals - mins[flat]).astype(np.float64)
    # image coordinates of every mosaic pixel
    col_in = np.tile(np.arange(s + 1), k)
    owner_col = np.repeat(np.arange(k), s + 1)
    gu = np.broadcast_to((c0[owner_col] + col_in).astype(np.float64), (s, k * (s + 1))).ravel()
    gv = np.broadcast_to((r0[:, None] + np.arange(s)[None, :]).T[:, owner_col].astype(
        np.float64), (s, k * (s + 1))).ravel()
    sw = np.bincount(flat, wts, num)[1:]
    su = np.bincount(flat, wts * gu, num)[1:]
    sv = np.bincount(flat, wts * gv, num)[1:]
    smean = np.bincount(flat, vals, num)[1:]
    x, y, w, h, area = (stats[1:, q].astype(np.float64) for q in range(5))
    owner = (stats[1:, 0] // (s + 1)).astype(np.int64)
    left = c0[owner] + (x - owner * (s + 1))
    top = r0[owner] + y
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(sw > 0, su / sw, left + 0.5 * (w - 1))
        v = np.where(sw > 0, sv / sw, top + 0.5 * (h - 1))
    blob_r = radii[owner] + 0.5 * params.log_sigma_px
    a_ref = np.pi * blob_r * blob_r
    ext = np.maximum.reduce([u - left, left + w - 1 - u, v - top, top + h - 1 - v])
    keep = ((area >= params.min_area_ratio * a_ref) & (area <= params.max_area_ratio * a_ref)
            & (ext <= blob_r + params.shape_margin_px) & (peak_resp[1:] > floor[owner]))
    has_comp = np.zeros(k, bool)
    has_comp[owner] = True
    has_keep = np.zeros(k, bool)
    has_keep[owner[keep]] = True
    reason[(reason == 0) & ~has_comp] = 2
    reason[(reason == 0) & has_comp & ~has_keep] = 3
    return (owner[keep], u[keep], v[keep], area[keep], sign * smean[keep] / area[keep], reason)


def _candidates(img, sign, centres, radii, params: DetectionParams, window_px=None):
    """Candidates of all windows (grouped by window and kernel size)."""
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
        *cand, why = _window_group(img, sign, centres[sel], radii[sel], params, s,
                                   params.kernel_size_for(r_max))
        reason[sel] = why
        cand[0] = sel[cand[0]]
        parts.append(cand)
    owner, u, v, area, mean = (np.concatenate([p[q] for p in parts]) for q in range(5))
    return owner, np.stack([u, v], axis=1), area, mean, reason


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
    idx = np.nonzero(finite)[0]
    if idx.size:
        owner_a, uv, c_area, c_mean, why = _candidates(img, sign, pred[idx], radii[idx], params,
                                                      window_px)
        reason[idx] = why
        owner_a = idx[owner_a]
        np.add.at(ncand, owner_a, 1)
    else:
        owner_a = np.empty(0, np.int64)
    if owner_a.size:
        if params.centroid == "refined":
            th = np.array([params.tophat_for(r) for r in radii[owner_a]])
            for t in np.unique(th):  # one disc size per call
                sel = th == t
                uv[sel] = _refine_centroids(img, sign, uv[sel], radii[owner_a][sel],
                                            params.refine_steps, params.median_px, int(t),
                                            split=params.method == "tophat")
        dist = np.hypot(uv[:, 0] - pred[owner_a, 0], uv[:, 1] - pred[owner_a, 1])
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
            cent[m] = (u, v)
            area[m], mean[m], score[m] = c_area[k], c_mean[k], sc[k]
            taken.append((u, v, max(radii[m], 1.0)))
    if params.centroid == "fit" and np.any(done):
        # the profile fit for the chosen blobs only (the ranking above used the component
        # centroids; the fit moves a centroid by a fraction of a pixel)
        sel = np.nonzero(done)[0]
        cent[sel] = _fit_centroids(img, sign, cent[sel], radii[sel], median_px=params.median_px,
                                   split=params.method == "tophat")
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
    params = DetectionParams() if params is None else params
    img = _as_image(image)
    radius = float(_radii(radius_px, 1, img.shape)[0])
    sign = -1.0 if params.polarity == "dark" else 1.0
    img_p = img.astype(np.float32)
    if sign < 0:
        np.negative(img_p, out=img_p)
    if params.median_px:
        img_p = cv2.medianBlur(img_p, params.median_px)
    ksize = params.kernel_size_for(radius)
    resp = _log_filter(_tophat(img_p, params.tophat_for(radius)), ksize, params.log_sigma_px)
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
        return np.zeros((0, 2))
    med = float(np.median(sample))
    mad = 1.4826 * float(np.median(np.abs(sample - med)))
    if not mad > 0:
        mad = float(np.std(sample)) or 1.0
    size = 2 * int(math.ceil(max(radius, 1.0))) + 1
    dil = cv2.dilate(resp, np.ones((size, size), np.uint8))
    peaks = (resp >= dil) & (resp > med + min_contrast * mad)
    if inner is not None:
        peaks &= inner
    vv, uu = np.nonzero(peaks)
    if uu.size == 0:
        return np.zeros((0, 2))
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
    win = max(2 * int(math.ceil(2.5 * radius + params.log_sigma_px)) + 1, 9)
    owner, uv, _, _, _ = _candidates(img, sign, pts, np.full(len(pts), radius), params,
                                     window_px=win)
    if owner.size == 0:
        return np.zeros((0, 2))
    # per peak, its candidate nearest the peak; then drop duplicates (strongest peak first)
    d = np.hypot(uv[:, 0] - pts[owner, 0], uv[:, 1] - pts[owner, 1])
    best = {}
    for q in np.lexsort((d, owner)):
        best.setdefault(int(owner[q]), q)
    found: list[tuple[float, float]] = []
    for peak in sorted(best):
        u, v = uv[best[peak]]
        if any((u - a) ** 2 + (v - b) ** 2 < radius * radius for a, b in found):
            continue
        found.append((float(u), float(v)))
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

    return uv
