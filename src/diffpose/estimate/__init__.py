"""Estimation: residuals, initialisation, pose solvers, statuses and information."""

# Names imported as `name as name` are the public API; the plain imports are for the other
# packages only (calibrate, analysis, images: the projection kernel with its analytic
# Jacobian, the safeguarded Gauss-Newton step, argument checks, the chi-square test), left out
# of the API reference and of `diffpose`.
from ._camera import (
    BEHIND_PENALTY_PX,
    MIN_DEPTH_MM,
    Camera,
    gauss_newton,
    linearise,
    usum,
)
from ._fit import DETECTOR_DOF_NAMES
from ._fit import PoseFit as PoseFit
from ._fit import to_detector_frame as to_detector_frame
from ._information import check_linearisation as check_linearisation
from ._information import crlb as crlb
from ._residuals import ray_residuals as ray_residuals
from ._residuals import reprojection_residuals as reprojection_residuals
from ._residuals import visibility
from ._robust import MAD_TO_SIGMA, outlier_flags, robust_sigma
from ._smooth import solve_smoothed as solve_smoothed
from ._solve import chi2_quantile, padded_length
from ._solve import default_solver as default_solver
from ._solve import initial_pose as initial_pose
from ._solve import solve_pose as solve_pose
from ._solve import solve_sequence as solve_sequence
from ._status import CodedStatus
from ._status import Status as Status
from ._status import status_messages as status_messages
from ._validate import check_inputs, check_positive_scalar
