"""Image-intensifier distortion correction from a radiograph of a regular bead grid.

The grid (beads at known positions in a plane, mm — typically a plate fixed to the
intensifier's input face) is imaged; an ideal pinhole would show it as a homography `H` of its
plane coordinates. The recorded bead centroids are modelled as
`distort(H(grid_mm))` with an [`IntensifierDistortion`][diffpose.geometry.IntensifierDistortion]
(pincushion + S-distortion, optionally decentering), and `H` and the distortion are fitted
together by Levenberg–Marquardt (optimistix). The homography absorbs everything a pinhole
explains (scale, rotation, shift, grid tilt), so the fitted model is only the distortion.

Host-side: takes and returns NumPy; `undistort_image` uses `cv2.remap` with maps computed once
per model and image size and cached.

Pixels: `(u, v)` = (column, row), the centre of the top-left pixel at (0, 0).
"""

from __future__ import annotations

from collections import OrderedDict

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from scipy.spatial import cKDTree  # pyright: ignore[reportAttributeAccessIssue]

from ..estimate import outlier_flags
from ..geometry import IntensifierDistortion
from ._linear import apply_homography, homography


# --- grid-index assignment ---------------------------------------------------------------------
def assign_grid_indices(centroids_px, *, start=None, tolerance: float = 0.35) -> np.ndarray:
    """Lattice indices `(n, 2)` of bead centroids `(n, 2)` of a regular square grid.

    A nearest-neighbour lattice walk from the bead nearest the centroid of all beads (or the
    bead index `start`): its neighbours define the two lattice steps (`a` nearest to +u, `b`
    to +v), and the walk proceeds breadth-first, predicting each neighbour one step away and
    accepting the nearest centroid within `tolerance` × step length, updating the local steps
    from the accepted beads so that it follows a distorted grid. Index `(i, j)` means `i` steps
    along `a` and `j` along `b` from the start bead (so indices may be negative). Unreached beads
    (isolated, or too displaced) get `(-2**31, -2**31)`; test with `assigned = idx[:, 0] >
    -2**31`.

    Preconditions: the distortion changes the local grid step by much less than `tolerance`
    between neighbours, and the start bead has neighbours along both grid directions.
    """
    pts = np.asarray(centroids_px, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 5:
        raise ValueError(f"assign_grid_indices: centroids_px must be (n, 2) with n >= 5; got "
                         f"{pts.shape}.")
    if not np.all(np.isfinite(pts)):
        raise ValueError("assign_grid_indices: centroids_px contains NaN or inf; drop the beads "
                         "not found first.")
    tree = cKDTree(pts)
    dist, _ = tree.query(pts, k=2)
    step = float(np.median(dist[:, 1]))
    if not step > 0:
        raise ValueError("assign_grid_indices: centroids coincide (duplicated beads).")
    if start is None:
        start = int(np.argmin(np.sum((pts - pts.mean(axis=0)) ** 2, axis=1)))
    near = [j for j in tree.query_ball_point(pts[start], 1.5 * step) if j != start]
    if len(near) < 2:
        raise ValueError("assign_grid_indices: the start bead has fewer than two neighbours.")
    vecs = pts[near] - pts[start]
    a = vecs[np.argmax(vecs[:, 0] / np.linalg.norm(vecs, axis=1))]
    perp = np.abs(vecs @ a) / (np.linalg.norm(vecs, axis=1) * np.linalg.norm(a)) < 0.5
    if not np.any(perp):
        raise ValueError("assign_grid_indices: no second lattice direction at the start bead.")
    cand = vecs[perp]
    b = cand[np.argmax(cand[:, 1] / np.linalg.norm(cand, axis=1))]
    unset = -(2**31)
    idx = np.full((len(pts), 2), unset, np.int64)
    idx[start] = (0, 0)
    queue = [(start, a, b)]
    while queue:
        k, ak, bk = queue.pop(0)
        for d_idx, step_vec, other, along_a in (((1, 0), ak, bk, True), ((-1, 0), -ak, bk, True),
                                                ((0, 1), bk, ak, False),
                                                ((0, -1), -bk, ak, False)):
            pred = pts[k] + step_vec
            dd, j = tree.query(pred)
            if dd > tolerance * np.linalg.norm(step_vec) or idx[j, 0] != unset:
                continue
            idx[j] = idx[k] + np.array(d_idx)
            actual = pts[j] - pts[k]
            sgn = 1.0 if (d_idx[0] + d_idx[1]) > 0 else -1.0
            new = sgn * actual
            queue.append((j, new, other) if along_a else (j, other, new))
    return idx


# --- fit -----------------------------------------------------------------------------------------
class IntensifierFit(eqx.Module):
    """An intensifier distortion fitted to a bead-grid radiograph, with its residual report.

    - `model`: the fitted `IntensifierDistortion` (ideal → recorded pixels).
    - `homography (3,3)`: grid plane (mm) → ideal pixels.
    - `grid_mm (n,2)`: the grid coordinates used (given, or `indices × spacing`).
    - `residuals_px (n,2)`: `undistort(centroid) − H(grid)`, the **residual distortion** in the
      corrected image (NaN for beads not used in the fit because unseen).
    - `uncorrected_residuals_px (n,2)`: `centroid − H₀(grid)` for the best homography alone
      (the distortion before correction).
    - `rms_px`, `max_px`: RMS and maximum residual distance after correction over the used beads;
      `uncorrected_rms_px`, `uncorrected_max_px`: the same before correction.
    - `used (n,)`, `outliers (n,)`, `outlier_threshold_px`: beads in the final fit; beads whose
      residual distance exceeds `max(5 σ_rob, 3 σ̂)` (misdetections, wrong grid index).
    - `sigma_px`: `sqrt(Σr²/(2n − p))`; `covariance (p,p)` `σ̂²(JᵀJ)⁻¹` over `parameter_names`
      (the model's, then `h0…h7` of the homography); `converged`.
    """

    model: IntensifierDistortion
    homography: np.ndarray
    grid_mm: np.ndarray
    residuals_px: np.ndarray
    uncorrected_residuals_px: np.ndarray
    rms_px: float
    max_px: float
    uncorrected_rms_px: float
    uncorrected_max_px: float
    used: np.ndarray
    outliers: np.ndarray
    outlier_threshold_px: float
    sigma_px: float
    covariance: np.ndarray
    parameter_names: tuple[str, ...] = eqx.field(static=True)
    converged: bool = eqx.field(static=True)

    @property
    def standard_errors(self) -> dict[str, float]:
        return dict(zip(self.parameter_names, np.sqrt(np.diag(self.covariance)), strict=True))

    def report(self) -> str:
        m = self.model
        se = self.standard_errors
        lines = [
            "diffpose image-intensifier distortion (pixels (u, v), top-left pixel centre at "
            "(0, 0); radius normalised by "
            f"{float(m.radius_px):.6g} px)",
            f"  beads used        {int(self.used.sum())} of {len(self.used)}; solver "
            f"{'converged' if self.converged else 'NOT CONVERGED'}",
            f"  before correction RMS {self.uncorrected_rms_px:.4g} px, max "
            f"{self.uncorrected_max_px:.4g} px (best homography)",
            f"  after correction  RMS {self.rms_px:.4g} px, max {self.max_px:.4g} px "
            f"(sigma {self.sigma_px:.4g} px per axis)",
        ]
        vec = np.asarray(m.to_vector(), np.float64)
        for name, v in zip(m.parameter_names, vec, strict=True):
            tag = f"+/- {se[name]:.2g}" if name in se else "(fixed)"
            lines.append(f"  {name:<18}{v:.6g} {tag}")
        out = np.flatnonzero(self.outliers)
        if out.size:
            d = np.sqrt(np.sum(self.residuals_px**2, axis=1))
            lines.append(f"  outliers          {out.size} above {self.outlier_threshold_px:.3g} "
                         "px: " + ", ".join(f"bead {i} ({d[i]:.3g} px)" for i in out[:20]))
        else:
            lines.append(f"  outliers          none above {self.outlier_threshold_px:.3g} px")
        return "\n".join(lines)


def _h_from_vec(h):
    return jnp.concatenate([h, jnp.ones(1, h.dtype)]).reshape(3, 3)


def _apply_h(h, xy):
    p = xy @ h[:, :2].T + h[:, 2]
    return p[:, :2] / p[:, 2:3]


def _residuals(y, args):
    model0, grid, px, w, h_norm, scale, base, free = args
    y = base + free * (y * scale)
    nm = model0.to_vector().shape[0]
    model = model0.with_vector(y[:nm])
    h = _h_from_vec(y[nm:])
    ideal = _apply_h(h, grid) * h_norm[0] + h_norm[1]
    return ((model.distort(ideal) - px) * w[:, None]).reshape(-1)


@eqx.filter_jit
def _fit(model0, y0, free, grid, px, w, h_norm, max_steps):
    """LM on the parameters where `free` is 1 (the others held at `y0`); returns the full
    vector, the residuals and the full Jacobian at the solution."""
    ones, zeros = jnp.ones_like(y0), jnp.zeros_like(y0)
    jac = jax.jacfwd(_residuals)(zeros, (model0, grid, px, w, h_norm, ones, y0, free))
    norms = jnp.sqrt(jnp.sum(jac**2, axis=0))
    scale = jnp.where(norms > 0, 1.0 / norms, 1.0)
    solver = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12,
                                     linear_solver=lx.Normal(lx.Cholesky()))
    sol = optx.least_squares(_residuals, solver, zeros,
                             args=(model0, grid, px, w, h_norm, scale, y0, free),
                             max_steps=max_steps, throw=False)
    y = y0 + free * sol.value * scale
    full = (model0, grid, px, w, h_norm, ones, y, ones)
    res = _residuals(zeros, full)
    jac = jax.jacfwd(_residuals)(zeros, full)
    return y, res, jac, sol.result == optx.RESULTS.successful


