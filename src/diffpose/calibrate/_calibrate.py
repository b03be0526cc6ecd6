"""`calibrate_cage`: single-view geometry from one radiograph of a two-plane cage (§1.3.4)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..estimate import outlier_flags
from ..geometry import XrayGeometry
from ._cage import OFF_PLANE_TOLERANCE, CalibrationCage, plane_frame
from ._linear import (
    apply_homography,
    decompose_projection,
    focus_from_lines,
    geometry_from_parts,
    homography,
)
from ._result import Calibration
from ._single_view import FREE_OPTIONS, parameter_names, refine


def _pixels(x, k: int, name: str) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be an array of pixel coordinates ({k}, 2); got "
                        f"{type(x).__name__}.") from None
    if a.shape != (k, 2):
        raise ValueError(f"{name} must have shape ({k}, 2): one (u, v) per cage bead, in the "
                         f"cage's order (NaN for beads not seen); got {a.shape}.")
    return a


def _mask(mask, k: int, name: str) -> np.ndarray:
    if mask is None:
        return np.ones(k, bool)
    m = np.asarray(mask)
    if m.shape != (k,):
        raise ValueError(f"{name} must have shape ({k},); got {m.shape}.")
    if not (m.dtype == np.bool_ or np.issubdtype(m.dtype, np.integer)):
        raise TypeError(f"{name} must be boolean (True = seen); got dtype {m.dtype}.")
    return m.astype(bool)


def _spacing(pixel_spacing_mm):
    if pixel_spacing_mm is None:
        return np.ones(2), False
    try:
        s = np.broadcast_to(np.asarray(pixel_spacing_mm, np.float64), (2,)).copy()
    except (TypeError, ValueError):
        raise ValueError(f"pixel_spacing_mm must be a positive number or (du, dv) mm; got "
                         f"{pixel_spacing_mm!r}.") from None
    if not (np.all(np.isfinite(s)) and np.all(s > 0)):
        raise ValueError(f"pixel_spacing_mm must be positive and finite; got {pixel_spacing_mm!r}.")
    return s, True


def _free(free) -> bool:
    names = (free,) if isinstance(free, str) else tuple(free)
    for f in names:
        if f not in FREE_OPTIONS:
            raise ValueError(
                f"free: unknown parameter {f!r}; the options are {FREE_OPTIONS} ('aspect' frees "
                "the pixel spacing dv with du held fixed: a single view cannot separate the SID "
                "from an overall pixel-spacing scale).")
    return "aspect" in names


def initial_geometry(cage: CalibrationCage, fid_px, fid_vis, ctl_px, ctl_vis, spacing,
                     free_aspect: bool, shape) -> XrayGeometry:
    """Closed-form steps (a)–(c) of `calibrate_cage` on the seen markers (NumPy, float64)."""
    centroid, axes, sv = plane_frame(np.asarray(cage.fiducial_mm, np.float64))
    radius = sv[0] / np.sqrt(cage.num_fiducial)
    fid = np.asarray(cage.fiducial_mm, np.float64)[fid_vis]
    ctl = np.asarray(cage.control_mm, np.float64)[ctl_vis]
    plane_xy = (fid - centroid) @ axes[:2].T
    h, cond = homography(plane_xy, fid_px[fid_vis])
    if cond < 1e-8 or not np.all(np.isfinite(h)):
        raise ValueError("calibrate_cage: the seen fiducial beads do not determine the homography "
                         "(three of four on one line, or all on one line); mark more fiducial "
                         "beads as seen.")
    # (b) control beads mapped through the image-to-plane homography onto the fiducial plane:
    # each bead and its image on the plane lie on one projection line through the focus.
    on_plane = apply_homography(np.linalg.inv(h), ctl_px[ctl_vis])
    mapped = centroid + on_plane @ axes[:2]
    off = np.abs((ctl - centroid) @ axes[2]) > OFF_PLANE_TOLERANCE * radius
    focus, fcond = focus_from_lines(ctl[off], mapped[off])
    if fcond < 1e-12 or not np.all(np.isfinite(focus)):
        raise ValueError("calibrate_cage: the lines through the control beads are parallel and "
                         "do not locate the focal spot.")
    # (c) plane-to-image homography of a pinhole at `focus`: H ~ M [e1 e2 (O - focus)], M = K R.
    basis = np.column_stack([axes[0], axes[1], centroid - focus])
    if abs(np.linalg.det(basis)) < 1e-9 * np.linalg.norm(centroid - focus):
        raise ValueError("calibrate_cage: the focal spot found lies in the fiducial plane; the "
                         "marker pixels are inconsistent with the cage.")
    m = h @ np.linalg.inv(basis)
    p = np.column_stack([m, -m @ focus])
    source, frame, fu, fv, _skew, u0, v0 = decompose_projection(p, centroid)
    if free_aspect:
        sid = fu * spacing[0]
        spacing = np.array([spacing[0], sid / fv])
    else:
        sid = float(np.sqrt(fu * spacing[0] * fv * spacing[1]))
    return geometry_from_parts(source, frame, sid, (u0, v0), spacing, shape)


def calibrate_cage(cage: CalibrationCage, fiducial_px, control_px, *, pixel_spacing_mm=None,
                   shape=None, fiducial_mask=None, control_mask=None, free=(),
                   reject_outliers: bool = False, solver=None, max_steps: int = 256
                   ) -> Calibration:
    """Single-view X-ray geometry from one radiograph of a two-plane calibration cage.

    Thesis §1.3.4, then a maximum-likelihood refinement:

    a. **Homography of the fiducial plate** (the thesis' DLT): the 2D projective map between
       the fiducial plane's own coordinates and the image, by Hartley-normalised DLT on the
       seen fiducial beads.
    b. **Focus**: each seen control bead's pixel is mapped through the inverse homography onto
       the fiducial plane; the bead and that point lie on one projection line. The focal spot is
       the point with the least summed squared distance to these lines (a 3×3 linear solve).
    c. **Detector pose**: a pinhole at the focus maps the plane point `O + a e1 + b e2` to the
       image by `H ~ M [e1 e2 O−focus]`, so `M = K R` follows from `H` and the focus without
       further fitting, and an RQ decomposition gives the detector axes (rows of `R`, with the
       handedness the image has: a mirrored read-out is kept), the principal point and the
       focal lengths `D/du`, `D/dv`; their geometric mean with the given spacing is the SID.
       This uses exactly the thesis' two steps; the free 11-parameter DLT of all beads would
       fit a skew that a flat detector does not have.
    d. **Refinement** of all parameters by optimistix Levenberg–Marquardt on the reprojection
       error of every seen bead (one jitted solve, Jacobi-scaled): `source (3)`, detector
       rotation increment about the focal spot (world-frame rotation vector, 3), principal point
       `(u0, v0)` (2) and SID (1); with `free=("aspect",)` also `dv` (du held fixed). These
       9 (10) parameters are exactly those a zero-skew pinhole identifies from one view: SID
       and an overall pixel-spacing scale are not separable, so the spacing is never fully
       free. With isotropic Gaussian centroid noise this is the maximum-likelihood estimate.

    Inputs (marker order = the cage's):

    - `fiducial_px (n,2)`, `control_px (m,2)`: measured bead centres, pixels `(u, v)` =
      (column, row) with the centre of the top-left pixel at (0, 0). NaN (or inf) = not seen.
    - `fiducial_mask (n,)`, `control_mask (m,)`: optional booleans, False = not seen.
    - `pixel_spacing_mm`: `(du, dv)` or a scalar, mm. `None`: unknown; a virtual detector with
      1 mm square pixels is used, projections (and so poses) are unaffected, but `sid_mm` is
      then the focal length in pixels. The report says so.
    - `shape (rows, cols)`: the image size; `None`: the smallest image holding every seen bead
      (reported as inferred).
    - `reject_outliers`: refit once without the markers flagged as outliers (they stay flagged
      and their residuals are reported against the refit).
    - `solver`, `max_steps`: an optimistix least-squares solver (default
      `LevenbergMarquardt(rtol=atol=1e-12)` in float64).

    Preconditions (ValueError otherwise): at least 4 seen fiducial beads, not collinear, and
    at least 2 seen control beads off the fiducial plane; more residuals (2 per seen bead) than
    parameters. Returns a [`Calibration`][diffpose.calibrate.Calibration]; `covariance` is
    `σ̂² (JᵀJ)⁻¹` with `σ̂` from the residuals (`2N - p` degrees of freedom).
    """
    if not isinstance(cage, CalibrationCage):
        raise TypeError(f"cage must be a diffpose.CalibrationCage; got {type(cage).__name__}.")
    n, m = cage.num_fiducial, cage.num_control
    fid_px = _pixels(fiducial_px, n, "fiducial_px")
    ctl_px = _pixels(control_px, m, "control_px")
    fid_vis = _mask(fiducial_mask, n, "fiducial_mask") & np.all(np.isfinite(fid_px), axis=1)
    ctl_vis = _mask(control_mask, m, "control_mask") & np.all(np.isfinite(ctl_px), axis=1)
    spacing, spacing_known = _spacing(pixel_spacing_mm)
    free_aspect = _free(free)
    names = parameter_names(free_aspect)

    if fid_vis.sum() < 4:
        raise ValueError(f"calibrate_cage: at least 4 fiducial beads must be seen (the plate's "
                         f"homography has 8 parameters); {int(fid_vis.sum())} of {n} are.")
    centroid, axes, sv = plane_frame(np.asarray(cage.fiducial_mm, np.float64))
    radius = sv[0] / np.sqrt(n)
    off = np.abs((np.asarray(cage.control_mm) - centroid) @ axes[2]) > OFF_PLANE_TOLERANCE * radius
    if (ctl_vis & off).sum() < 2:
        raise ValueError(f"calibrate_cage: at least 2 control beads off the fiducial plane must be "
                         f"seen to locate the focal spot (depth); {int((ctl_vis & off).sum())} "
                         "are.")
    n_seen = int(fid_vis.sum() + ctl_vis.sum())
    if 2 * n_seen <= len(names):
        raise ValueError(f"calibrate_cage: {n_seen} seen beads give {2 * n_seen} residuals, not "
                         f"more than the {len(names)} parameters; mark more beads as seen.")

    seen_px = np.concatenate([fid_px[fid_vis], ctl_px[ctl_vis]])
    shape_inferred = shape is None
    if shape_inferred:
        if np.any(seen_px < -0.5):
            raise ValueError("calibrate_cage: some seen beads have negative pixel coordinates, "
                             "so the image size cannot be inferred; pass shape=(rows, cols).")
        shape = (int(np.ceil(seen_px[:, 1].max() + 0.5)), int(np.ceil(seen_px[:, 0].max() + 0.5)))
    try:
        rows, cols = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise TypeError(f"shape must be (rows, cols) integers; got {shape!r}.") from None

    init = initial_geometry(cage, fid_px, fid_vis, ctl_px, ctl_vis, spacing, free_aspect,
                            (rows, cols))

    points = np.asarray(cage.points_mm, np.float64)
    visible = np.concatenate([fid_vis, ctl_vis])
    pixels = np.where(visible[:, None], np.concatenate([fid_px, ctl_px]), 0.0)
    used = visible.copy()
    start = init
    rounds = 2 if reject_outliers else 1
    for k in range(rounds):
        fit = refine(start, points, pixels, used.astype(np.float64), free_aspect=free_aspect,
                     solver=solver, max_steps=max_steps)
        comps = np.where(visible[:, None], fit.predicted_px - pixels, np.nan)
        dist = np.sqrt(np.sum(comps**2, axis=1))
        dof = 2 * int(used.sum()) - len(names)
        cost = float(np.sum(comps[used] ** 2))
        sigma = np.sqrt(cost / dof)
        outliers, threshold = outlier_flags(dist, comps[used], sigma)
        if k + 1 < rounds and outliers.any():
            used = visible & ~outliers
            start = fit.geometry
            if 2 * int(used.sum()) <= len(names):
                raise ValueError("calibrate_cage: too few beads are left after rejecting "
                                 "outliers; check the bead order.")
        else:
            break
    if not fit.in_front:
        raise ValueError("calibrate_cage: the refined geometry puts cage beads on or behind the "
                         "source; the bead pixels do not match the cage (check the order).")

    jac = fit.jacobian.reshape(-1, 2, len(names))[used].reshape(-1, len(names))
    jtj = jac.T @ jac
    try:
        cov = sigma**2 * np.linalg.inv(jtj)
    except np.linalg.LinAlgError:
        cov = np.full_like(jtj, np.nan)
    dtype = jnp.result_type(float)
    return Calibration(
        geometry=fit.geometry,
        initial_geometry=init,
        residuals_px=jnp.asarray(comps, dtype),
        visible=jnp.asarray(visible),
        used=jnp.asarray(used),
        outliers=jnp.asarray(outliers),
        outlier_threshold_px=jnp.asarray(threshold, dtype),
        rms_px=jnp.asarray(np.sqrt(np.mean(np.sum(comps[used] ** 2, axis=1))), dtype),
        sigma_px=jnp.asarray(sigma, dtype),
        covariance=jnp.asarray(cov, dtype),
        converged=jnp.asarray(fit.converged),
        num_steps=jnp.asarray(fit.num_steps),
        fiducial_normal=jnp.asarray(axes[2], dtype),
        parameter_names=names,
        num_fiducial=n,
        pixel_spacing_known=spacing_known,
        shape_inferred=shape_inferred,
    )
