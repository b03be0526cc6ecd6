"""The tracking loop of thesis Figure 2-3 for one or more bodies, without stopping for the user.

Per frame and body: predict each marker's 3D position by linear extrapolation (eq. 4),
project it to centre the search windows, identify and measure the beads (`detect_markers`),
register the body warm-started from its last pose, and apply the three failure tests of
§2.2.2 (≥ 4 beads, registration error, plausible motion). Where the thesis re-initialises by
hand, this loop recovers by itself: it drops the worst bead when one bead spoils the fit,
widens the search windows, then detects every bead-like blob in the frame and re-matches
them to the body model (ICP-style: project, assign, re-solve, from the last pose turned by
up to ±30° about the beam), and finally identifies the body among those blobs with no pose
prior (`find_bodies`, the code that starts a track without clicks). Frames that still fail
are reported with their reason and the loop goes on.

After the loop, every body's accepted centroids are solved together by `solve_sequence`
(warm-started from the loop's poses), which gives the reported poses, covariances and the
core's own per-frame statuses.

This module holds the entry point `track` (argument handling, the frame loop, the final solve);
the per-body state and per-frame decisions (prediction, failure tests, recovery) are
`_tracker.py`.
"""

from __future__ import annotations

import sys
from typing import Mapping, Sequence

import numpy as np

from ..estimate import Status, solve_sequence
from ..geometry import Pose, RigidBody, XrayGeometry, pixel_distortion
from ._find import initial_pixels
from ._track_inputs import (
    _check_bodies,
    _check_clicks_in_image,
    _check_initial,
    _frame_times,
    _read_frame,
)
from ._track_result import InitialPositionWarning, Track, TrackingParams, TrackStatus
from ._tracker import _BodyState, _Tracker

__all__ = ["TrackStatus", "TrackingParams", "Track", "track", "InitialPositionWarning"]


def _progress(total, enabled):
    if enabled is None:
        enabled = total >= 500 and sys.stderr.isatty()
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="track", unit="frame", leave=False)


