"""What `track` takes and returns: its parameters (`TrackingParams`), per-frame statuses
(`TrackStatus`) with their messages, the result (`Track`) and the warning for an unused
initial position."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..estimate import CodedStatus
from ._detect import DetectionParams


class InitialPositionWarning(UserWarning):
    """An initial (clicked) bead position was not used: outside the image, not finite, or
    inconsistent with the body model and the other clicks (the warning names the body and
    the bead index)."""


class TrackStatus(CodedStatus):
    """Per-frame, per-body outcome of the tracking loop (the core solver's own statuses are
    in `Track.fits[name].status`)."""

    TRACKED = 0
    WIDENED = 1
    REDETECTED = 2
    TOO_FEW_MARKERS = 3
    HIGH_RESIDUAL = 4
    EXCESSIVE_MOTION = 5
    BAD_FRAME = 6

    @classmethod
    def _message_table(cls) -> dict:
        return _MESSAGES

    @property
    def tracked(self) -> bool:
        return self <= TrackStatus.REDETECTED


_MESSAGES = {
    TrackStatus.TRACKED: "tracked",
    TrackStatus.WIDENED: "tracked after widening the search windows",
    TrackStatus.REDETECTED: "tracked after full-frame detection and re-matching to the body "
    "model (from the last pose, or identified with no pose prior)",
    TrackStatus.TOO_FEW_MARKERS: "lost: fewer than 4 beads identified (occluded, out of the "
    "field of view or not detectable)",
    TrackStatus.HIGH_RESIDUAL: "lost: the registration error stayed above max_rms_px",
    TrackStatus.EXCESSIVE_MOTION: "lost: the pose moved more than is plausible since the last "
    "tracked frame",
    TrackStatus.BAD_FRAME: "bad frame: unreadable, wrong shape or dtype, or blank/saturated",
}


@dataclasses.dataclass(frozen=True)
class TrackingParams:
    """Settings of the tracking loop.

    Attributes:
        detection: `DetectionParams` (window size, LoG σ, γ, ranking weights, polarity).
        max_rms_px: failure test (ii), the largest acceptable RMS reprojection error, pixels.
        max_speed_mm_s, max_angular_speed_deg_s: failure test (iii): the plausible speed of a
            body (its marker centroid) and angular speed; with the frame times they bound the
            motion between tracked frames.
        motion_margin_mm, motion_margin_deg: added to the motion bound (covers the pose noise,
            mostly out of plane).
        max_step_mm: motion bound per frame when no frame times are known (None: test off).
        widen_factor: search-window scale of the first recovery stage.
        full_frame_recovery: run the full-frame recovery stages (every blob of the frame
            re-matched from the last pose, then identified with no pose prior).
        drop_outliers: up to this many worst beads may be dropped when the fit is poor: in
            the loop when the RMS error exceeds `max_rms_px`, and in the final solve when a
            frame fails its χ² test (status HIGH_RESIDUAL), while at least 5 beads remain.
        max_extrapolation_frames: beyond this many frames since the last tracked one, the
            prediction stops extrapolating the velocity (holds the last pose).
        gn_steps: Gauss–Newton steps of the per-frame registration.
        final_solve: run `solve_sequence` over the accepted centroids (covariances, statuses).
        click_tolerance_px: the first frame's consistency test of the initial positions: a
            click whose reprojection residual under the provisional pose of the others exceeds
            this many pixels is dropped (with an `InitialPositionWarning` naming it), while at
            least 4 remain.
        max_magnification: the projected bead radius used for search windows and kernels is
            bounded by `max_magnification · radius_mm / pixel spacing` (and by 1/16 of the
            smaller image side), so that a poor provisional pose can never ask for huge
            windows.
    """

    detection: DetectionParams = dataclasses.field(default_factory=DetectionParams)
    max_rms_px: float = 1.0
    max_speed_mm_s: float = 1500.0
    max_angular_speed_deg_s: float = 720.0
    motion_margin_mm: float = 5.0
    motion_margin_deg: float = 5.0
    max_step_mm: float | None = None
    widen_factor: float = 2.5
    full_frame_recovery: bool = True
    drop_outliers: int = 2
    max_extrapolation_frames: int = 5
    gn_steps: int = 6
    final_solve: bool = True
    click_tolerance_px: float = 10.0
    max_magnification: float = 4.0

    def __post_init__(self):
        for name in ("max_rms_px", "max_speed_mm_s", "max_angular_speed_deg_s", "widen_factor",
                     "click_tolerance_px", "max_magnification"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"TrackingParams: {name} must be positive; got {v!r}.")
        if self.widen_factor < 1:
            raise ValueError("TrackingParams: widen_factor must be ≥ 1.")
        if self.max_step_mm is not None and not self.max_step_mm > 0:
            raise ValueError("TrackingParams: max_step_mm must be positive or None.")


@dataclasses.dataclass
class Track:
    """Result of `track`: per body name, arrays over frames.

    Attributes:
        poses: `Pose` batched over frames (world-from-body); NaN where the body was not
            tracked. From the final `solve_sequence` when `final_solve` is on.
        fits: `PoseFit` of the final solve (covariances, core statuses), or None.
        centroids_px: `(T, n, 2)` accepted bead centroids `(u, v)` (NaN: not used).
        detected_px: `(T, n, 2)` what detection returned in the last attempt of each frame,
            accepted or not (for quality control; never lost).
        status: `(T,)` `TrackStatus` codes.
        rms_px: `(T,)` RMS reprojection error of the loop's registration.
        times_s: `(T,)` frame times, or None.
        bodies: the bodies by name.
    """

    poses: dict
    fits: dict
    centroids_px: dict
    detected_px: dict
    status: dict
    rms_px: dict
    times_s: np.ndarray | None
    bodies: dict

    @property
    def names(self) -> list[str]:
        return list(self.bodies)

    @property
    def num_frames(self) -> int:
        return int(next(iter(self.status.values())).shape[0])

    def tracked(self, name: str) -> np.ndarray:
        """`(T,)` bool: frames where `name` was tracked (any recovery stage)."""
        return self.status[name] <= TrackStatus.REDETECTED

    def messages(self, name: str) -> list[str]:
        return list(TrackStatus.messages(self.status[name]))

    def summary(self) -> str:
        lines = [f"{self.num_frames} frame(s)"]
        for name in self.bodies:
            st = self.status[name]
            lines.append(f"  {name}: {np.mean(st <= TrackStatus.REDETECTED) * 100:.2f}% "
                         f"tracked")
            for s in TrackStatus:
                k = int(np.sum(st == s))
                if k:
                    lines.append(f"    {s.name:<18} {k:>7}  {s.message}")
        return "\n".join(lines)


