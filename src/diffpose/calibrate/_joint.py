r"""`refine_jointly`: every pose of a tracked sequence and the single-view geometry, together.

Thesis §3.4: small calibration errors turn into large pose errors, above all along the beam. A
tracked sequence holds information about the geometry too (a known rigid marker set seen in
many poses is itself a calibration target), so the poses and the geometry are refined as one
least-squares problem, with the cage calibration as a Gaussian prior:

$$\min_{y,\theta}\;\sum_t\sum_i \frac{\|\pi_\theta(P_t\,b_i) - m_{ti}\|^2}{\sigma^2}
  \;+\;\|L^{-1}\,\phi(\theta)\|^2, \qquad P_t = M(\theta)\circ B_t.\mathrm{retract}(y_t)$$

- `θ`: the freed geometry parameters of `_single_view.py` as increments about the given geometry
  (source, detector rotation about the focal spot, principal point, SID; pixel spacing held);
- `B_t`: the per-frame solution (`solve_sequence`), `y_t` its increment; `M(θ)` is the rigid
  motion that takes the given camera (source and detector axes) to the trial one, so the
  poses ride with the camera and `π_θ(M(θ) x) = π_θ'(x)` with `θ'` = the intrinsics alone;
- `φ(θ)`: the trial geometry's parameters relative to the prior's mean geometry, `L` the
  Cholesky factor of the prior covariance restricted to the freed parameters.

**Gauge.** One rigid body in one view cannot tell a rigid motion of the camera from the same
motion of every pose: moving the source (with the detector) or turning the detector about the
focal spot, together with all poses, leaves every image unchanged. So `source` and `rotation`
are identified by the prior alone: with the poses riding on the camera the images do not
depend on them at all, their posterior equals their prior (up to correlations in the prior),
and the world-frame poses inherit that uncertainty (relative poses between bodies do not).
The intrinsics (`principal_point`, `sid`) are identified by the data through perspective:
the SID well (the body's depth extent and its motion fix the magnification), the principal
point weakly (shifting it looks almost like turning the camera).

**Structure.** Frame `t`'s residuals depend on `y_t` and `θ` only, so the Jacobian is an arrow:
block-diagonal `A_t (m×6)` plus a dense border `B_t (m×p)`, and the prior's `C (q×p)`. Six
coloured JVPs (one per pose coordinate, every frame at once) and `p` JVPs recover it exactly;
`ArrowLinearSolver` solves the least-squares problem by the Schur complement on `θ`,
`S = Σ BᵀB + CᵀC - Σ_t W_tᵀ U_t⁻¹ W_t` (`U_t = A_tᵀA_t`, `W_t = A_tᵀB_t`), formed as
`Σ |B_t - A_t U_t⁻¹ W_t|² + CᵀC` (squared projected columns, no cancellation), in
O(T (m + p) p) time and memory: no `(6T+p)²` matrix anywhere. The same factors give the
posterior covariance of `θ` (`S⁻¹`), each frame's marginal (`U_t⁻¹ + Z_t S⁻¹ Z_tᵀ`,
`Z_t = U_t⁻¹ W_t`) and their cross-covariance (`-Z_t S⁻¹`), from which the world-frame pose
covariance follows through `M(θ)`.
"""

from __future__ import annotations

import numbers
from typing import cast

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from ..estimate import (
    BEHIND_PENALTY_PX,
    MIN_DEPTH_MM,
    PoseFit,
    Status,
    check_inputs,
    check_positive_scalar,
    chi2_quantile,
    padded_length,
    solve_sequence,
)
from ..geometry import Pose, RigidBody, XrayGeometry
from ..geometry import so3 as _so3
from ..geometry.projection import project_points
from ._arrow import ArrowLinearSolver
from ._joint_result import JointFit
from ._single_view import BASE_NAMES, Reference, geometry_from_theta, unpack

