r"""Calibration uncertainty carried into poses and joint kinematics, linearised and by Monte Carlo.

Thesis §3.4 and §4.2.2: besides centroid noise, the reconstructed projective geometry is a
source of pose error, above all along the beam. The geometry is parametrised as in
`diffpose.calibrate._single_view` (increments `θ` of the source mm, the detector rotation about the
focal spot rad, the principal point px and the SID mm about the given geometry) with the
calibration's covariance `Σ_θ` (`Calibration.covariance` or a `GeometryPrior`).

**Linearised.** Frame by frame the estimate `ŷ(θ)` minimises
`Σ_i |π_θ(P.retract(y) b_i) - m_i|²`; by the implicit function theorem a geometry error `δθ`
moves it by `δy = -(J_yᵀJ_y)⁻¹ J_yᵀ J_θ δθ = D δθ`, so the calibration part of the pose
covariance is `D Σ_θ Dᵀ` and the centroid-noise part `σ² (J_yᵀJ_y)⁻¹`; they are independent
and add. A calibration error is the same for every frame and every body of a view, so it is fully
correlated between bodies: for joint kinematics (femur relative to tibia) the sensitivities are
combined *before* the covariance is formed, `D_rel = G_ref D_ref + G_mov D_mov` (`G` the
derivatives of the joint DOFs with respect to each body's pose tangent), and much of it cancels:
a rigid motion of the camera (source, detector rotation) moves both bones together.

**Monte Carlo.** Geometries drawn from `N(θ̂, Σ_θ)` (the truth as the calibration sees it),
every frame re-solved with each (`solve_sequence`), the spread of the results about the
solution with the nominal geometry. Nonlinear effects (and the solver itself) are included.

Conventions: world-frame pose errors are tangents of `Pose.retract` (rotation vector rad, then
translation mm) reported on the detector axes (rotation about u, v, out-of-plane; translation
in-plane u, in-plane v, out-of-plane = along the detector normal). Joint DOFs are
`cardan_angles(relative_pose(reference, moving), sequence)` (rad) and the moving body's origin
in the reference body's frame (mm), as `KneeSequence.true_dofs`.
"""

from __future__ import annotations

import dataclasses
import numbers

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..calibrate import BASE_NAMES, GROUPS, Reference, geometry_from_theta, project_theta
from ..estimate import (
    DETECTOR_DOF_NAMES,
    check_positive_scalar,
    solve_sequence,
    to_detector_frame,
    visibility,
)
from ..geometry import Pose, RigidBody, XrayGeometry
from ._kinematics import cardan_angles, relative_pose

JOINT_DOF_NAMES = ("angle_1", "angle_2", "angle_3", "t_x", "t_y", "t_z")
"""Joint DOFs: the three Cardan angles (rad) and the moving origin in the reference frame (mm)."""


@dataclasses.dataclass(frozen=True)
class CalibrationBudget:
    """Per-frame covariances of six DOFs split by source, NumPy arrays.

    - `noise_covariance (T, 6, 6)`: from centroid noise alone (calibration exact).
    - `calibration_covariance (T, 6, 6)`: from the calibration's uncertainty alone.
    - `dof_names`: `DETECTOR_DOF_NAMES` (world poses on the detector axes) or
      `JOINT_DOF_NAMES` (joint kinematics).
    - `method`: `"linearised"` or `"monte carlo"`; `num_draws` for the latter.
    """

    noise_covariance: np.ndarray
    calibration_covariance: np.ndarray
    dof_names: tuple[str, ...]
    method: str
    num_draws: int = 0

    @property
    def total_covariance(self) -> np.ndarray:
        return self.noise_covariance + self.calibration_covariance

    def std(self) -> dict[str, np.ndarray]:
        """`{"noise", "calibration", "total"}` → per-frame SDs `(T, 6)`."""
        sd = lambda c: np.sqrt(np.maximum(np.diagonal(c, axis1=-2, axis2=-1), 0.0))  # noqa
        return {"noise": sd(self.noise_covariance),
                "calibration": sd(self.calibration_covariance),
                "total": sd(self.total_covariance)}

    def calibration_fraction(self) -> np.ndarray:
        """Share `(T, 6)` of each DOF's total variance that comes from the calibration."""
        c = np.diagonal(self.calibration_covariance, axis1=-2, axis2=-1)
        t = np.diagonal(self.total_covariance, axis1=-2, axis2=-1)
        return np.where(t > 0, c / np.where(t > 0, t, 1.0), np.nan)

    def report(self, *, degrees: bool = True) -> str:
        """A table: the median over frames of each DOF's SD from noise, from the calibration,
        in total, and the calibration's share of the variance."""
        sd = self.std()
        frac = self.calibration_fraction()
        lines = [f"{self.method}" + (f" ({self.num_draws} draws)" if self.num_draws else "")
                 + f", median over {sd['total'].shape[0]} frames",
                 f"{'DOF':<9}{'noise':>11}{'calib.':>11}{'total':>11}{'calib. share':>14}"]
        for k, name in enumerate(self.dof_names):
            rot = k < 3
            f = np.degrees(1.0) if (rot and degrees) else 1.0
            unit = ("deg" if degrees else "rad") if rot else "mm"
            vals = [np.nanmedian(sd[s][:, k]) * f for s in ("noise", "calibration", "total")]
            lines.append(f"{name:<9}" + "".join(f"{v:>11.4f}" for v in vals)
                         + f"{100 * np.nanmedian(frac[:, k]):>12.1f} %  ({unit})")
        return "\n".join(lines)


