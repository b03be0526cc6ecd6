"""Image filters and centroid measurement for bead detection: the inverted LoG kernel
(thesis eqs. 5–6), the top-hat background removal, and the centroid refinements (the
intensity-weighted centroid of eqs. 8–9 and the least-squares bead-profile fit on a local
plane). Host-side NumPy/OpenCV; pixels `(u, v)` = (column, row)."""

from __future__ import annotations

import math

import cv2
import numpy as np

_KERNELS: dict = {}  # inverted LoG kernels by (size, sigma)
# the profile fit's disc reaches this many pixels beyond the bead's radius
_FIT_MARGIN = 3.0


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
_LINES: dict = {}

# orientations of the line openings (`_line_opening`): a band of width w fits a line of
# length L tilted δ from it while δ ≤ asin(w / L); 8 steps of 22.5° cover bands from 3 px up
# at L = 15 (δ ≤ 11.25°)
_LINE_ANGLES = 8


def _line_kernels(length: int) -> list:
    """Digital line segments of `length` px (odd) through the centre of a `length²` kernel,
    one per orientation (0°, 22.5°, …)."""
    ks = _LINES.get(length)
    if ks is None:
        half = length // 2
        t = np.arange(-half, half + 1, dtype=np.float64)
        ks = []
        for q in range(_LINE_ANGLES):
            a = math.pi * q / _LINE_ANGLES
            k = np.zeros((length, length), np.uint8)
            k[np.rint(half + t * math.sin(a)).astype(int),
              np.rint(half + t * math.cos(a)).astype(int)] = 1
            ks.append(k)
        _LINES[length] = ks
    return ks


def _line_opening(img: np.ndarray, length: int) -> np.ndarray:
    """Supremum over orientations of the grey openings of `img` (float32) by line segments of
    `length` px: what a segment that long fits under in some direction — a band, a bone edge's
    ridge, a wire — stays, a bead narrower than `length` in every direction is removed.
    `img − _line_opening(img, L)` keeps the beads and drops the bands they sit on. Reach
    `length` px (callers keep that margin of real context)."""
    out = np.full_like(img, -np.inf)
    for k in _line_kernels(length):
        np.maximum(out, cv2.morphologyEx(img, cv2.MORPH_OPEN, k,
                                         borderType=cv2.BORDER_REPLICATE), out=out)
    return out


def _tophat(img: np.ndarray, radius: int) -> np.ndarray:
    """`img` (float32, beads bright) minus its grey opening by a disc of `radius` px: what
    is narrower than the disc (beads) stays, the background (edges, ramps: anything the disc
    fits under) becomes ~0. An opening's reach is `2·radius` px: callers keep that margin of
    real context around what they use."""
    if radius <= 0:
        return img
    opened = cv2.morphologyEx(img, cv2.MORPH_OPEN, _disc(radius),
                              borderType=cv2.BORDER_REPLICATE)
    return img - opened


def _disc(radius: int) -> np.ndarray:
    """OpenCV's elliptical structuring element of `radius` px (cached)."""
    se = _DISCS.get(radius)
    if se is None:
        se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        _DISCS[radius] = se
    return se


# unsigned integer images whose median and opening run on the integers (`_bright_tophat`)
_INT_TOP = {np.dtype(np.uint8): 255, np.dtype(np.uint16): 65535}


def _bright_tophat(img: np.ndarray, sign: float, median_px: int, radius: int):
    """`img` (2D, any dtype) with the beads made bright (`sign` −1: dark beads), median-filtered
    when `median_px`, as float32, and its top-hat residual (`_tophat`; the same array when
    `radius` is 0): `(bright, residual)`.

    For uint8 and uint16 images the median and the opening run on the integers, with dark
    beads made bright as `max − x` (2–3.5× faster than on float32 in OpenCV). That is exactly
    the float result: the median and the opening commute with `x → c − x` up to the constant,
    which the residual cancels and `bright` subtracts again, and integers below 2²⁴ are exact
    in float32."""
    top = _INT_TOP.get(img.dtype)
    if top is not None and (not median_px or img.dtype == np.uint8 or median_px in (3, 5)):
        y = img if sign > 0 else (top - img).astype(img.dtype, copy=False)
        if median_px:
            y = cv2.medianBlur(np.ascontiguousarray(y), median_px)
        bright = y.astype(np.float32)
        if sign < 0:
            bright -= np.float32(top)
        if radius <= 0:
            return bright, bright
        opened = cv2.morphologyEx(y, cv2.MORPH_OPEN, _disc(radius),
                                  borderType=cv2.BORDER_REPLICATE)
        return bright, (y - opened).astype(np.float32)
    bright = img.astype(np.float32)
    if sign < 0:
        np.negative(bright, out=bright)
    if median_px:
        bright = cv2.medianBlur(bright, median_px)
    return bright, _tophat(bright, radius)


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


def _gather(img, r0, c0, size: int, out=None) -> np.ndarray:
    """`(k, size, size)` patches with top-left corners `(r0, c0)`; indices outside the image
    are clipped (the border pixel is repeated). Interior patches are plain slices. `out`: a
    `(k, size, size)` array (or view) of `img`'s dtype to fill."""
    rows, cols = img.shape
    k = r0.shape[0]
    if out is None:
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
    # (a start is up to 0.71 px from its rounded centre: the largest disc reaches this far)
    keep = (ox * ox + oy * oy).ravel() <= (float(radius.max()) + _FIT_MARGIN + 0.75) ** 2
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

    wx, wy, wz = w * x, w * y, w * z

    def resid_jac(p):
        s2 = np.exp(2.0 * p[:, 6])[:, None]
        beta = np.exp(p[:, 7:8])
        dx, dy = x - p[:, 4:5], y - p[:, 5:6]
        q = np.maximum(0.5 * (dx * dx + dy * dy) / s2, 1e-12)
        lq = np.log(q)
        qb = np.exp(beta * lq)  # q ** β (exp and log: ~2x faster than the power)
        g = np.exp(-qb)
        wg = w * g
        r = p[:, 0:1] * w + p[:, 1:2] * wx + p[:, 2:3] * wy + p[:, 3:4] * wg - wz
        wab = wg * (p[:, 3:4] * beta) * qb  # w A β q^β g
        dq = wab / q  # −∂(A g)/∂q, masked
        dqs = dq / s2
        jac = np.empty((k, 8, x.shape[1]))  # parameter-major: fast batched products
        jac[:, 0] = w
        jac[:, 1] = wx
        jac[:, 2] = wy
        jac[:, 3] = wg
        jac[:, 4] = dqs * dx
        jac[:, 5] = dqs * dy
        jac[:, 6] = 2.0 * wab
        jac[:, 7] = -wab * lq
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


