"""The result of `refine_jointly` (`JointFit`): the refined geometry and poses with their
posterior covariances, what was used, and the report."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..estimate import (
    PoseFit,
    chi2_quantile,
)
from ..geometry import XrayGeometry


class JointFit(eqx.Module):
    """Result of [`refine_jointly`][diffpose.calibrate.refine_jointly].

    - `geometry`: the refined `XrayGeometry`; `initial_geometry`: the one given.
    - `poses`: a `PoseFit` (batch `(T,)`) of the refined poses: `rms_px`, `residuals_px`,
      statuses (`OK`, `HIGH_RESIDUAL` by the χ² test at `sigma_px`, or the per-frame status of
      a frame that was left out, with NaN pose) and `covariance (T, 6, 6)`: each frame's
      marginal covariance under the joint posterior (so it includes the geometry's
      uncertainty), in `PoseFit`'s `(rotvec, translation_mm)` tangent at the estimate.
    - `parameter_names (p,)`: the freed parameters (`_single_view.py` names and units).
    - `covariance (p, p)`: their posterior covariance, tangent at the refined geometry.
    - `prior_covariance (p, p)`: the prior's, restricted to them (`None` without a prior).
    - `change (p,)`: refined minus initial parameters (chart of `initial_geometry`).
    - `prior_offset (p,)`: refined minus the prior mean (chart of the prior's geometry).
    - `sigma_px`: the centroid noise level used; `residual_sigma_px`: the one the refined
      residuals imply (`√(Σ r² / (2N - 6T_used - p))`).
    - `data_chi2`, `prior_chi2`: the two terms of the cost at the solution (σ units).
    - `converged`, `num_steps`, `num_frames_used`.
    """

    geometry: XrayGeometry
    initial_geometry: XrayGeometry
    poses: PoseFit
    covariance: jnp.ndarray
    prior_covariance: jnp.ndarray | None
    change: jnp.ndarray
    prior_offset: jnp.ndarray | None
    sigma_px: jnp.ndarray
    residual_sigma_px: jnp.ndarray
    data_chi2: jnp.ndarray
    prior_chi2: jnp.ndarray
    converged: jnp.ndarray
    num_steps: jnp.ndarray
    num_frames_used: int = eqx.field(static=True)
    parameter_names: tuple[str, ...] = eqx.field(static=True)

    @property
    def standard_errors(self) -> jnp.ndarray:
        """Posterior standard deviations `(p,)`, in `parameter_names` order."""
        return jnp.sqrt(jnp.diag(self.covariance))

    @property
    def prior_standard_errors(self) -> jnp.ndarray | None:
        return None if self.prior_covariance is None else jnp.sqrt(jnp.diag(
            self.prior_covariance))

    def prior_conflict(self) -> tuple[float, int] | None:
        """Prior–data conflict: `(statistic, dof)`, or `None` without a prior.

        Under the model (the truth drawn from the prior), the offset `d` of the estimate from
        the prior mean has covariance `Σ_prior - Σ_post`; the statistic is
        `dᵀ (Σ_prior - Σ_post)⁺ d` over the directions in which the data removed at least 1%
        of the prior variance (the gauge directions, which the data cannot move, drop out),
        and is χ² with that many degrees of freedom. Large values mean that the data contradict
        the prior: a calibration error the prior rules out, which the fit then absorbs
        elsewhere (e.g. in the SID).
        """
        if self.prior_covariance is None or self.prior_offset is None:
            return None
        prior = np.asarray(self.prior_covariance, np.float64)
        low_inv = np.linalg.inv(np.linalg.cholesky(prior))
        post = low_inv @ np.asarray(self.covariance, np.float64) @ low_inv.T
        shares, vecs = np.linalg.eigh(np.eye(len(prior)) - 0.5 * (post + post.T))
        keep = shares > 0.01
        z = vecs[:, keep].T @ (low_inv @ np.asarray(self.prior_offset, np.float64))
        return float(np.sum(z**2 / shares[keep])), int(keep.sum())

    @property
    def prior_consistent(self) -> bool | None:
        """`prior_conflict()` is below the χ² quantile at 1 - 1e-3 (or the data inform no
        direction). `None` without a prior."""
        conflict = self.prior_conflict()
        if conflict is None:
            return None
        stat, dof = conflict
        return dof == 0 or stat <= float(chi2_quantile(jnp.asarray(float(dof)), z=3.090232))

    @property
    def posterior_finite(self) -> bool:
        """The posterior covariance exists (finite and positive on its diagonal)."""
        c = np.asarray(self.covariance)
        return bool(np.all(np.isfinite(c)) and np.all(np.diag(c) > 0))

    def data_share(self) -> np.ndarray | None:
        """`1 - var_post / var_prior` per parameter: the share of the prior variance the data
        removed (0: identified by the prior alone; near 1: by the data)."""
        if self.prior_covariance is None:
            return None
        return 1.0 - np.diag(np.asarray(self.covariance)) / np.diag(np.asarray(
            self.prior_covariance))

    def report(self) -> str:
        """A readable summary: frames, solver, noise, and per parameter its change, prior and
        posterior standard deviations (rotations shown in degrees, lengths mm, pixels px)."""
        g = self.geometry
        total = int(self.poses.status.shape[0])
        lines = [
            ("diffpose joint pose + geometry refinement (single view; world = calibration frame; "
             "mm, pixels (u, v) with the top-left pixel centre at (0, 0); rotations in deg)"),
            (f"  frames            {self.num_frames_used} of {total} used "
             f"({total - self.num_frames_used} left out: too few markers or failed per-frame)"),
            (f"  solver            {'converged' if bool(self.converged) else 'NOT CONVERGED'} "
             f"in {int(self.num_steps)} steps"),
            (f"  noise             sigma = {float(self.sigma_px):.4g} px used; the refined "
             f"residuals imply {float(self.residual_sigma_px):.4g} px"),
            (f"  cost              data chi2 {float(self.data_chi2):.6g}, prior chi2 "
             f"{float(self.prior_chi2):.4g}"),
            (f"  SID               {float(g.sid_mm):.4f} mm (was "
             f"{float(self.initial_geometry.sid_mm):.4f})"),
            (f"  principal point   {_vec(g.principal_point_px, 3)} px (was "
             f"{_vec(self.initial_geometry.principal_point_px, 3)})"),
            f"  source            {_vec(g.source_mm, 4)} mm",
            f"  detector normal   {_vec(g.detector_normal, 6)}",
            "  parameter               change   from prior   prior SD   posterior SD   data share",
        ]
        se = np.asarray(self.standard_errors, np.float64)
        pse = self.prior_standard_errors
        share = self.data_share()
        for k, name in enumerate(self.parameter_names):
            f = np.degrees(1.0) if name.startswith("rotation") else 1.0
            label = name.replace("_rad", "_deg")
            off = "" if self.prior_offset is None else f"{float(self.prior_offset[k]) * f:+.4g}"
            p_sd = "" if pse is None else f"{float(pse[k]) * f:.3g}"
            sh = "" if share is None else f"{share[k]:.2f}"
            lines.append(f"  {label:<22} {float(self.change[k]) * f:+9.4g} {off:>12} "
                         f"{p_sd:>10} {se[k] * f:>14.3g} {sh:>12}")
        gauge = [n for n in self.parameter_names if n.startswith(("source", "rotation"))]
        if gauge:
            lines.append("  note              source and rotation are fixed by the prior alone (up "
                         "to its correlations): a rigid motion of the camera and all poses leaves "
                         "every image unchanged")
        conflict = self.prior_conflict()
        if conflict is not None:
            stat, dof = conflict
            verdict = "consistent" if self.prior_consistent else "CONFLICT"
            lines.append(f"  prior vs data     {verdict}: {stat:.3g} for {dof} data-informed "
                         "direction(s) (chi2 test at 1e-3)")
        if self.prior_consistent is False:
            lines.append("  WARNING           the data contradict the prior: the calibration error "
                         "may lie outside its covariance (e.g. a detector tilt without its "
                         "principal-point correlation), and the fit absorbs it elsewhere")
        if not self.posterior_finite:
            lines.append("  WARNING           the posterior covariance is not finite: some freed "
                         "parameter is not identified; give it a prior or hold it fixed")
        return "\n".join(lines)


def _vec(x, digits: int) -> str:
    return "(" + ", ".join(f"{v:.{digits}f}" for v in np.asarray(x, np.float64)) + ")"