def track(frames, bodies: Sequence[RigidBody] | Mapping[str, RigidBody], geometry: XrayGeometry,
          initial_px=None, *, params: TrackingParams | None = None, times_s=None, fps=None,
          distortion=None, sigma_px=None, progress: bool | None = None) -> Track:
    """Track one or more bead-marked bodies through a radiograph sequence (thesis Fig. 2-3).

    Arguments:
        frames: `(T, H, W)` array, a `diffpose.io.Radiographs` (read lazily, one frame at a
            time; its frame times are used when `times_s`/`fps` are not given), or any
            sequence of `(H, W)` arrays.
        bodies: named `RigidBody` objects (a list using each body's `name`, or a dict).
        geometry: the calibrated `XrayGeometry` (ideal pinhole; see `distortion`).
        initial_px: `{name: (n, 2)}` the beads' `(u, v)` in the first frame (the thesis'
            clicks), one row per marker in the body's order, NaN for beads not visible; at
            least 4 per body. Detection refines them. `None`: found automatically in the
            first frame by `find_bodies` (a `ValueError` if a body is not found confidently).
        params: `TrackingParams`.
        times_s, fps: frame times (s) or a constant frame rate, for the motion test and the
            extrapolation over gaps; neither: frames are taken as evenly spaced and the motion
            test uses `params.max_step_mm` (off by default).
        distortion: optional distortion model: a pixel-to-pixel one with `distort(px)` and
            `undistort(px)` on `(k, 2)` pixel arrays (`IntensifierDistortion`,
            `BrownConradyPixels`, XMALab's `LookupDistortion`), or a `BrownConrady` in
            normalised coordinates, adapted with `geometry`'s camera matrix
            (`pixel_distortion`): detection works in the distorted image, registration on
            undistorted centroids.
        sigma_px: centroid noise for the final solve's covariances (None: estimated).
        progress: show a progress bar (None: on for ≥ 500 frames on a terminal).

    Returns:
        `Track`. Every frame gets a status per body; tracking goes on past bad and lost frames.
    """
    params = TrackingParams() if params is None else params
    if not isinstance(geometry, XrayGeometry):
        raise TypeError(f"track: geometry must be an XrayGeometry; got "
                        f"{type(geometry).__name__}.")
    bodies = _check_bodies(bodies)
    initial = None if initial_px is None else _check_initial(initial_px, bodies)
    if hasattr(frames, "geometry_hints") and hasattr(frames, "frames"):  # io.Radiographs
        if times_s is None and fps is None and frames.times_s is not None:
            t = np.asarray(frames.times_s, dtype=np.float64)
            if t.shape[0] == len(frames.frames) and np.all(np.diff(t) > 0):
                times_s = t
        frames = frames.frames
    if getattr(frames, "ndim", None) == 2:
        raise ValueError(f"track: frames must be a sequence of images (T, H, W); got one 2D "
                         f"image of shape {tuple(frames.shape)} (for a single frame pass "
                         f"frames[None]).")
    if getattr(frames, "ndim", 3) not in (3,) and not isinstance(frames, (list, tuple)):
        raise ValueError(f"track: frames must have shape (T, H, W); got shape "
                         f"{tuple(frames.shape)}.")
    try:
        num = len(frames)
    except TypeError:
        raise TypeError("track: frames must be an array (T, H, W), a Radiographs object or a "
                        "sequence of 2D arrays.") from None
    if num == 0:
        raise ValueError("track: no frames.")
    try:
        distortion = pixel_distortion(distortion, geometry)
    except TypeError as err:
        raise TypeError(f"track: {err}") from None
    times = _frame_times(times_s, fps, num)
    tracker = _Tracker(bodies, geometry, params, times, distortion)
    states = [_BodyState(name, b, num, k) for k, (name, b) in enumerate(bodies.items())]

    img0, why = _read_frame(frames, 0, None)
    if img0 is None:
        raise ValueError(f"track: the first frame is not usable ({why}); tracking starts from "
                         f"the first frame's initial positions.")
    shape = img0.shape
    if tuple(shape) != tuple(geometry.shape):
        raise ValueError(f"track: the frames are {shape[0]} × {shape[1]} (rows × columns) but "
                         f"geometry.shape is {tuple(geometry.shape)}; the calibration must be "
                         f"for these images (crop/bin the images or the geometry to match).")
    if initial is None:  # no clicks: every body identified in the first frame
        initial = _check_initial(initial_pixels(img0, bodies, geometry, detection=params.detection,
                                                distortion=distortion), bodies)
    # the first frame's bead positions: the user's clicks, checked against the image
    initial, wanted = _check_clicks_in_image(initial, shape)
    bar = _progress(num, progress)
    tracker.first_frame(img0, states, initial, wanted)
    if bar is not None:
        bar.update(1)
    for f in range(1, num):
        img, why = _read_frame(frames, f, shape)
        if img is None:
            for st in states:
                st.status[f] = TrackStatus.BAD_FRAME
        else:
            tracker.frame(img, f, states)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()

    poses, fits = {}, {}
    for st in states:
        ok = st.status <= TrackStatus.REDETECTED
        loop_pose = Pose(np.where(ok[:, None], st.quat, np.nan),
                         np.where(ok[:, None], st.trans, np.nan))
        if params.final_solve and np.any(ok):
            ideal = tracker.to_ideal(st.centroids.reshape(-1, 2)).reshape(st.centroids.shape)
            ideal = np.where(ok[:, None, None], ideal, np.nan)
            # init for lost frames: any tracked pose (their pixels are NaN anyway)
            k = int(np.argmax(ok))
            qi = np.where(ok[:, None], st.quat, st.quat[k])
            ti = np.where(ok[:, None], st.trans, st.trans[k])
            fit = solve_sequence(st.body, ideal, geometry, init=Pose(qi, ti), sigma_px=sigma_px)
            # A bead spoiled by a partial occlusion or an overlapping blob fails the final χ²
            # test although it passed the loop's max_rms_px: drop the worst bead of such
            # frames (while ≥ 5 remain) and solve again (same shapes: no recompilation).
            for _ in range(params.drop_outliers):
                high = np.asarray(fit.status) == Status.HIGH_RESIDUAL
                nvis = np.count_nonzero(np.all(np.isfinite(ideal), axis=2), axis=1)
                redo = high & (nvis >= 5)
                if not np.any(redo):
                    break
                res = np.linalg.norm(np.nan_to_num(np.asarray(fit.residuals_px), nan=-1.0),
                                     axis=2)
                worst = np.argmax(res, axis=1)
                for f in np.nonzero(redo)[0]:
                    ideal[f, worst[f]] = np.nan
                    st.centroids[f, worst[f]] = np.nan
                qi = np.where(np.isfinite(np.asarray(fit.pose.quaternion_wxyz)),
                              np.asarray(fit.pose.quaternion_wxyz), qi)
                ti = np.where(np.isfinite(np.asarray(fit.pose.translation_mm)),
                              np.asarray(fit.pose.translation_mm), ti)
                fit = solve_sequence(st.body, ideal, geometry, init=Pose(qi, ti),
                                     sigma_px=sigma_px)
            fits[st.name] = fit
            poses[st.name] = fit.pose
        else:
            fits[st.name] = None
            poses[st.name] = loop_pose
    return Track(poses=poses, fits=fits,
                 centroids_px={st.name: st.centroids for st in states},
                 detected_px={st.name: st.detected for st in states},
                 status={st.name: st.status for st in states},
                 rms_px={st.name: st.rms for st in states}, times_s=times,
                 bodies=dict(bodies))
