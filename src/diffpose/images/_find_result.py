"""What `find_bodies` returns: per body a `BodyMatch` (which blob is which bead, the pose, the
confidence) with its `MatchStatus`."""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

from ..estimate import PoseFit
from ..geometry import Pose


class MatchStatus(enum.IntEnum):
    """Outcome of `find_bodies` for one body (0 = found)."""

    FOUND = 0
    AMBIGUOUS = 1
    LOW_CONFIDENCE = 2
    NOT_FOUND = 3
    OUT_OF_RANGE = 4
    TOO_FEW_BLOBS = 5
    NO_BLOBS = 6


@dataclasses.dataclass(frozen=True)
class BodyMatch:
    """One body found (or not) in one image by `find_bodies`.

    Attributes:
        name: the body's name.
        pose: world-from-body `Pose` (NaN when not `FOUND`).
        pixels: `(n, 2)` the blob `(u, v)` of each bead in the body's marker order, in the
            image as given (distorted, when a distortion model is used); NaN = not seen. All
            NaN unless the status is `FOUND`.
        blob_index: `(n,)` index of each bead's blob in `blobs_px` (−1: not seen).
        num_inliers: beads matched to a blob.
        rms_px: RMS reprojection error of the refined pose on its inliers, pixels.
        margin: log-likelihood ratio of the scene with the best hypothesis over the scene
            with the best conflicting one (or with the body "not in the image"), the other
            undecided bodies explained as well as each can be in both; `inf` is never
            reported.
        confidence: `1 / (1 + exp(-margin))`, the probability of the reported labelling
            against its runner-up under the inlier/clutter model.
        ambiguous: the runner-up was within `min_margin` (or the pose has a mirror
            solution that fits as well).
        status: `MatchStatus` code; `message` says what was (not) found.
        fit: the refined `PoseFit` (covariance at the calibrated noise), or None.
        blobs_px: `(k, 2)` every blob detected in the frame (shared by all bodies).
    """

    name: str
    pose: Pose
    pixels: np.ndarray
    blob_index: np.ndarray
    num_inliers: int
    rms_px: float
    margin: float
    confidence: float
    ambiguous: bool
    status: MatchStatus
    message: str
    fit: PoseFit | None = None
    blobs_px: np.ndarray | None = None

    @property
    def found(self) -> bool:
        return self.status == MatchStatus.FOUND


# --- input checks --------------------------------------------------------------------------
