"""Image I/O: radiograph sequences from DICOM and PNG/TIFF stacks, and DICOM output; the
trial files of XMALab, DeepXROMM / DeepLabCut and Autoscoper (points, poses, references); videos
(AVI/MP4 through OpenCV) and Phantom CINE files.

Host-side NumPy code (pydicom, pillow); nothing here is traced by JAX.
"""

# Names imported as `name as name` are the public API; the plain imports are for the
# application layer (the command line's CSV tables: bodies, first-frame clicks, tracks, marker
# layouts, and the one CSV reader every table goes through, `read_csv_rows`), left out of the
# API reference.
from ..calibrate import read_mayacam as read_mayacam
from ..calibrate import write_mayacam as write_mayacam
from ._autoscoper import read_tra as read_tra
from ._autoscoper import write_autoscoper_trial as write_autoscoper_trial
from ._autoscoper import write_tra as write_tra
from ._cells import read_rows as read_csv_rows
from ._cine import read_cine as read_cine
from ._dicom_write import TRANSFER_SYNTAXES as TRANSFER_SYNTAXES
from ._dicom_write import write_dicom as write_dicom
from ._points import MarkerPoints as MarkerPoints
from ._points import MarkerPoints3D as MarkerPoints3D
from ._points import read_dlc_points as read_dlc_points
from ._points import read_xmalab_points as read_xmalab_points
from ._points import read_xmalab_points3d as read_xmalab_points3d
from ._points import write_xmalab_points as write_xmalab_points
from ._points import write_xmalab_points3d as write_xmalab_points3d
from ._radiographs import GeometryHints as GeometryHints
from ._radiographs import LazyFrames as LazyFrames
from ._radiographs import RadiographReadError as RadiographReadError
from ._radiographs import Radiographs as Radiographs
from ._radiographs import blank_frames as blank_frames
from ._read import read_radiographs as read_radiographs
from ._stack import read_image_stack as read_image_stack
from ._stack import write_png_stack as write_png_stack
from ._tables import number as csv_number
from ._tables import (
    read_body_csv,
    read_initial_csv,
    read_markers_csv,
    write_body_csv,
    write_initial_csv,
    write_track_csv,
)
from ._undistortion import LookupDistortion as LookupDistortion
from ._undistortion import read_xmalab_undistortion as read_xmalab_undistortion
from ._video import read_video as read_video
from ._xmalab import MergedDlts as MergedDlts
from ._xmalab import read_merged_dlts as read_merged_dlts
from ._xmalab import read_pose_sd as read_pose_sd
from ._xmalab import read_xmalab_reference as read_xmalab_reference
from ._xmalab import read_xmalab_transforms as read_xmalab_transforms
from ._xmalab import write_merged_dlts as write_merged_dlts
from ._xmalab import write_pose_sd as write_pose_sd
from ._xmalab import write_xmalab_reference as write_xmalab_reference
from ._xmalab import write_xmalab_transforms as write_xmalab_transforms
