"""Images: bead identification and measurement (thesis §2.2.2) and the tracking loop (Fig. 2-3)."""

from ._detect import detect_blobs as detect_blobs
from ._detect import detect_markers as detect_markers
from ._detect_params import DetectionParams as DetectionParams
from ._detect_params import Detections as Detections
from ._filters import log_kernel as log_kernel
from ._find import find_bodies as find_bodies
from ._find_result import BodyMatch as BodyMatch
from ._find_result import MatchStatus as MatchStatus
from ._track import track as track
from ._track_result import InitialPositionWarning as InitialPositionWarning
from ._track_result import Track as Track
from ._track_result import TrackingParams as TrackingParams
from ._track_result import TrackStatus as TrackStatus
