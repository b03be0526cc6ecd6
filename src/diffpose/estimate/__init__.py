"""Estimation: residuals, initialisation, pose solvers, statuses and information."""

from ._fit import PoseFit as PoseFit
from ._fit import to_detector_frame as to_detector_frame
from ._information import check_linearisation as check_linearisation
from ._information import crlb as crlb
from ._residuals import ray_residuals as ray_residuals
from ._residuals import reprojection_residuals as reprojection_residuals
from ._solve import initial_pose as initial_pose
from ._solve import solve_pose as solve_pose
from ._solve import solve_sequence as solve_sequence
from ._smooth import solve_smoothed as solve_smoothed
from ._status import Status as Status
from ._status import status_messages as status_messages
