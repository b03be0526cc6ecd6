"""Per-frame status codes of the pose solvers."""

from __future__ import annotations

import enum

import numpy as np


class CodedStatus(enum.IntEnum):
    """Base of the package's per-frame outcome codes (`Status` here, `images.TrackStatus`):
    integers stored per frame in arrays, each with a readable `message`. A subclass lists its
    members and returns its message table from `_message_table`."""

    @classmethod
    def _message_table(cls) -> dict:
        raise NotImplementedError(f"{cls.__name__} has no message table")

    @property
    def message(self) -> str:
        return type(self)._message_table()[self]

    @classmethod
    def messages(cls, codes) -> np.ndarray:
        """Readable message for every entry of an integer code array (same shape, object)."""
        arr = np.asarray(codes)
        out = np.empty(arr.shape, dtype=object)
        for idx, c in np.ndenumerate(arr):
            out[idx] = cls(int(c)).message
        return out


class Status(CodedStatus):
    """Why a frame's pose can or cannot be trusted. Stored per frame as an integer array.

    The codes are ordered by precedence: a frame gets the first that applies.
    """

    OK = 0
    TOO_FEW_MARKERS = 1
    DEGENERATE_MARKERS = 2
    BEHIND_SOURCE = 3
    NOT_CONVERGED = 4
    HIGH_RESIDUAL = 5
    AMBIGUOUS = 6
    INTERPOLATED = 7
    NONLINEAR = 8

    @classmethod
    def _message_table(cls) -> dict:
        return _MESSAGES


_MESSAGES = {
    Status.OK: "ok",
    Status.TOO_FEW_MARKERS: "fewer than 4 visible markers: the pose is not determined "
    "(no pose is reported)",
    Status.DEGENERATE_MARKERS: "the visible markers are collinear: the rotation about their "
    "line is not determined (no pose is reported)",
    Status.BEHIND_SOURCE: "the solution puts markers on or behind the source plane",
    Status.NOT_CONVERGED: "the least-squares solver did not converge within max_steps",
    Status.HIGH_RESIDUAL: "the reprojection error is above the threshold (chi-square test at "
    "the given or estimated noise level, or max_rms_px), or a centroid lies more than one "
    "image size outside the image: a marker may be mislabelled or mislocated",
    Status.AMBIGUOUS: "a second, distinct pose fits the points almost as well (mirror "
    "solution of a near-planar layout); see PoseFit.alternative",
    Status.INTERPOLATED: "no usable markers in this frame: the pose is bridged by the motion "
    "prior of solve_smoothed (its covariance says how well)",
    Status.NONLINEAR: "the linearisation is poor, so the covariance and its confidence regions "
    "are not calibrated: a pose many covariance SDs away fits the points almost as well (a "
    "near face-on planar body: its two mirror minima merging; set by solve_sequence), or the "
    "cost at the covariance's 2-sigma points departs from the quadratic prediction by more "
    "than the threshold (few beads or large noise; set by check_linearisation); sample the "
    "posterior (sample_posterior) for this frame",
}


def status_messages(status) -> np.ndarray:
    """Readable message for every entry of an integer status array (same shape)."""
    return Status.messages(status)