GROUPS = {"source": (0, 1, 2), "rotation": (3, 4, 5), "principal_point": (6, 7), "sid": (8,)}
"""Parameter groups that `free=` accepts, and their indices in `_single_view.BASE_NAMES`."""
GAUGE_GROUPS = ("source", "rotation")
"""Groups that a single body in one view cannot separate from a rigid motion of all poses."""
HALF_DEGREE = float(np.radians(0.5))


class _Prior(eqx.Module):
    """`L⁻¹ φ(θ)`: whitened offset of the trial geometry from the prior's mean geometry."""

    mean: Reference
    whiten: jnp.ndarray  # (q, q) = L⁻¹
    index: tuple[int, ...] = eqx.field(static=True)

    def residual(self, source, rotation, pp, sid):
        m = self.mean
        phi = jnp.concatenate([source - m.source,
                               _so3.rotvec_from_matrix(rotation @ m.rotation.T),
                               pp - m.principal_point, jnp.reshape(sid - m.sid, (1,))])
        return self.whiten @ phi[np.asarray(self.index)]


class _Problem(eqx.Module):
    base: Pose  # (T,) poses the increments are taken about
    markers: jnp.ndarray  # (n, 3)
    pixels: jnp.ndarray  # (T, n, 2), finite everywhere
    weights: jnp.ndarray  # (T, n)
    ref: Reference
    inv_sigma: jnp.ndarray
    prior: _Prior | None
    pose_scale: jnp.ndarray  # (T, 6)
    theta_scale: jnp.ndarray  # (p,)
    free: tuple[int, ...] = eqx.field(static=True)

    def theta(self, y_theta):
        full = jnp.zeros(len(BASE_NAMES), y_theta.dtype)
        return full.at[np.asarray(self.free)].set(y_theta * self.theta_scale)

    def camera_motion(self, theta) -> Pose:
        """`M(θ)`: the rigid motion that takes the reference camera (source, detector axes) to
        the trial one, `x ↦ exp(δω)(x - s₀) + s₀ + δs`."""
        rot = _so3.matrix_from_rotvec(theta[3:6])
        s0 = self.ref.source
        return Pose(_so3.quat_from_rotvec(theta[3:6]), s0 + theta[0:3] - rot @ s0)

    def world_poses(self, y) -> Pose:
        """World-from-body poses: the increments are taken in the camera's frame, so the
        poses move with the camera, `M(θ) ∘ B_t.retract(y_t)`."""
        pose = self.base.retract(y["poses"] * self.pose_scale)
        return self.camera_motion(self.theta(y["theta"])).compose(pose)

    def residuals(self, y):
        source, rotation, pp, sid, spacing = unpack(self.theta(y["theta"]), self.ref, False)
        # Poses ride with the camera (`world_poses`), so the images depend on the intrinsics
        # only: with `M(θ)` applied to pose and camera alike, the reference extrinsics serve.
        # The gauge (source, rotation) then enters through the prior alone, exactly, instead
        # of as a near-cancellation between the geometry and 6T pose columns.
        poses = self.base.retract(y["poses"] * self.pose_scale)
        # Vectorised over frames and markers (not `linearise`'s unrolled arithmetic): the
        # runtime is negligible here and this compiles several times faster.
        world = jnp.einsum("tij,nj->tni", poses.rotation_matrix(), self.markers)
        world = world + poses.translation_mm[:, None, :]
        uv, _, front = project_points(self.ref.rotation.T, self.ref.source, pp, sid / spacing,
                                      world, MIN_DEPTH_MM)
        r = jnp.where(front[..., None], uv - self.pixels, BEHIND_PENALTY_PX)
        r = r * self.weights[..., None] * self.inv_sigma
        out = {"frames": r.reshape(r.shape[0], -1)}
        if self.prior is not None:
            out["prior"] = self.prior.residual(source, rotation, pp, sid)
        return out

    def zeros(self):
        dtype = self.markers.dtype
        return {"poses": jnp.zeros(self.base.batch_shape + (6,), dtype),
                "theta": jnp.zeros(len(self.free), dtype)}


def _fn(y, problem: _Problem):
    return problem.residuals(y)