def _grid(centroids, grid_mm, spacing_mm, indices):
    if grid_mm is not None:
        if spacing_mm is not None or indices is not None:
            raise ValueError("fit_intensifier_distortion: pass grid_mm, or spacing_mm (with or "
                             "without indices), not both.")
        g = np.asarray(grid_mm, np.float64)
        if g.shape != centroids.shape:
            raise ValueError(f"fit_intensifier_distortion: grid_mm must be (n, 2) like "
                             f"centroids_px {centroids.shape}; got {g.shape}.")
        if not np.all(np.isfinite(g)):
            raise ValueError("fit_intensifier_distortion: grid_mm contains NaN or inf.")
        return g, np.ones(len(g), bool)
    if spacing_mm is None:
        raise ValueError("fit_intensifier_distortion: pass grid_mm (n, 2), or spacing_mm and "
                         "optionally indices (n, 2) (else they are assigned automatically).")
    s = np.broadcast_to(np.asarray(spacing_mm, np.float64), (2,))
    if not (np.all(np.isfinite(s)) and np.all(s > 0)):
        raise ValueError(f"fit_intensifier_distortion: spacing_mm must be positive; got "
                         f"{spacing_mm!r}.")
    if indices is None:
        seen = np.all(np.isfinite(centroids), axis=1)
        idx = np.full((len(centroids), 2), -(2**31), np.int64)
        idx[seen] = assign_grid_indices(centroids[seen])
    else:
        idx = np.asarray(indices)
        if idx.shape != centroids.shape or not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"fit_intensifier_distortion: indices must be (n, 2) integers like "
                             f"centroids_px {centroids.shape}; got {idx.shape} {idx.dtype}.")
    ok = idx[:, 0] > -(2**31)
    return np.where(ok[:, None], idx, 0) * s, ok


