"""Image I/O: radiograph sequences from DICOM and PNG/TIFF stacks, and DICOM output.

Host-side NumPy code (pydicom, pillow); nothing here is traced by JAX.
"""

from ._dicom_write import TRANSFER_SYNTAXES as TRANSFER_SYNTAXES
from ._dicom_write import write_dicom as write_dicom
from ._frames import GeometryHints as GeometryHints
from ._frames import LazyFrames as LazyFrames
from ._frames import Radiographs as Radiographs
from ._frames import RadiographReadError as RadiographReadError
from ._frames import blank_frames as blank_frames
from ._radiographs import read_radiographs as read_radiographs
from ._stack import read_image_stack as read_image_stack
from ._stack import write_png_stack as write_png_stack
