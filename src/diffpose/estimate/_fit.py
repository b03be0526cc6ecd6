"""`PoseFit`: the result of the pose solvers, with per-frame statuses and covariances."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..geometry import Pose, XrayGeometry
from ._status import Status, status_messages

DETECTOR_DOF_NAMES = ("rot_u", "rot_v", "rot_out", "t_u", "t_v", "t_out")


class PoseFit(eqx.Module):
    """Poses of one body over a batch of frames (or one frame), with their quality.

    Fields (leading axes = the frame batch, none for `solve_pose`):

    - `pose`: world-from-body `Pose`. Frames with `TOO_FEW_MARKERS` or `DEGENERATE_MARKERS`
      have no pose: NaN, never a fabricated value.
    - `status (…,)` int: a [`Status`][diffpose.Status] code; `messages()` reads them.
    - `converged (…,)` bool: the least-squares solver met its tolerances.
    - `rms_px (…,)`: RMS reprojection distance over the visible markers, pixels.
    - `cost (…,)`: sum of squared reprojection residuals, px².
    - `num_visible (…,)`, `num_steps (…,)`.
    - `covariance (…,6,6)`: over `(rotvec, translation_mm)` increments as in `Pose.retract`
      (a world-frame rotation vector about the body origin, radians, then the translation,
      mm): `σ² (JᵀJ)⁻¹` with `σ = sigma_px`.
    - `sigma_px ()`: the centroid noise level used: the one given, or the one estimated from
      the residuals of all good frames of the call (`Σ cost / Σ (2 n_visible - 6)`).
    - `residuals_px (…,n,2)`: projected minus measured; NaN for markers not visible.
    - `alternative`, `alternative_cost`: the best pose from the other initial hypothesis (the
      mirror solution); compare with `pose` where the status is `AMBIGUOUS`.
    - `smoothing (6,)`: for `solve_smoothed`, the motion prior's acceleration noise densities
      used (detector axes); `None` for per-frame solves.
    - `nonlinearity (…,)`: set by [`check_linearisation`][diffpose.estimate._information.
      check_linearisation] (else `None`): the largest relative departure of the cost at the
      covariance's ±2σ principal points from the quadratic prediction.
    """

    pose: Pose
    status: jnp.ndarray
    converged: jnp.ndarray
    rms_px: jnp.ndarray
    cost: jnp.ndarray
    num_visible: jnp.ndarray
    num_steps: jnp.ndarray
    covariance: jnp.ndarray
    sigma_px: jnp.ndarray
    residuals_px: jnp.ndarray
    alternative: Pose
    alternative_cost: jnp.ndarray
    smoothing: jnp.ndarray | None = None
    nonlinearity: jnp.ndarray | None = None

    @property
    def ok(self) -> jnp.ndarray:
        """Frames whose status is `OK`."""
        return self.status == Status.OK

    def messages(self) -> np.ndarray:
        """The readable status message of every frame."""
        return status_messages(self.status)

    def summary(self) -> str:
        """A line per status code that occurs, with its count."""
        codes = np.asarray(self.status).ravel()
        lines = [f"{codes.size} frame(s); noise level sigma = {float(self.sigma_px):.4g} px"]
        for s in Status:
            k = int(np.sum(codes == s))
            if k:
                lines.append(f"  {s.name:<20} {k:>7}  {s.message}")
        return "\n".join(lines)

    def __getitem__(self, index) -> "PoseFit":
        leaves = {name: getattr(self, name) for name in self.__dataclass_fields__}
        out = {}
        for name, value in leaves.items():
            keep = name in ("sigma_px", "smoothing")
            out[name] = value if keep or value is None else value[index]
        return PoseFit(**out)

    def covariance_detector(self, geometry: XrayGeometry) -> jnp.ndarray:
        """`covariance` with both blocks expressed on the detector axes.

        Order: rotation about (u, v, out-of-plane), then translation along (in-plane u,
        in-plane v, out-of-plane), where out-of-plane is the detector normal.
        """
        return to_detector_frame(self.covariance, geometry)

    def std_detector(self, geometry: XrayGeometry) -> dict[str, np.ndarray]:
        """Per-DOF standard deviations on the detector axes (rad and mm), keyed by
        `rot_u, rot_v, rot_out, t_u, t_v, t_out`."""
        sd = np.sqrt(np.asarray(jnp.diagonal(self.covariance_detector(geometry), axis1=-2,
                                             axis2=-1)))
        return {n: sd[..., i] for i, n in enumerate(DETECTOR_DOF_NAMES)}


def to_detector_frame(covariance, geometry: XrayGeometry) -> jnp.ndarray:
    """Rotate a `(…,6,6)` pose covariance (world axes) onto the detector axes (u, v, normal)."""
    f = geometry.detector_frame()
    zero = jnp.zeros((3, 3), f.dtype)
    big = jnp.block([[f, zero], [zero, f]])
    return jnp.einsum("ij,...jk,lk->...il", big, jnp.asarray(covariance), big)