def fit_intensifier_distortion(centroids_px, grid_mm=None, *, spacing_mm=None, indices=None,
                               mask=None, radial_terms: int = 2, s_terms: int = 2,
                               tangential: bool = False, centre_px=None, radius_px=None,
                               fix_centre: bool = False, reject_outliers: bool = True,
                               max_steps: int = 200
                               ) -> IntensifierFit:
    """Fit an [`IntensifierDistortion`][diffpose.geometry.IntensifierDistortion] to a grid image.

    - `centroids_px (n,2)`: detected bead centres, pixels (NaN = not found: the circular field
      edge, a bead hidden by a marker).
    - The grid positions: `grid_mm (n,2)` in the grid's plane, or `spacing_mm` (scalar or
      `(su, sv)`) with integer lattice `indices (n,2)`, or `spacing_mm` alone, in which case
      [`assign_grid_indices`][diffpose.calibrate.assign_grid_indices] assigns them by a lattice
      walk from the central bead.
    - `mask (n,)`: optional, False = do not use.
    - Model structure: `radial_terms` (k1 r², k2 r⁴, …), `s_terms` (S-distortion θ = s1 r +
      s2 r² + …), `tangential` (decentering p1, p2; strongly correlated with a grid tilt, so off
      by default). `centre_px` starts the distortion centre (default: the centroid of the
      beads); `radius_px` normalises the radius (default: the largest distance of a bead from
      that centre). `fix_centre`: hold the centre at `centre_px` (its covariance rows are then
      left out).
    - `reject_outliers`: refit once without the beads flagged as outliers (misdetections).

    Needs at least `(p + 8)/2 + 1` beads (p model parameters, 8 of the homography), not all on
    one line. Returns an [`IntensifierFit`][diffpose.calibrate.IntensifierFit]; its `report()`
    gives the residual distortion (RMS and max after correction) next to the distortion before.
    """
    px = np.asarray(centroids_px, np.float64)
    if px.ndim != 2 or px.shape[1] != 2:
        raise ValueError(f"fit_intensifier_distortion: centroids_px must be (n, 2) pixels; got "
                         f"{px.shape}.")
    grid, ok = _grid(px, grid_mm, spacing_mm, indices)
    seen = np.all(np.isfinite(px), axis=1) & ok
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != (len(px),) or m.dtype != np.bool_:
            raise ValueError(f"fit_intensifier_distortion: mask must be ({len(px)},) booleans.")
        seen &= m
    model0 = IntensifierDistortion.identity(
        np.zeros(2), 1.0, radial_terms, s_terms, tangential)
    num_params = model0.to_vector().shape[0] + 8 - (2 if fix_centre else 0)
    if 2 * seen.sum() <= num_params:
        raise ValueError(f"fit_intensifier_distortion: {int(seen.sum())} usable beads give "
                         f"{2 * int(seen.sum())} residuals for {num_params} parameters; more "
                         "beads are needed.")
    c = np.mean(px[seen], axis=0) if centre_px is None else np.asarray(centre_px, np.float64)
    r = float(np.max(np.linalg.norm(px[seen] - c, axis=1))) if radius_px is None else \
        float(radius_px)
    if not (np.all(np.isfinite(c)) and c.shape == (2,) and np.isfinite(r) and r > 0):
        raise ValueError("fit_intensifier_distortion: centre_px must be (u, v) and radius_px "
                         "positive.")
    model0 = IntensifierDistortion.identity(c, r, radial_terms, s_terms, tangential)
    # Homography start from the central beads, where the distortion is smallest; it is
    # expressed in pixels relative to the centre and divided by the radius (conditioning).
    central = seen & (np.linalg.norm(px - c, axis=1) <= 0.5 * r)
    if central.sum() < 8:
        central = seen
    h0, cond = homography(grid[central], (px[central] - c) / r)
    if cond < 1e-10 or not np.all(np.isfinite(h0)):
        raise ValueError("fit_intensifier_distortion: the beads are collinear; they do not "
                         "determine the grid's image.")
    h_norm = (jnp.asarray(r), jnp.asarray(c))
    used = seen.copy()
    for _pass in range(2 if reject_outliers else 1):
        y0 = jnp.concatenate([model0.to_vector(), jnp.asarray(h0.ravel()[:8])])
        nm = model0.to_vector().shape[0]
        data = (jnp.asarray(grid), jnp.asarray(np.where(seen[:, None], px, 0.0)),
                jnp.asarray(used, jnp.float64), h_norm)
        # With zero distortion the centre has no effect (a zero Jacobian column) and, freed at
        # once, wanders off along a near-degenerate valley: fit the coefficients about the
        # starting centre first, then free it.
        free = np.ones(nm + 8)
        free[:2] = 0.0
        y0, *_ = _fit(model0, y0, jnp.asarray(free), *data, max_steps)
        if not fix_centre:
            free[:2] = 1.0
        y, res, jac, conv = _fit(model0, y0, jnp.asarray(free), *data, max_steps)
        y, res, jac = np.asarray(y), np.asarray(res), np.asarray(jac)
        if fix_centre:
            jac = jac[:, 2:]
        model = model0.with_vector(jnp.asarray(y[:nm]))
        hn = np.append(y[nm:], 1.0).reshape(3, 3)
        h = np.array([[r, 0, c[0]], [0, r, c[1]], [0, 0, 1.0]]) @ hn
        ideal = apply_homography(h, grid)
        und = np.asarray(model.undistort(jnp.asarray(np.where(seen[:, None], px, ideal))))
        resid = np.where(seen[:, None], und - ideal, np.nan)
        dof = 2 * int(used.sum()) - num_params
        sigma = float(np.sqrt(np.sum(res**2) / dof))
        dist = np.sqrt(np.sum(resid**2, axis=1))
        outliers, threshold = outlier_flags(dist, resid[used], sigma)
        if not reject_outliers or _pass == 1 or not np.any(outliers & used):
            break
        used = used & ~outliers
        h0 = hn
        model0 = model
    jtj = jac.T @ jac
    d = np.sqrt(np.diag(jtj))
    d = np.where(d > 0, d, 1.0)
    cov = sigma**2 * np.linalg.pinv(jtj / np.outer(d, d)) / np.outer(d, d)
    hb, _ = homography(grid[used], px[used])
    before = np.where(seen[:, None], px - apply_homography(hb, grid), np.nan)
    bd = np.sqrt(np.sum(before**2, axis=1))
    ad = dist[used]
    names = tuple(model.parameter_names)[2 if fix_centre else 0:] + \
        tuple(f"h{i}" for i in range(8))
    return IntensifierFit(model=model, homography=h, grid_mm=grid, residuals_px=resid,
                          uncorrected_residuals_px=before,
                          rms_px=float(np.sqrt(np.mean(ad**2))), max_px=float(np.max(ad)),
                          uncorrected_rms_px=float(np.sqrt(np.mean(bd[used] ** 2))),
                          uncorrected_max_px=float(np.max(bd[used])), used=used,
                          outliers=outliers, outlier_threshold_px=float(threshold),
                          sigma_px=sigma, covariance=cov, parameter_names=names,
                          converged=bool(conv))


