"""MayaCam 1.0 camera files (XMALab's `<image>_MayaCam.csv` export, Autoscoper's first camera
format): 5 lines of 3 comma-separated numbers.

As Autoscoper reads them (`Camera::loadMayaCam1` in `BrownBiomechanics/Autoscoper`, read, not
copied; XMALab's `Project::exportMayaCam` writes the same 15 values, 5 per line):

| line | values |
| --- | --- |
| 1 | camera (focal spot) position in world coordinates |
| 2 | rotations `rx, ry, rz` in degrees about the camera's local x, y, z axes, applied z, then y, then x: the camera's world-from-camera rotation is `Rz(rz) Ry(ry) Rx(rx)` (`CoordFrame::from_xyzypr`) |
| 3 | position of the film plane in camera space (derived from lines 4 and 5; not used) |
| 4 | `u0, v0, z`: principal point in 1-based pixels of a **y-up** image, and `z` = minus the principal distance in pixels (`|z|` is used) |
| 5 | `scale, width, height`: the image-plane scale, and the image size (0 means 1024) |

The camera looks along its local −z axis with local x to the right and y up. In diffpose's
pixels (top-left pixel centre (0, 0), `v` down) that is OpenCV's camera `x_cv = x`, `y_cv = −y`,
`z_cv = −z`, with `K = [[f, 0, u0 − 1], [0, f, H − v0], [0, 0, 1]]`, `f = |z|`. World lengths
are the calibration's unit (`units`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NoReturn

import numpy as np


def _fail(path, problem) -> NoReturn:
    raise ValueError(f"{path}: {problem}")


def rotation_zyx_deg(rx: float, ry: float, rz: float) -> np.ndarray:
    """`Rz(rz) Ry(ry) Rx(rx)` for angles in degrees."""
    x, y, z = (math.radians(a) for a in (rx, ry, rz))
    cx, sx, cy, sy, cz, sz = math.cos(x), math.sin(x), math.cos(y), math.sin(y), math.cos(z), \
        math.sin(z)
    rzm = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    rym = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rxm = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    return rzm @ rym @ rxm


def read_mayacam1_parts(path) -> dict:
    """The OpenCV camera of a MayaCam 1.0 file (module docstring): `{"image_size": (width,
    height), "camera_matrix": K, "rotation": R, "translation": t (world units of the file),
    "distortion": None, "values": (5, 3)}` with `x_cam = R X + t`, pixel `= K x_cam / z`.

    Raises:
        ValueError: not 5 lines of 3 numbers (file and line named), a zero principal distance,
            a non-integer or negative image size.
    """
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        _fail(path, "not a text file (a MayaCam file is plain text).")
    rows = [(no, ln.strip()) for no, ln in enumerate(text.splitlines(), start=1) if ln.strip()]
    if len(rows) != 5:
        _fail(path, f"a MayaCam 1.0 file has 5 lines of 3 comma-separated numbers; found "
                    f"{len(rows)} non-blank line(s) (a MayaCam 2.0 file starts with 'image "
                    "size').")
    vals = np.empty((5, 3))
    for i, (no, ln) in enumerate(rows):
        cells = [c.strip() for c in ln.strip(",").split(",")]
        if len(cells) != 3:
            _fail(path, f"line {no}: expected 3 comma-separated numbers; got {len(cells)}.")
        for j, c in enumerate(cells):
            try:
                x = float(c)
            except ValueError:
                _fail(path, f"line {no}, column {j + 1}: {c!r} is not a number.")
            if not math.isfinite(x):
                _fail(path, f"line {no}, column {j + 1}: {c!r} is not a finite number.")
            vals[i, j] = x
    width, height = vals[4, 1] or 1024.0, vals[4, 2] or 1024.0
    if width != int(width) or height != int(height) or width < 0 or height < 0:
        _fail(path, f"line {rows[4][0]}: the image size {vals[4, 1]:g} x {vals[4, 2]:g} must be "
                    "whole numbers of pixels.")
    f = abs(vals[3, 2])
    if f == 0:
        _fail(path, f"line {rows[3][0]}, column 3: the principal distance z is 0.")
    position = vals[0]
    r_as = rotation_zyx_deg(*vals[1])  # world-from-camera, camera x right, y up, looking -z
    r_cv = np.diag([1.0, -1.0, -1.0]) @ r_as.T
    t_cv = -r_cv @ position
    k = np.array([[f, 0.0, vals[3, 0] - 1.0], [0.0, f, height - vals[3, 1]], [0.0, 0.0, 1.0]])
    return {"image_size": (int(width), int(height)), "camera_matrix": k, "rotation": r_cv,
            "translation": t_cv, "distortion": None, "values": vals}