def _linearised_state(problem: _Problem):
    y0 = problem.zeros()
    res, jvp = jax.linearize(problem.residuals, y0)
    op = lx.FunctionLinearOperator(jvp, jax.eval_shape(lambda: y0))
    return res, ArrowLinearSolver().init(op, {})


@eqx.filter_jit
def _linearised(problem: _Problem):
    """At `problem`'s base (y = 0): the residuals, the scales of the unknowns (each scaled
    unknown moves the whitened residuals by about 1) and the covariances, unscaled.

    One function for both uses (scales at the start, covariances at the estimate), so that
    it compiles once.
    """
    res, state = _linearised_state(problem)
    pose_norm = jnp.sqrt(jnp.sum(state.a**2, axis=1)) / problem.pose_scale
    # The geometry's scale comes from the Schur complement's diagonal (its information with
    # the poses free), not from its Jacobian columns: the principal point, nearly a gauge
    # (a detector shift looks like a camera rotation), has a large column but little
    # information once the poses are free.
    theta_norm = jnp.sqrt(jnp.sum(state.chol_s**2, axis=1)) / problem.theta_scale
    def good(x):
        return jnp.isfinite(x) & (x > 0)
    scales = (jnp.where(good(pose_norm), 1.0 / pose_norm, 1.0),
              jnp.where(good(theta_norm), 1.0 / theta_norm, 1.0))
    cov_s, cov_p, cov_x = ArrowLinearSolver.marginal_covariances(state)
    ts, ps = problem.theta_scale, problem.pose_scale
    cov_theta = cov_s * ts[:, None] * ts[None, :]
    cov_y = cov_p * ps[:, :, None] * ps[:, None, :]
    cov_yt = cov_x * ps[:, :, None] * ts[None, None, :]
    # world tangent = δy_t + G_t δθ (the pose moves with the camera): G_t = ∂ local / ∂θ
    zero = jnp.zeros(len(problem.free), ts.dtype)

    def gauge_jacobian(pose):
        def moved(theta):
            return pose.local(problem.camera_motion(problem.theta(theta / ts)).compose(pose))
        return jax.jacfwd(moved)(zero)

    g = jax.vmap(gauge_jacobian)(problem.base)
    cross = jnp.einsum("tij,tkj->tik", cov_yt, g)
    cov_pose = (cov_y + cross + jnp.swapaxes(cross, 1, 2)
                + jnp.einsum("tij,jk,tlk->til", g, cov_theta, g))
    return res, scales, cov_theta, 0.5 * (cov_pose + jnp.swapaxes(cov_pose, 1, 2))


@eqx.filter_jit
def _solve(problem: _Problem, solver, max_steps):
    sol = optx.least_squares(_fn, solver, problem.zeros(), args=problem, max_steps=max_steps,
                             throw=False)
    y = sol.value
    ok = sol.result == optx.RESULTS.successful
    return problem.world_poses(y), problem.theta(y["theta"]), ok, sol.stats["num_steps"]


def default_solver(dtype=jnp.float64) -> optx.GaussNewton:
    """Gauss–Newton with `ArrowLinearSolver`, tolerances `rtol` 1e-8, `atol` 1e-7 in float64
    (1e-3, 1e-2 in float32) on the scaled unknowns and the whitened residuals (one unit moves
    the residuals by about one σ).

    The start (per-frame poses at the given geometry) is close, and undamped steps converge
    in 5–8 iterations even from a 150 mm / 5° geometry error; optimistix' Levenberg–Marquardt
    (`optx.LevenbergMarquardt(..., linear_solver=ArrowLinearSolver())`, also supported) needed
    20–26 steps in the same tests, and compiles about twice as slowly.
    """
    # float32 resolves a point ~750 mm from the source to ~5e-5 mm, i.e. its residuals to
    # ~3e-3 σ at σ = 0.1 px: the tolerances must sit above that jitter.
    rtol, atol = (1e-8, 1e-7) if dtype == jnp.float64 else (1e-3, 1e-2)
    return optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=ArrowLinearSolver())