# --- parameter selection --------------------------------------------------------------------
def _calibration(calibration, free):
    if not (hasattr(calibration, "geometry") and hasattr(calibration, "covariance")
            and hasattr(calibration, "parameter_names")):
        raise TypeError("calibration must be a Calibration or a GeometryPrior (geometry, "
                        f"covariance, parameter_names); got {type(calibration).__name__}.")
    groups = tuple(GROUPS) if free is None else ((free,) if isinstance(free, str) else
                                                 tuple(free))
    for g in groups:
        if g not in GROUPS:
            raise ValueError(f"unknown calibration group {g!r}; the groups are "
                             f"{tuple(GROUPS)}.")
    if not groups:
        raise ValueError("free names no calibration group.")
    index = tuple(sorted({i for g in groups for i in GROUPS[g]}))
    names = tuple(calibration.parameter_names)
    missing = [BASE_NAMES[i] for i in index if BASE_NAMES[i] not in names]
    if missing:
        raise ValueError(f"the calibration has no covariance for {missing}.")
    cov = np.asarray(calibration.covariance, np.float64)
    if cov.shape != (len(names), len(names)):
        raise ValueError(f"calibration.covariance must be ({len(names)}, {len(names)}); got "
                         f"{cov.shape}.")
    sel = [names.index(BASE_NAMES[i]) for i in index]
    sub = cov[np.ix_(sel, sel)]
    if not np.all(np.isfinite(sub)) or np.any(np.linalg.eigvalsh(0.5 * (sub + sub.T)) < 0):
        raise ValueError("the calibration covariance of the chosen parameters must be finite "
                         "and positive semi-definite.")
    return index, 0.5 * (sub + sub.T)


def _check_pose_batch(pose, name):
    if not isinstance(pose, Pose) or len(pose.batch_shape) > 1:
        raise TypeError(f"{name} must be a Pose, unbatched or batched over frames (T,).")
    return pose if pose.batch_shape else Pose(pose.quaternion_wxyz[None],
                                              pose.translation_mm[None])


def _weights(body, pose, pixels, mask):
    num = pose.batch_shape[0]
    if pixels is None:
        vis = jnp.ones((num, body.num_markers), bool)
    else:
        px = jnp.asarray(pixels)
        if px.ndim == 2:
            px = px[None]
        if px.shape != (num, body.num_markers, 2):
            raise ValueError(f"pixels must have shape ({num}, {body.num_markers}, 2) to match "
                             f"the poses; got {px.shape}.")
        vis = visibility(px, None if mask is None else jnp.reshape(jnp.asarray(mask),
                                                                   px.shape[:2]))
    return vis.astype(jnp.float64)