# --- points and images ---------------------------------------------------------------------------
@eqx.filter_jit
def _undistort(model, px):
    return model.undistort(px)


def undistort_points(model: IntensifierDistortion, pixels) -> np.ndarray:
    """Recorded pixels `(…,2)` → ideal (distortion-free) pixels, NumPy float64.

    NaN in, NaN out; NaN also where the model has no inverse (far outside the fitted field).
    """
    if not isinstance(model, IntensifierDistortion):
        raise TypeError("undistort_points: model must be an IntensifierDistortion (for a "
                        "BrownConrady camera use its undistort_pixels with the intrinsics).")
    px = np.asarray(pixels, np.float64)
    if px.shape[-1:] != (2,):
        raise ValueError(f"undistort_points: pixels must be (..., 2); got {px.shape}.")
    ok = np.all(np.isfinite(px), axis=-1)
    out = np.asarray(_undistort(model, jnp.asarray(np.where(ok[..., None], px, 0.0))))
    return np.where(ok[..., None], out, np.nan)


_MAPS: OrderedDict = OrderedDict()
_MAPS_SIZE = 8


def _key(model, shape):
    return (np.asarray(model.to_vector(), np.float64).tobytes(), float(model.radius_px),
            model.k.shape[0], model.s.shape[0], model.p.shape[0], tuple(shape))


