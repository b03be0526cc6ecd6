"""The inputs of `solve_points` (`diffpose solve`) other than the bodies: the camera from a
calibration (`load_camera`: `XrayGeometry`, diffpose JSON, MayaCam 2.0 or 1, XMALab DLT), the
undistortion of recorded pixels (OpenCV's model), and the 2D points (XMALab / DeepXROMM 2D
points CSV, DeepLabCut CSV, `MarkerPoints` or arrays)."""

from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np

from .geometry import XrayGeometry


# --- calibration ---------------------------------------------------------------------------------
def _first_line(path) -> str:
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as f:
            for line in f:
                if line.strip() and not line.lstrip().startswith("#"):
                    return line.strip()
    except OSError as err:
        raise ValueError(f"{path}: cannot read the file ({err.strerror}).") from None
    raise ValueError(f"{path}: the file is empty.")


def load_camera(calibration, *, units: str = "mm", image_size=None, pixel_spacing_mm=None,
                camera: int = 1):
    """`(geometry, distortion)` from a calibration: an `XrayGeometry`; a diffpose JSON
    (`diffpose calibrate`, mm); a MayaCam 2.0 file (XMALab's camera export; its world in
    `units`; `distortion` = the 8 OpenCV coefficients and the camera matrix when its
    `undistortion` section is not zero, else None); a MayaCam 1 file (5 × 3 values); or an
    XMALab DLT file (`MergedDlts`: 11 rows, one column per camera, XMALab's 1-based v-up
    pixels; needs `image_size (width, height)`; `camera` picks the column).

    `pixel_spacing_mm`: a MayaCam or DLT file fixes only the focal length in pixels; without a
    spacing a virtual detector with 1 mm pixels is used (poses are exact either way)."""
    from ._units import unit_scale_mm

    scale = unit_scale_mm(units)
    if isinstance(calibration, XrayGeometry):
        return calibration, None
    if not isinstance(calibration, (str, os.PathLike)):
        raise TypeError(f"calibration must be an XrayGeometry or a file path; got "
                        f"{type(calibration).__name__}.")
    path = os.fspath(calibration)
    if not os.path.isfile(path):
        raise ValueError(f"calibration {path}: no such file.")
    if path.lower().endswith(".json"):
        from .calibrate import load_geometry

        return load_geometry(path), None
    head = _first_line(path)
    if " ".join(head.lower().rstrip(":").split()) == "image size":  # MayaCam 2.0
        from .calibrate import geometry_from_camera_matrix, read_mayacam_parts

        parts = read_mayacam_parts(path)
        width, height = parts["image_size"]
        geometry = geometry_from_camera_matrix(
            parts["camera_matrix"], parts["rotation"], np.asarray(parts["translation"]) * scale,
            (int(height), int(width)), pixel_spacing_mm, where=path)
        dist = parts["distortion"]
        if dist is not None and np.any(np.asarray(dist) != 0):
            return geometry, {"camera_matrix": np.asarray(parts["camera_matrix"]),
                              "coefficients": np.asarray(dist, np.float64)}
        return geometry, None
    from .io import read_csv_rows as read_rows

    _, rows = read_rows(path)
    if len(rows) == 11:
        from .io import read_merged_dlts

        dlts = read_merged_dlts(path)
        if image_size is None:
            raise ValueError(f"calibration {path}: a DLT file does not hold the image size; "
                             "give image_size (width, height) (CLI: --image-size W H).")
        w, h = _image_size(image_size)
        return dlts.geometry(camera, (h, w), 1.0 if pixel_spacing_mm is None
                             else pixel_spacing_mm, units=units), None
    import inspect

    from .calibrate import read_mayacam

    kwargs = {}
    if "units" in inspect.signature(read_mayacam).parameters:
        kwargs["units"] = units
    elif scale != 1.0:
        raise ValueError(f"calibration {path}: this reader cannot convert {units!r}; give a "
                         "MayaCam 2.0 file.")
    g = read_mayacam(path, pixel_spacing_mm, **kwargs)
    return (g if isinstance(g, XrayGeometry) else g[0]), None


def _image_size(image_size):
    try:
        w, h = (int(x) for x in image_size)
    except (TypeError, ValueError):
        raise ValueError(f"image_size must be (width, height) in pixels; got "
                         f"{image_size!r}.") from None
    if w <= 0 or h <= 0:
        raise ValueError(f"image_size must be positive; got {image_size!r}.")
    return w, h


def _undistort(pixels, distortion):
    """Recorded (distorted) pixels → ideal pixels with OpenCV's model (MayaCam coefficients)."""
    import cv2

    px = np.asarray(pixels, np.float64)
    ok = np.all(np.isfinite(px), axis=-1)
    out = np.full_like(px, np.nan)
    if np.any(ok):
        k = distortion["camera_matrix"]
        # iterated to convergence (cv2.undistortPoints stops after 5 fixed-point steps,
        # which leaves ~0.1 px at a few per cent of distortion)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
        und = cv2.undistortPoints(px[ok].reshape(-1, 1, 2), k, distortion["coefficients"],
                                  R=None, P=k, criteria=crit).reshape(-1, 2)
        out[ok] = und
    return out


# --- points --------------------------------------------------------------------------------------
def _load_points(points, *, camera, one_based, y_up, image_height, likelihood_threshold):
    from .io import MarkerPoints, read_dlc_points, read_xmalab_points

    if isinstance(points, MarkerPoints):
        return points
    if isinstance(points, (str, os.PathLike)):
        path = os.fspath(points)
        if not os.path.isfile(path):
            raise ValueError(f"points {path}: no such file.")
        head = _first_line(path)
        if head.split(",")[0].strip().lower() == "scorer":
            return read_dlc_points(path, likelihood_threshold=likelihood_threshold)
        return read_xmalab_points(path, camera, one_based=one_based, y_up=y_up,
                                  image_height=image_height)
    if isinstance(points, Mapping):
        names = [str(k) for k in points]
        arrs = [np.asarray(v, dtype=np.float64) for v in points.values()]
        if not arrs or any(a.ndim != 2 or a.shape[1] != 2 for a in arrs) or len(
                {a.shape for a in arrs}) != 1:
            raise ValueError("points: a dict must map each marker name to a (T, 2) array of "
                             "pixels, all of the same length.")
        return MarkerPoints(np.stack(arrs, axis=1), tuple(names), None, None, "points")
    if isinstance(points, tuple) and len(points) == 2:
        px, names = points
        px = np.asarray(px)
        if px.dtype.kind not in "fiu":
            raise TypeError(f"points: pixels must be numbers; got dtype {px.dtype}.")
        px = px.astype(np.float64)
        names = tuple(str(n) for n in names)
        if px.ndim != 3 or px.shape[2] != 2 or px.shape[1] != len(names):
            raise ValueError(f"points: pixels must have shape (T, {len(names)}, 2) for "
                             f"{len(names)} marker names; got {px.shape}.")
        if len(set(names)) != len(names):
            raise ValueError("points: marker names must be unique.")
        return MarkerPoints(px, names, None, None, "points")
    raise TypeError("points must be a 2D-points file, MarkerPoints, (pixels (T, m, 2), names) "
                    f"or {{name: (T, 2)}}; got {type(points).__name__}.")