# --- linearised -------------------------------------------------------------------------------
@eqx.filter_jit
def _sensitivities(pose: Pose, markers, weights, ref: Reference, index):
    """Per frame: `(J_yᵀJ_y)⁻¹ (6,6)` and `D = -(J_yᵀJ_y)⁻¹ J_yᵀ J_θ (6, p)`."""
    idx = np.asarray(index)

    def one(p, w):
        def res(y, th):
            theta = jnp.zeros(len(BASE_NAMES), y.dtype).at[idx].set(th)
            uv, _ = project_theta(theta, ref, p.retract(y).apply(markers), False)
            return (uv * w[:, None]).reshape(-1)

        y0 = jnp.zeros(6, markers.dtype)
        t0 = jnp.zeros(len(index), markers.dtype)
        jy = jax.jacfwd(res, 0)(y0, t0)
        jt = jax.jacfwd(res, 1)(y0, t0)
        info = jy.T @ jy
        cov = jnp.linalg.inv(info)
        cov = 0.5 * (cov + cov.T)
        return cov, -cov @ (jy.T @ jt)

    return jax.vmap(one)(pose, weights)


def propagate_calibration(body: RigidBody, pose: Pose, geometry: XrayGeometry, calibration, *,
                          sigma_px, pixels=None, mask=None, free=None) -> CalibrationBudget:
    """Linearised budget of one body's world pose: centroid noise vs calibration, per frame.

    Arguments:
        body: the `RigidBody`; `pose`: its (fitted) world-from-body poses, `(T,)` or one.
        geometry: the geometry the poses were solved with (the calibration's estimate).
        calibration: a `Calibration` or `GeometryPrior` whose `covariance` describes the
            geometry's error (its mean geometry is not used: sensitivities are taken at
            `geometry`).
        sigma_px: centroid noise SD per image axis, pixels (positive).
        pixels, mask: optional `(T, n, 2)` / `(T, n)`: only the visible markers count (NaN =
            not visible); default all markers.
        free: the calibration groups included (`"source"`, `"rotation"`,
            `"principal_point"`, `"sid"`; default all).

    Returns a `CalibrationBudget` on the detector axes (`DETECTOR_DOF_NAMES`).
    """
    cov_noise, d_world, _ = _linear_parts(body, pose, geometry, calibration, sigma_px, pixels,
                                          mask, free)
    sigma_theta = _calibration(calibration, free)[1]
    cov_cal = np.einsum("tij,jk,tlk->til", d_world, sigma_theta, d_world)
    to_det = lambda c: np.asarray(to_detector_frame(c, geometry))  # noqa: E731
    return CalibrationBudget(to_det(cov_noise), to_det(cov_cal), DETECTOR_DOF_NAMES, "linearised")


def _linear_parts(body, pose, geometry, calibration, sigma_px, pixels, mask, free):
    sigma = check_positive_scalar(sigma_px, "sigma_px", allow_none=False)
    if not isinstance(body, RigidBody):
        raise TypeError(f"body must be a RigidBody; got {type(body).__name__}.")
    if not isinstance(geometry, XrayGeometry):
        raise TypeError("geometry must be an XrayGeometry.")
    pose = _check_pose_batch(pose, "pose")
    if not (np.all(np.isfinite(np.asarray(pose.translation_mm)))
            and np.all(np.isfinite(np.asarray(pose.quaternion_wxyz)))):
        raise ValueError("pose contains NaN (frames without a pose): pass only solved frames.")
    index, _ = _calibration(calibration, free)
    w = _weights(body, pose, pixels, mask)
    if np.any(np.asarray(jnp.sum(w, axis=1)) < 4):
        raise ValueError("every frame needs at least 4 visible markers.")
    ref = Reference.from_geometry(geometry, jnp.float64)
    cov_unit, d = _sensitivities(Pose(pose.quaternion_wxyz.astype(jnp.float64),
                                      pose.translation_mm.astype(jnp.float64)),
                                 jnp.asarray(body.markers_mm, jnp.float64), w, ref, index)
    return sigma**2 * np.asarray(cov_unit), np.asarray(d), pose


def _joint_dofs(reference: Pose, moving: Pose, sequence: str):
    rel = relative_pose(reference, moving)
    return jnp.concatenate([cardan_angles(rel, sequence), rel.translation_mm], axis=-1)