# --- prior and result --------------------------------------------------------------------------
class GeometryPrior(eqx.Module):
    """A Gaussian prior on the geometry: mean `geometry`, `covariance (p, p)` over
    `parameter_names` (those of `_single_view.py`: increments about `geometry`; rotation radians).

    A [`Calibration`][diffpose.calibrate.Calibration] is one (its `geometry`, `covariance` and
    `parameter_names`); `GeometryPrior.from_sd` builds an independent one from standard
    deviations, e.g. for a nominal geometry from the scanner's specification.
    """

    geometry: XrayGeometry
    covariance: jnp.ndarray
    parameter_names: tuple[str, ...] = eqx.field(static=True, default=BASE_NAMES)

    @classmethod
    def from_sd(cls, geometry: XrayGeometry, *, source_mm=2.0, rotation_rad=HALF_DEGREE,
                principal_point_px=2.0, sid_mm=5.0) -> GeometryPrior:
        """Independent Gaussian errors: source `(3,)` or scalar mm, detector rotation about the
        focal spot `(3,)` or scalar rad (world axes), principal point `(2,)` or scalar px, SID
        mm. Defaults: 2 mm, 0.5°, 2 px, 5 mm."""
        sd = np.concatenate([np.broadcast_to(np.asarray(x, np.float64), (k,)) for x, k in
                             ((source_mm, 3), (rotation_rad, 3), (principal_point_px, 2),
                              (sid_mm, 1))])
        if not (np.all(np.isfinite(sd)) and np.all(sd > 0)):
            raise ValueError(f"GeometryPrior.from_sd: standard deviations must be positive and "
                             f"finite; got {sd}.")
        return cls(geometry, jnp.asarray(np.diag(sd**2), jnp.result_type(float)), BASE_NAMES)


# --- input checks -----------------------------------------------------------------------------
def _free_indices(free, has_prior: bool) -> tuple[tuple[str, ...], tuple[int, ...]]:
    if free is None:
        groups = tuple(GROUPS) if has_prior else ("principal_point", "sid")
    else:
        groups = (free,) if isinstance(free, str) else tuple(free)
    for gname in groups:
        if gname not in GROUPS:
            raise ValueError(f"refine_jointly: unknown parameter group {gname!r} in free; the "
                             f"groups are {tuple(GROUPS)}.")
    if not groups:
        raise ValueError("refine_jointly: free names no parameter group; with the geometry held "
                         "fixed use solve_sequence.")
    gauge = [gname for gname in GAUGE_GROUPS if gname in groups]
    if gauge and not has_prior:
        raise ValueError(f"refine_jointly: without a prior, {tuple(gauge)} cannot be freed: a "
                         "single rigid body in one view cannot separate the source position or "
                         "the detector rotation from a rigid motion of all poses. Pass "
                         "prior=your Calibration, or free=('principal_point', 'sid').")
    index = tuple(sorted({i for gname in groups for i in GROUPS[gname]}))
    return tuple(gname for gname in GROUPS if gname in groups), index


def _prior_term(prior, geometry: XrayGeometry, index, dtype):
    if not (hasattr(prior, "geometry") and hasattr(prior, "covariance")
            and hasattr(prior, "parameter_names")):
        raise TypeError(f"refine_jointly: prior must be a Calibration or a GeometryPrior (with "
                        f"geometry, covariance, parameter_names); got {type(prior).__name__}.")
    if not isinstance(prior.geometry, XrayGeometry):
        raise TypeError("refine_jointly: prior.geometry must be an XrayGeometry.")
    names = tuple(prior.parameter_names)
    cov = np.asarray(prior.covariance, np.float64)
    if cov.shape != (len(names), len(names)):
        raise ValueError(f"refine_jointly: prior.covariance must have shape ({len(names)}, "
                         f"{len(names)}) for its parameter_names; got {cov.shape}.")
    missing = [BASE_NAMES[i] for i in index if BASE_NAMES[i] not in names]
    if missing:
        raise ValueError(f"refine_jointly: the prior has no covariance for {missing}.")
    sel = [names.index(BASE_NAMES[i]) for i in index]
    sub = cov[np.ix_(sel, sel)]
    if not np.all(np.isfinite(sub)) or not np.allclose(sub, sub.T, rtol=1e-8,
                                                       atol=1e-12 * np.abs(sub).max(initial=1)):
        raise ValueError("refine_jointly: the prior covariance of the freed parameters must be "
                         "finite and symmetric.")
    try:
        low = np.linalg.cholesky(0.5 * (sub + sub.T))
    except np.linalg.LinAlgError:
        raise ValueError("refine_jointly: the prior covariance of the freed parameters is not "
                         "positive definite; check the calibration, or hold the parameters it "
                         "does not determine fixed.") from None
    det_g = np.linalg.det(np.asarray(geometry.detector_frame(), np.float64))
    det_p = np.linalg.det(np.asarray(prior.geometry.detector_frame(), np.float64))
    if np.sign(det_g) != np.sign(det_p):
        raise ValueError("refine_jointly: the prior's geometry and the given geometry differ in "
                         "handedness (one image is read out mirrored).")
    whiten = np.linalg.inv(low)
    return _Prior(Reference.from_geometry(prior.geometry, dtype), jnp.asarray(whiten, dtype),
                  index), sub


