"""`Calibration`: the result of a cage calibration, with its uncertainty and a readable report."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..geometry import XrayGeometry
from ._single_view import ASPECT_NAME as ASPECT


class Calibration(eqx.Module):
    """A calibrated single-view geometry and how well the cage supports it.

    Marker order everywhere is the cage's: its `n` fiducial beads, then its `m` control beads.

    - `geometry`: the refined `XrayGeometry` (world = cage frame, mm).
    - `initial_geometry`: the closed-form start (homography, focus, decomposition) before
      refinement.
    - `residuals_px (n+m, 2)`: projected minus measured pixels; NaN for unseen markers.
    - `visible (n+m,)`: the marker was seen (mask True and finite pixels).
    - `used (n+m,)`: the marker entered the final fit (visible and not rejected).
    - `outliers (n+m,)`: the residual distance exceeds `outlier_threshold_px`.
    - `outlier_threshold_px`: `max(5 σ_rob, 3 σ̂, 1e-6 px)` with `σ_rob = 1.4826 MAD` of the
      residual components of the used markers (a robust noise level: with Gaussian noise, a
      good marker exceeds `5 σ` with probability 4e-6) and `σ̂ = sigma_px`.
    - `rms_px`: RMS residual distance over the used markers.
    - `sigma_px`: `σ̂ = sqrt(Σ r² / (2N - p))` over the used markers: the centroid noise level
      per image axis the residuals imply.
    - `covariance (p, p)`: `σ̂² (JᵀJ)⁻¹` over `parameter_names` (see
      [`calibrate_cage`][diffpose.calibrate.calibrate_cage]), in the tangent at the estimate.
    - `converged`, `num_steps`: the Levenberg–Marquardt solve met its tolerances, in that many
      steps.
    - `fiducial_normal (3,)`: the fiducial plate's unit normal (for the report's detector tilt).
    - `pixel_spacing_known`: False when no spacing was given and the geometry uses a virtual
      detector with 1 mm pixels (`sid_mm` is then the focal length in pixels).
    - `shape_inferred`: True when no image shape was given and the smallest one that holds every
      seen marker was used.
    """

    geometry: XrayGeometry
    initial_geometry: XrayGeometry
    residuals_px: jnp.ndarray
    visible: jnp.ndarray
    used: jnp.ndarray
    outliers: jnp.ndarray
    outlier_threshold_px: jnp.ndarray
    rms_px: jnp.ndarray
    sigma_px: jnp.ndarray
    covariance: jnp.ndarray
    converged: jnp.ndarray
    num_steps: jnp.ndarray
    fiducial_normal: jnp.ndarray
    parameter_names: tuple[str, ...] = eqx.field(static=True)
    num_fiducial: int = eqx.field(static=True)
    pixel_spacing_known: bool = eqx.field(static=True, default=True)
    shape_inferred: bool = eqx.field(static=True, default=False)

    @property
    def num_markers(self) -> int:
        return int(self.residuals_px.shape[0])

    @property
    def fiducial_residuals_px(self) -> jnp.ndarray:
        return self.residuals_px[: self.num_fiducial]

    @property
    def control_residuals_px(self) -> jnp.ndarray:
        return self.residuals_px[self.num_fiducial:]

    @property
    def residual_distance_px(self) -> jnp.ndarray:
        """Per-marker residual distance `(n+m,)`, pixels; NaN for unseen markers."""
        return jnp.sqrt(jnp.sum(self.residuals_px**2, axis=-1))

    @property
    def standard_errors(self) -> jnp.ndarray:
        """Square roots of the covariance diagonal, in `parameter_names` order."""
        return jnp.sqrt(jnp.diag(self.covariance))

    def marker_label(self, index: int) -> str:
        """`"fiducial 12"` or `"control 3"` (0-based within each plate)."""
        i = int(index)
        return f"fiducial {i}" if i < self.num_fiducial else f"control {i - self.num_fiducial}"

    def detector_tilt_rad(self) -> float:
        """Angle between the detector normal and the fiducial plate's normal, radians."""
        n = np.asarray(self.geometry.detector_normal, np.float64)
        f = np.asarray(self.fiducial_normal, np.float64)
        return float(np.arccos(np.clip(abs(n @ f), 0.0, 1.0)))

    def report(self) -> str:
        """A readable summary: SID, principal point, source, detector tilt, RMS, outliers.

        Lengths in mm, pixels as `(u, v)` with the top-left pixel centre at (0, 0); the tilt is
        shown in degrees. `±` values are one standard error from `covariance`.
        """
        g = self.geometry
        se = dict(zip(self.parameter_names, np.asarray(self.standard_errors, np.float64),
                      strict=True))
        pp = np.asarray(g.principal_point_px, np.float64)
        src = np.asarray(g.source_mm, np.float64)
        n_f = int(np.sum(np.asarray(self.used)[: self.num_fiducial]))
        n_c = int(np.sum(np.asarray(self.used)[self.num_fiducial:]))
        dof = 2 * (n_f + n_c) - len(self.parameter_names)
        rows, cols = g.shape
        inferred = ", size inferred from the markers" if self.shape_inferred else ""
        lines = [
            ("diffpose cage calibration (single view; world frame = cage frame; mm, pixels "
             "(u, v) with the top-left pixel centre at (0, 0))"),
            (f"  markers used      {n_f} fiducial + {n_c} control of "
             f"{self.num_fiducial} + {self.num_markers - self.num_fiducial}"),
            (f"  solver            {'converged' if bool(self.converged) else 'NOT CONVERGED'} "
             f"in {int(self.num_steps)} Levenberg-Marquardt steps"),
            (f"  RMS residual      {float(self.rms_px):.4g} px  (sigma = "
             f"{float(self.sigma_px):.4g} px per axis, {dof} degrees of freedom)"),
            f"  SID               {float(g.sid_mm):.4f} +/- {se['sid_mm']:.2g} mm",
            (f"  principal point   ({pp[0]:.3f}, {pp[1]:.3f}) +/- "
             f"({se['principal_point_u_px']:.2g}, {se['principal_point_v_px']:.2g}) px "
             f"(image {cols} x {rows} px{inferred})"),
            (f"  source            ({src[0]:.4f}, {src[1]:.4f}, {src[2]:.4f}) +/- "
             f"({se['source_x_mm']:.2g}, {se['source_y_mm']:.2g}, {se['source_z_mm']:.2g}) mm"),
            (f"  detector normal   ({', '.join(f'{x:.5f}' for x in np.asarray(g.detector_normal))})"
             f"; tilt from the fiducial plate {np.degrees(self.detector_tilt_rad()):.3f} deg"),
            (f"  detector u, v     ({', '.join(f'{x:.5f}' for x in np.asarray(g.detector_u))}), "
             f"({', '.join(f'{x:.5f}' for x in np.asarray(g.detector_v))})"),
        ]
        spacing = np.asarray(g.pixel_spacing_mm, np.float64)
        if not self.pixel_spacing_known:
            lines.append("  pixel spacing     not given: virtual detector with 1 mm pixels, so "
                         "sid_mm is the focal length in pixels and the detector position is "
                         "nominal (projections are unaffected)")
        elif ASPECT in self.parameter_names:
            lines.append(f"  pixel spacing     ({spacing[0]:.6g} fixed, {spacing[1]:.6g} +/- "
                         f"{se[ASPECT]:.2g}) mm")
        else:
            lines.append(f"  pixel spacing     ({spacing[0]:.6g}, {spacing[1]:.6g}) mm (fixed)")
        out = np.flatnonzero(np.asarray(self.outliers))
        dist = np.asarray(self.residual_distance_px, np.float64)
        if out.size:
            items = ", ".join(f"{self.marker_label(int(i))} ({dist[i]:.3g} px"
                              f"{'' if bool(self.used[i]) else ', rejected'})" for i in out)
            lines.append(f"  outliers          {out.size} above "
                         f"{float(self.outlier_threshold_px):.3g} px: {items}")
        else:
            lines.append(f"  outliers          none above "
                         f"{float(self.outlier_threshold_px):.3g} px")
        unseen = int(np.sum(~np.asarray(self.visible)))
        if unseen:
            lines.append(f"  unseen markers    {unseen}")
        return "\n".join(lines)