@eqx.filter_jit
def _joint_jacobians(reference: Pose, moving: Pose, sequence: str):
    """`d dofs / d tangent` of the reference and of the moving pose, `(T, 6, 6)` each."""
    def one(r, m):
        f = lambda yr, ym: _joint_dofs(r.retract(yr), m.retract(ym), sequence)  # noqa: E731
        z = jnp.zeros(6, r.translation_mm.dtype)
        return jax.jacfwd(f, 0)(z, z), jax.jacfwd(f, 1)(z, z)

    return jax.vmap(one)(reference, moving)


def _check_sequence(sequence):
    if not isinstance(sequence, str) or len(sequence) != 3:
        raise ValueError(f"sequence must be a Cardan sequence such as 'xyz'; got {sequence!r}.")
    return sequence


def propagate_relative(reference_body: RigidBody, reference_pose: Pose, moving_body: RigidBody,
                       moving_pose: Pose, geometry: XrayGeometry, calibration, *, sigma_px,
                       reference_pixels=None, moving_pixels=None, free=None,
                       sequence: str = "xyz") -> CalibrationBudget:
    """Linearised budget of joint kinematics (`moving` relative to `reference`, e.g. the femur
    relative to the tibia): centroid noise (independent between the bodies) vs calibration
    (one error shared by both bodies, so it is combined before the covariance is formed).

    Poses are `(T,)` (or single) fitted world-from-body poses of both bodies in the same
    frames; `*_pixels (T, n, 2)` optionally restrict each body to its visible markers. Returns
    a `CalibrationBudget` over `JOINT_DOF_NAMES` (Cardan angles of `sequence`, rad, then the moving
    origin in the reference frame, mm).
    """
    sequence = _check_sequence(sequence)
    cov_r, d_r, ref_pose = _linear_parts(reference_body, reference_pose, geometry, calibration,
                                         sigma_px, reference_pixels, None, free)
    cov_m, d_m, mov_pose = _linear_parts(moving_body, moving_pose, geometry, calibration,
                                         sigma_px, moving_pixels, None, free)
    if ref_pose.batch_shape != mov_pose.batch_shape:
        raise ValueError(f"reference and moving poses must cover the same frames; got "
                         f"{ref_pose.batch_shape} and {mov_pose.batch_shape}.")
    g_r, g_m = (np.asarray(a) for a in _joint_jacobians(ref_pose, mov_pose, sequence))
    sigma_theta = _calibration(calibration, free)[1]
    noise = (np.einsum("tij,tjk,tlk->til", g_r, cov_r, g_r)
             + np.einsum("tij,tjk,tlk->til", g_m, cov_m, g_m))
    d_rel = np.einsum("tij,tjp->tip", g_r, d_r) + np.einsum("tij,tjp->tip", g_m, d_m)
    calib = np.einsum("tip,pq,tjq->tij", d_rel, sigma_theta, d_rel)
    return CalibrationBudget(noise, calib, JOINT_DOF_NAMES, "linearised")


# --- Monte Carlo ------------------------------------------------------------------------------
def draw_geometries(geometry: XrayGeometry, calibration, num_draws: int, *, seed: int = 0,
                    free=None) -> list[XrayGeometry]:
    """`num_draws` geometries with parameters drawn from `N(0, Σ_θ)` about `geometry` (the
    `_single_view.py` parametrisation; the groups in `free`, default all)."""
    if (isinstance(num_draws, bool) or not isinstance(num_draws, numbers.Integral)
            or num_draws < 2):
        raise ValueError(f"num_draws must be an integer >= 2; got {num_draws!r}.")
    index, sigma_theta = _calibration(calibration, free)
    rng = np.random.default_rng(seed)
    w, v = np.linalg.eigh(sigma_theta)
    z = rng.standard_normal((int(num_draws), len(index))) * np.sqrt(np.maximum(w, 0.0))
    draws = z @ v.T
    ref = Reference.from_geometry(geometry, jnp.float64)
    out = []
    for d in draws:
        theta = np.zeros(len(BASE_NAMES))
        theta[list(index)] = d
        out.append(geometry_from_theta(theta, ref, False, geometry.shape))
    return out


