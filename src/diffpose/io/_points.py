"""Marker point files: XMALab 2D points (also DeepXROMM's predictions in that layout),
DeepLabCut prediction CSVs and XMALab 3D points.

**XMALab 2D points** (`Trial::save2dPoints` / `Trial::load2dPoints` in XMALab's
`src/core/Trial.cpp`, read, not copied): one header row with two columns per marker and camera,
`<marker>_cam<j>_X,<marker>_cam<j>_Y` (markers outer, cameras inner, `j` from 1), then one row
per frame (no frame column), `NaN,NaN` where a marker is not tracked. Options XMALab offers on
export, undone here on reading:

- *offset columns*: one leading column per camera, header `cam0_offset`, `cam1_offset`, ... (XMALab
  writes these header names without separating commas, glued to the first marker's name; both
  forms are read) and `0` in every row; they are skipped.
- *1-based* (`offset1`): XMALab adds 1 to x and y; `one_based=True` subtracts it.
- *y up* (`yinvert`): XMALab writes `y = H − 1 − y` for an image of height `H`;
  `y_up=True, image_height=H` undoes it.
- *undistorted or distorted* coordinates: the file does not say which; read them as they are and
  use the matching geometry / distortion model.

XMALab's default export (none of the options) is exactly diffpose's pixel convention: `(u, v)` =
(column, row) with the centre of the top-left pixel at (0, 0), `v` down. An **empty cell is not a
point**: XMALab's own reader would turn it into 0; here it is missing, like NaN, and a pair with
one missing coordinate is missing as a whole (as XMALab reads it).

**DeepLabCut** CSVs (`<video>DLC_<scorer>.csv`): header rows `scorer`, optionally `individuals`
(multi-animal), `bodyparts`, `coords` (`x, y, likelihood` per body part), then one row per frame
whose first cell is the frame index (or an image path); pixel convention as OpenCV's (top-left
pixel centre (0, 0)).

**XMALab 3D points** (`Trial::save3dPoints`): header `<marker>_X,<marker>_Y,<marker>_Z` (with a
`_<f>Hz` suffix on the name when filtered at `f` Hz: `<marker>_<f>Hz_X`), optionally a leading
`Frame` column (1-based frame numbers, possibly a sub-range), `NaN` where not reconstructed; world
units as calibrated (often cm: see `units`).

Everything here is host-side NumPy; errors are ValueErrors naming the file, line and column.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from typing import cast

import numpy as np

from .._outputs import atomic_file
from .._units import unit_scale_mm
from ._cells import fail, fmt, is_number, numbers, read_rows, trim_trailing

_COL2D = re.compile(r"^(?P<name>.+)_cam(?P<cam>\d+)_(?P<axis>[XY])$")
_OFFSETS = re.compile(r"^((?:cam\d+_offset)+)(.*)$", re.IGNORECASE)
_COL3D = re.compile(r"^(?P<name>.+?)(?:_(?P<hz>[0-9.]+)Hz)?_(?P<axis>[XYZ])$")


@dataclasses.dataclass(frozen=True, eq=False)
class MarkerPoints:
    """2D marker positions of one camera over a trial.

    Unpacks as `pixels, names = read_xmalab_points(...)`.

    Attributes:
        pixels: `(T, n, 2)` float64 pixels `(u, v)` = (column, row), centre of the top-left
            pixel at (0, 0), `v` down; NaN where the marker was not tracked (or, for DeepLabCut
            with a threshold, not confident).
        names: the `n` marker names, in the order of `pixels`' second axis.
        camera: the camera number in the file (1-based, as XMALab numbers them), or None.
        likelihood: `(T, n)` DeepLabCut likelihoods in [0, 1] (NaN where absent), or None.
        path: the file read.
    """

    pixels: np.ndarray
    names: tuple[str, ...]
    camera: int | None = None
    likelihood: np.ndarray | None = None
    path: str = ""

    def __iter__(self) -> Iterator:
        return iter((self.pixels, self.names))

    def __len__(self) -> int:
        return int(self.pixels.shape[0])

    @property
    def num_frames(self) -> int:
        return int(self.pixels.shape[0])

    @property
    def mask(self) -> np.ndarray:
        """`(T, n)` bool: True where the point is present (both coordinates finite)."""
        return np.all(np.isfinite(self.pixels), axis=-1)

    def select(self, names: Sequence[str]) -> MarkerPoints:
        """The same points for the markers `names` only, in that order."""
        idx = _indices(self.path or "points", self.names, names)
        lik = None if self.likelihood is None else self.likelihood[:, idx]
        return dataclasses.replace(self, pixels=self.pixels[:, idx],
                                   names=tuple(self.names[i] for i in idx), likelihood=lik)


@dataclasses.dataclass(frozen=True, eq=False)
class MarkerPoints3D:
    """3D marker positions over a trial (XMALab 3D points).

    Attributes:
        points_mm: `(T, n, 3)` float64 world coordinates in millimetres (converted from the
            file's `units`); NaN where not reconstructed. Row `t` is frame `t` (0-based): with a
            `Frame` column, rows are placed at `Frame − 1` and frames the file leaves out are NaN.
        names: the `n` marker names (without a `_<f>Hz` suffix).
        cutoff_hz: the filter cut-off named in the header (`_<f>Hz`), or None.
        path: the file read.
    """

    points_mm: np.ndarray
    names: tuple[str, ...]
    cutoff_hz: float | None = None
    path: str = ""

    def __iter__(self) -> Iterator:
        return iter((self.points_mm, self.names))

    def __len__(self) -> int:
        return int(self.points_mm.shape[0])


def _indices(path: str, have: Sequence[str], want, what: str = "marker") -> list[int]:
    if isinstance(want, str):
        want = [want]
    want = list(want)
    if not want:
        raise ValueError(f"{path}: no {what} names given; name at least one {what}.")
    pos = {n: i for i, n in enumerate(have)}
    out = []
    for w in want:
        if not isinstance(w, str):
            raise TypeError(f"{what} names must be strings; got {w!r}.")
        if w not in pos:
            close = difflib.get_close_matches(w, list(have), n=3)
            hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
            raise ValueError(f"{path}: unknown {what} {w!r}.{hint} The file has: "
                             f"{', '.join(have)}.")
        out.append(pos[w])
    if len(set(out)) != len(out):
        raise ValueError(f"{path}: a {what} is named twice: {want}.")
    return out


def _height(image_height, path):
    if image_height is None:
        raise ValueError(f"{path}: y_up=True needs image_height (rows of the image), since "
                         "XMALab writes y = H - 1 - y.")
    h = float(image_height)
    if not (math.isfinite(h) and h > 0 and h == int(h)):
        raise ValueError(f"image_height must be a positive whole number of rows; got "
                         f"{image_height!r}.")
    return h


def _check_camera(camera) -> int:
    if isinstance(camera, bool) or not isinstance(camera, (int, np.integer)) or camera < 1:
        raise ValueError(f"camera must be a camera number >= 1 (XMALab numbers cameras from "
                         f"1); got {camera!r}.")
    return int(camera)


# --- XMALab 2D points ---------------------------------------------------------------------------
def _parse_2d_header(path, no, cells):
    n_offset = 0
    cells = list(cells)
    while cells:
        m = _OFFSETS.match(cells[0])
        if not m:
            break
        n_offset += len(re.findall(r"cam\d+_offset", m.group(1), re.IGNORECASE))
        if m.group(2):
            cells[0] = m.group(2)  # XMALab glues the offset names to the first marker's name
            break
        cells.pop(0)
    if not cells:
        fail(path, "the header has no marker columns (<marker>_cam<j>_X, <marker>_cam<j>_Y).",
             no)
    if len(cells) % 2:
        fail(path, f"the header has {len(cells)} marker columns, an odd number; XMALab writes "
                   "an _X and a _Y column per marker and camera.", no)
    columns: dict[tuple[str, int], int] = {}
    names: list[str] = []
    for k in range(0, len(cells), 2):
        mx, my = _COL2D.match(cells[k]), _COL2D.match(cells[k + 1])
        for j, m, axis in ((k, mx, "X"), (k + 1, my, "Y")):
            if m is None or m.group("axis") != axis:
                fail(path, f"expected a column named <marker>_cam<j>_{axis}; got "
                           f"{cells[j]!r}.", no, n_offset + j + 1, cells[j])
        mx, my = cast("re.Match[str]", mx), cast("re.Match[str]", my)  # both checked above
        name, cam = mx.group("name").strip(), int(mx.group("cam"))
        if my.group("name").strip() != name or int(my.group("cam")) != cam:
            fail(path, f"{cells[k]!r} is not followed by its _Y column (got {cells[k + 1]!r}).",
                 no, n_offset + k + 2, cells[k + 1])
        if (name, cam) in columns:
            fail(path, f"marker {name!r} camera {cam} appears twice.", no, n_offset + k + 1,
                 cells[k])
        columns[(name, cam)] = n_offset + k
        if name not in names:
            names.append(name)
    cams = sorted({c for _, c in columns})
    for name in names:
        have = sorted(c for n, c in columns if n == name)
        if have != cams:
            fail(path, f"marker {name!r} has columns for camera(s) {have} but the file has "
                       f"cameras {cams}.", no)
    labels = [f"cam{j}_offset" for j in range(n_offset)] + cells
    return n_offset, names, cams, columns, labels


def read_xmalab_points(path, camera: int = 1, *, markers: Sequence[str] | None = None,
                       one_based: bool = False, y_up: bool = False,
                       image_height: int | None = None,
                       num_cameras: int | None = None) -> MarkerPoints:
    """Read one camera's 2D marker positions from an XMALab 2D points CSV.

    The layout is XMALab's (module docstring): `<marker>_cam<j>_X,<marker>_cam<j>_Y` columns,
    one row per frame, `NaN` for untracked points; leading `camN_offset` columns are skipped.
    DeepXROMM writes its predictions in this layout, so they read the same way.

    Args:
        path: the CSV file.
        camera: which camera's columns to read, numbered from 1 as in the header (`_cam1_`).
        markers: marker names to read, in the order wanted (default: all, in file order).
        one_based: the file was exported with XMALab's "offset 1" option (x and y + 1).
        y_up: the file was exported with "y inverted" (`y = H − 1 − y`); needs `image_height`.
        image_height: image rows `H` (for `y_up`).
        num_cameras: only for a file without a header row: the number of cameras (markers are
            then named `marker001`, `marker002`, … as XMALab names unnamed markers).

    Returns:
        `MarkerPoints` with `pixels (T, n, 2)` in diffpose's convention (top-left pixel centre
        (0, 0), `v` down) and `names`; unpacks as `pixels, names`.

    Raises:
        FileNotFoundError: no such file.
        ValueError: a malformed header or cell (file, line, column), a camera that is not in the
            file, an unknown marker name, `y_up` without `image_height`.
    """
    camera = _check_camera(camera)
    path, rows = read_rows(path)
    no0, head = rows[0]
    if all(is_number(c) or c.lower() == "nan" or c == "" for c in head):
        if num_cameras is None:
            fail(path, "the first row holds numbers, not a header; pass num_cameras= to read a "
                       "file exported without a header row.", no0)
        nc = int(num_cameras)
        width = len(head)
        if nc < 1 or width % (2 * nc):
            fail(path, f"{width} columns cannot be 2 per marker for {nc} camera(s).", no0)
        names = [f"marker{i + 1:03d}" for i in range(width // (2 * nc))]
        cams = list(range(1, nc + 1))
        columns = {(n, c): 2 * (i * nc + c - 1) for i, n in enumerate(names) for c in cams}
        labels = [f"{n}_cam{c}_{a}" for n in names for c in cams for a in "XY"]
        n_offset, data = 0, rows
    else:
        n_offset, names, cams, columns, labels = _parse_2d_header(path, no0, head)
        data = rows[1:]
    if camera not in cams:
        raise ValueError(f"{path}: camera {camera} is not in the file; it has camera(s) "
                         f"{', '.join(str(c) for c in cams)} (columns <marker>_cam<j>_X).")
    if markers is not None:
        names = [names[i] for i in _indices(path, names, markers)]
    if y_up:
        h = _height(image_height, path)
    width = n_offset + 2 * len(columns)
    cols = np.array([columns[(n, camera)] for n in names])
    out = np.empty((len(data), len(names), 2))
    for t, (no, cells) in enumerate(data):
        cells = trim_trailing(cells, width)
        if len(cells) != width:
            fail(path, f"expected {width} columns (as the header); got {len(cells)}.", no)
        vals = numbers(path, no, cells, labels)
        out[t, :, 0] = vals[cols]
        out[t, :, 1] = vals[cols + 1]
    out[~np.all(np.isfinite(out), axis=-1)] = np.nan
    if one_based:
        out -= 1.0
    if y_up:
        out[..., 1] = h - 1.0 - out[..., 1]
    return MarkerPoints(out, tuple(names), camera, None, path)


def _pixels_arg(pixels, names, camera):
    if isinstance(pixels, Mapping):
        per_cam = {_check_camera(c): p for c, p in pixels.items()}
    else:
        per_cam = {_check_camera(camera): pixels}
    if not per_cam:
        raise ValueError("pixels is empty: give at least one camera's (T, n, 2) points.")
    arrays = {}
    for c, p in sorted(per_cam.items()):
        a = np.asarray(p, dtype=np.float64)
        if a.ndim != 3 or a.shape[-1] != 2:
            raise ValueError(f"pixels must have shape (T, n, 2); camera {c} has {a.shape}.")
        arrays[c] = a
    shapes = {a.shape for a in arrays.values()}
    if len(shapes) != 1:
        raise ValueError(f"every camera's pixels must have the same (T, n, 2) shape; got "
                         f"{sorted(shapes)}.")
    n = next(iter(shapes))[1]
    names = [str(s) for s in names]
    if len(names) != n:
        raise ValueError(f"names has {len(names)} entries for {n} markers.")
    if len(set(names)) != n or any(not s or "," in s for s in names):
        raise ValueError(f"marker names must be distinct, non-empty and without commas; got "
                         f"{names}.")
    return arrays, names


def write_xmalab_points(path, pixels, names: Sequence[str], *, camera: int = 1,
                        one_based: bool = False, y_up: bool = False,
                        image_height: int | None = None, offset_columns: bool = False) -> str:
    """Write 2D marker positions as an XMALab 2D points CSV (the layout `read_xmalab_points`
    reads and XMALab's "Import 2D points" loads).

    Args:
        path: the CSV file (written to a temporary name, then renamed).
        pixels: `(T, n, 2)` pixels of `camera` in diffpose's convention, or a dict
            `{camera: (T, n, 2)}` for several cameras (columns markers outer, cameras inner).
            NaN (either coordinate) is written `NaN,NaN`.
        names: the `n` marker names.
        camera: the camera number of a single `(T, n, 2)` array (from 1).
        one_based, y_up, image_height: XMALab's export options (see `read_xmalab_points`);
            applied as XMALab applies them (y inverted first, then + 1).
        offset_columns: write a `cam<j>_offset` column per camera (value 0), comma-separated.

    Returns:
        the path written. Numbers are written with Python's shortest round-trip text, so the
        file reads back exactly.
    """
    arrays, names = _pixels_arg(pixels, names, camera)
    if y_up:
        h = _height(image_height, os.fspath(path))
    cams = sorted(arrays)
    header = [f"cam{j}_offset" for j in range(len(cams))] if offset_columns else []
    header += [f"{n}_cam{c}_{a}" for n in names for c in cams for a in "XY"]
    stacked = np.stack([arrays[c] for c in cams], axis=2).copy()  # (T, n, C, 2)
    stacked[~np.all(np.isfinite(stacked), axis=-1)] = np.nan
    if y_up:
        stacked[..., 1] = h - 1.0 - stacked[..., 1]
    if one_based:
        stacked += 1.0
    flat = stacked.reshape(stacked.shape[0], -1)
    lead = ["0"] * len(cams) if offset_columns else []
    with atomic_file(path) as f:
        f.write(",".join(header) + "\n")
        for row in flat:
            f.write(",".join(lead + [fmt(x) for x in row]) + "\n")
    return os.fspath(path)


# --- DeepLabCut ----------------------------------------------------------------------------------
def read_dlc_points(path, *, markers: Sequence[str] | None = None,
                    likelihood_threshold: float | None = None) -> MarkerPoints:
    """Read a DeepLabCut predictions CSV (single- or multi-animal) as `MarkerPoints`.

    The header rows are `scorer`, optionally `individuals`, `bodyparts` and `coords`
    (`x`, `y`, `likelihood` per body part); then one row per frame, first cell the frame index
    or image path. Multi-animal body parts are named `<individual>_<bodypart>`.

    Args:
        markers: body-part names to read, in that order (default: all).
        likelihood_threshold: if given (0 to 1), points with a likelihood below it become NaN
            in `pixels` (a mask); the likelihoods themselves are kept in `likelihood (T, n)`
            either way, for use as per-point weights.

    Raises:
        ValueError: a missing header row, a coordinate column other than x/y/likelihood, a bad
            cell (file, line, column), an unknown marker, a threshold outside [0, 1].
    """
    if likelihood_threshold is not None:
        thr = float(likelihood_threshold)
        if not 0.0 <= thr <= 1.0:
            raise ValueError(f"likelihood_threshold must be in [0, 1]; got "
                             f"{likelihood_threshold!r}.")
    path, rows = read_rows(path)
    header = {}
    k = 0
    while k < len(rows) and rows[k][1] and rows[k][1][0].lower() in (
            "scorer", "individuals", "bodyparts", "coords"):
        header[rows[k][1][0].lower()] = rows[k]
        k += 1
    for need in ("scorer", "bodyparts", "coords"):
        if need not in header:
            fail(path, f"not a DeepLabCut CSV: no '{need}' header row (expected rows scorer, "
                       "[individuals,] bodyparts, coords).")
    no_c, coords = header["coords"]
    width = len(coords)
    if (width - 1) % 3:
        fail(path, f"the coords row has {width - 1} data columns, not 3 per body part.", no_c)
    _, parts = header["bodyparts"]
    ind = header.get("individuals", (None, None))[1]
    names, cols = [], {}
    for j in range(1, width, 3):
        triple = [c.lower() for c in coords[j:j + 3]]
        if triple != ["x", "y", "likelihood"]:
            fail(path, f"expected coords x, y, likelihood; got {coords[j:j + 3]}.", no_c,
                 j + 1, coords[j])
        part = parts[j] if j < len(parts) else ""
        name = f"{ind[j]}_{part}" if ind is not None and j < len(ind) and ind[j] else part
        if not name or name in cols:
            fail(path, f"body part {name!r} is empty or repeated.", header["bodyparts"][0],
                 j + 1)
        names.append(name)
        cols[name] = j
    if markers is not None:
        names = [names[i] for i in _indices(path, names, markers)]
    data = rows[k:]
    idx = np.array([cols[n] for n in names])
    labels = ["frame"] + [f"{(parts[j] if j < len(parts) else '')}_{coords[j]}"
                          for j in range(1, width)]
    px = np.empty((len(data), len(names), 2))
    lik = np.empty((len(data), len(names)))
    for t, (no, cells) in enumerate(data):
        cells = trim_trailing(cells, width)
        if len(cells) != width:
            fail(path, f"expected {width} columns (as the coords row); got {len(cells)}.", no)
        vals = numbers(path, no, [""] + cells[1:], labels)
        px[t, :, 0], px[t, :, 1], lik[t] = vals[idx], vals[idx + 1], vals[idx + 2]
    if np.any((lik < 0) | (lik > 1)):
        t, i = np.argwhere((lik < 0) | (lik > 1))[0]
        fail(path, f"likelihood {lik[t, i]!r} is outside [0, 1].", data[t][0],
             int(idx[i]) + 3, labels[int(idx[i]) + 2])
    px[~np.all(np.isfinite(px), axis=-1)] = np.nan
    if likelihood_threshold is not None:
        px[~(lik >= thr)] = np.nan
    return MarkerPoints(px, tuple(names), None, lik, path)


# --- XMALab 3D points ---------------------------------------------------------------------------
def _frame_rows(path, data_frames, n_rows_wanted=None):
    """Row index (0-based frame) of each data row from a Frame column (1-based numbers)."""
    frames = []
    for no, text in data_frames:
        try:
            f = float(text)
        except ValueError:
            fail(path, f"Frame {text!r} is not a frame number.", no, 1, "Frame")
        if not (f == int(f) and f >= 1):
            fail(path, f"Frame {text!r} must be a whole number >= 1 (XMALab counts frames from "
                       "1).", no, 1, "Frame")
        frames.append(int(f) - 1)
    if len(set(frames)) != len(frames):
        dup = next(f for f in frames if frames.count(f) > 1)
        fail(path, f"frame {dup + 1} appears twice in the Frame column.")
    return np.asarray(frames, dtype=np.int64)


def read_xmalab_points3d(path, *, markers: Sequence[str] | None = None,
                         units: str = "mm") -> MarkerPoints3D:
    """Read an XMALab 3D points CSV (`<m>_X,<m>_Y,<m>_Z` per marker, optional leading `Frame`
    column, optional `_<f>Hz` filter suffix, `NaN` where not reconstructed).

    Args:
        markers: names to read, in that order (default all).
        units: the length unit of the file's world coordinates, "mm", "cm" or "m" (XMALab
            writes the calibration object's unit, often cm); the result is in mm.

    Raises:
        ValueError: a malformed header or cell (file, line, column), mixed filter cut-offs,
            an unknown marker or unit.
    """
    scale = unit_scale_mm(units)
    path, rows = read_rows(path)
    no0, head = rows[0]
    has_frame = bool(head) and head[0].lower() == "frame"
    cells = head[1:] if has_frame else head
    if len(cells) % 3 or not cells:
        fail(path, f"the header has {len(cells)} point columns, not 3 per marker "
                   "(<m>_X,<m>_Y,<m>_Z).", no0)
    names, hz = [], set()
    off = 1 if has_frame else 0
    for k in range(0, len(cells), 3):
        ms = [_COL3D.match(c) for c in cells[k:k + 3]]
        m0 = cast("re.Match[str]", ms[0])  # checked first (j = 0) in the loop
        for j, (m, axis) in enumerate(zip(ms, "XYZ")):
            if m is None or m.group("axis") != axis or m.group("name") != m0.group("name") \
                    or m.group("hz") != m0.group("hz"):
                fail(path, f"expected <marker>_{axis} after {cells[k]!r}; got "
                           f"{cells[k + j]!r}.", no0, off + k + j + 1, cells[k + j])
        name = m0.group("name")
        if name in names:
            fail(path, f"marker {name!r} appears twice.", no0, off + k + 1, cells[k])
        names.append(name)
        hz.add(m0.group("hz"))
    if len(hz) > 1:
        fail(path, f"the header mixes filter cut-offs {sorted(str(h) for h in hz)}.", no0)
    cutoff = next(iter(hz))
    order = list(range(len(names)))
    if markers is not None:
        order = _indices(path, names, markers)
    labels = (["Frame"] if has_frame else []) + cells
    width = len(labels)
    data = rows[1:]
    vals = np.empty((len(data), len(names) * 3))
    for t, (no, row) in enumerate(data):
        row = trim_trailing(row, width)
        if len(row) != width:
            fail(path, f"expected {width} columns (as the header); got {len(row)}.", no)
        vals[t] = numbers(path, no, row[off:], labels[off:])
    pts = vals.reshape(len(data), len(names), 3)[:, order] * scale
    pts[~np.all(np.isfinite(pts), axis=-1)] = np.nan
    if has_frame:
        frames = _frame_rows(path, [(no, row[0]) for no, row in data])
        full = np.full((int(frames.max(initial=-1)) + 1, len(order), 3), np.nan)
        full[frames] = pts
        pts = full
    return MarkerPoints3D(pts, tuple(names[i] for i in order),
                          None if cutoff is None else float(cutoff), path)


def write_xmalab_points3d(path, points_mm, names: Sequence[str], *, units: str = "mm",
                          frame_column: bool = False, cutoff_hz: float | None = None) -> str:
    """Write `(T, n, 3)` world points (mm) as an XMALab 3D points CSV in `units`; NaN rows for
    missing points; `frame_column` adds XMALab's 1-based `Frame` column; `cutoff_hz` adds the
    `_<f>Hz` suffix XMALab writes for filtered points. Written to a temporary name, renamed."""
    scale = unit_scale_mm(units)
    p = np.asarray(points_mm, np.float64)
    if p.ndim != 3 or p.shape[-1] != 3:
        raise ValueError(f"points_mm must have shape (T, n, 3); got {p.shape}.")
    names = [str(s) for s in names]
    if len(names) != p.shape[1] or len(set(names)) != len(names) or any(
            not s or "," in s for s in names):
        raise ValueError(f"names must be {p.shape[1]} distinct non-empty names without commas; "
                         f"got {names}.")
    suffix = "" if cutoff_hz is None else f"_{float(cutoff_hz):g}Hz"
    header = (["Frame"] if frame_column else []) + [
        f"{n}{suffix}_{a}" for n in names for a in "XYZ"]
    q = p / scale
    q[~np.all(np.isfinite(q), axis=-1)] = np.nan
    with atomic_file(path) as f:
        f.write(",".join(header) + "\n")
        for t, row in enumerate(q.reshape(q.shape[0], -1)):
            lead = [str(t + 1)] if frame_column else []
            f.write(",".join(lead + [fmt(x) for x in row]) + "\n")
    return os.fspath(path)
