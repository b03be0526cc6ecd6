"""The result of `refine_calibration` (`MultiViewCalibration`): the refined intrinsics and
distortion, the per-view poses, their covariances and the report."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..geometry import BrownConrady, IntensifierDistortion, Pose, XrayGeometry


class MultiViewCalibration(eqx.Module):
    """The result of [`refine_calibration`][diffpose.calibrate.refine_calibration].

    Views are indexed `0…V-1` and points `0…N-1` within a view (ragged views are padded; padded
    points are neither visible nor used).

    - `geometry`: the refined `XrayGeometry` (extrinsics held, see the module notes; for an
      optical camera the source is the camera centre and `sid_mm = fu du`).
    - `distortion`: the fitted distortion model (same class and structure as the start), or None.
    - `poses`: batched `Pose (V,)`, world-from-target of each view (target units, mm).
    - `initial_geometry`, `initial_distortion`: the starting point (Zhang's closed form or the
      given geometry).
    - `residuals_px (V, N, 2)`: predicted minus observed (distorted) pixels; NaN where unseen.
    - `visible`, `used`, `outliers (V, N)`: seen; entered the final fit; residual distance above
      `outlier_threshold_px = max(5 σ_rob, 3 σ̂)` with `σ_rob = 1.4826 MAD` of the residual
      components (a duplicated or swapped marker shows up here).
    - `rms_px`: RMS residual distance over the used points; `sigma_px`: `σ̂ = sqrt(Σr² / (2N −
      p))`, the centroid noise per image axis implied, with `p` all optimised parameters
      (intrinsics, distortion and `6V` pose parameters).
    - `covariance (P, P)`: `σ̂² (JᵀJ)⁻¹` restricted to the intrinsic and distortion parameters
      `parameter_names` (marginal over the poses; rows and columns of fixed parameters are 0;
      with `aspect` fixed, `focal_v_px` moves with `focal_u_px`).
    - `pose_covariance (V, 6, 6)`: marginal covariance of each view's pose increment
      `(δω world-frame rotation vector, δt)`, as `Pose.retract`.
    - `converged`, `num_steps`, `in_front` (every seen point in front of the source).
    """

    geometry: XrayGeometry
    distortion: BrownConrady | IntensifierDistortion | None
    poses: Pose
    initial_geometry: XrayGeometry
    initial_distortion: BrownConrady | IntensifierDistortion | None
    residuals_px: jnp.ndarray
    visible: jnp.ndarray
    used: jnp.ndarray
    outliers: jnp.ndarray
    outlier_threshold_px: jnp.ndarray
    rms_px: jnp.ndarray
    sigma_px: jnp.ndarray
    covariance: jnp.ndarray
    pose_covariance: jnp.ndarray
    converged: jnp.ndarray
    num_steps: jnp.ndarray
    in_front: jnp.ndarray
    parameter_names: tuple[str, ...] = eqx.field(static=True)
    optimised: tuple[bool, ...] = eqx.field(static=True)
    aspect_fixed: bool = eqx.field(static=True, default=False)
    pixel_spacing_known: bool = eqx.field(static=True, default=True)

    @property
    def num_views(self) -> int:
        return int(self.residuals_px.shape[0])

    @property
    def values(self) -> dict[str, float]:
        """Fitted intrinsic and distortion parameters by name."""
        g = self.geometry
        vals = list(np.asarray(g.focal_length_px(), np.float64)) + \
            list(np.asarray(g.principal_point_px, np.float64))
        if self.distortion is not None:
            vals += list(np.asarray(self.distortion.to_vector(), np.float64))
        return dict(zip(self.parameter_names, (float(v) for v in vals), strict=True))

    @property
    def standard_errors(self) -> dict[str, float]:
        """One standard error per parameter name (0 for fixed ones)."""
        se = np.sqrt(np.clip(np.diag(np.asarray(self.covariance, np.float64)), 0, None))
        return dict(zip(self.parameter_names, (float(v) for v in se), strict=True))

    @property
    def residual_distance_px(self) -> jnp.ndarray:
        return jnp.sqrt(jnp.sum(self.residuals_px**2, axis=-1))

    def per_view_rms_px(self) -> np.ndarray:
        """RMS residual distance of each view's used points `(V,)`."""
        d2 = np.sum(np.asarray(self.residuals_px, np.float64) ** 2, axis=-1)
        u = np.asarray(self.used)
        return np.sqrt(np.sum(np.where(u, d2, 0.0), axis=1) / np.maximum(u.sum(axis=1), 1))

    def in_target_frame(self, view: int) -> tuple[XrayGeometry, Pose]:
        """The geometry and all poses re-expressed with view `view`'s target as the world frame.

        E.g. a cage imaged in several views: `geometry, poses = cal.in_target_frame(0)` gives the
        X-ray geometry in the cage frame of view 0 (where `poses[0]` is the identity), ready for
        `solve_pose` with bodies measured in that frame. Projections are unchanged.
        """
        k = int(view)
        if not 0 <= k < self.num_views:
            raise ValueError(f"in_target_frame: view must be in 0..{self.num_views - 1}; got "
                             f"{view!r}.")
        inv = self.poses[k].inverse()
        r = np.asarray(inv.rotation_matrix(), np.float64)
        g = self.geometry
        moved = XrayGeometry(np.asarray(inv.apply(g.source_mm)),
                             np.asarray(inv.apply(g.detector_origin_mm)),
                             r @ np.asarray(g.detector_u), r @ np.asarray(g.detector_v),
                             np.asarray(g.pixel_spacing_mm), g.shape)
        batch = Pose(jnp.broadcast_to(inv.quaternion_wxyz, (self.num_views, 4)),
                     jnp.broadcast_to(inv.translation_mm, (self.num_views, 3)))
        return moved, batch.compose(self.poses)

    def camera_matrix(self) -> np.ndarray:
        """OpenCV's `K (3,3)`: `[[fu, 0, u0], [0, fv, v0], [0, 0, 1]]`, pixels."""
        v = self.values
        return np.array([[v["focal_u_px"], 0.0, v["principal_point_u_px"]],
                         [0.0, v["focal_v_px"], v["principal_point_v_px"]], [0.0, 0.0, 1.0]])

    def report(self) -> str:
        """A readable summary: parameters ± one standard error, RMS, per-view RMS, outliers."""
        vals, se = self.values, self.standard_errors
        used = np.asarray(self.used)
        p = sum(self.optimised) - (1 if self.aspect_fixed and self.optimised[0] else 0) + \
            6 * self.num_views
        lines = [
            ("diffpose multi-view calibration (pixels (u, v), top-left pixel centre at (0, 0); "
             "distortion: " + ("none" if self.distortion is None else
                               f"{type(self.distortion).__name__}, "
                               f"{self.distortion.coordinates} coordinates") + ")"),
            f"  views             {self.num_views}, {int(used.sum())} points used of "
            f"{int(np.asarray(self.visible).sum())} seen",
            (f"  solver            {'converged' if bool(self.converged) else 'NOT CONVERGED'} "
             f"in {int(self.num_steps)} Levenberg-Marquardt steps"),
            (f"  RMS residual      {float(self.rms_px):.4g} px  (sigma = "
             f"{float(self.sigma_px):.4g} px per axis, {2 * int(used.sum()) - p} degrees of "
             "freedom)"),
        ]
        for name, opt in zip(self.parameter_names, self.optimised, strict=True):
            tag = f"+/- {se[name]:.3g}" if opt else "(fixed)"
            if name == "focal_v_px" and self.aspect_fixed and opt:
                tag += " (aspect fixed)"
            lines.append(f"  {name:<18}{vals[name]:.6g} {tag}")
        g = self.geometry
        lines.append(f"  SID               {float(g.sid_mm):.6g} mm with pixel spacing "
                     f"({', '.join(f'{x:.6g}' for x in np.asarray(g.pixel_spacing_mm))}) mm"
                     + ("" if self.pixel_spacing_known else " (nominal: du as given, so SID is "
                        "fu in units of du)"))
        pv = self.per_view_rms_px()
        lines.append("  per-view RMS px   " + ", ".join(f"{x:.3g}" for x in pv))
        out = np.argwhere(np.asarray(self.outliers))
        dist = np.asarray(self.residual_distance_px, np.float64)
        thr = float(self.outlier_threshold_px)
        if len(out):
            items = ", ".join(f"view {i} point {j} ({dist[i, j]:.3g} px"
                              f"{'' if used[i, j] else ', rejected'})" for i, j in out[:20])
            more = f" and {len(out) - 20} more" if len(out) > 20 else ""
            lines.append(f"  outliers          {len(out)} above {thr:.3g} px: {items}{more} "
                         "(duplicated or swapped markers?)")
        else:
            lines.append(f"  outliers          none above {thr:.3g} px")
        return "\n".join(lines)


# --- inputs --------------------------------------------------------------------------------------
