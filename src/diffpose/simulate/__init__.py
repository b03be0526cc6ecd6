"""Synthetic data with known truth: phantoms and simulated sequences.

- [`knee_phantom`][diffpose.simulate.knee_phantom]: femur and tibia RSA bead sets.
- [`knee_flexion_sequence`][diffpose.simulate.knee_flexion_sequence]: a medial-lateral
  single-plane flexion sequence (thesis §3.2.3 set-up) as a
  [`KneeSequence`][diffpose.simulate.KneeSequence].
- [`render_frames`][diffpose.simulate.render_frames] / `Renderer`: radiographs of beads
  (partial volume, anatomy, noise, motion blur, bit depth, intensifier effects) with
  [`ImagingParams`][diffpose.simulate.ImagingParams] presets; cines of the knee, the stylus
  and skull, the calibration cage and a distortion grid (`simulate_*`).

The renderer distorts with `diffpose.IntensifierDistortion`, the model the calibration fits and
`track` corrects with (the `ImagingParams.image_intensifier` preset is one), or any other
pixel-to-pixel model.
"""

from ._anatomy import MU_PER_MM as MU_PER_MM
from ._anatomy import Capsule as Capsule
from ._anatomy import knee_anatomy as knee_anatomy
from ._cine import SimulatedCine as SimulatedCine
from ._cine import StylusSequence as StylusSequence
from ._cine import knee_occluder as knee_occluder
from ._cine import simulate_cage_image as simulate_cage_image
from ._cine import simulate_grid_image as simulate_grid_image
from ._cine import simulate_knee_cine as simulate_knee_cine
from ._cine import simulate_stylus_cine as simulate_stylus_cine
from ._cine import stylus_sequence as stylus_sequence
from ._hard_cases import simulate_edge_cases as simulate_edge_cases
from ._imaging import ImagingParams as ImagingParams
from ._knee import BEAD_RADIUS_MM as BEAD_RADIUS_MM
from ._knee import FEMUR_AXIS_HEIGHT_MM as FEMUR_AXIS_HEIGHT_MM
from ._knee import KneeSequence as KneeSequence
from ._knee import knee_flexion_sequence as knee_flexion_sequence
from ._knee import knee_phantom as knee_phantom
from ._motion import MOTION_KINDS as MOTION_KINDS
from ._motion import MotionCase as MotionCase
from ._motion import motion_case as motion_case
from ._motion import motion_library as motion_library
from ._motion import noisy_pixels as noisy_pixels
from ._phantoms import STYLUS_BALL_RADIUS_MM as STYLUS_BALL_RADIUS_MM
from ._phantoms import STYLUS_TIP_RADIUS_MM as STYLUS_TIP_RADIUS_MM
from ._phantoms import GridPhantom as GridPhantom
from ._phantoms import StylusPhantom as StylusPhantom
from ._phantoms import cage_scene as cage_scene
from ._phantoms import cage_view_geometry as cage_view_geometry
from ._phantoms import calibration_cage_phantom as calibration_cage_phantom
from ._phantoms import grid_phantom as grid_phantom
from ._phantoms import skull_phantom as skull_phantom
from ._phantoms import stylus_phantom as stylus_phantom
from ._radiograph import Renderer as Renderer
from ._radiograph import render_frames as render_frames
from ._scene import BeadTruth as BeadTruth
from ._scene import SceneBody as SceneBody
