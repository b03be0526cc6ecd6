"""MayaCam 2.0 (and, on reading, 1.0) camera files (XMALab, Autoscoper) and OpenCV `K, R, t`, to
and from `XrayGeometry`.

**The file.** XMALab writes one MayaCam 2.0 text file per calibrated camera and frame
(`Camera::saveMayaCamVersion2`); Autoscoper and SlicerAutoscoperM read it. Plain text, sections
separated by a blank line, numbers separated by commas:

```text
image size
1024,768            <- width (columns), height (rows)

camera matrix
fx,0,cx             <- OpenCV intrinsics K, one row per line
0,fy,cy
0,0,1

rotation
r00,r01,r02         <- R, one row per line
r10,r11,r12
r20,r21,r22

translation
t0                  <- t, one value per line
t1
t2

undistortion        <- optional (XMALab reads it): k1,k2,p1,p2,k3,k4,k5,k6
0,0,0,0,0,0,0,0
```

**Its model** is OpenCV's pinhole (XMALab calibrates with OpenCV and writes its camera matrix,
`cv::Rodrigues` of the rotation vector and the translation vector unchanged):
`x_cam = R X_world + t`, `(u, v) = (fx x/z + cx, fy y/z + cy)` for the point
`x_cam = (x, y, z)`, with `z > 0` in front of the camera. Image coordinates are OpenCV's:
`u` = column to the right, `v` = row downwards, and the **centre of the top-left pixel is
(0, 0)** (Autoscoper, whose images are y-up, converts with `cy' = (height - 1) - cy`). These are
diffpose's pixel coordinates too, so no pixel offset or flip is applied either way. World
coordinates are the calibration frame's (mm for a cage measured in mm).

**To an `XrayGeometry`.** The focal spot is the camera centre `-Rᵀ t`; the detector axes are
`detector_u = Rᵀ e_x`, `detector_v = Rᵀ e_y` and the normal `Rᵀ e_z` (rows of `R`); the
principal point is `(cx, cy)`. `K` fixes only `fx = SID/du` and `fy = SID/dv`: the SID and the
pixel spacing are not separately identifiable from it, so the spacing comes from the caller
(`pixel_spacing_mm`; default a virtual detector with 1 mm pixels, where `sid_mm` is then `fx`
in pixels and the detector position is nominal; projections are exact either way). `fx ≠ fy`
becomes rectangular pixels, `dv = du fx / fy`. `K` must have no skew (`|K[0,1]| ≤ 1e-6 |fx|`):
an `XrayGeometry` has orthogonal pixel axes. A negative `fx` or `fy` (a mirrored read-out)
reverses the corresponding detector axis.

No lens distortion is modelled in an `XrayGeometry`: a file whose `undistortion` coefficients
are not all zero is read with `return_distortion=True` (the coefficients become a
`BrownConrady`, and `BrownConradyPixels` makes it the pixel-to-pixel model `track` takes), or
with `ignore_distortion=True` when the pixel coordinates were undistorted first.

Sources for the layout and conventions (read, not copied): XMALab's `Camera::saveMayaCamVersion2`
(writer: width,height; `cameramatrix`; `cv::Rodrigues` of the rotation vector; the translation
vector) and its MayaCam import dialog (reads the same order, then an optional `undistortion`
line of 8 numbers); Autoscoper's `Camera::loadMayaCam2` (reads by line number: size on line 2, K
on 5-7, R on 10-12, t on 15-17; flips `cy` to `(height - 1) - cy`). SlicerAutoscoperM's format
page writes the size as "height,width"; both programs' code read and write width,height.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import NoReturn

import numpy as np

from ..geometry import (
    BrownConrady,
    BrownConradyPixels,
    XrayGeometry,
    geometry_to_camera_matrix,
)
from ._linear import geometry_from_parts

SECTIONS = ("image size", "camera matrix", "rotation", "translation", "undistortion")
_REQUIRED = SECTIONS[:4]
SKEW_TOLERANCE = 1e-6
ROTATION_TOLERANCE = 1e-6
_SPLIT = re.compile(r"[,;\s]+")


def _fail(path, problem: str) -> NoReturn:
    raise ValueError(f"{path}: {problem}")


def _spacing(pixel_spacing_mm, where: str):
    if pixel_spacing_mm is None:
        return None
    try:
        s = np.asarray(pixel_spacing_mm, np.float64).ravel()
    except (TypeError, ValueError):
        s = np.array([np.nan])
    if s.size not in (1, 2) or not (np.all(np.isfinite(s)) and np.all(s > 0)):
        raise ValueError(f"{where}: pixel_spacing_mm must be a positive number or (du, dv) mm; "
                         f"got {pixel_spacing_mm!r}.")
    return s


def geometry_from_camera_matrix(camera_matrix, rotation, translation, shape,
                                pixel_spacing_mm=None, *, where: str = "camera") -> XrayGeometry:
    """An `XrayGeometry` from an OpenCV pinhole camera `K (3,3)`, `R (3,3)`, `t (3,)`.

    OpenCV's model: `x_cam = R X_world + t`, pixel `= K x_cam / z`, with the centre of the
    top-left pixel at (0, 0), `u` = column, `v` = row downwards (diffpose's pixel convention, so
    no offset is applied). World units are kept (mm for diffpose).

    - `shape (rows, cols)`: the image size.
    - `pixel_spacing_mm`: `K` fixes only `fx = SID/du` and `fy = SID/dv`, so the spacing must
      come from elsewhere. `None` (default): a **virtual detector with 1 mm pixels along u**
      (`du = 1`, `dv = fx/fy`), so `sid_mm` equals `fx` in pixels and the detector plane's
      position is nominal; projections, and so poses, are exact. A scalar `du`: `SID = fx du`,
      `dv = du fx/fy`. A pair `(du, dv)` must agree with `fx/fy` to 1e-6 (relative), else a
      ValueError gives the `dv` that would.
    - `K` must be upper triangular with `K[2] = (0, 0, k)`, `k > 0` (it is divided by `k`), and
      have no skew (`|K[0,1]| ≤ 1e-6 |fx|`): an `XrayGeometry` has orthogonal pixel axes. A
      negative `fx` or `fy` (mirrored read-out) reverses that detector axis.
    - `R` must be a proper rotation (`|RᵀR - I| ≤ 1e-6`, `det R > 0`); it is replaced by the
      nearest exact rotation (a change below 1e-6).

    Source `= -Rᵀ t`; `detector_u`, `detector_v`, normal `=` rows 0, 1, 2 of `R` (signs of
    `fx`, `fy` applied); principal point `(cx, cy)`. `where` prefixes error messages.
    """
    k = np.asarray(camera_matrix, np.float64)
    r = np.asarray(rotation, np.float64)
    t = np.asarray(translation, np.float64).ravel()
    if k.shape != (3, 3) or r.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"{where}: need camera matrix (3, 3), rotation (3, 3) and translation "
                         f"(3,); got {k.shape}, {r.shape} and {t.shape}.")
    for name, a in (("camera matrix", k), ("rotation", r), ("translation", t)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: the {name} contains NaN or inf.")
    try:
        rows, cols = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: shape must be (rows, cols); got {shape!r}.") from None
    if rows <= 0 or cols <= 0:
        raise ValueError(f"{where}: the image size must be positive; got {cols} x {rows}.")
    scale = np.abs(k).max()
    if not k[2, 2] > 0 or abs(k[2, 0]) > 1e-12 * scale or abs(k[2, 1]) > 1e-12 * scale:
        raise ValueError(f"{where}: the camera matrix's last row must be (0, 0, 1); got "
                         f"{k[2].tolist()}.")
    k = k / k[2, 2]
    fx, fy, skew, cx, cy = k[0, 0], k[1, 1], k[0, 1], k[0, 2], k[1, 2]
    if fx == 0 or fy == 0:
        raise ValueError(f"{where}: the camera matrix has a zero focal length (fx = {fx:g}, "
                         f"fy = {fy:g}).")
    if abs(k[1, 0]) > SKEW_TOLERANCE * abs(fy):
        raise ValueError(f"{where}: the camera matrix must be upper triangular; K[1,0] = "
                         f"{k[1, 0]:g}.")
    if abs(skew) > SKEW_TOLERANCE * abs(fx):
        raise ValueError(
            f"{where}: the camera matrix has skew K[0,1] = {skew:g} (skew/fx = {skew / fx:.3g}, "
            f"tolerance {SKEW_TOLERANCE:g}); diffpose's XrayGeometry has orthogonal pixel axes "
            "and cannot represent a skewed camera. Recalibrate with zero skew (OpenCV's "
            "default).")
    err = np.abs(r.T @ r - np.eye(3)).max()
    if err > ROTATION_TOLERANCE or np.linalg.det(r) <= 0:
        raise ValueError(f"{where}: the rotation is not a proper rotation matrix (max |R^T R - I| "
                         f"= {err:.2e}, tolerance {ROTATION_TOLERANCE:g}; det R = "
                         f"{np.linalg.det(r):.6g}).")
    uu, _, vt = np.linalg.svd(r)
    r = uu @ vt  # nearest rotation (det stays +1: det r > 0 and r is near-orthogonal)
    spacing = _spacing(pixel_spacing_mm, where)
    du = 1.0 if spacing is None else float(spacing[0])
    sid = abs(fx) * du
    dv = sid / abs(fy)
    if spacing is not None and spacing.size == 2 and abs(spacing[1] - dv) > 1e-6 * dv:
        raise ValueError(
            f"{where}: pixel_spacing_mm {tuple(float(x) for x in spacing)} disagrees with the "
            f"camera matrix's aspect fx/fy = {abs(fx / fy):.9g}, which implies dv = du fx/fy = "
            f"{dv:.9g} mm. Pass du alone (dv then follows) or (du, {dv:.9g}).")
    frame = np.stack([np.sign(fx) * r[0], np.sign(fy) * r[1], r[2]])
    source = -r.T @ t
    return geometry_from_parts(source, frame, sid, (cx, cy), (du, dv), (rows, cols))


# --- files ---------------------------------------------------------------------------------------
def _numbers(path, line_no: int, text: str, section: str) -> list[float]:
    out = []
    for item in _SPLIT.split(text.strip().strip(",;").strip()):
        try:
            x = float(item)
        except ValueError:
            _fail(path, f"line {line_no} ('{section}'): {item!r} is not a number.")
        if not math.isfinite(x):
            _fail(path, f"line {line_no} ('{section}'): {item!r} is not a finite number.")
        out.append(x)
    return out


def _parse(path) -> dict:
    """`{section: [(line_no, [numbers...]), ...]}` of a MayaCam 2.0 file."""
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        _fail(path, "not a text file (a MayaCam 2.0 file is plain text).")
    sections: dict[str, list] = {}
    current = None
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        name = " ".join(line.lower().rstrip(":").split())
        if name in SECTIONS:
            if name in sections:
                _fail(path, f"line {no}: section '{name}' appears twice.")
            sections[name] = []
            current = name
            continue
        if not re.match(r"^[+\-.\d]", line):
            _fail(path, f"line {no}: unexpected text {line[:40]!r}: neither numbers nor one of "
                        f"the section headers {', '.join(repr(s) for s in SECTIONS)}.")
        if current is None:
            _fail(path, f"line {no}: numbers before the first section header ('image size').")
        sections[current].append((no, _numbers(path, no, line, current)))
    missing = [s for s in _REQUIRED if s not in sections]
    if missing:
        _fail(path, f"not a MayaCam 2.0 file: missing section(s) "
                    f"{', '.join(repr(s) for s in missing)} (expected 'image size', "
                    "'camera matrix', 'rotation', 'translation').")
    return sections


def _matrix(path, sections, name) -> np.ndarray:
    rows = sections[name]
    if len(rows) != 3 or any(len(r) != 3 for _, r in rows):
        got = ", ".join(str(len(r)) for _, r in rows) or "none"
        _fail(path, f"'{name}' must be 3 lines of 3 comma-separated numbers; got {len(rows)} "
                    f"line(s) with {got} number(s).")
    return np.array([r for _, r in rows])


def _flat(path, sections, name, counts) -> np.ndarray:
    values = [x for _, r in sections[name] for x in r]
    if len(values) not in counts:
        want = " or ".join(str(c) for c in counts)
        _fail(path, f"'{name}' must hold {want} numbers; got {len(values)}.")
    return np.array(values)


def read_mayacam_parts(path) -> dict:
    """The raw contents of a MayaCam 2.0 file, checked for shape and numbers.

    Returns `{"image_size": (width, height), "camera_matrix": K (3,3), "rotation": R (3,3),
    "translation": t (3,), "distortion": (k,) or None}` (OpenCV's coefficient order
    `k1, k2, p1, p2, k3[, k4, k5, k6, ...]`). A malformed file raises a ValueError naming the file
    and the problem.
    """
    sections = _parse(path)
    size = _flat(path, sections, "image size", (2,))
    if not np.all(size == np.round(size)) or np.any(size <= 0):
        _fail(path, f"'image size' must be two positive integers (width, height); got "
                    f"{size.tolist()}.")
    dist = None
    if "undistortion" in sections:
        dist = _flat(path, sections, "undistortion", (4, 5, 8, 12, 14))
    return {"image_size": (int(size[0]), int(size[1])),
            "camera_matrix": _matrix(path, sections, "camera matrix"),
            "rotation": _matrix(path, sections, "rotation"),
            "translation": _flat(path, sections, "translation", (3,)),
            "distortion": dist}


def read_mayacam(path, pixel_spacing_mm=None, *, units: str = "mm",
                 ignore_distortion: bool = False, return_distortion: bool = False):
    """An `XrayGeometry` from a MayaCam camera file: 2.0 (as written by XMALab) or 1.0 (XMALab's
    `<image>_MayaCam.csv`, 5 lines of 3 values; see `diffpose.calibrate._mayacam1`), told apart
    by content (a 2.0 file starts with `image size`).

    The file holds OpenCV's camera: `image size` (width, height in pixels), `camera matrix` `K`,
    `rotation` `R` and `translation` `t` with `x_cam = R X_world + t` and pixel `= K x_cam / z`;
    image coordinates with the centre of the top-left pixel at (0, 0), `u` along columns, `v`
    down the rows (diffpose's convention: no offset or flip is applied).

    - `units`: the length unit of the file's world coordinates, "mm" (default), "cm" or "m"
      (XMALab's world is that of its calibration object, often cm). The geometry is in mm:
      `t` is scaled, `K` and `R` are unit-free, so projections of the same physical points are
      unchanged.
    - `pixel_spacing_mm`: `K` fixes only `SID/du` and `SID/dv`. `None` (default): a **virtual
      detector with 1 mm pixels** (`du = 1 mm`, `dv = fx/fy mm`): `sid_mm` is then the focal
      length `fx` in pixels and the detector plane's position is nominal, while projections and
      poses are exact. Give the real spacing (scalar `du`, or `(du, dv)` consistent with
      `fx/fy`) for a physical SID.
    - `return_distortion`: return `(geometry, distortion)`, where `distortion` is the
      `undistortion` section as a [`BrownConrady`][diffpose.geometry.BrownConrady] (XMALab's 8
      coefficients `k1, k2, p1, p2, k3, k4, k5, k6`; k4–k6 must be 0) or None when the section
      is absent or all zero. Wrap it as `BrownConradyPixels(distortion, K)` for `track`, which
      needs a pixel-to-pixel model.
    - `ignore_distortion`: without `return_distortion`, a file whose `undistortion` coefficients
      are not all zero raises a ValueError (an `XrayGeometry` models no lens distortion); `True`
      reads the pinhole part anyway, for pixel coordinates that were undistorted beforehand.

    Malformed files (a missing section, non-numeric values, wrong counts, skew, a rotation that
    is not orthonormal, an unknown unit) raise a ValueError naming the file and the problem. See
    [`geometry_from_camera_matrix`][diffpose.calibrate.geometry_from_camera_matrix] for the
    conversion.
    """
    from .._units import unit_scale_mm
    from ._mayacam1 import read_mayacam1_parts

    scale = unit_scale_mm(units)
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: no such file")
    parts = read_mayacam_parts(path) if _is_version2(path) else read_mayacam1_parts(path)
    dist = parts["distortion"]
    brown = None
    if dist is not None and np.any(dist != 0):
        if return_distortion:
            from ..geometry import BrownConrady

            try:
                brown = BrownConrady.from_opencv(dist)
            except ValueError as err:
                _fail(path, f"'undistortion': {err}")
        elif not ignore_distortion:
            _fail(path, f"the 'undistortion' coefficients {dist.tolist()} are not zero, and "
                        "diffpose's XrayGeometry models no lens distortion. Pass "
                        "return_distortion=True for the BrownConrady model (for track: "
                        "BrownConradyPixels), or undistort the pixel coordinates first (OpenCV "
                        "model, same coefficients) and pass ignore_distortion=True.")
    width, height = parts["image_size"]
    geometry = geometry_from_camera_matrix(
        parts["camera_matrix"], parts["rotation"], np.asarray(parts["translation"]) * scale,
        (height, width), pixel_spacing_mm, where=str(path))
    return (geometry, brown) if return_distortion else geometry


def _is_version2(path) -> bool:
    """A MayaCam 2.0 file has section headers (`image size`, ...); a file of numbers only is
    taken as 1.0 (5 lines of 3 values). Undecodable files go the 2.0 way (its error says so)."""
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        return True
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return not lines or any(not re.match(r"^[+\-.\d]", ln) for ln in lines)


def _fmt(x: float) -> str:
    x = float(x)
    return "0" if x == 0 else repr(x)


def write_mayacam(path, geometry: XrayGeometry, *, units: str = "mm", distortion=None) -> None:
    """Write `geometry` as a MayaCam 2.0 camera file (for XMALab, Autoscoper).

    The layout is XMALab's (`image size` as width,height; `camera matrix`, `rotation` one row per
    line; `translation` one value per line; sections separated by one blank line, so readers that
    go by line number, like Autoscoper's, find every value). Numbers are written with Python's
    shortest round-trip representation, so [`read_mayacam`][diffpose.calibrate.read_mayacam]
    returns the same projections. `K`, `R`, `t` are those of
    [`geometry_to_camera_matrix`][diffpose.calibrate.geometry_to_camera_matrix] (OpenCV model,
    centre of the top-left pixel at (0, 0)). `units` ("mm", "cm", "m") is the length unit the
    translation is written in (read back with the same `units`). `distortion`: a `BrownConrady`
    (or `BrownConradyPixels`) written as the `undistortion` section, XMALab's 8 coefficients
    `k1, k2, p1, p2, k3, 0, 0, 0` one per line; None (default) writes no section. The file is
    written under a temporary name and renamed.

    The pixel spacing is not stored (only `SID/du`, `SID/dv`): read the file back with the same
    `pixel_spacing_mm` to recover the same SID and detector position. A mirrored read-out is
    written with a negative `fy`, which tools assuming positive focal lengths may reject.
    """
    from .._outputs import atomic_file
    from .._units import unit_scale_mm

    scale = unit_scale_mm(units)
    if isinstance(distortion, BrownConradyPixels):
        distortion = distortion.model
    if distortion is not None and not isinstance(distortion, BrownConrady):
        raise TypeError(f"distortion must be None or a BrownConrady; got "
                        f"{type(distortion).__name__}.")
    k, r, t = geometry_to_camera_matrix(geometry)
    t = t / scale
    rows, cols = geometry.shape
    lines = ["image size", f"{cols},{rows}", "", "camera matrix"]
    lines += [",".join(_fmt(x) for x in row) for row in k]
    lines += ["", "rotation"]
    lines += [",".join(_fmt(x) for x in row) for row in r]
    lines += ["", "translation"]
    lines += [_fmt(x) for x in t]
    if distortion is not None:
        lines += ["", "undistortion"]
        lines += [_fmt(x) for x in np.concatenate([distortion.to_opencv(), np.zeros(3)])]
    with atomic_file(path, newline="\n") as f:
        f.write("\n".join(lines) + "\n")
