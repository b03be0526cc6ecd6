"""Calibration of the single-view geometry from known 3D targets (thesis §1.3.4).

Host-side entry points (they take and return NumPy-compatible arrays and call jitted JAX
maths): the two-plane cage ([`CalibrationCage`][diffpose.calibrate.CalibrationCage],
[`calibrate_cage`][diffpose.calibrate.calibrate_cage]), the result
([`Calibration`][diffpose.calibrate.Calibration]), JSON files and 11-parameter DLT
coefficients; multi-view refinement with distortion
([`refine_calibration`][diffpose.calibrate.refine_calibration]) and image-intensifier
correction from a bead grid
([`fit_intensifier_distortion`][diffpose.calibrate.fit_intensifier_distortion]).
"""

# Names imported as `name as name` are the public API; the plain imports (the geometry's
# parameter vector θ about a reference, the joint refinement's parameter groups) are for
# `analysis` only, left out of the API reference.
from ._cage import CalibrationCage as CalibrationCage
from ._calibrate import calibrate_cage as calibrate_cage
from ._dlt import dlt_project as dlt_project
from ._dlt import geometry_from_dlt as geometry_from_dlt
from ._dlt import geometry_to_dlt as geometry_to_dlt
from ._formats import load_calibration as load_calibration
from ._formats import load_geometry as load_geometry
from ._formats import save_calibration as save_calibration
from ._from_image import ImageCalibration as ImageCalibration
from ._from_image import calibrate_from_image as calibrate_from_image
from ._intensifier import IntensifierFit as IntensifierFit
from ._intensifier import assign_grid_indices as assign_grid_indices
from ._intensifier import fit_intensifier_distortion as fit_intensifier_distortion
from ._intensifier import fit_intensifier_from_image as fit_intensifier_from_image
from ._intensifier import undistort_image as undistort_image
from ._intensifier import undistort_points as undistort_points
from ._intensifier import undistortion_maps as undistortion_maps
from ._joint import GROUPS
from ._joint import GeometryPrior as GeometryPrior
from ._joint import refine_jointly as refine_jointly
from ._joint_result import JointFit as JointFit
from ._mayacam import BrownConradyPixels as BrownConradyPixels
from ._mayacam import geometry_from_camera_matrix as geometry_from_camera_matrix
from ._mayacam import geometry_to_camera_matrix as geometry_to_camera_matrix
from ._mayacam import read_mayacam as read_mayacam
from ._mayacam import read_mayacam_parts as read_mayacam_parts
from ._mayacam import write_mayacam as write_mayacam
from ._mayacam1 import read_mayacam1_parts as read_mayacam1_parts
from ._multiview import refine_calibration as refine_calibration
from ._multiview_result import MultiViewCalibration as MultiViewCalibration
from ._result import Calibration as Calibration
from ._single_view import BASE_NAMES, Reference, geometry_from_theta, project_theta
