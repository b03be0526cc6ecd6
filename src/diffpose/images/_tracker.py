"""The tracking loop's state machine: what it remembers of each body and what it decides per frame.

`_BodyState` holds one body's per-frame results and its last two poses; `_Tracker` predicts
the beads' positions (eq. 4), measures and registers them, applies the failure tests of
§2.2.2, recovers a failed body by itself (wider windows, then full-frame re-detection and
re-matching to the body model, then identification without a pose prior) and registers the
first frame from the initial positions. `track` (in `_track.py`) drives it frame by frame.
"""

from __future__ import annotations

import math
import warnings
from typing import cast

import cv2
import numpy as np

from ..estimate import initial_pose
from ..geometry import geometry_to_camera_matrix
from ._detect import Detections, detect_blobs, detect_markers
from ._find import find_bodies
from ._step import FrameSolver
from ._track_inputs import _angle_deg, _matrix_from_quat, _quat_from_matrix, _rotation_about
from ._track_result import InitialPositionWarning, TrackingParams, TrackStatus


def _worst(fit, use) -> float:
    """The largest distance (px) of a used click from a `_click_fit` result's projection
    (inf without a fit or a finite distance)."""
    if fit[0] is None:
        return math.inf
    d = fit[1][use & np.isfinite(fit[1])]
    return float(d.max()) if d.size else math.inf


class _BodyState:
    """What the loop remembers of one body."""

    def __init__(self, name, body, num_frames, slot):
        self.name = name
        self.body = body
        self.slot = slot
        self.n = int(body.markers_mm.shape[0])
        self.radius_mm = np.asarray(body.radius_mm, np.float64)
        self.markers = np.asarray(body.markers_mm, np.float64)
        self.centroid_body = self.markers.mean(axis=0)
        self.last: tuple | None = None  # (frame, quat, trans, R, world (n,3))
        self.before: tuple | None = None
        self.area = np.full(self.n, np.nan)
        self.intensity = np.full(self.n, np.nan)
        self.centroids = np.full((num_frames, self.n, 2), np.nan)
        self.detected = np.full((num_frames, self.n, 2), np.nan)
        self.status = np.full(num_frames, TrackStatus.BAD_FRAME, np.int32)
        self.rms = np.full(num_frames, np.nan)
        self.quat = np.full((num_frames, 4), np.nan)
        self.trans = np.full((num_frames, 3), np.nan)


