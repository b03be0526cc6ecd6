"""Fisher information and the Cramér–Rao bound of a single-view pose."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..geometry import Pose, RigidBody, XrayGeometry
from ._camera import Camera, covariance_unit
from ._validate import check_positive_scalar


def crlb(body: RigidBody, pose: Pose, geometry: XrayGeometry, sigma_px, mask=None):
    """Cramér–Rao lower bound `(…,6,6)` of the pose covariance.

    For independent isotropic Gaussian centroid noise of SD `sigma_px` on every visible marker
    the Fisher information is `JᵀJ / σ²`, with `J` the Jacobian of the reprojection in the
    tangent of `Pose.retract` (world-frame rotation vector about the body origin, then
    translation); the bound is its inverse, in the same order as `PoseFit.covariance`.
    `pose` may be batched; `mask (…, n)` removes markers.
    """
    sigma = check_positive_scalar(sigma_px, "sigma_px", allow_none=False)
    if not isinstance(body, RigidBody) or not isinstance(pose, Pose):
        raise TypeError("crlb(body: RigidBody, pose: Pose, geometry: XrayGeometry, sigma_px)")
    cam = Camera.from_geometry(geometry, pose.translation_mm.dtype)
    batch = pose.batch_shape
    markers = body.markers_mm.astype(pose.translation_mm.dtype)
    w = jnp.ones(batch + (body.num_markers,), markers.dtype) if mask is None else \
        jnp.broadcast_to(jnp.asarray(mask, markers.dtype), batch + (body.num_markers,))
    flat_pose = Pose(pose.quaternion_wxyz.reshape(-1, 4), pose.translation_mm.reshape(-1, 3))
    cov = jax.vmap(lambda p, wi: covariance_unit(p, markers, wi, cam))(
        flat_pose, w.reshape(-1, w.shape[-1]))
    return (sigma**2 * cov).reshape(batch + (6, 6))


NONLINEARITY_THRESHOLD = 0.25
"""Default `check_linearisation` threshold (see its docstring for how it was chosen)."""


def check_linearisation(fit, body: RigidBody, pixels, geometry: XrayGeometry, *, mask=None,
                        threshold: float = NONLINEARITY_THRESHOLD):
    r"""Flag frames whose covariance is a poor (linearised) description of the likelihood.

    `PoseFit.covariance` is `σ² (JᵀJ)⁻¹`, the inverse curvature of the cost at the solution
    (Gauss–Newton: the cost is treated as quadratic in the pose). Along each of its principal
    axes `v_k` (eigenvectors, variances `λ_k`) the quadratic model predicts that the points
    `ŷ ± 2√λ_k v_k`, which lie on the boundary of the 2σ ellipsoid, raise the cost by exactly
    `4 σ²`. This computes the actual increase at those 12 points,

    $$\mathrm{nonlinearity} = \max_{k,\pm}\;\Bigl|\frac{C(\hat y \pm 2\sqrt{\lambda_k}\,v_k)
      - C(\hat y)}{4\,\sigma^2} - 1\Bigr|,$$

    a direct, cheap measure of the curvature (intrinsic and parameter-effects, in the sense of
    Bates & Watts) at the scale that matters for 95% regions. A frame whose status is `OK`
    and whose measure exceeds `threshold` gets `Status.NONLINEAR`: its Laplace regions are not
    to be trusted; sample its posterior instead (`sample_posterior`).

    The default threshold 0.25 (a 25% error of the log-likelihood ratio at 2σ, i.e. a 2σ
    boundary that really sits between 1.79σ and 2.24σ) was set from seed-fixed Monte Carlo runs
    (2000-4000 frames each, `tests/test_information.py`, docs/uncertainty.md): 8 beads over
    50 mm at 0.2 px give measures of about 0.002 and 6-DOF coverage 0.952; 4 beads over 50 mm
    at 1-2 px give medians 0.03-0.07 and still calibrated regions; 4 beads within ±6 mm at
    2 px give a median of 0.31 and 6-DOF coverage 0.90. It is a per-frame indicator of a
    regime, not a per-frame guarantee: in that last case the frames above the threshold cover
    0.894 and those below 0.915.

    Arguments: the `PoseFit` of `solve_pose`/`solve_sequence` (any batch shape) and the body,
    pixels `(…, n, 2)` (NaN = not visible), geometry and optional mask it was solved with.
    Returns a copy of `fit` with `nonlinearity (…,)` set (NaN where the frame has no pose or
    covariance) and `status` updated. Pure and jit-able apart from the input checks.
    """
    from ._fit import PoseFit
    from ._residuals import visibility
    from ._status import Status

    if not isinstance(fit, PoseFit):
        raise TypeError(f"check_linearisation: fit must be a PoseFit; got {type(fit).__name__}.")
    thr = check_positive_scalar(threshold, "threshold", allow_none=False)
    batch = fit.pose.batch_shape
    px = jnp.asarray(pixels)
    if px.shape != batch + (body.num_markers, 2):
        raise ValueError(f"check_linearisation: pixels must have shape "
                         f"{batch + (body.num_markers, 2)} to match the fit; got {px.shape}.")
    vis = visibility(px, None if mask is None else jnp.reshape(jnp.asarray(mask),
                                                               px.shape[:-1]))
    measure = _nonlinearity(fit.pose, fit.covariance, fit.sigma_px, body.markers_mm, px, vis,
                            Camera.from_geometry(geometry, fit.pose.translation_mm.dtype))
    status = jnp.where((fit.status == Status.OK) & (measure > thr), Status.NONLINEAR,
                       fit.status).astype(fit.status.dtype)
    return eqx.tree_at(lambda f: (f.status, f.nonlinearity), fit, (status, measure),
                       is_leaf=lambda x: x is None)


@eqx.filter_jit
def _nonlinearity(pose, cov, sigma_px, markers, pixels, visible, cam):
    from ._camera import linearise

    batch = pose.batch_shape
    n = markers.shape[0]
    flat_pose = Pose(pose.quaternion_wxyz.reshape(-1, 4), pose.translation_mm.reshape(-1, 3))
    markers = markers.astype(flat_pose.translation_mm.dtype)

    def one(p, c, px, v):
        ok = jnp.all(jnp.isfinite(c)) & jnp.all(jnp.isfinite(p.translation_mm))
        c = jnp.where(ok, c, jnp.eye(6, dtype=c.dtype))
        p = Pose(jnp.where(ok, p.quaternion_wxyz, jnp.array([1.0, 0, 0, 0], c.dtype)),
                 jnp.where(ok, p.translation_mm, jnp.array([0, 0, 1e3], c.dtype)))
        w = v.astype(c.dtype)
        px = jnp.where(v[:, None], px, 0.0)
        lam, vec = jnp.linalg.eigh(0.5 * (c + c.T))
        steps = 2.0 * jnp.sqrt(jnp.maximum(lam, 0.0))[None, :] * vec  # columns: 2σ axes
        deltas = jnp.concatenate([steps.T, -steps.T])  # (12, 6)
        c0 = linearise(p, markers, px, w, cam).cost()
        costs = jax.vmap(lambda d: linearise(p.retract(d), markers, px, w, cam).cost())(deltas)
        m = jnp.max(jnp.abs((costs - c0) / (4.0 * sigma_px**2) - 1.0))
        return jnp.where(ok & jnp.isfinite(m), m, jnp.nan)

    out = jax.vmap(one)(flat_pose, cov.reshape(-1, 6, 6), pixels.reshape(-1, n, 2),
                        visible.reshape(-1, n))
    return out.reshape(batch)
