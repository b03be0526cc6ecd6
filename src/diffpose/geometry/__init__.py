"""Geometry: X-ray projection, rigid poses, sparse bodies and distortion models (no estimation
here)."""

from . import projection as projection
from . import so3 as so3
from ._body import CoplanarMarkersWarning as CoplanarMarkersWarning
from ._body import RigidBody as RigidBody
from ._distortion import BrownConrady as BrownConrady
from ._distortion import BrownConradyPixels as BrownConradyPixels
from ._distortion import IntensifierDistortion as IntensifierDistortion
from ._distortion import pixel_distortion as pixel_distortion
from ._pose import Pose as Pose
from ._xray import XrayGeometry as XrayGeometry
from ._xray import backproject as backproject
from ._xray import camera_matrix as camera_matrix
from ._xray import depth_mm as depth_mm
from ._xray import geometry_to_camera_matrix as geometry_to_camera_matrix
from ._xray import project as project
from ._xray import project_with_depth as project_with_depth