@eqx.filter_jit
def _distort_grid(model, rows: int, cols: int):
    v, u = jnp.meshgrid(jnp.arange(rows, dtype=jnp.float64), jnp.arange(cols, dtype=jnp.float64),
                        indexing="ij")
    return model.distort(jnp.stack([u, v], axis=-1))


def undistortion_maps(model: IntensifierDistortion, shape):
    """`cv2.remap` maps `(map1, map2)` (fixed-point, `CV_16SC2`) that undistort an image.

    Output pixel `(u, v)` (ideal) samples the recorded image at `model.distort((u, v))`.
    Cached per model values and image shape (the last 8), so repeated frames cost only the
    `remap`.
    """
    rows, cols = (int(s) for s in shape[:2])
    key = _key(model, (rows, cols))
    if key in _MAPS:
        _MAPS.move_to_end(key)
        return _MAPS[key]
    src = np.asarray(_distort_grid(model, rows, cols), np.float32)
    maps = cv2.convertMaps(np.ascontiguousarray(src[..., 0]), np.ascontiguousarray(src[..., 1]),
                           cv2.CV_16SC2)
    _MAPS[key] = maps
    if len(_MAPS) > _MAPS_SIZE:
        _MAPS.popitem(last=False)
    return maps


def undistort_image(model: IntensifierDistortion, image, *, interpolation=cv2.INTER_LINEAR,
                    border_value=0) -> np.ndarray:
    """The distortion-free image (same shape and dtype), by `cv2.remap` with cached maps.

    Pixels whose source lies outside the recorded image get `border_value`.
    """
    if not isinstance(model, IntensifierDistortion):
        raise TypeError("undistort_image: model must be an IntensifierDistortion (use "
                        "cv2.undistort for a BrownConrady camera).")
    img = np.asarray(image)
    if img.ndim not in (2, 3) or img.size == 0:
        raise ValueError(f"undistort_image: image must be (rows, cols) or (rows, cols, "
                         f"channels); got {img.shape}.")
    m1, m2 = undistortion_maps(model, img.shape[:2])
    return cv2.remap(img, m1, m2, interpolation, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=border_value)