class _Tracker:
    def __init__(self, bodies: dict, geometry, params: TrackingParams, times, distortion):
        self.bodies = bodies
        self.params = params
        self.times = times
        self.distortion = distortion
        self.solver = FrameSolver([b.markers_mm for b in bodies.values()], geometry,
                                  steps=params.gn_steps)
        self.geometry = geometry
        self.spacing = float(np.mean(np.asarray(geometry.pixel_spacing_mm)))
        self.r_max = max(min(geometry.shape) / 16.0, 3.0)

    # -- prediction ---------------------------------------------------------------------
    def _elapsed(self, f_from, f_to):
        if self.times is None:
            return float(f_to - f_from)
        return float(self.times[f_to] - self.times[f_from])

    def predict(self, st: _BodyState, f):
        """Predicted world markers (eq. 4 generalised to uneven gaps), init pose."""
        f1, q1, t1, r1, x1 = cast(tuple, st.last)  # called once the body has a pose
        x = x1
        if st.before is not None and f - f1 <= self.params.max_extrapolation_frames:
            f0, _, _, _, x0 = st.before
            alpha = self._elapsed(f1, f) / max(self._elapsed(f0, f1), 1e-12)
            x = x1 + alpha * (x1 - x0)
        return x, q1, t1

    def to_image(self, pts):
        px, depth = self.solver.project(pts)
        if self.distortion is not None:
            ok = np.all(np.isfinite(px), axis=-1)
            d = np.full_like(px, np.nan)
            if np.any(ok):
                d[ok] = np.asarray(self.distortion.distort(px[ok]))
            px = d
        return px, depth

    def to_ideal(self, px):
        if self.distortion is None:
            return px
        ok = np.all(np.isfinite(px), axis=-1)
        out = np.full_like(px, np.nan)
        if np.any(ok):
            out[ok] = np.asarray(self.distortion.undistort(px[ok]))
        return out

    def radius_px(self, st: _BodyState, depth):
        """Projected bead radii (px) at the given depths, bounded on both sides: a wild
        provisional pose (a bead near the focal spot) must not ask for huge windows and
        kernels (their cost grows with the square of the radius)."""
        f = float(np.mean(self.solver.f))
        d = np.where(np.isfinite(depth) & (depth > 1e-3), depth, np.nan)
        if not np.any(np.isfinite(d)):
            d = np.full_like(d, f * self.spacing)  # no depth known: the detector plane
        if not np.all(np.isfinite(d)):
            d = np.where(np.isfinite(d), d, np.nanmedian(d))
        cap = np.minimum(np.maximum(self.params.max_magnification * st.radius_mm
                                    / self.spacing, 3.0), self.r_max)
        return np.clip(st.radius_mm * f / d, 0.5, cap)

    # -- one attempt ----------------------------------------------------------------------
    def detect(self, img, st, pred_px, radius, scale=1.0):
        dp = self.params.detection
        window = None
        if scale != 1.0:
            window = int(math.ceil(dp.window_for(float(np.max(radius))) * scale)) | 1
        return detect_markers(img, pred_px, radius, params=dp, previous_area_px=st.area,
                              previous_intensity=st.intensity, window_px=window)

    def detect_all(self, img, states, preds, radii):
        """One `detect_markers` call for the beads of every body (one mosaic, one filter and
        one labelling for the frame; no blob is given to two bodies), split back per body."""
        dp = self.params.detection
        sizes = [st.n for st in states]
        det = detect_markers(
            img, np.concatenate([preds[st.name] for st in states]),
            np.concatenate([radii[st.name] for st in states]), params=dp,
            previous_area_px=np.concatenate([st.area for st in states]),
            previous_intensity=np.concatenate([st.intensity for st in states]))
        out, k = {}, 0
        for st, n in zip(states, sizes):
            sl = slice(k, k + n)
            out[st.name] = Detections(
                centroids_px=det.centroids_px[sl], found=det.found[sl], area_px=det.area_px[sl],
                mean_intensity=det.mean_intensity[sl], score=det.score[sl],
                num_candidates=det.num_candidates[sl], reason=det.reason[sl])
            k += n
        return out

    def register(self, sts, q0, t0, pixels):
        """Solve all given bodies from their inits; returns per-body results."""
        b, nmax = self.solver.shape
        quat = np.tile(np.array([1.0, 0, 0, 0]), (b, 1))
        trans = np.tile(np.array([0.0, 0.0, 1000.0]), (b, 1))
        px = np.zeros((b, nmax, 2))
        w = np.zeros((b, nmax))
        for st in sts:
            k = st.slot
            quat[k], trans[k] = q0[st.name], t0[st.name]
            ideal = self.to_ideal(pixels[st.name])
            ok = np.all(np.isfinite(ideal), axis=1)
            px[k, : st.n] = np.where(ok[:, None], ideal, 0.0)
            w[k, : st.n] = ok
        out = self.solver.solve(quat, trans, px, w)
        res = {}
        for st in sts:
            k = st.slot
            nvis = int(w[k].sum())
            cost = float(out[4][k])
            rms = math.sqrt(cost / nvis) if nvis >= 4 and math.isfinite(cost) else math.inf
            res[st.name] = dict(quat=out[0][k], trans=out[1][k], R=out[2][k],
                                world=out[3][k, : st.n], rms=rms, nvis=nvis,
                                resid=out[5][k, : st.n])
        return res

    def motion_ok(self, st: _BodyState, f, r):
        p = self.params
        if st.last is None:
            return True
        f1, _, t1, r1, _ = st.last
        if self.times is not None:
            dt = self._elapsed(f1, f)
            lim_t = p.max_speed_mm_s * dt + p.motion_margin_mm
            lim_r = p.max_angular_speed_deg_s * dt + p.motion_margin_deg
        elif p.max_step_mm is not None:
            lim_t = p.max_step_mm * (f - f1) + p.motion_margin_mm
            lim_r = math.inf
        else:
            return True
        c1 = r1 @ st.centroid_body + t1
        c = r["R"] @ st.centroid_body + r["trans"]
        return (np.linalg.norm(c - c1) <= lim_t) and (_angle_deg(r["R"], r1) <= lim_r)

    def evaluate(self, st, f, det_px, r):
        """Failure tests; may drop outlying beads. Returns (status or None, result, px)."""
        p = self.params
        px = det_px.copy()
        if r["nvis"] < 4:
            return TrackStatus.TOO_FEW_MARKERS, r, px
        drops = 0
        while r["rms"] > p.max_rms_px and drops < p.drop_outliers and r["nvis"] > 4:
            resid = np.where(np.all(np.isfinite(px), axis=1), r["resid"], -1.0)
            worst = int(np.argmax(resid))
            px[worst] = np.nan
            r = self.register([st], {st.name: r["quat"]}, {st.name: r["trans"]},
                              {st.name: px})[st.name]
            drops += 1
        if r["rms"] > p.max_rms_px:
            return TrackStatus.HIGH_RESIDUAL, r, px
        if not self.motion_ok(st, f, r):
            return TrackStatus.EXCESSIVE_MOTION, r, px
        return None, r, px

    # -- recovery -------------------------------------------------------------------------
    def starts(self, st, f):
        """Start poses for re-matching: the prediction and the last pose, each also turned
        about the beam axis through the body's centroid (the in-plane rotation is what a
        lost body has most likely changed) by ±10°, ±20°, ±30°."""
        _, q_last, t_last, r_last, _ = st.last
        x_pred, _, _ = self.predict(st, f)
        # a rigid pose for the extrapolated points: last rotation, shifted to their centroid
        t_pred = t_last + (x_pred.mean(axis=0) - st.last[4].mean(axis=0))
        axis = self.solver.frame[2]
        out = []
        for angle in (0.0, 10.0, -10.0, 20.0, -20.0, 30.0, -30.0):
            rot = _rotation_about(axis, math.radians(angle))
            for t0 in (t_pred, t_last):
                c = r_last @ st.centroid_body + t0
                r = rot @ r_last
                t = c - r @ st.centroid_body
                out.append((_quat_from_matrix(r), t))
        return out

    def _assign(self, pred, blobs, gate):
        """Each marker to its nearest free blob within `gate` px (greedy by distance)."""
        px = np.full(pred.shape, np.nan)
        if not len(blobs):
            return px
        d = np.linalg.norm(pred[:, None, :] - blobs[None, :, :], axis=2)
        d = np.where(np.isfinite(d), d, np.inf)
        used = set()
        for flat in np.argsort(d, axis=None):
            m, k = np.unravel_index(flat, d.shape)
            if d[m, k] > gate:
                break
            if np.isfinite(px[m, 0]) or k in used:
                continue
            px[m] = blobs[k]
            used.add(k)
        return px

    def rematch(self, img, st, f, blobs, starts):
        """Full-frame re-matching to the body model.

        For every start pose the projected markers are shifted in the image so that one
        marker lands on one blob (every marker–blob pair is a hypothesis); the shift that puts
        the most markers within a few pixels of a blob wins (a RANSAC-like vote, exhaustive
        because it is small: markers × blobs shifts per start). Its matches seed the
        registration, refined by two rounds of nearest-blob re-assignment, then the beads are
        measured again in normal windows and the failure tests applied.
        """
        p = self.params
        if len(blobs) < 4:
            return None
        best = None  # (inliers, -spread, matched px, q, t)
        for q0, t0 in starts:
            world = st.markers @ _matrix_from_quat(q0).T + t0
            pred, depth = self.to_image(world)
            ok = np.all(np.isfinite(pred), axis=1)
            if ok.sum() < 4:
                continue
            radius = float(np.median(self.radius_px(st, depth)))
            tol = max(2.0 * radius, 4.0)
            pr = pred[ok]
            shifts = (blobs[None, :, :] - pr[:, None, :]).reshape(-1, 2)  # (n·B, 2)
            moved = pr[None, :, :] + shifts[:, None, :]  # (S, n, 2)
            dist = np.linalg.norm(moved[:, :, None, :] - blobs[None, None, :, :], axis=3)
            dmin = dist.min(axis=2)  # (S, n)
            inl = (dmin < tol).sum(axis=1)
            score = inl - (np.where(dmin < tol, dmin, 0.0).sum(axis=1) / (tol * st.n + 1.0))
            k = int(np.argmax(score))
            if best is None or score[k] > best[0]:
                best = (score[k], q0, t0, pred + shifts[k], tol)
        if best is None or best[0] < 4:
            return None
        _, q, t, pred, tol = best
        px = self._assign(pred, blobs, tol)
        r = None
        for _ in range(3):
            if np.count_nonzero(np.all(np.isfinite(px), axis=1)) < 4:
                return None
            r = self.register([st], {st.name: q}, {st.name: t}, {st.name: px})[st.name]
            q, t = r["quat"], r["trans"]
            pred, _ = self.to_image(r["world"])
            px = self._assign(pred, blobs, max(3.0 * p.max_rms_px + 2.0, 3.0))
        return self.remeasure(img, st, f, q, t, cast(dict, r)["world"])  # the loop ran

    def remeasure(self, img, st, f, q, t, world):
        """After a full-frame match: the beads measured in normal windows around the matched
        pose's projections `world (n,3)`, registered from `(q, t)` and put through the
        failure tests. `(status or None, registration, used pixels, detections)`."""
        pred, depth = self.to_image(world)
        det = self.detect(img, st, pred, self.radius_px(st, depth))
        r = self.register([st], {st.name: q}, {st.name: t},
                          {st.name: det.centroids_px})[st.name]
        status, r, used_px = self.evaluate(st, f, det.centroids_px, r)
        return status, r, used_px, det

    def identify(self, img, st, f, blobs):
        """Recovery without a pose prior: `find_bodies` on the frame's free blobs (which blob
        is which bead, any orientation), at the noise level of this body's tracked frames and
        within ±30 % of its last magnification; then the beads are measured in normal windows
        around the identified blobs and the failure tests applied, as after `rematch`. For a
        body that came back turned further than `rematch`'s starts (±30° about the beam)."""
        if len(blobs) < 4 or st.last is None:
            return None
        # the noise level: twice the per-axis error of the tracked frames (their RMS over
        # 2n coordinates and 6 fitted DOF), at least 0.05 px; a tighter gate loses beads whose
        # centroids touching shadows bias by tenths of a pixel
        rms = st.rms[np.isfinite(st.rms) & (st.status <= TrackStatus.REDETECTED)]
        dof = 2.0 * st.n
        sigma = max(2.0 * float(np.median(rms)) * math.sqrt(dof / max(dof - 6.0, 1.0)), 0.05) \
            if rms.size else 0.3
        depth = float(np.median(self.solver.project(st.last[4])[1]))
        mag = self.geometry.sid_mm / depth if math.isfinite(depth) and depth > 0 else 1.5
        match = find_bodies(img, {st.name: st.body}, self.geometry, distortion=self.distortion,
                            blobs_px=blobs, sigma_px=sigma,
                            magnification=(max(mag / 1.3, 1e-3), mag * 1.3))[0]
        if not match.found:
            return None
        q = np.asarray(match.pose.quaternion_wxyz, np.float64)
        t = np.asarray(match.pose.translation_mm, np.float64)
        return self.remeasure(img, st, f, q, t, st.markers @ _matrix_from_quat(q).T + t)

    # -- the loop -------------------------------------------------------------------------
    def accept(self, st, f, r, px, det, status):
        st.status[f] = status
        st.centroids[f] = px
        st.rms[f] = r["rms"]
        st.quat[f], st.trans[f] = r["quat"], r["trans"]
        if st.last is not None and st.last[0] != f:
            st.before = st.last
        st.last = (f, r["quat"], r["trans"], r["R"], r["world"])
        ok = np.all(np.isfinite(px), axis=1)
        st.area = np.where(ok, det.area_px, st.area)
        st.intensity = np.where(ok, det.mean_intensity, st.intensity)

    def _pnp_start(self, st, ideal, use):
        """A start pose from ideal pixels `ideal (n,2)` of the beads in `use` by OpenCV's
        SQPnP (no compilation: the clicked first frame needs no `initial_pose` executable),
        as world `(quat, trans)`, or None where it fails. The registration refines it."""
        if np.count_nonzero(use) < 4:
            return None
        cam, rot, trans = geometry_to_camera_matrix(self.geometry)  # x_cam = rot X + trans
        try:
            ok, rvec, tvec = cv2.solvePnP(
                np.ascontiguousarray(st.markers[use], np.float64).reshape(-1, 1, 3),
                np.ascontiguousarray(ideal[use], np.float64).reshape(-1, 1, 2), cam, None,
                flags=cv2.SOLVEPNP_SQPNP)
        except cv2.error:
            return None
        if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            return None
        body_rot = rot.T @ cv2.Rodrigues(rvec)[0]
        body_trans = rot.T @ (np.asarray(tvec, np.float64).ravel() - trans)
        return _quat_from_matrix(body_rot), body_trans

    def _click_fit(self, st, clicks, use):
        """Provisional pose from the clicks in `use`: the registration result and every
        bead's distance (px) from its click (NaN where no click), or (None, None). Started
        from SQPnP (`_pnp_start`); from `initial_pose` where SQPnP fails or its fit leaves a
        click beyond `click_tolerance_px` (the better of the two fits is kept then), so that
        a start SQPnP gets wrong costs a compile, not a rejected click."""
        px = np.where(use[:, None], clicks, np.nan)
        ideal = self.to_ideal(px)
        fit = self._fit_from(st, clicks, px,
                             self._pnp_start(st, ideal, use & np.all(np.isfinite(ideal), axis=1)))
        if _worst(fit, use) <= self.params.click_tolerance_px:
            return fit
        pose0 = initial_pose(st.body, ideal, self.geometry, mask=use)
        other = self._fit_from(st, clicks, px, (np.asarray(pose0.quaternion_wxyz),
                                                np.asarray(pose0.translation_mm)))
        if other[0] is None:
            return fit
        return fit if fit[0] is not None and _worst(fit, use) <= _worst(other, use) else other

    def _fit_from(self, st, clicks, px, start):
        """`_click_fit`'s registration from `start` `(quat, trans)` (or None)."""
        if start is None:
            return None, None
        q0, t0 = start
        if not (np.all(np.isfinite(q0)) and np.all(np.isfinite(t0))):
            return None, None
        r = self.register([st], {st.name: q0}, {st.name: t0}, {st.name: px})[st.name]
        if not math.isfinite(r["rms"]):
            return None, None
        pred, _ = self.to_image(r["world"])
        with np.errstate(invalid="ignore"):
            dist = np.linalg.norm(pred - clicks, axis=1)
        return r, np.where(np.isfinite(dist), dist, np.nan)

    def consistent_clicks(self, st, clicks):
        """The registration's residual test on the clicks themselves: a click farther than
        `click_tolerance_px` from where the others put it is dropped (leave-one-out: the
        click whose removal fits the rest best), while ≥ 4 remain. Returns the provisional
        registration and the mask of the clicks kept; raises naming the worst clicks when
        no consistent subset is found."""
        tol = self.params.click_tolerance_px
        use = np.all(np.isfinite(clicks), axis=1)
        r, dist = self._click_fit(st, clicks, use)
        first = dist
        dropped = []
        for _ in range(max(self.params.drop_outliers, 2) + 1):
            if r is not None and dist is not None and np.nanmax(np.where(use, dist, np.nan)) <= tol:
                for text in dropped:  # only once the rest is known to be consistent
                    warnings.warn(text, InitialPositionWarning, stacklevel=4)
                return r, use
            if use.sum() <= 4:
                break
            best = None
            for i in np.nonzero(use)[0]:
                m2 = use.copy()
                m2[i] = False
                r2, d2 = self._click_fit(st, clicks, m2)
                if r2 is None or d2 is None:
                    continue
                worst = float(np.nanmax(np.where(m2, d2, np.nan)))
                if best is None or worst < best[0]:
                    best = (worst, i, r2, d2)
            if best is None:
                break
            _, i, r, dist = best
            use = use.copy()
            use[i] = False
            dropped.append(
                f"track: body {st.name!r}: the initial position of bead {i} "
                f"({clicks[i, 0]:.6g}, {clicks[i, 1]:.6g}) is {dist[i]:.3g} px from where the "
                f"other {int(use.sum())} put it (tolerance {tol:g} px); it is ignored and the "
                f"bead is searched for at the position predicted by the others.")
        if first is None:
            detail = "no pose fits them"
        else:
            order = [int(i) for i in np.argsort(-np.nan_to_num(first, nan=-1.0))[:3]
                     if np.isfinite(first[i])]
            detail = "largest residuals: " + ", ".join(
                f"bead {i} ({clicks[i, 0]:.6g}, {clicks[i, 1]:.6g}) {first[i]:.3g} px"
                for i in order)
        raise ValueError(
            f"track: body {st.name!r} could not be registered in the first frame: its initial "
            f"positions do not fit the body model ({detail}; tolerance {tol:g} px). Check the "
            f"initial positions (u = column, v = row, top-left pixel centre at (0, 0)), the "
            f"marker order and the geometry.")

    def first_frame(self, img, states, initial, wanted=None):
        """Register every body in the first frame from `initial` (`{name: (n, 2)}`, NaN: no
        usable position); `wanted` (`{name: (n,) bool}`) marks the beads to search for even
        without a usable position (a click that was outside the image)."""
        for st in states:
            clicks = initial[st.name]
            clicked = np.all(np.isfinite(clicks), axis=1)
            if wanted is not None:
                clicked = clicked | wanted[st.name]
            # a provisional pose from the (consistent) clicks gives the depth, hence the bead
            # radius in px, and the positions of clicks that were dropped
            r0, use = self.consistent_clicks(st, clicks)
            q0, t0 = r0["quat"], r0["trans"]
            pred, depth = self.to_image(r0["world"])
            radius = self.radius_px(st, depth)
            start = np.where(use[:, None], clicks, np.where(clicked[:, None], pred, np.nan))
            det = self.detect(img, st, start, radius)
            r = self.register([st], {st.name: q0}, {st.name: t0},
                              {st.name: det.centroids_px})[st.name]
            st.detected[0] = det.centroids_px
            status, r, px = self.evaluate(st, 0, det.centroids_px, r)
            if status is None:
                self.accept(st, 0, r, px, det, TrackStatus.TRACKED)
            else:
                msgs = det.messages()
                missing = "; ".join(f"bead {i}: {msgs[i]}" for i in range(st.n)
                                    if clicked[i] and not det.found[i])
                raise ValueError(
                    f"track: body {st.name!r} could not be registered in the first frame "
                    f"({status.message}; {det.num_found} of {st.n} beads found, rms "
                    f"{r['rms']:.3g} px{'; ' + missing if missing else ''}). Check the initial "
                    f"positions (u = column, v = row, top-left pixel centre at (0, 0)), the "
                    f"marker order, the polarity "
                    f"('{self.params.detection.polarity}') and the geometry.")

    def frame(self, img, f, states):
        p = self.params
        preds, q0, t0, radii = {}, {}, {}, {}
        for st in states:
            x, q, t = self.predict(st, f)
            pred, depth = self.to_image(x)
            preds[st.name], q0[st.name], t0[st.name] = pred, q, t
            radii[st.name] = self.radius_px(st, depth)
        dets = self.detect_all(img, states, preds, radii)
        res = self.register(states, q0, t0, {k: d.centroids_px for k, d in dets.items()})
        blobs = None
        for st in states:
            det = dets[st.name]
            st.detected[f] = det.centroids_px
            status, r, px = self.evaluate(st, f, det.centroids_px, res[st.name])
            if status is None:
                self.accept(st, f, r, px, det, TrackStatus.TRACKED)
                continue
            # recovery 1: widen the search windows around the prediction
            det = self.detect(img, st, preds[st.name], radii[st.name], scale=p.widen_factor)
            r = self.register([st], q0, t0, {st.name: det.centroids_px})[st.name]
            st.detected[f] = det.centroids_px
            status2, r, px = self.evaluate(st, f, det.centroids_px, r)
            if status2 is None:
                self.accept(st, f, r, px, det, TrackStatus.WIDENED)
                continue
            # recovery 2: every bead-like blob in the frame, re-matched to the body model
            if p.full_frame_recovery:
                if blobs is None:
                    rad = float(np.median(np.concatenate([radii[s.name] for s in states])))
                    blobs = detect_blobs(img, rad, params=p.detection, max_blobs=400)
                # blobs claimed by the bodies already tracked in this frame are not candidates
                free = blobs
                for other in states:
                    if other is not st and other.status[f] <= TrackStatus.REDETECTED:
                        c = other.centroids[f][np.all(np.isfinite(other.centroids[f]), axis=1)]
                        if len(c) and len(free):
                            d = np.linalg.norm(free[:, None] - c[None], axis=2).min(axis=1)
                            free = free[d > 2.0]
                # re-matching from the last pose, then (recovery 3) identification without a
                # pose prior (find_bodies)
                found = False
                for attempt in (lambda: self.rematch(img, st, f, free, self.starts(st, f)),  # noqa: B023 (called in this iteration)
                                lambda: self.identify(img, st, f, free)):  # noqa: B023 (called in this iteration)
                    cand = attempt()
                    if cand is not None:
                        status3, r3, px3, det3 = cand
                        st.detected[f] = det3.centroids_px
                        if status3 is None:
                            self.accept(st, f, r3, px3, det3, TrackStatus.REDETECTED)
                            found = True
                            break
                if found:
                    continue
            st.status[f] = status
            st.rms[f] = res[st.name]["rms"] if math.isfinite(res[st.name]["rms"]) else np.nan
