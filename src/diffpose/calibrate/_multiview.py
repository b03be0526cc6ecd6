"""`refine_calibration`: one geometry (and distortion) shared by many views of known targets.

The unknowns are the intrinsic parameters of one pinhole geometry — focal lengths in pixels
`(fu, fv) = (SID/du, SID/dv)`, principal point `(u0, v0)` — the coefficients of an optional
distortion model, and one world-from-target `Pose` per view. The geometry's extrinsics (focal
spot and detector orientation) are held where the starting geometry has them: with every target
pose unknown they are a gauge (moving the camera and all targets together changes nothing), so
the world frame *is* the starting geometry's frame. With `geometry=None` (planar targets) that
frame is the camera's, OpenCV style: source at the origin, `u` along +x, `v` along +y, the
viewing direction +z.

Projection of target point `X` in view `i` (pixels `(u, v)` = (column, row), the centre of the
top-left pixel at (0, 0)): `c = F (P_i X - s)` with `F` the rows `detector_u, detector_v,
detector_normal` and `s` the source; normalised coordinates `x = c_x/c_z, y = c_y/c_z`; then

- Brown–Conrady (OpenCV convention, in normalised coordinates): `(u, v) = (u0, v0) + (fu, fv) ⊙
  distort(x, y)`;
- image intensifier (in pixels): `(u, v) = distort((u0, v0) + (fu, fv) ⊙ (x, y))`;
- none: `(u, v) = (u0, v0) + (fu, fv) ⊙ (x, y)` (`project`).

The Jacobian is built dense (`jax.jacfwd`): fine up to ~50 views × ~100 points (a 10⁴ × 300
matrix); the per-view pose blocks are independent, so a larger problem would call for a
Schur-complement solve, which is not implemented.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from ..estimate import outlier_flags
from ..geometry import BrownConrady, IntensifierDistortion, Pose, XrayGeometry
from ..geometry.projection import camera_entries, pinhole_entries
from ._linear import geometry_from_parts
from ._multiview_result import MultiViewCalibration
from ._multiview_start import _plane, _pnp_start, _zhang_start

PLANAR_TOLERANCE = 1e-6
MIN_POINTS_PER_VIEW = 4
INTRINSIC_NAMES = ("focal_u_px", "focal_v_px", "principal_point_u_px", "principal_point_v_px")
GROUPS = {"focal": ("focal_u_px", "focal_v_px"),
          "principal_point": ("principal_point_u_px", "principal_point_v_px"),
          "centre": ("centre_u_px", "centre_v_px")}


def _views(targets, observations, mask):
    """Padded `(V, N, 3)` targets, `(V, N, 2)` pixels and `(V, N)` visibility."""
    if isinstance(observations, (list, tuple)):
        obs = [np.asarray(o, np.float64) for o in observations]
    else:
        o = np.asarray(observations, np.float64)
        if o.ndim == 2:
            o = o[None]
        if o.ndim != 3 or o.shape[-1] != 2:
            raise ValueError("refine_calibration: observations must be (views, n, 2) pixels or a "
                             f"list of (n_i, 2) arrays; got shape {o.shape}.")
        obs = list(o)
    num_views = len(obs)
    if num_views == 0:
        raise ValueError("refine_calibration: no views given.")
    if isinstance(targets, (list, tuple)):
        tgt = [np.asarray(t, np.float64) for t in targets]
    else:
        t = np.asarray(targets, np.float64)
        tgt = [t] * num_views if t.ndim == 2 else list(t)
    if len(tgt) != num_views:
        raise ValueError(f"refine_calibration: {len(tgt)} target arrays for {num_views} views; "
                         "pass one (n, 3) target shared by all views or one per view.")
    for i, (t, o) in enumerate(zip(tgt, obs, strict=True)):
        if t.ndim != 2 or t.shape[1] != 3:
            raise ValueError(f"refine_calibration: targets of view {i} must be (n, 3) mm; got "
                             f"{t.shape}.")
        if o.ndim != 2 or o.shape[1] != 2:
            raise ValueError(f"refine_calibration: observations of view {i} must be (n, 2) "
                             f"pixels; got {o.shape}.")
        if len(t) != len(o):
            raise ValueError(f"refine_calibration: view {i} has {len(o)} observed points for "
                             f"{len(t)} target points; they must correspond one to one (NaN "
                             "pixels for points not seen).")
        if not np.all(np.isfinite(t)):
            raise ValueError(f"refine_calibration: the target points of view {i} contain NaN or "
                             "inf; target coordinates must be known (mark unseen points by NaN "
                             "pixels or the mask instead).")
    n = max(len(t) for t in tgt)
    pts = np.zeros((num_views, n, 3))
    px = np.zeros((num_views, n, 2))
    vis = np.zeros((num_views, n), bool)
    for i, (t, o) in enumerate(zip(tgt, obs, strict=True)):
        pts[i, : len(t)] = t
        ok = np.all(np.isfinite(o), axis=1)
        px[i, : len(o)] = np.where(ok[:, None], o, 0.0)
        vis[i, : len(o)] = ok
    if mask is not None:
        if isinstance(mask, (list, tuple)):
            m = [np.asarray(x) for x in mask]
        else:
            m = list(np.asarray(mask).reshape(num_views, -1)) if np.ndim(mask) >= 1 else None
        if m is None or len(m) != num_views:
            raise ValueError("refine_calibration: mask must be (views, n) booleans (True = seen).")
        for i, mi in enumerate(m):
            if mi.shape != (len(tgt[i]),) or mi.dtype != np.bool_:
                raise ValueError(f"refine_calibration: mask of view {i} must be ({len(tgt[i])},) "
                                 f"booleans; got {mi.shape} {mi.dtype}.")
            vis[i, : len(mi)] &= mi
    counts = vis.sum(axis=1)
    for i, c in enumerate(counts):
        if c < MIN_POINTS_PER_VIEW:
            raise ValueError(f"refine_calibration: view {i} has {c} seen points; each view needs "
                             f"at least {MIN_POINTS_PER_VIEW} to fix its target pose (drop the "
                             "view).")
    return pts, px, vis


def _names(distortion):
    return INTRINSIC_NAMES + (tuple(distortion.parameter_names) if distortion is not None else ())


def _selection(names, free, fixed, theta0):
    """The map `θ = θ0 + M y` from the optimised `y` to all intrinsic parameters `θ`."""
    valid = set(names) | {g for g, members in GROUPS.items() if set(members) <= set(names)}
    valid.add("aspect")

    def expand(items, what):
        items = (items,) if isinstance(items, str) else tuple(items)
        out = set()
        for it in items:
            if it not in valid:
                raise ValueError(f"refine_calibration: unknown parameter {it!r} in {what}; the "
                                 f"options are {sorted(valid)}.")
            out |= set(GROUPS.get(it, (it,)))
        return out

    free_set = set(names) if free is None else expand(free, "free")
    fixed_set = expand(fixed, "fixed")
    tie_aspect = "aspect" in fixed_set
    opt = [n for n in names if n in free_set and n not in fixed_set]
    if tie_aspect and "focal_v_px" in opt:
        opt.remove("focal_v_px")
    cols = []
    for n in opt:
        col = np.zeros(len(names))
        col[names.index(n)] = 1.0
        if n == "focal_u_px" and tie_aspect:
            col[names.index("focal_v_px")] = theta0[1] / theta0[0]
        cols.append(col)
    m = np.column_stack(cols) if cols else np.zeros((len(names), 0))
    return m, tuple(opt), tie_aspect


# --- model ---------------------------------------------------------------------------------------
class _Problem(eqx.Module):
    source: jnp.ndarray
    frame: jnp.ndarray
    theta0: jnp.ndarray
    select: jnp.ndarray
    poses0: Pose
    points: jnp.ndarray
    pixels: jnp.ndarray
    weights: jnp.ndarray
    distortion: BrownConrady | IntensifierDistortion | None
    num_intrinsic: int = eqx.field(static=True)


def _unpack(y, pb: _Problem):
    theta = pb.theta0 + pb.select @ y[: pb.num_intrinsic]
    poses = pb.poses0.retract(y[pb.num_intrinsic:].reshape(-1, 6))
    dist = None if pb.distortion is None else pb.distortion.with_vector(theta[4:])
    return theta, poses, dist


def _predict(theta, poses, dist, pb: _Problem):
    world = poses.apply(pb.points)  # (V, N, 3)
    c = camera_entries(pb.frame, pb.source, world[..., 0], world[..., 1], world[..., 2])
    f, pp = theta[0:2], theta[2:4]
    u, v, valid, x, y, _ = pinhole_entries(c, pp, f, 1e-9)
    if dist is None:
        uv = jnp.stack([u, v], axis=-1)
    elif isinstance(dist, BrownConrady):  # lens distortion acts on normalised coordinates
        uv = pp + f * dist.distort(jnp.stack([x, y], axis=-1))
    else:
        uv = dist.distort(jnp.stack([u, v], axis=-1))
    return uv, valid


def _residuals(y, args):
    pb, scale = args
    theta, poses, dist = _unpack(y * scale, pb)
    uv, _ = _predict(theta, poses, dist, pb)
    return ((uv - pb.pixels) * pb.weights[..., None]).reshape(-1)


@eqx.filter_jit
def _solve(pb: _Problem, solver, max_steps):
    p = pb.select.shape[1] + 6 * pb.points.shape[0]
    ones = jnp.ones(p, pb.points.dtype)
    y0 = jnp.zeros(p, pb.points.dtype)
    jac = jax.jacfwd(_residuals)(y0, (pb, ones))
    norms = jnp.sqrt(jnp.sum(jac**2, axis=0))
    scale = jnp.where(norms > 0, 1.0 / norms, 1.0)
    sol = optx.least_squares(_residuals, solver, y0, args=(pb, scale), max_steps=max_steps,
                             throw=False)
    y = sol.value * scale
    return y, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]


@eqx.filter_jit
def _linearise(y, pb: _Problem):
    ones = jnp.ones(y.shape, y.dtype)
    res = _residuals(y, (pb, ones))
    jac = jax.jacfwd(_residuals)(y, (pb, ones))
    theta, poses, dist = _unpack(y, pb)
    uv, valid = _predict(theta, poses, dist, pb)
    return res, jac, uv, valid, theta, poses


def default_solver():
    # Damped normal equations by Cholesky: with the Jacobi scaling they are well conditioned in
    # float64, and on this problem size far faster than the default QR path.
    return optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10,
                                   linear_solver=lx.Normal(lx.Cholesky()))


# --- entry point --------------------------------------------------------------------------------
def refine_calibration(geometry: XrayGeometry | None, targets, observations, *, distortion=None,
                       free=None, fixed=(), mask=None, shape=None, pixel_spacing_mm=1.0,
                       reject_outliers: bool = False, solver=None, max_steps: int = 200
                       ) -> MultiViewCalibration:
    """Refine one geometry (and distortion) shared by many views of known targets.

    Each view `i` shows a known target (a two-plane cage, a planar grid or chessboard, a 3D
    cube: any points known in their own frame, mm) at an unknown pose `P_i` (world-from-target).
    All parameters are estimated together by Levenberg–Marquardt (optimistix, one jitted,
    Jacobi-scaled solve) on the reprojection error in pixels; with isotropic Gaussian centroid
    noise that is the maximum-likelihood estimate.

    **Parameters** (names for `free` / `fixed`): `focal_u_px`, `focal_v_px` (group `focal`:
    `SID/du`, `SID/dv`), `principal_point_u_px`, `principal_point_v_px` (group
    `principal_point`), the distortion model's names (`k1, k2, k3, p1, p2` for
    [`BrownConrady`][diffpose.geometry.BrownConrady]; `centre_u_px, centre_v_px` (group
    `centre`), `k1…`, `s1…`, `p1, p2` for
    [`IntensifierDistortion`][diffpose.geometry.IntensifierDistortion]), and `aspect`: in
    `fixed` it holds `fv/fu` at its starting value (square pixels when that is 1). A parameter
    is optimised when it is in `free` (`None`: all) and not in `fixed`; fixed ones keep their
    starting value. Skew is always zero. The per-view poses are always free.

    **Starting point.** With a `geometry`, its intrinsics and `distortion` are the start and each
    view's pose comes from OpenCV's SQPnP on the undistorted pixels. With `geometry=None` the
    targets must be planar (Zhang 1998): homography per view, zero-skew intrinsics from them
    (principal point at the image centre if only one view or parallel views), extrinsics from
    `K⁻¹H`, and (Brown–Conrady with `k1, k2` free and zero) Zhang's linear `k1, k2`.

    **Units and frames.** World = the starting geometry's frame (see the module notes); with
    `geometry=None`, the camera frame (OpenCV's) with source at the origin and the detector at
    `z = SID`. A camera matrix in pixels leaves the physical pixel size unknown: the result uses
    `du = pixel_spacing_mm` (default 1.0, so `sid_mm` is `fu` in pixels — the convention of
    [`geometry_from_camera_matrix`][diffpose.calibrate.geometry_from_camera_matrix]) and
    `dv = du fu/fv`. With a `geometry`, its `du` is kept and `pixel_spacing_mm` is not used.
    Target coordinates set the length unit of the poses.

    Inputs:

    - `targets`: `(n, 3)` shared by all views, `(V, n, 3)`, or a list of `(n_i, 3)`; finite. A
      `CalibrationCage` stands for its fiducial then control beads (the cage's marker order).
    - `observations`: `(V, n, 2)` or a list of `(n_i, 2)` distorted (raw) pixels; NaN = not seen.
    - `mask`: optional `(V, n)` booleans (list of `(n_i,)` for ragged views), False = not seen.
    - `distortion`: `None`, a `BrownConrady` or an `IntensifierDistortion` (its values are the
      start; its structure — how many coefficients — is kept).
    - `shape (rows, cols)`: the image size; required with `geometry=None`.
    - `reject_outliers`: refit without the points flagged as outliers (up to 3 passes).

    Preconditions (a `ValueError` says which one fails): at least 4 seen points per view, more
    residuals than parameters, planar targets when `geometry=None`, at least two views at
    different tilts of a planar target when the focal length or principal point is free (a single
    plane has no depth to fix them), no NaN in targets, and a well-conditioned problem at the
    solution (parameters that the data do not determine are named).

    Returns a [`MultiViewCalibration`][diffpose.calibrate.MultiViewCalibration]: geometry,
    fitted distortion, per-view poses, per-point residuals, RMS, covariance `σ̂² (JᵀJ)⁻¹` with
    `σ̂² = Σr²/(2N − p)` over all `p` optimised parameters (poses included), outlier flags, and a
    `report()`.
    """
    if distortion is not None and not isinstance(distortion, (BrownConrady,
                                                              IntensifierDistortion)):
        raise TypeError("refine_calibration: distortion must be None, a BrownConrady or an "
                        f"IntensifierDistortion; got {type(distortion).__name__}.")
    if hasattr(targets, "fiducial_mm") and hasattr(targets, "control_mm"):  # CalibrationCage
        targets = np.concatenate([np.asarray(targets.fiducial_mm, np.float64),
                                  np.asarray(targets.control_mm, np.float64)])
    pts, px, vis = _views(targets, observations, mask)
    num_views = len(pts)
    planar = all(_plane(pts[i][vis[i]])[2] < PLANAR_TOLERANCE for i in range(num_views))

    if geometry is None:
        if shape is None:
            raise ValueError("refine_calibration: with geometry=None pass shape=(rows, cols), the "
                             "image size (the principal point starts at its centre).")
        try:
            shape = tuple(int(s) for s in shape)
        except (TypeError, ValueError):
            shape = ()
        if len(shape) != 2 or min(shape) <= 0:
            raise ValueError("refine_calibration: shape must be (rows, cols) positive integers.")
        if not planar:
            raise ValueError("refine_calibration: geometry=None needs planar targets (Zhang's "
                             "homography initialisation); for a 3D target pass a starting "
                             "geometry, e.g. from calibrate_cage.")
        du = float(np.asarray(pixel_spacing_mm, np.float64))
        if not (np.isfinite(du) and du > 0):
            raise ValueError(f"refine_calibration: pixel_spacing_mm must be positive; got "
                             f"{pixel_spacing_mm!r}.")
        zero = distortion is not None and isinstance(distortion, BrownConrady) and \
            float(distortion.k1) == 0 and float(distortion.k2) == 0
        k, cam_poses, dist0, centred = _zhang_start(pts, px, vis, shape, distortion, zero)
        source, frame = np.zeros(3), np.eye(3)
    else:
        if not isinstance(geometry, XrayGeometry):
            raise TypeError("refine_calibration: geometry must be an XrayGeometry or None; got "
                            f"{type(geometry).__name__}.")
        shape = geometry.shape
        du = float(geometry.pixel_spacing_mm[0])
        source = np.asarray(geometry.source_mm, np.float64)
        frame = np.asarray(geometry.detector_frame(), np.float64)
        if np.linalg.det(frame) < 0:
            raise ValueError("refine_calibration: the geometry's detector axes are mirrored "
                             "(u × v points away from the detector); flip detector_v first.")
        fu, fv = np.asarray(geometry.focal_length_px(), np.float64)
        u0, v0 = np.asarray(geometry.principal_point_px, np.float64)
        k = np.array([[fu, 0, u0], [0, fv, v0], [0, 0, 1.0]])
        dist0 = distortion
        centred = False
        cam_poses = _pnp_start(pts, px, vis, k, dist0)

    names = _names(dist0)
    theta0 = np.concatenate([[k[0, 0], k[1, 1], k[0, 2], k[1, 2]],
                             np.asarray(dist0.to_vector(), np.float64) if dist0 is not None
                             else np.zeros(0)])
    select, opt_names, tie_aspect = _selection(names, free, fixed, theta0)
    if planar and num_views == 1 and {"focal_u_px", "principal_point_u_px",
                                      "principal_point_v_px"} & set(opt_names):
        raise ValueError("refine_calibration: one view of a planar target (all points coplanar) "
                         "cannot determine the focal length and principal point together: the "
                         "method needs depth. Add views at different tilts, use a 3D target, or "
                         "fix 'principal_point'.")
    if planar and centred and {"principal_point_u_px", "principal_point_v_px"} & set(opt_names):
        raise ValueError("refine_calibration: the planar views do not determine the principal "
                         "point (the target planes are parallel in every view); add views at "
                         "different tilts or fix 'principal_point'.")
    # World-from-target poses: c = F (X_w - s) and c = R_c X_t + t_c.
    rot = np.stack([frame.T @ r for r, _ in cam_poses])
    trans = np.stack([frame.T @ t + source for _, t in cam_poses])
    poses0 = Pose.from_matrix(np.concatenate([np.concatenate([rot, trans[:, :, None]], axis=2),
                                              np.tile([[[0, 0, 0, 1.0]]], (num_views, 1, 1))],
                                             axis=1))
    solver = default_solver() if solver is None else solver
    used = vis.copy()
    initial = (geometry_from_parts(source, frame, k[0, 0] * du, k[:2, 2],
                                   (du, du * k[0, 0] / k[1, 1]), shape), dist0)
    for _pass in range(4 if reject_outliers else 1):
        num_params = select.shape[1] + 6 * num_views
        n_used = int(used.sum())
        if 2 * n_used <= num_params:
            raise ValueError(f"refine_calibration: {n_used} seen points give {2 * n_used} "
                             f"residuals for {num_params} parameters ({select.shape[1]} "
                             f"intrinsic + 6 per view); more points are needed than parameters.")
        pb = _Problem(jnp.asarray(source), jnp.asarray(frame), jnp.asarray(theta0),
                      jnp.asarray(select), poses0, jnp.asarray(pts), jnp.asarray(px),
                      jnp.asarray(used, jnp.float64), dist0, select.shape[1])
        y, ok, steps = _solve(pb, solver, max_steps)
        res, jac, uv, valid, theta, poses = _linearise(y, pb)
        res, jac = np.asarray(res), np.asarray(jac)
        dof = 2 * n_used - num_params
        sigma = float(np.sqrt(np.sum(res**2) / dof))
        comps = np.asarray(uv) - px
        comps = np.where(vis[..., None], comps, np.nan)
        distance = np.sqrt(np.sum(comps**2, axis=-1))
        outliers, threshold = outlier_flags(distance, comps[used], sigma)
        if not reject_outliers or _pass == 3 or not np.any(outliers & used):
            break
        used = used & ~outliers
        for i, c in enumerate(used.sum(axis=1)):
            if c < MIN_POINTS_PER_VIEW:
                raise ValueError(f"refine_calibration: after rejecting outliers view {i} has {c} "
                                 "points left; it cannot be fitted (check its correspondences).")
    # Covariance over all optimised parameters, conditioning checked in the scaled problem.
    jtj = jac.T @ jac
    d = np.sqrt(np.diag(jtj))
    d = np.where(d > 0, d, 1.0)
    scaled = jtj / np.outer(d, d)
    ev = np.linalg.eigvalsh(scaled)
    if not ev[0] > 1e-12 * ev[-1]:
        _, vecs = np.linalg.eigh(scaled)
        weak = np.argsort(-np.abs(vecs[: select.shape[1], 0]))[:3]
        involved = [opt_names[j] for j in weak if j < len(opt_names)]
        raise ValueError("refine_calibration: the data do not determine all parameters (the "
                         "Jacobian is rank deficient); the weakest combination involves "
                         f"{involved}. Fix some of them or add views with more tilt and depth.")
    cov_y = sigma**2 * np.linalg.inv(scaled) / np.outer(d, d)
    q = select.shape[1]
    cov_theta = select @ cov_y[:q, :q] @ select.T
    pose_cov = np.stack([cov_y[q + 6 * i: q + 6 * i + 6, q + 6 * i: q + 6 * i + 6]
                         for i in range(num_views)])
    theta = np.asarray(theta, np.float64)
    dist = None if dist0 is None else dist0.with_vector(jnp.asarray(theta[4:]))
    fu, fv = theta[0], theta[1]
    sid = fu * du
    geometry_out = geometry_from_parts(source, frame, sid, theta[2:4], (du, sid / fv), shape)
    residuals = np.where(vis[..., None], comps, np.nan)
    rms = float(np.sqrt(np.nanmean(np.sum(residuals[used] ** 2, axis=-1))))
    return MultiViewCalibration(
        geometry=geometry_out, distortion=dist, poses=poses, initial_geometry=initial[0],
        initial_distortion=initial[1], residuals_px=jnp.asarray(residuals),
        visible=jnp.asarray(vis), used=jnp.asarray(used), outliers=jnp.asarray(outliers),
        outlier_threshold_px=jnp.asarray(threshold), rms_px=jnp.asarray(rms),
        sigma_px=jnp.asarray(sigma), covariance=jnp.asarray(cov_theta),
        pose_covariance=jnp.asarray(pose_cov), converged=jnp.asarray(bool(ok)),
        num_steps=jnp.asarray(int(steps)), in_front=jnp.asarray(bool(np.all(
            np.asarray(valid) | ~vis))), parameter_names=names,
        optimised=tuple(n in opt_names or (n == "focal_v_px" and tie_aspect and "focal_u_px"
                                           in opt_names) for n in names),
        aspect_fixed=tie_aspect, pixel_spacing_known=geometry is not None)
