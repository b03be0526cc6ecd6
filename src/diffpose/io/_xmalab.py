"""XMALab rigid-body files: transformations CSV (and a companion SD CSV), rigid-body reference
files, and the multi-camera `MergedDlts` DLT file.

**Rigid-body transformations** (`Trial::saveRigidBodyTransformations`,
`RigidBody::getTransformationMatrix` in XMALab's `src/core/`, read, not copied): 16 values per
body per row, the body's world-from-body 4×4 transform `T` in **column-major** order,
`r11,r21,r31,0, r12,r22,r32,0, r13,r23,r33,0, tx,ty,tz,1` (what Maya, Blender and the xromm
tools import). The header labels are `<body>_R11,<body>_R12,<body>_R13,<body>_01,<body>_R21,…,
<body>_TX,<body>_TY,<body>_TZ,<body>_1` (XMALab labels the values as if row-major: they are
transposed relative to the values), with a `_<f>Hz` suffix when filtered; optionally a leading
`Frame` column (1-based); an untracked frame is 16 × `NaN`. Lengths are the calibration's world
unit (often cm: see `units`).

**Rigid-body reference** (`Trial::loadMarkersFromCSV`): two lines, `A_x,A_y,A_z,B_x,…` and the
marker positions in the body's reference frame.

**MergedDlts** (`Project::exportDLT`): 11 rows (DLT coefficients L1…L11), one column per camera.
XMALab's DLTs use 1-based pixels with `v` up (`origin="bottom_left_1"` of
`diffpose.calibrate.geometry_from_dlt`).
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Mapping, Sequence
from typing import cast

import numpy as np

from .._outputs import atomic_file
from .._units import unit_scale_mm
from ..geometry import Pose, RigidBody
from ._cells import fail, fmt, is_number, numbers, read_rows, trim_trailing
from ._points import _frame_rows, _indices
from ._poses import pose_from_matrices, poses_dict

TRANSFORM_LABELS = ("R11", "R12", "R13", "01", "R21", "R22", "R23", "02", "R31", "R32", "R33",
                    "03", "TX", "TY", "TZ", "1")
_LABEL = re.compile(r"^(?P<name>.+)_(?P<label>" + "|".join(TRANSFORM_LABELS) +
                    r")(?:_(?P<hz>[0-9.]+)Hz)?$")
SD_KEYS = ("rot_u", "rot_v", "rot_out", "t_u", "t_v", "t_out")


def _rowmajor_hint(vals16: np.ndarray) -> str:
    m = vals16.reshape(4, 4)
    if np.allclose(m[3], [0, 0, 0, 1]) and not np.allclose(m[:3, 3], 0):
        return (" The values look row-major (translation in positions 4, 8, 12); XMALab writes "
                "column-major: pass row_major=True for a file written that way.")
    return ""


def read_xmalab_transforms(path, *, units: str = "mm", names: Sequence[str] | None = None,
                           row_major: bool = False) -> dict[str, Pose]:
    """Read an XMALab rigid-body transformations CSV as `{body name: Pose (T,)}`.

    Each body's 16 values per row are its world-from-body transform in column-major order
    (module docstring); rows of NaN are untracked frames and become NaN poses. With a `Frame`
    column the row for frame `f` (1-based) is placed at index `f − 1` and frames missing from
    the file are NaN, so index `t` is always frame `t` (0-based).

    Args:
        units: the file's length unit ("mm", "cm" or "m"); translations are returned in mm.
        names: body names for a file without a header row (16 columns per body); with a header,
            the bodies to read (default all, in file order).
        row_major: read each 16-value block row-major instead (for files from other tools).

    Raises:
        ValueError: a malformed header, a row of the wrong length, a bad cell, a block that is
            not a rigid transform (file, line and body named), an unknown body or unit.
    """
    scale = unit_scale_mm(units)
    path, rows = read_rows(path)
    no0, head = rows[0]
    has_header = not all(is_number(c) or c == "" for c in head)
    has_frame = has_header and head[0].lower() == "frame"
    off = 1 if has_frame else 0
    if has_header:
        cells = head[off:]
        if len(cells) % 16 or not cells:
            fail(path, f"the header has {len(cells)} transform columns, not 16 per body.", no0)
        bodies = []
        for k in range(0, len(cells), 16):
            first = _LABEL.match(cells[k])
            for j in range(16):
                m = _LABEL.match(cells[k + j])
                if m is None or m.group("label") != TRANSFORM_LABELS[j] or first is None or \
                        m.group("name") != first.group("name"):
                    fail(path, f"expected <body>_{TRANSFORM_LABELS[j]}; got {cells[k + j]!r}.",
                         no0, off + k + j + 1, cells[k + j])
            first = cast("re.Match[str]", first)  # checked in the loop
            if first.group("name") in bodies:
                fail(path, f"body {first.group('name')!r} appears twice.", no0, off + k + 1)
            bodies.append(first.group("name"))
        labels = (["Frame"] if has_frame else []) + cells
        data = rows[1:]
        order = list(range(len(bodies))) if names is None else _indices(path, bodies, names,
                                                                         "body")
    else:
        width = len(head)
        if width % 16:
            fail(path, f"a row has {width} values, not 16 per body.", no0)
        count = width // 16
        bodies = list(names) if names is not None else [f"RigidBody{i + 1:03d}"
                                                         for i in range(count)]
        if len(bodies) != count:
            raise ValueError(f"{path}: names has {len(bodies)} entries; the file has {count} "
                             "bodies (16 columns each).")
        labels = [f"{b}_{lab}" for b in bodies for lab in TRANSFORM_LABELS]
        data = rows
        order = list(range(count))
    width = len(labels)
    vals = np.empty((len(data), width - off))
    for t, (no, row) in enumerate(data):
        row = trim_trailing(row, width)
        if len(row) != width:
            fail(path, f"expected {width} columns; got {len(row)}.", no)
        vals[t] = numbers(path, no, row[off:], labels[off:])
    lines = [no for no, _ in data]
    frames = _frame_rows(path, [(no, row[0]) for no, row in data]) if has_frame else None
    out = {}
    for i in order:
        block = vals[:, 16 * i:16 * i + 16]
        mats = block.reshape(-1, 4, 4)
        if not row_major:
            mats = np.swapaxes(mats, 1, 2)
        mats = mats.copy()
        mats[:, :3, 3] *= scale
        finite = np.all(np.isfinite(block), axis=1)
        hint = _rowmajor_hint(block[np.flatnonzero(finite)[0]]) if finite.any() and \
            not row_major else ""
        pose = pose_from_matrices(path, mats, lines, bodies[i], hint)
        if frames is not None:
            n = int(frames.max(initial=-1)) + 1
            q = np.full((n, 4), np.nan)
            tr = np.full((n, 3), np.nan)
            q[frames] = np.asarray(pose.quaternion_wxyz)
            tr[frames] = np.asarray(pose.translation_mm)
            pose = Pose(q, tr)
        out[bodies[i]] = pose
    return out


def write_xmalab_transforms(path, poses: Mapping[str, Pose], *, units: str = "mm",
                            frame_column: bool = False, cutoff_hz: float | None = None,
                            header: bool = True) -> str:
    """Write `{body name: Pose (T,)}` as an XMALab rigid-body transformations CSV.

    Exactly XMALab's layout (module docstring): per body 16 columns, world-from-body in
    column-major order, header `<body>_R11 … <body>_1` (plus `_<f>Hz` with `cutoff_hz`),
    `NaN` × 16 for frames whose pose is NaN, translations in `units`. `frame_column` adds the
    1-based `Frame` column. Written to a temporary name, then renamed.

    Raises:
        TypeError / ValueError: poses is not a dict of batched Poses of equal length, bad
            names or units.
    """
    scale = unit_scale_mm(units)
    mats = poses_dict(poses)
    suffix = "" if cutoff_hz is None else f"_{float(cutoff_hz):g}Hz"
    cols = (["Frame"] if frame_column else []) + [
        f"{name}_{lab}{suffix}" for name in mats for lab in TRANSFORM_LABELS]
    blocks = []
    for m in mats.values():
        m = m.copy()
        m[:, :3, 3] /= scale
        blocks.append(np.swapaxes(m, 1, 2).reshape(m.shape[0], 16))
    table = np.concatenate(blocks, axis=1)
    with atomic_file(path) as f:
        if header:
            f.write(",".join(cols) + "\n")
        for t, row in enumerate(table):
            lead = [str(t + 1)] if frame_column else []
            f.write(",".join(lead + [fmt(x) for x in row]) + "\n")
    return os.fspath(path)


# --- per-frame standard deviations ---------------------------------------------------------------
def _sd_arrays(name, value, geometry):
    if hasattr(value, "std_detector"):
        if geometry is None:
            raise ValueError(f"sd[{name!r}] is a PoseFit: pass geometry= to put its covariance "
                             "on the detector axes.")
        value = value.std_detector(geometry)
    if not isinstance(value, Mapping):
        raise TypeError(f"sd[{name!r}] must be a PoseFit or a dict with keys "
                        f"{', '.join(SD_KEYS)}; got {type(value).__name__}.")
    missing = [k for k in SD_KEYS if k not in value]
    if missing:
        raise ValueError(f"sd[{name!r}] lacks {', '.join(missing)}.")
    arrs = [np.asarray(value[k], np.float64).reshape(-1) for k in SD_KEYS]
    if len({a.shape for a in arrs}) != 1:
        raise ValueError(f"sd[{name!r}]: the six SD arrays must have the same length.")
    return arrs


def write_pose_sd(path, sd: Mapping, geometry=None, *, units: str = "mm",
                  frame_column: bool = False) -> str:
    """Write the companion CSV of per-frame pose standard deviations on the detector axes.

    `sd` maps each body name to a `PoseFit` (its `std_detector(geometry)` is used) or to a dict
    with `rot_u, rot_v, rot_out` (rad) and `t_u, t_v, t_out` (mm) arrays `(T,)`. Columns
    `<body>_sd_rot_u_deg, <body>_sd_rot_v_deg, <body>_sd_rot_out_deg, <body>_sd_t_u_<units>,
    <body>_sd_t_v_<units>, <body>_sd_t_out_<units>` (rotations in degrees about the detector's
    u, v and normal axes; translations along them), one row per frame, NaN where unknown.
    Read back with `read_pose_sd`.
    """
    scale = unit_scale_mm(units)
    u = units.strip().lower()
    if not isinstance(sd, Mapping) or not sd:
        raise TypeError("sd must be a non-empty dict {body name: PoseFit or SD arrays}.")
    cols, blocks = (["Frame"] if frame_column else []), []
    for name, value in sd.items():
        arrs = _sd_arrays(str(name), value, geometry)
        cols += [f"{name}_sd_{k}_deg" for k in SD_KEYS[:3]]
        cols += [f"{name}_sd_{k}_{u}" for k in SD_KEYS[3:]]
        blocks.append(np.column_stack([np.degrees(a) for a in arrs[:3]] +
                                      [a / scale for a in arrs[3:]]))
    if len({b.shape[0] for b in blocks}) != 1:
        raise ValueError("sd: every body needs the same number of frames.")
    table = np.concatenate(blocks, axis=1)
    with atomic_file(path) as f:
        f.write(",".join(cols) + "\n")
        for t, row in enumerate(table):
            lead = [str(t + 1)] if frame_column else []
            f.write(",".join(lead + [fmt(x) for x in row]) + "\n")
    return os.fspath(path)


def read_pose_sd(path) -> dict[str, dict[str, np.ndarray]]:
    """Read a file written by `write_pose_sd`: `{body: {rot_u, rot_v, rot_out (rad), t_u, t_v,
    t_out (mm)}}`, one value per frame."""
    path, rows = read_rows(path)
    no0, head = rows[0]
    off = 1 if head and head[0].lower() == "frame" else 0
    cells = head[off:]
    pat = re.compile(r"^(?P<name>.+)_sd_(?P<key>rot_u|rot_v|rot_out|t_u|t_v|t_out)_"
                     r"(?P<unit>deg|mm|cm|m)$")
    if len(cells) % 6 or not cells:
        fail(path, "not a pose SD file: expected 6 columns per body.", no0)
    data = rows[1:]
    table = np.empty((len(data), len(cells)))
    for t, (no, row) in enumerate(data):
        row = trim_trailing(row, len(head))
        if len(row) != len(head):
            fail(path, f"expected {len(head)} columns; got {len(row)}.", no)
        table[t] = numbers(path, no, row[off:], cells)
    out = {}
    for k in range(0, len(cells), 6):
        ms = [pat.match(c) for c in cells[k:k + 6]]
        m0 = cast("re.Match[str]", ms[0])  # checked first (j = 0) in the loop
        for j, m in enumerate(ms):
            if m is None or m.group("key") != SD_KEYS[j] or m.group("name") != m0.group(
                    "name") or (j < 3) != (m.group("unit") == "deg"):
                fail(path, f"expected <body>_sd_{SD_KEYS[j]}_<unit>; got {cells[k + j]!r}.",
                     no0, off + k + j + 1)
        body = {}
        for j, m in enumerate(cast("list[re.Match[str]]", ms)):  # all checked above
            col = table[:, k + j]
            body[SD_KEYS[j]] = np.radians(col) if j < 3 else col * unit_scale_mm(m.group("unit"))
        out[m0.group("name")] = body
    return out


# --- rigid-body reference ------------------------------------------------------------------------
def read_xmalab_reference(path, *, markers: Sequence[str] | None = None,
                          name: str | None = None, radius_mm=0.5, units: str = "mm",
                          return_names: bool = False):
    """A `RigidBody` from an XMALab rigid-body reference file (`A_x,A_y,A_z,B_x,…` then one row
    of values in the body's reference frame).

    Args:
        markers: the marker names that make up the body, in the order wanted (default: every
            marker in the file); at least 4.
        name: the body's name (default: the file's stem).
        radius_mm: bead radius (scalar or per marker), mm.
        units: the file's length unit ("mm", "cm", "m"); the body is in mm.
        return_names: also return the marker names, `(body, names)`, so that 2D points can be
            matched to the body's markers by name.

    Raises:
        ValueError: a malformed header or value (file, line, column), an unknown marker, a
            marker without a position (NaN), fewer than 4 markers.
    """
    scale = unit_scale_mm(units)
    path, rows = read_rows(path)
    if len(rows) < 2:
        fail(path, "a reference file has two lines (names, then values); found one.")
    (no0, head), (no1, vals) = rows[0], rows[1]
    if len(rows) > 2:
        fail(path, "a reference file has two lines (names, then values); found more.",
             rows[2][0])
    head = trim_trailing(head, len(vals)) if len(head) > len(vals) else head
    vals = trim_trailing(vals, len(head))
    if len(head) % 3 or not head:
        fail(path, f"the header has {len(head)} columns, not 3 per marker (A_x,A_y,A_z,…).",
             no0)
    if len(vals) != len(head):
        fail(path, f"the header has {len(head)} columns but the values line {len(vals)}.", no1)
    names = []
    for k in range(0, len(head), 3):
        base = None
        for j, axis in enumerate("xyz"):
            cell = head[k + j]
            if not cell.lower().endswith(f"_{axis}"):
                fail(path, f"expected <marker>_{axis}; got {cell!r}.", no0, k + j + 1, cell)
            stem = cell[:-2]
            base = stem if base is None else base
            if stem != base or not stem:
                fail(path, f"{cell!r} does not belong to marker {base!r}.", no0, k + j + 1)
        if base in names:
            fail(path, f"marker {base!r} appears twice.", no0, k + 1)
        names.append(base)
    pts = numbers(path, no1, vals, head).reshape(-1, 3) * scale
    order = list(range(len(names))) if markers is None else _indices(path, names, markers)
    for i in order:
        if not np.all(np.isfinite(pts[i])):
            fail(path, f"marker {names[i]!r} has no reference position (NaN); leave it out "
                       "with markers=.", no1, 3 * i + 1, head[3 * i])
    if len(order) < 4:
        raise ValueError(f"{path}: a rigid body needs at least 4 markers; "
                         f"{'the file has' if markers is None else 'markers names'} "
                         f"{len(order)} ({', '.join(names[i] for i in order)}).")
    body_name = name if name else os.path.splitext(os.path.basename(path))[0]
    try:
        body = RigidBody(pts[order], radius_mm, name=body_name)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    sel = tuple(names[i] for i in order)
    return (body, sel) if return_names else body


def write_xmalab_reference(path, body: RigidBody, names: Sequence[str] | None = None, *,
                           units: str = "mm") -> str:
    """Write a body's markers as an XMALab rigid-body reference file (`<m>_x,<m>_y,<m>_z` names,
    then the values in `units`); `names` default `marker001`, `marker002`, …"""
    scale = unit_scale_mm(units)
    if not isinstance(body, RigidBody):
        raise TypeError(f"body must be a diffpose.RigidBody; got {type(body).__name__}.")
    pts = np.asarray(body.markers_mm, np.float64) / scale
    names = [f"marker{i + 1:03d}" for i in range(len(pts))] if names is None else \
        [str(s) for s in names]
    if len(names) != len(pts) or len(set(names)) != len(names) or any(
            not s or "," in s for s in names):
        raise ValueError(f"names must be {len(pts)} distinct non-empty names without commas; "
                         f"got {names}.")
    with atomic_file(path) as f:
        f.write(",".join(f"{n}_{a}" for n in names for a in "xyz") + "\n")
        f.write(",".join(fmt(x) for x in pts.ravel()) + "\n")
    return os.fspath(path)


# --- MergedDlts ----------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class MergedDlts:
    """The cameras of an XMALab `MergedDlts` file: `coefficients (C, 11)` (L1…L11 per camera,
    XMALab's 1-based, v-up pixel convention, world units as calibrated) and the file path."""

    coefficients: np.ndarray
    path: str = ""

    @property
    def num_cameras(self) -> int:
        return int(self.coefficients.shape[0])

    def geometry(self, camera: int, shape, pixel_spacing_mm=1.0, *, units: str = "mm",
                 **kwargs):
        """The `XrayGeometry` of `camera` (from 1) for images of `shape (rows, cols)`, with the
        world scaled from `units` to mm (`diffpose.calibrate.geometry_from_dlt` with
        `origin="bottom_left_1"`; `kwargs` go to it)."""
        from ..calibrate import geometry_from_dlt

        if isinstance(camera, bool) or not isinstance(camera, (int, np.integer)) or not (
                1 <= camera <= self.num_cameras):
            raise ValueError(f"{self.path}: camera {camera!r} is not in the file; it has "
                             f"cameras 1 to {self.num_cameras}.")
        scale = unit_scale_mm(units)
        c = self.coefficients[camera - 1].astype(np.float64).copy()
        # World x' = x_mm / scale: L1..L3, L5..L7, L9..L11 act on world lengths.
        c[[0, 1, 2, 4, 5, 6, 8, 9, 10]] /= scale
        return geometry_from_dlt(c, shape, pixel_spacing_mm, origin="bottom_left_1", **kwargs)


def read_merged_dlts(path) -> MergedDlts:
    """Read XMALab's `MergedDlts_Frame<k>.csv`: 11 rows (L1…L11), one comma-separated column
    per camera.

    Raises:
        ValueError: not 11 rows, rows of different lengths, a non-numeric or NaN cell (file,
            line, column).
    """
    path, rows = read_rows(path)
    if len(rows) != 11:
        fail(path, f"a MergedDlts file has 11 rows (DLT coefficients L1..L11); found "
                   f"{len(rows)}.")
    width = len(rows[0][1])
    table = np.empty((11, width))
    for i, (no, row) in enumerate(rows):
        row = trim_trailing(row, width)
        if len(row) != width:
            fail(path, f"expected {width} columns (one per camera, as line {rows[0][0]}); got "
                       f"{len(row)}.", no)
        table[i] = numbers(path, no, row, [f"camera {j + 1} L{i + 1}" for j in range(width)],
                           empty_is_nan=False)
        if not np.all(np.isfinite(table[i])):
            j = int(np.flatnonzero(~np.isfinite(table[i]))[0])
            fail(path, "NaN is not a DLT coefficient.", no, j + 1, f"camera {j + 1} L{i + 1}")
    return MergedDlts(table.T.copy(), path)


def write_merged_dlts(path, coefficients) -> str:
    """Write `(C, 11)` DLT coefficients as a MergedDlts file (11 rows, one column per camera)."""
    c = np.asarray(coefficients, np.float64)
    if c.ndim == 1:
        c = c[None]
    if c.ndim != 2 or c.shape[1] != 11 or not np.all(np.isfinite(c)):
        raise ValueError(f"coefficients must be finite (C, 11); got shape {c.shape}.")
    with atomic_file(path) as f:
        for i in range(11):
            f.write(",".join(fmt(x) for x in c[:, i]) + "\n")
    return os.fspath(path)