def _check_int(value, name, lo=1):
    if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < lo:
        raise ValueError(f"refine_jointly: {name} must be an integer >= {lo}; got {value!r}.")
    return int(value)


# --- entry point --------------------------------------------------------------------------------
def refine_jointly(geometry: XrayGeometry, body: RigidBody, pixels, *, prior=None, free=None,
                   mask=None, sigma_px=None, init: PoseFit | None = None, max_steps: int = 50,
                   solver=None) -> JointFit:
    """Refine every frame's pose and the freed geometry parameters together over a sequence.

    Arguments:
        geometry: the `XrayGeometry` to start from (usually the cage calibration's); its pixel
            spacing is held fixed (SID and an overall spacing scale are not separable).
        body: the tracked `RigidBody` (markers in its own frame, mm).
        pixels: `(T, n, 2)` measured centroids `(u, v)`, pixels (top-left pixel centre at
            (0, 0)); NaN = not visible.
        prior: a [`Calibration`][diffpose.calibrate.Calibration] or `GeometryPrior`: its
            `geometry` is the prior mean and its `covariance`, restricted to the freed
            parameters (the marginal; correlations with held parameters are dropped), the
            Gaussian prior. `None`: no prior, and only `principal_point` and `sid` may be freed.
        free: parameter groups to refine, any of `"source"` (3, mm), `"rotation"` (3, the
            detector axes turned about the focal spot, rad), `"principal_point"` (2, px),
            `"sid"` (1, mm). Default: all four with a prior, `("principal_point", "sid")`
            without. See the module docstring on which of them the data can identify.
        mask: optional `(T, n)` bool, False = not visible.
        sigma_px: the centroid noise level; `None` uses the one `init` estimated.
        init: the `PoseFit` of `solve_sequence` on the same data and geometry (computed if
            `None`). Frames it could not solve (too few or collinear markers, behind the
            source, not converged) are left out and keep their status with a NaN pose.
        max_steps: Gauss–Newton step limit.
        solver: an optimistix least-squares solver whose linear solver is
            `ArrowLinearSolver()` (default `default_solver`).

    Returns:
        A [`JointFit`][diffpose.calibrate.JointFit]. Cost O(T p²) time, O(T) memory.

    Raises `ValueError`/`TypeError` for wrong shapes or types, unknown groups, a prior
    covariance that is not positive definite, no frames, or no frame the per-frame solve could
    use. Host-side (returns concrete arrays; not differentiable).
    """
    px, visible, _ = check_inputs(body, pixels, geometry, mask=mask, init=None,
                                  sigma_px=sigma_px, max_steps=max_steps, gn_steps=0,
                                  max_rms_px=None)
    max_steps = _check_int(max_steps, "max_steps")
    dtype = px.dtype
    num = px.shape[0]
    _, index = _free_indices(free, prior is not None)
    prior_term, prior_cov = (None, None) if prior is None else _prior_term(prior, geometry, index,
                                                                           dtype)
    if solver is None:
        solver = default_solver(dtype)
    elif not isinstance(getattr(getattr(solver, "descent", None), "linear_solver", None),
                        ArrowLinearSolver):
        raise TypeError("refine_jointly: solver must be an optimistix least-squares solver built "
                        "with linear_solver=ArrowLinearSolver() (e.g. optx.GaussNewton(rtol, "
                        "atol, linear_solver=ArrowLinearSolver())).")
    if init is None:
        init = solve_sequence(body, px, geometry, mask=mask, sigma_px=sigma_px)
    elif not isinstance(init, PoseFit) or init.pose.batch_shape != (num,):
        raise TypeError(f"refine_jointly: init must be the PoseFit of solve_sequence over the "
                        f"same {num} frames.")
    sigma = float(init.sigma_px) if sigma_px is None else cast(
        float, check_positive_scalar(sigma_px, "sigma_px"))
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError("refine_jointly: the noise level could not be estimated from init; pass "
                         "sigma_px.")
    status0 = np.asarray(init.status)
    used = np.all(np.isfinite(np.asarray(init.pose.translation_mm)), -1) & np.all(
        np.isfinite(np.asarray(init.pose.quaternion_wxyz)), -1)
    used &= ~np.isin(status0, [Status.BEHIND_SOURCE, Status.NOT_CONVERGED])
    if not used.any():
        raise ValueError("refine_jointly: no frame has a usable per-frame pose (too few visible "
                         "markers, or every per-frame solve failed); nothing to refine.")

    # Left-out and padding frames: a placeholder pose in front of the source, zero weights.
    size = padded_length(num)
    ref = Reference.from_geometry(geometry, dtype)
    in_front = np.asarray(geometry.source_mm) + 500.0 * np.asarray(geometry.detector_normal)
    quat = np.tile(np.array([1.0, 0, 0, 0]), (size, 1))
    trans = np.tile(in_front, (size, 1))
    quat[:num][used] = np.asarray(init.pose.quaternion_wxyz)[used]
    trans[:num][used] = np.asarray(init.pose.translation_mm)[used]
    weights = np.zeros((size, body.num_markers))
    weights[:num] = np.asarray(visible) & used[:, None]
    pix = np.zeros((size, body.num_markers, 2))
    pix[:num] = np.where(weights[:num, :, None] > 0, np.asarray(px), 0.0)
    p = len(index)
    problem = _Problem(Pose(jnp.asarray(quat, dtype), jnp.asarray(trans, dtype)),
                       body.markers_mm.astype(dtype), jnp.asarray(pix, dtype),
                       jnp.asarray(weights, dtype), ref, jnp.asarray(1.0 / sigma, dtype),
                       prior_term, jnp.ones((size, 6), dtype), jnp.ones(p, dtype), index)
    _, (pose_scale, theta_scale), _, _ = _linearised(problem)
    problem = eqx.tree_at(lambda pr: (pr.pose_scale, pr.theta_scale), problem,
                          (pose_scale, theta_scale))
    poses, theta, ok, steps = _solve(problem, solver, max_steps)
    if not (np.all(np.isfinite(np.asarray(theta))) and np.all(np.isfinite(np.asarray(
            poses.translation_mm))) and np.all(np.isfinite(np.asarray(poses.quaternion_wxyz)))):
        # A failed solve is reported (converged False, every frame NOT_CONVERGED), not raised:
        # keep the start so that the result can still be built and inspected.
        poses, theta, ok = problem.base, jnp.zeros_like(theta), False

    refined = geometry_from_theta(theta, ref, False, geometry.shape)
    at_estimate = eqx.tree_at(lambda pr: (pr.base, pr.ref), problem,
                              (poses, Reference.from_geometry(refined, dtype)))
    res, _, cov_theta, cov_pose = _linearised(at_estimate)
    return _assemble(geometry, refined, init, used, visible, res, cov_theta, cov_pose, poses,
                     theta, ok, steps, sigma, index, prior_term, prior_cov, num)