def _solve_all(body, pixels, geometries, sigma_px):
    poses = []
    ok = []
    for g in geometries:
        fit = solve_sequence(body, pixels, g, sigma_px=sigma_px)
        poses.append(fit.pose)
        ok.append(np.asarray(fit.ok))
    return poses, np.stack(ok)


def monte_carlo_calibration(body: RigidBody, pixels, geometry: XrayGeometry, calibration, *,
                            sigma_px, num_draws: int = 100, seed: int = 0, free=None,
                            moving_body: RigidBody | None = None, moving_pixels=None,
                            sequence: str = "xyz") -> dict[str, np.ndarray]:
    """Calibration errors carried through the solver: re-solve with drawn geometries.

    Every frame of `pixels (T, n, 2)` is solved with `geometry` and with each of `num_draws`
    geometries from the calibration's covariance (`draw_geometries`). Returns a dict of
    NumPy arrays:

    - `"pose_errors" (K, T, 6)`: each draw's pose minus the nominal one (tangent, on the
      detector axes: rotations about u, v, out-of-plane rad, translations in-plane u, v and
      out-of-plane mm); NaN where either solve failed;
    - with `moving_body` and `moving_pixels` (same frames): `"moving_pose_errors"` likewise,
      and `"joint_errors" (K, T, 6)`: joint DOFs of `moving` relative to `body` (Cardan
      angles of `sequence` rad, the moving origin in `body`'s frame mm) minus the nominal
      ones.

    `CalibrationBudget`-style covariances follow as `np.cov` over the draws
    (`budget_from_monte_carlo`).
    """
    sigma = check_positive_scalar(sigma_px, "sigma_px", allow_none=False)
    sequence = _check_sequence(sequence)
    geoms = draw_geometries(geometry, calibration, num_draws, seed=seed, free=free)
    (nominal,), ok0 = _solve_all(body, pixels, [geometry], sigma)
    poses, ok = _solve_all(body, pixels, geoms, sigma)
    good = ok & ok0
    f = np.asarray(geometry.detector_frame(), np.float64)

    def det(e):
        return np.concatenate([e[..., :3] @ f.T, e[..., 3:] @ f.T], axis=-1)

    out = {"pose_errors": np.where(good[..., None], np.stack(
        [det(np.asarray(nominal.local(p))) for p in poses]), np.nan)}
    if moving_body is not None:
        if moving_pixels is None:
            raise ValueError("monte_carlo_calibration: moving_body needs moving_pixels.")
        (nom_m,), okm0 = _solve_all(moving_body, moving_pixels, [geometry], sigma)
        poses_m, okm = _solve_all(moving_body, moving_pixels, geoms, sigma)
        good_m = okm & okm0
        out["moving_pose_errors"] = np.where(good_m[..., None], np.stack(
            [det(np.asarray(nom_m.local(p))) for p in poses_m]), np.nan)
        dof0 = np.asarray(_joint_dofs(nominal, nom_m, sequence))
        joint = np.stack([np.asarray(_joint_dofs(p, q, sequence)) - dof0
                          for p, q in zip(poses, poses_m)])
        joint[..., :3] = (joint[..., :3] + np.pi) % (2 * np.pi) - np.pi
        out["joint_errors"] = np.where((good & good_m)[..., None], joint, np.nan)
    return out


def budget_from_monte_carlo(noise_errors, calibration_errors, dof_names) -> CalibrationBudget:
    """An `CalibrationBudget` from Monte Carlo error samples `(K, T, 6)` of each source (NaN draws
    are dropped per frame): the covariance over the draws, frame by frame."""
    def cov(e):
        e = np.asarray(e, np.float64)
        if e.ndim != 3 or e.shape[-1] != 6:
            raise ValueError(f"error samples must be (K, T, 6); got {e.shape}.")
        out = np.full((e.shape[1], 6, 6), np.nan)
        for t in range(e.shape[1]):
            x = e[:, t][np.all(np.isfinite(e[:, t]), axis=1)]
            if x.shape[0] >= 2:
                out[t] = np.cov(x, rowvar=False)
        return out

    return CalibrationBudget(cov(noise_errors), cov(calibration_errors), tuple(dof_names),
                       "monte carlo", int(np.shape(calibration_errors)[0]))
