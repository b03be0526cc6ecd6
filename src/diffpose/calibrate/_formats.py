"""JSON files for a `Calibration` or a bare `XrayGeometry`, with their conventions written in.

Layout (format version 1):

```json
{
  "format": "diffpose.calibration",
  "format_version": 1,
  "kind": "calibration",            // or "geometry"
  "conventions": {...},             // units, pixel origin, frames: for people, not parsed
  "geometry": {"source_mm": [x, y, z], "detector_origin_mm": [...], "detector_u": [...],
               "detector_v": [...], "pixel_spacing_mm": [du, dv], "shape": [rows, cols]},
  "summary": {...},                 // SID, principal point, normal: derived, not parsed
  "calibration": {...}              // only for kind "calibration"
}
```

Floats are written with Python's shortest round-trip representation, so a load returns the
saved numbers exactly. Unseen markers' residuals (NaN) are written as `null`.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import NoReturn, overload

import jax.numpy as jnp
import numpy as np

from ..geometry import XrayGeometry
from ._result import Calibration

FORMAT = "diffpose.calibration"
FORMAT_VERSION = 1
CONVENTIONS = {
    "units": "lengths in millimetres, angles in radians, image coordinates in pixels",
    "world_frame": "the calibration-cage frame, right-handed",
    "pixel_origin": "(u, v) = (column, row); the centre of the top-left pixel is (0, 0)",
    "detector_origin_mm": "world position of the centre of pixel (0, 0)",
    "detector_axes": "detector_u, detector_v: world unit vectors of increasing u and v",
    "projection": "a world point projects along the line from source_mm onto the detector "
                  "plane (point source, flat detector, no distortion)",
    "pose_direction": "diffpose poses map body to world: p_world = R p_body + t",
    "residuals": "projected minus measured pixels; marker order: fiducial beads, then control",
    "covariance": "sigma^2 (J^T J)^-1 over parameter_names; rotations are world-frame rotation "
                  "vector increments of the detector axes about the source",
}
_GEOMETRY_VECTORS = (("source_mm", 3), ("detector_origin_mm", 3), ("detector_u", 3),
                     ("detector_v", 3), ("pixel_spacing_mm", 2))


def _floats(a) -> list:
    return [None if not math.isfinite(x) else float(x) for x in np.asarray(a, np.float64).ravel()]


def _nested(a) -> list:
    a = np.asarray(a, np.float64)
    return [_floats(row) for row in a] if a.ndim == 2 else _floats(a)


def _geometry_dict(g: XrayGeometry) -> dict:
    d = {name: _floats(getattr(g, name)) for name, _ in _GEOMETRY_VECTORS}
    d["shape"] = [int(g.shape[0]), int(g.shape[1])]
    return d


def _summary(g: XrayGeometry) -> dict:
    return {"sid_mm": float(g.sid_mm), "principal_point_px": _floats(g.principal_point_px),
            "detector_normal": _floats(g.detector_normal),
            "note": "derived from 'geometry'; not read back"}


def save_calibration(path, calibration) -> None:
    """Write a `Calibration` (or a bare `XrayGeometry`) to a JSON file at `path`.

    The file states its units and conventions (`"conventions"`) and a `"format_version"`;
    read it back with [`load_calibration`][diffpose.calibrate.load_calibration].
    """
    if isinstance(calibration, Calibration):
        g = calibration.geometry
        c = calibration
        body = {
            "parameter_names": list(c.parameter_names),
            "covariance": _nested(c.covariance),
            "residuals_px": _nested(c.residuals_px),
            "visible": [bool(x) for x in np.asarray(c.visible)],
            "used": [bool(x) for x in np.asarray(c.used)],
            "outliers": [bool(x) for x in np.asarray(c.outliers)],
            "outlier_threshold_px": float(c.outlier_threshold_px),
            "rms_px": float(c.rms_px),
            "sigma_px": float(c.sigma_px),
            "converged": bool(c.converged),
            "num_steps": int(c.num_steps),
            "num_fiducial": int(c.num_fiducial),
            "fiducial_normal": _floats(c.fiducial_normal),
            "pixel_spacing_known": bool(c.pixel_spacing_known),
            "shape_inferred": bool(c.shape_inferred),
            "initial_geometry": _geometry_dict(c.initial_geometry),
        }
        doc = {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": "calibration",
               "conventions": CONVENTIONS, "geometry": _geometry_dict(g), "summary": _summary(g),
               "calibration": body, "report": c.report().splitlines()}
    elif isinstance(calibration, XrayGeometry):
        doc = {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": "geometry",
               "conventions": CONVENTIONS, "geometry": _geometry_dict(calibration),
               "summary": _summary(calibration)}
    else:
        raise TypeError(f"save_calibration: expected a Calibration or an XrayGeometry; got "
                        f"{type(calibration).__name__}.")
    text = json.dumps(doc, indent=1, allow_nan=False)
    Path(path).write_text(text + "\n", encoding="utf-8")


class _Reader:
    """Field access that turns every malformation into a ValueError naming file and field."""

    def __init__(self, path):
        self.path = str(path)

    def fail(self, problem: str) -> NoReturn:
        raise ValueError(f"{self.path}: {problem}")

    def get(self, d: dict, key: str, where: str):
        if not isinstance(d, dict):
            self.fail(f"'{where}' must be a JSON object.")
        if key not in d:
            self.fail(f"missing field '{where}.{key}'." if where else f"missing field '{key}'.")
        return d[key]

    def numbers(self, value, shape, name: str, allow_null: bool = False) -> np.ndarray:
        def bad() -> NoReturn:
            dims = " x ".join("k" if s < 0 else str(s) for s in shape)
            self.fail(f"'{name}' must be {dims} numbers"
                      f"{' (or null)' if allow_null else ''}; got {json.dumps(value)[:80]}.")

        def walk(v, depth):
            if depth == len(shape):
                if v is None and allow_null:
                    return math.nan
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    bad()
                if not allow_null and not math.isfinite(v):
                    bad()
                return float(v)
            if not isinstance(v, list) or (shape[depth] >= 0 and len(v) != shape[depth]):
                bad()
            return [walk(x, depth + 1) for x in v]

        out = np.asarray(walk(value, 0), np.float64)
        if out.ndim != len(shape):
            bad()
        return out

    def booleans(self, value, k: int, name: str) -> np.ndarray:
        if not isinstance(value, list) or len(value) != k or not all(
                isinstance(x, bool) for x in value):
            self.fail(f"'{name}' must be a list of {k} true/false values.")
        return np.asarray(value, bool)

    @overload
    def scalar(self, d, key, where, kind: type[bool]) -> bool: ...
    @overload
    def scalar(self, d, key, where, kind: type[int]) -> int: ...
    @overload
    def scalar(self, d, key, where, kind: type[float] = ...) -> float: ...

    def scalar(self, d, key, where, kind: type = float):
        v = self.get(d, key, where)
        if kind is bool:
            if not isinstance(v, bool):
                self.fail(f"'{where}.{key}' must be true or false; got {json.dumps(v)}.")
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (
                kind is int and int(v) != v):
            self.fail(f"'{where}.{key}' must be a{'n integer' if kind is int else ' number'}; "
                      f"got {json.dumps(v)}.")
        return kind(v)

    def geometry(self, d, where: str) -> XrayGeometry:
        vals = {name: self.numbers(self.get(d, name, where), (k,), f"{where}.{name}")
                for name, k in _GEOMETRY_VECTORS}
        shape = self.get(d, "shape", where)
        if not (isinstance(shape, list) and len(shape) == 2 and all(
                isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in shape)):
            self.fail(f"'{where}.shape' must be [rows, cols], two positive integers; got "
                      f"{json.dumps(shape)}.")
        try:
            return XrayGeometry(*(jnp.asarray(vals[n]) for n, _ in _GEOMETRY_VECTORS),
                                shape=tuple(shape))
        except (TypeError, ValueError) as err:
            self.fail(f"'{where}' is not a valid geometry: {err}")


def _read(path):
    r = _Reader(path)
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        r.fail(f"not a valid JSON file ({err}).")
    except UnicodeDecodeError:
        r.fail("not a text (UTF-8 JSON) file.")
    if not isinstance(doc, dict):
        r.fail("the top level must be a JSON object.")
    if r.get(doc, "format", "") != FORMAT:
        r.fail(f"'format' must be {FORMAT!r}; got {json.dumps(doc['format'])}: not a diffpose "
               "calibration file.")
    version = r.get(doc, "format_version", "")
    if isinstance(version, bool) or not isinstance(version, int):
        r.fail(f"'format_version' must be an integer; got {json.dumps(version)}.")
    if version > FORMAT_VERSION:
        r.fail(f"format_version {version} is newer than this diffpose reads "
               f"({FORMAT_VERSION}); upgrade diffpose.")
    if version < 1:
        r.fail(f"format_version must be >= 1; got {version}.")
    kind = r.get(doc, "kind", "")
    if kind not in ("calibration", "geometry"):
        r.fail(f"'kind' must be 'calibration' or 'geometry'; got {json.dumps(kind)}.")
    return r, doc, kind


def load_geometry(path) -> XrayGeometry:
    """The `XrayGeometry` of a file written by `save_calibration` (of either kind)."""
    r, doc, _ = _read(path)
    return r.geometry(r.get(doc, "geometry", ""), "geometry")


def load_calibration(path):
    """Read a file written by [`save_calibration`][diffpose.calibrate.save_calibration].

    Returns a `Calibration` for a calibration file and an `XrayGeometry` for a geometry-only
    file (use [`load_geometry`][diffpose.calibrate.load_geometry] to get the geometry of
    either). A malformed file (not JSON, missing fields, wrong lengths, non-numeric or
    non-finite values, an invalid geometry, a newer format version) raises a ValueError that
    names the file and the problem.
    """
    r, doc, kind = _read(path)
    geometry = r.geometry(r.get(doc, "geometry", ""), "geometry")
    if kind == "geometry":
        return geometry
    c = r.get(doc, "calibration", "")
    w = "calibration"
    names = r.get(c, "parameter_names", w)
    if not (isinstance(names, list) and names and all(isinstance(x, str) for x in names)):
        r.fail("'calibration.parameter_names' must be a non-empty list of strings.")
    p = len(names)
    residuals = r.numbers(r.get(c, "residuals_px", w), (-1, 2), f"{w}.residuals_px",
                          allow_null=True)
    k = residuals.shape[0]
    num_fiducial = r.scalar(c, "num_fiducial", w, int)
    if not 0 < num_fiducial < k:
        r.fail(f"'calibration.num_fiducial' must be between 1 and {k - 1} (the number of "
               f"markers in residuals_px); got {num_fiducial}.")
    dtype = jnp.result_type(float)
    return Calibration(
        geometry=geometry,
        initial_geometry=r.geometry(r.get(c, "initial_geometry", w), f"{w}.initial_geometry"),
        residuals_px=jnp.asarray(residuals, dtype),
        visible=jnp.asarray(r.booleans(r.get(c, "visible", w), k, f"{w}.visible")),
        used=jnp.asarray(r.booleans(r.get(c, "used", w), k, f"{w}.used")),
        outliers=jnp.asarray(r.booleans(r.get(c, "outliers", w), k, f"{w}.outliers")),
        outlier_threshold_px=jnp.asarray(r.scalar(c, "outlier_threshold_px", w), dtype),
        rms_px=jnp.asarray(r.scalar(c, "rms_px", w), dtype),
        sigma_px=jnp.asarray(r.scalar(c, "sigma_px", w), dtype),
        covariance=jnp.asarray(r.numbers(r.get(c, "covariance", w), (p, p),
                                         f"{w}.covariance", allow_null=True), dtype),
        converged=jnp.asarray(r.scalar(c, "converged", w, bool)),
        num_steps=jnp.asarray(r.scalar(c, "num_steps", w, int)),
        fiducial_normal=jnp.asarray(r.numbers(r.get(c, "fiducial_normal", w), (3,),
                                              f"{w}.fiducial_normal"), dtype),
        parameter_names=tuple(names),
        num_fiducial=num_fiducial,
        pixel_spacing_known=r.scalar(c, "pixel_spacing_known", w, bool),
        shape_inferred=r.scalar(c, "shape_inferred", w, bool),
    )