def _assemble(geometry, refined, init, used, visible, res, cov_theta, cov_pose, poses, theta,
              ok, steps, sigma, index, prior_term, prior_cov, num):
    dtype = cov_theta.dtype
    n = visible.shape[1]
    r_frames = np.asarray(res["frames"], np.float64)[:num].reshape(num, n, 2) * sigma
    vis = np.asarray(visible) & used[:, None]
    nvis = vis.sum(1)
    cost = np.sum(np.where(vis[..., None], r_frames, 0.0) ** 2, axis=(1, 2))
    data_chi2 = float(np.sum(cost)) / sigma**2
    prior_chi2 = 0.0 if prior_term is None else float(np.sum(np.asarray(res["prior"]) ** 2))
    converged = bool(ok)
    dof = 2.0 * nvis - 6.0
    high = (dof > 0) & (cost > sigma**2 * np.asarray(chi2_quantile(jnp.asarray(dof))))
    status = np.where(high, Status.HIGH_RESIDUAL, Status.OK)
    if not converged:
        status = np.full(num, Status.NOT_CONVERGED)
    status = np.where(used, status, np.asarray(init.status)).astype(np.int32)
    nan = np.nan
    quat = np.where(used[:, None], np.asarray(poses.quaternion_wxyz)[:num], nan)
    trans = np.where(used[:, None], np.asarray(poses.translation_mm)[:num], nan)
    cov_p = np.where(used[:, None, None], np.asarray(cov_pose)[:num], nan)
    total_dof = 2.0 * nvis[used].sum() - 6.0 * used.sum() - len(index)
    resid_sigma = np.sqrt(np.sum(cost) / total_dof) if total_dof > 0 else nan
    fit = PoseFit(
        pose=Pose(jnp.asarray(quat, dtype), jnp.asarray(trans, dtype)),
        status=jnp.asarray(status),
        converged=jnp.asarray(np.full(num, converged) & used),
        rms_px=jnp.asarray(np.where(used, np.sqrt(cost / np.maximum(nvis, 1)), nan), dtype),
        cost=jnp.asarray(np.where(used, cost, nan), dtype),
        num_visible=jnp.asarray(np.asarray(visible).sum(1), jnp.int32),
        num_steps=jnp.full((num,), int(steps), jnp.int32),
        covariance=jnp.asarray(cov_p, dtype),
        sigma_px=jnp.asarray(sigma, dtype),
        residuals_px=jnp.asarray(np.where(vis[..., None], r_frames, nan), dtype),
        alternative=Pose(jnp.full((num, 4), nan, dtype), jnp.full((num, 3), nan, dtype)),
        alternative_cost=jnp.full((num,), nan, dtype),
    )
    theta = np.asarray(theta, np.float64)
    offset = None
    if prior_term is not None:
        m = prior_term.mean
        s, rot, pp, sid, _ = (np.asarray(a, np.float64) for a in unpack(
            jnp.asarray(theta), Reference.from_geometry(geometry, dtype), False))
        phi = np.concatenate([s - np.asarray(m.source), np.asarray(_so3.rotvec_from_matrix(
            jnp.asarray(rot @ np.asarray(m.rotation).T))), pp - np.asarray(m.principal_point),
            [sid - float(m.sid)]])
        offset = jnp.asarray(phi[list(index)], dtype)
    return JointFit(
        geometry=refined, initial_geometry=geometry, poses=fit,
        covariance=jnp.asarray(cov_theta, dtype),
        prior_covariance=None if prior_cov is None else jnp.asarray(prior_cov, dtype),
        change=jnp.asarray(theta[list(index)], dtype), prior_offset=offset,
        sigma_px=jnp.asarray(sigma, dtype), residual_sigma_px=jnp.asarray(resid_sigma, dtype),
        data_chi2=jnp.asarray(data_chi2, dtype), prior_chi2=jnp.asarray(prior_chi2, dtype),
        converged=jnp.asarray(converged), num_steps=jnp.asarray(int(steps)),
        num_frames_used=int(used.sum()), parameter_names=tuple(BASE_NAMES[i] for i in index),
    )