def fit_intensifier_from_image(image, spacing_mm, radius_px: float, *, polarity: str = "dark",
                               field_mask=None, detection=None, **fit_kwargs) -> IntensifierFit:
    """Fit the intensifier distortion from a radiograph of a regular bead grid.

    The beads are found by full-frame detection (`diffpose.images.detect_blobs`, the thesis'
    LoG with windowed measurement), indexed by the lattice walk of `assign_grid_indices`, and
    passed to `fit_intensifier_distortion` (`fit_kwargs`: model structure, centre, outliers).

    Arguments:
        image: `(H, W)` grid radiograph.
        spacing_mm: the grid pitch, mm (scalar or `(su, sv)`).
        radius_px: the beads' projected radius, pixels.
        polarity: "dark" (raw intensifier video, default) or "bright".
        field_mask: optional `(H, W)` bool, True inside the circular field (keeps its edge
            from being taken for beads).
        detection: `DetectionParams` overriding `polarity`.
    """
    from ..images import DetectionParams, detect_blobs

    params = DetectionParams(polarity=polarity) if detection is None else detection
    blobs = detect_blobs(image, radius_px, params=params, mask=field_mask, max_blobs=5000)
    if len(blobs) < 9:
        raise ValueError(f"fit_intensifier_from_image: only {len(blobs)} beads found in the "
                         f"image; check radius_px ({radius_px}) and the polarity "
                         f"('{params.polarity}').")
    idx = assign_grid_indices(blobs)
    ok = idx[:, 0] > -(2**31)
    return fit_intensifier_distortion(blobs[ok], spacing_mm=spacing_mm, indices=idx[ok],
                                      **fit_kwargs)
