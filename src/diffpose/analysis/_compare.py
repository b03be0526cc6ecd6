"""`compare_poses`: validation of a pose series against a reference system (e.g. biplanar).

Per DOF on the detector axes (in-plane u, in-plane v, out-of-plane) and on the body's axes:
the thesis' bias / precision / 95% prediction interval (§3.2.4–3.2.5), RMS, Bland–Altman limits
of agreement, the share of frames inside the reported 95% regions and a time-lag check.
Host-side NumPy; the pose algebra goes through the public `Pose` methods.

The result class and its report/CSV writing are in `_comparison.py`, the pose-to-DOF
conversion and the NumPy quaternion algebra in `_dofs.py`.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

from ..estimate import PoseFit, Status
from ..geometry import Pose, XrayGeometry
from ._agreement import check_lag, error_statistics
from ._comparison import BODY_DOF_NAMES, DETECTOR_DOF_NAMES, WORLD_DOF_NAMES, Comparison
from ._dofs import _dofs, _pose_arrays, _rotmat, _rotvec_between, pose_dofs

__all__ = ["BODY_DOF_NAMES", "DETECTOR_DOF_NAMES", "Comparison", "compare_poses",
           "pose_dofs"]


def _rotate_cov(cov, a):
    """`A Σ Aᵀ` with `A = blockdiag(a, a)` per frame (`a` (3,3) or (T,3,3)), block by block so
    that an unknown (NaN) rotation block leaves the translation block finite."""
    rr, rt, tt = cov[:, :3, :3], cov[:, :3, 3:], cov[:, 3:, 3:]
    sub = "ij,tjk,lk->til" if a.ndim == 2 else "tij,tjk,tlk->til"
    rr, rt, tt = (np.einsum(sub, a, b, a) for b in (rr, rt, tt))
    top = np.concatenate([rr, rt], axis=2)
    bottom = np.concatenate([np.swapaxes(rt, 1, 2), tt], axis=2)
    return np.concatenate([top, bottom], axis=1)


def _mahalanobis(e, cov):
    """Squared Mahalanobis distances `(T,)`; NaN where the covariance is not finite or not
    positive definite."""
    out = np.full(e.shape[0], np.nan)
    ok = np.all(np.isfinite(cov), axis=(1, 2)) & np.all(np.isfinite(e), axis=1)
    if not np.any(ok):
        return out
    c = 0.5 * (cov[ok] + np.swapaxes(cov[ok], 1, 2))
    lam, vec = np.linalg.eigh(c)
    pd = lam[:, 0] > 1e-14 * np.maximum(lam[:, -1], 1e-300)
    proj = np.einsum("tji,tj->ti", vec, e[ok])
    m = np.sum(proj**2 / np.where(lam > 0, lam, 1.0), axis=1)
    idx = np.flatnonzero(ok)
    out[idx[pd]] = m[pd]
    return out


def _share(inside, n):
    return (float(inside) / n) if n else None


def _covariance_arg(x, name, num, fn):
    if x is None:
        return None
    if isinstance(x, (str, bytes)):
        raise TypeError(f"{fn}: {name} must be an array; got {type(x).__name__}.")
    try:
        a = np.array(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{fn}: {name} must be an array of numbers.") from None
    return a


def compare_poses(estimate, reference, geometry: XrayGeometry | None, *, valid=None,
                  times_s=None, frame_rate_hz=None, reference_covariance=None,
                  estimate_sd_detector=None, level: float = 0.95, max_lag_frames=None
                  ) -> Comparison:
    """Compare a pose series with a reference system's (e.g. single-plane vs biplanar).

    Errors are estimate minus reference per frame: the rotation vector of `R_est R_refᵀ` and
    `t_est − t_ref` (world frame, the parametrisation of `PoseFit.covariance`), expressed on

    - the **detector axes** (in-plane u, in-plane v, out-of-plane = the detector normal;
      rotations about them): what single-plane accuracy depends on, and invariant to the
      choice of world frame;
    - the **body axes** of the reference pose (the relative pose `ref⁻¹ ∘ est`).

    Per DOF: the thesis' bias (mean), precision (SD) and "95% PI" (t·SD; §3.2.4–3.2.5), the
    prediction interval for a new error, RMS, Bland–Altman limits of agreement (bias ± 1.96 SD),
    a t-test of the bias and a KS normality test ([`error_statistics`][diffpose.analysis.
    error_statistics]). When the estimate carries covariances (a `PoseFit`, or
    `estimate_sd_detector`): the share of frames inside the reported per-DOF intervals and the
    6-D / 3-D-translation Mahalanobis regions at `level` (calibrated covariances give ≈ level).
    A time-lag check ([`check_lag`][diffpose.analysis.check_lag]) on the six DOF series.

    Arguments:
        estimate: a `PoseFit` (batch `(T,)`; only frames with status OK are compared, its
            `covariance` gives the coverage) or a `Pose` `(T,)`, world-from-body.
        reference: a `Pose` `(T,)` of the same body in the same world frame and frames (or a
            `PoseFit`, whose covariance is then added to the estimate's). Frames with a NaN
            pose are skipped and counted.
        geometry: the `XrayGeometry` of the estimate's view (for the detector axes), or
            None to use the world axes instead.
        valid: optional `(T,)` bool, False = leave the frame out.
        times_s: optional `(T,)` increasing frame times (seconds); or `frame_rate_hz`. Used
            for the lag in seconds (frames are taken as uniformly spaced).
        reference_covariance: optional `(T, 6, 6)` covariance of the reference poses (same
            parametrisation as `PoseFit.covariance`), added to the estimate's.
        estimate_sd_detector: optional `(T, 6)` SDs of a `Pose` estimate on the detector axes
            (order `rot_u, rot_v, rot_out, t_u, t_v, t_out`; radians, mm; NaN = unknown), e.g.
            from a results file; taken as uncorrelated.
        level: coverage of the intervals and regions (default 0.95).
        max_lag_frames: the largest shift searched by the lag check (default min(50, T/4)).

    Returns a [`Comparison`][diffpose.analysis.Comparison]. Raises `TypeError` for inputs of
    the wrong kind and `ValueError` for mismatched lengths, an all-NaN reference or fewer than
    3 frames to compare.
    """
    fn = "compare_poses"
    # --- inputs --------------------------------------------------------------------------
    est_cov = ref_cov = None
    status = None
    if isinstance(estimate, PoseFit):
        est_pose = estimate.pose
        status = np.asarray(estimate.status)
        est_cov = np.array(estimate.covariance, dtype=np.float64)
    elif isinstance(estimate, Pose):
        est_pose = estimate
    else:
        raise TypeError(f"{fn}: estimate must be a PoseFit or a Pose with one pose per frame; "
                        f"got {type(estimate).__name__}.")
    if isinstance(reference, PoseFit):
        ref_cov = np.array(reference.covariance, dtype=np.float64)
        reference = reference.pose
    q_e, t_e = _pose_arrays(est_pose, "estimate", fn)
    q_r, t_r = _pose_arrays(reference, "reference", fn)
    T = q_e.shape[0]
    if q_r.shape[0] != T:
        raise ValueError(f"{fn}: estimate and reference must have the same number of frames; "
                         f"got {T} and {q_r.shape[0]}.")
    if geometry is not None and not isinstance(geometry, XrayGeometry):
        raise TypeError(f"{fn}: geometry must be an XrayGeometry or None; got "
                        f"{type(geometry).__name__}.")
    if est_cov is not None and est_cov.shape != (T, 6, 6):
        raise ValueError(f"{fn}: the estimate's covariance must have shape ({T}, 6, 6); got "
                         f"{est_cov.shape}.")
    rc = _covariance_arg(reference_covariance, "reference_covariance", T, fn)
    if rc is not None:
        if rc.shape != (T, 6, 6):
            raise ValueError(f"{fn}: reference_covariance must have shape ({T}, 6, 6); got "
                             f"{rc.shape}.")
        ref_cov = rc if ref_cov is None else ref_cov + rc
    sd_det = _covariance_arg(estimate_sd_detector, "estimate_sd_detector", T, fn)
    if sd_det is not None:
        if est_cov is not None:
            raise ValueError(f"{fn}: estimate_sd_detector is for a Pose estimate; a PoseFit "
                             f"carries its own covariance.")
        if sd_det.shape != (T, 6):
            raise ValueError(f"{fn}: estimate_sd_detector must have shape ({T}, 6); got "
                             f"{sd_det.shape}.")
        if np.any(sd_det[np.isfinite(sd_det)] < 0):
            raise ValueError(f"{fn}: estimate_sd_detector must be non-negative (NaN = "
                             f"unknown).")
        if geometry is None:
            raise ValueError(f"{fn}: estimate_sd_detector is on the detector axes and needs "
                             f"the geometry.")
    if valid is not None:
        try:
            keep = np.array(valid)
        except (TypeError, ValueError):
            raise TypeError(f"{fn}: valid must be a (T,) bool array.") from None
        if keep.dtype != bool:
            raise TypeError(f"{fn}: valid must be a bool array; got dtype {keep.dtype}.")
        if keep.shape != (T,):
            raise ValueError(f"{fn}: valid must have shape ({T},); got {keep.shape}.")
    else:
        keep = np.ones(T, bool)
    frame_dt, times = _time_arg(times_s, frame_rate_hz, T, fn)
    lvl = float(level) if isinstance(level, (int, float, np.floating)) and not isinstance(
        level, bool) else None
    if lvl is None or not 0 < lvl < 1:
        raise ValueError(f"{fn}: level must be a number in (0, 1); got {level!r}.")

    # --- which frames ----------------------------------------------------------------------
    ref_ok = np.all(np.isfinite(q_r), axis=1) & np.all(np.isfinite(t_r), axis=1)
    if not np.any(ref_ok):
        raise ValueError(f"{fn}: the reference has no finite pose in any of its {T} frames.")
    est_ok = np.all(np.isfinite(q_e), axis=1) & np.all(np.isfinite(t_e), axis=1) & keep
    status_counts = {}
    if status is not None:
        good = status == Status.OK
        for code in np.unique(status[~good]):
            status_counts[Status(int(code)).name] = int(np.sum(status == code))
        est_ok &= good
    used = ref_ok & est_ok
    n_used = int(used.sum())
    if n_used < 3:
        raise ValueError(f"{fn}: only {n_used} frame(s) have both a reference and a usable "
                         f"estimate (reference missing in {int((~ref_ok).sum())}, estimate "
                         f"missing or not OK in {int((~est_ok).sum())} of {T}); at least 3 "
                         f"are needed.")

    # --- errors on the axes sets -----------------------------------------------------------
    ident = np.array([1.0, 0, 0, 0])
    qe = np.where(used[:, None], q_e, ident)
    qr = np.where(used[:, None], q_r, ident)
    d_rot = _rotvec_between(qe, qr)
    d_t = np.where(used[:, None], t_e - t_r, 0.0)
    world_err = np.concatenate([d_rot, d_t], axis=1)
    r_ref = _rotmat(qr)  # world-from-body of the reference, per frame
    frames = ("detector" if geometry is not None else "world", "body")
    f = (np.asarray(geometry.detector_frame(), np.float64) if geometry is not None
         else np.eye(3))
    errors = {frames[0]: np.concatenate([d_rot @ f.T, d_t @ f.T], axis=1),
              "body": np.concatenate([np.einsum("tji,tj->ti", r_ref, d_rot),
                                      np.einsum("tji,tj->ti", r_ref, d_t)], axis=1)}
    for e in errors.values():
        e[~used] = np.nan
    names = {frames[0]: DETECTOR_DOF_NAMES if geometry is not None else WORLD_DOF_NAMES,
             "body": BODY_DOF_NAMES}
    statistics = {a: error_statistics(errors[a], level=lvl, names=names[a]) for a in frames}

    # --- DOF values (Bland–Altman abscissa, lag check) -------------------------------------
    first = int(np.argmax(used))
    q0 = q_r[first]
    values = {frames[0]: (_dofs(q_e, t_e, est_ok, q0, geometry),
                          _dofs(q_r, t_r, ref_ok, q0, geometry))}
    r0 = _rotmat(q0)
    body_vals = []
    for q, t, ok in ((q_e, t_e, est_ok), (q_r, t_r, ref_ok)):
        v = _dofs(q, t - t_r[first], ok, q0, None)
        body_vals.append(np.concatenate([v[:, :3] @ r0, v[:, 3:] @ r0], axis=1))
    values["body"] = tuple(body_vals)

    # --- covariances and coverage ----------------------------------------------------------
    cov_world = None
    cov: dict[str, np.ndarray] = {}
    if est_cov is not None:
        cov_world = est_cov if ref_cov is None else est_cov + ref_cov
    elif sd_det is not None:
        det = np.zeros((T, 6, 6))
        idx = np.arange(6)
        det[:, idx, idx] = sd_det**2
        det[:, :3, :3] = np.where(np.all(np.isfinite(sd_det[:, :3]), axis=1)[:, None, None],
                                  det[:, :3, :3], np.nan)
        det[:, 3:, 3:] = np.where(np.all(np.isfinite(sd_det[:, 3:]), axis=1)[:, None, None],
                                  det[:, 3:, 3:], np.nan)
        cov_world = _rotate_cov(det, f.T)
        if ref_cov is not None:
            cov_world = cov_world + ref_cov
        # Per-DOF SDs the user gave stay as given (NaN = unknown) on the detector axes.
    elif ref_cov is not None:
        cov_world = ref_cov
    z = float(stats.norm.ppf(0.5 + lvl / 2))
    sd: dict[str, np.ndarray | None] = {a: None for a in frames}
    coverage: dict[str, np.ndarray | None] = {a: None for a in frames}
    coverage_n: dict[str, np.ndarray | None] = {a: None for a in frames}
    cov6 = cov3 = None
    n6 = n3 = 0
    if cov_world is not None:
        cov_world = np.where(used[:, None, None], cov_world, np.nan)
        cov[frames[0]] = _rotate_cov(cov_world, f)
        cov["body"] = _rotate_cov(cov_world, np.swapaxes(r_ref, 1, 2))
        for a in frames:
            var = np.diagonal(cov[a], axis1=1, axis2=2).copy()
            var[~(var >= 0)] = np.nan
            s = np.sqrt(var)
            if a == "detector" and sd_det is not None and ref_cov is None:
                s = np.where(used[:, None], sd_det, np.nan)
            sd[a] = s
            has = np.isfinite(s) & used[:, None]
            inside = (np.abs(np.where(has, errors[a], 0.0)) <= z * np.where(has, s, 0.0)) & has
            coverage_n[a] = n_a = has.sum(axis=0)
            with np.errstate(invalid="ignore", divide="ignore"):
                coverage[a] = np.where(n_a > 0, inside.sum(axis=0) / np.maximum(n_a, 1),
                                       np.nan)
        m6 = _mahalanobis(world_err, cov_world)
        m3 = _mahalanobis(d_t, cov_world[:, 3:, 3:])
        ok6, ok3 = np.isfinite(m6), np.isfinite(m3)
        n6, n3 = int(ok6.sum()), int(ok3.sum())
        cov6 = _share(np.sum(m6[ok6] <= stats.chi2.ppf(lvl, 6)), n6)
        cov3 = _share(np.sum(m3[ok3] <= stats.chi2.ppf(lvl, 3)), n3)

    lag = check_lag(values[frames[0]][0], values[frames[0]][1], frame_interval_s=frame_dt,
                    max_lag_frames=max_lag_frames, level=lvl)
    return Comparison(
        frames=frames, dof_names=names, errors=errors, values=values, statistics=statistics,
        sd=sd, coverage=coverage, coverage_n=coverage_n, coverage_6d=cov6, coverage_6d_n=n6,
        coverage_translation_3d=cov3, coverage_translation_3d_n=n3, lag=lag, used=used,
        num_frames=T, num_used=n_used, num_reference_missing=int((~ref_ok).sum()),
        num_estimate_missing=int((~est_ok).sum()), estimate_status_counts=status_counts,
        times_s=times, level=lvl)


def _time_arg(times_s, frame_rate_hz, T, fn):
    if times_s is not None and frame_rate_hz is not None:
        raise ValueError(f"{fn}: give times_s or frame_rate_hz, not both.")
    if frame_rate_hz is not None:
        if isinstance(frame_rate_hz, bool) or not isinstance(frame_rate_hz,
                                                             (int, float, np.floating)):
            raise TypeError(f"{fn}: frame_rate_hz must be a number.")
        rate = float(frame_rate_hz)
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"{fn}: frame_rate_hz must be positive and finite; got {rate}.")
        return 1.0 / rate, np.arange(T) / rate
    if times_s is None:
        return None, None
    if isinstance(times_s, (str, bytes)):
        raise TypeError(f"{fn}: times_s must be a (T,) array of seconds.")
    try:
        t = np.array(times_s, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{fn}: times_s must be a (T,) array of seconds.") from None
    if t.shape != (T,):
        raise ValueError(f"{fn}: times_s must have shape ({T},); got {t.shape}.")
    if not np.all(np.isfinite(t)) or (T > 1 and not np.all(np.diff(t) > 0)):
        raise ValueError(f"{fn}: times_s must be finite and strictly increasing.")
    return (float(np.median(np.diff(t))) if T > 1 else None), t
