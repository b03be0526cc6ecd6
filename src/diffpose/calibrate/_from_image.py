"""Cage calibration straight from a radiograph: a few clicked beads, then every bead detected.

The thesis' calibration clicks every cage bead; here a handful are enough. From them a
provisional geometry (`calibrate_cage` on the clicked beads) predicts where every bead
projects; `detect_markers` measures each one in a window around its prediction (thesis
§2.2.2), and `calibrate_cage` is run on all of them. The prediction–measurement–calibration
step is repeated (`iterations`), with outlier rejection, so beads the first geometry placed a
few pixels off are found on the second pass.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..geometry import depth_mm, project_with_depth
from ._cage import CalibrationCage
from ._calibrate import calibrate_cage
from ._result import Calibration


@dataclasses.dataclass(frozen=True)
class ImageCalibration:
    """Result of `calibrate_from_image`.

    Attributes:
        calibration: the final `Calibration` (from the detected beads).
        fiducial_px, control_px: `(n,2)`, `(m,2)` measured bead centres (NaN: not found).
        fiducial_found, control_found: `(n,)`, `(m,)` bool.
        provisional: the `Calibration` from the clicked beads alone.
    """

    calibration: Calibration
    fiducial_px: np.ndarray
    control_px: np.ndarray
    fiducial_found: np.ndarray
    control_found: np.ndarray
    provisional: Calibration
    num_clicked: int = 0

    def report(self) -> str:
        n, m = self.fiducial_found.size, self.control_found.size
        head = (f"beads detected: {int(self.fiducial_found.sum())} of {n} fiducial, "
                f"{int(self.control_found.sum())} of {m} control (from {self.num_clicked} "
                f"clicked)")
        return head + "\n" + self.calibration.report()


def calibrate_from_image(image, cage: CalibrationCage, fiducial_clicks_px, control_clicks_px,
                         *, bead_radius_mm: float = 0.5, pixel_spacing_mm=None,
                         detection=None, iterations: int = 2, reject_outliers: bool = True,
                         free=()) -> ImageCalibration:
    """Calibrate from one radiograph of a two-plane cage and a few clicked beads.

    Arguments:
        image: `(H, W)` radiograph of the cage (its shape is the detector's).
        cage: the `CalibrationCage` (world = cage frame, mm).
        fiducial_clicks_px, control_clicks_px: `(n,2)`, `(m,2)` approximate `(u, v)` of the
            clicked beads in the cage's order, NaN for beads not clicked; at least the
            minimum of `calibrate_cage` (4 fiducial, 2 control off the plate, more residuals
            than parameters: 6 beads in all). Clicks need only be within a few pixels: they
            are refined by detection before the provisional calibration.
        bead_radius_mm: the cage beads' radius (for the projected radius and the criteria).
        pixel_spacing_mm: `(du, dv)` or scalar; None: unknown (see `calibrate_cage`).
        detection: `DetectionParams` (polarity, windows); default bright beads.
        iterations: predict–detect–calibrate passes after the provisional calibration.
        reject_outliers, free: passed to `calibrate_cage`.

    Raises ValueError with what is wrong (too few clicks, too few beads found).
    """
    from ..images import DetectionParams, detect_markers

    if not isinstance(cage, CalibrationCage):
        raise TypeError(f"calibrate_from_image: cage must be a CalibrationCage; got "
                        f"{type(cage).__name__}.")
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"calibrate_from_image: image must be 2D (H, W); got {img.shape}.")
    n, m = cage.num_fiducial, cage.num_control
    fc = np.asarray(fiducial_clicks_px, np.float64)
    cc = np.asarray(control_clicks_px, np.float64)
    if fc.shape != (n, 2) or cc.shape != (m, 2):
        raise ValueError(f"calibrate_from_image: clicks must have shapes ({n}, 2) and ({m}, 2) "
                         f"(one row per cage bead, NaN = not clicked); got {fc.shape} and "
                         f"{cc.shape}.")
    if not (bead_radius_mm > 0 and np.isfinite(bead_radius_mm)):
        raise ValueError("calibrate_from_image: bead_radius_mm must be positive.")
    if int(iterations) != iterations or iterations < 1:
        raise ValueError("calibrate_from_image: iterations must be a positive integer.")
    detection = DetectionParams() if detection is None else detection
    shape = img.shape
    pts = np.concatenate([np.asarray(cage.fiducial_mm), np.asarray(cage.control_mm)])

    def measure(pred, radius_px):
        det = detect_markers(img, pred, radius_px, params=detection)
        return det.centroids_px, det.found

    # refine the clicks themselves (radius unknown yet: a mid-size guess from the image size)
    clicks = np.concatenate([fc, cc])
    guess_r = max(2.0, 0.004 * max(shape))
    clicked = np.all(np.isfinite(clicks), axis=1)
    px, found = measure(np.where(clicked[:, None], clicks, np.nan), guess_r)
    px = np.where(found[:, None], px, clicks)  # keep a click detection could not improve
    px[~clicked] = np.nan
    provisional = calibrate_cage(cage, px[:n], px[n:], pixel_spacing_mm=pixel_spacing_mm,
                                 shape=shape, free=free)
    cal = provisional
    for _ in range(int(iterations)):
        proj, valid = (np.asarray(a) for a in project_with_depth(cal.geometry, pts))
        depth = np.asarray(depth_mm(cal.geometry, pts))
        f_px = float(np.mean(np.asarray(cal.geometry.focal_length_px())))
        radius_px = np.where(valid, bead_radius_mm * f_px / np.where(valid, depth, 1.0), 1.0)
        inside = valid & (proj[:, 0] >= 0) & (proj[:, 0] <= shape[1] - 1) & (
            proj[:, 1] >= 0) & (proj[:, 1] <= shape[0] - 1)
        pred = np.where(inside[:, None], proj, np.nan)
        px, found = measure(pred, np.clip(radius_px, 0.75, None))
        px = np.where(found[:, None], px, np.nan)
        try:
            cal = calibrate_cage(cage, px[:n], px[n:], pixel_spacing_mm=pixel_spacing_mm,
                                 shape=shape, free=free, reject_outliers=reject_outliers)
        except ValueError as err:
            raise ValueError(f"calibrate_from_image: too few beads detected around their "
                             f"predicted positions ({int(found.sum())} of {n + m}): {err}. "
                             f"Check the clicks' order and the polarity "
                             f"('{detection.polarity}').") from None
    return ImageCalibration(cal, px[:n], px[n:], found[:n], found[n:], provisional,
                            int(clicked.sum()))
