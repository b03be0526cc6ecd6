"""Small text formats of the tracking pipeline: rigid-body files, first-frame bead positions
("clicks") and the per-frame results.

Conventions: millimetres, seconds, pixels `(u, v)` = (column, row) with the centre of the
top-left pixel at `(0, 0)`. CSV files have a header line; column names are matched without
regard to case or surrounding spaces; blank lines and lines starting with `#` are skipped.
Every error is a `ValueError` naming the file (and line) and what is wrong. Writers write
to a temporary file next to the target and rename it when done (`diffpose._outputs.atomic_file`):
an interrupted write leaves no half file.
"""

from __future__ import annotations

import csv
import math
import os

import numpy as np

from .._outputs import atomic_file
from ..geometry import RigidBody
from ._cells import read_rows

__all__ = ["read_body_csv", "read_initial_csv", "read_markers_csv", "number",
           "write_body_csv", "write_initial_csv", "write_track_csv"]


def _rows(path):
    path, rows = read_rows(path, comments=True)
    return path, [no for no, _ in rows], [cells for _, cells in rows]


def number(path, no, column, text) -> float:
    """`float(text)`, or a ValueError naming the file, line and column."""
    return _number(path, no, column, text)


def _number(path, no, column, text, *, allow_missing=False):
    if allow_missing and text.lower() in ("", "nan"):
        return math.nan
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{path}: line {no}: {column} = {text!r} is not a number.") from None
    if not math.isfinite(value):
        raise ValueError(f"{path}: line {no}: {column} = {text!r} must be finite.")
    return value


def _is_number(text):
    try:
        float(text)
        return True
    except ValueError:
        return False


def read_markers_csv(path):
    """Bead centres `(n, 3)` (mm) and radii `(n,)` or None from a CSV.

    Columns `x_mm, y_mm, z_mm` (or `x, y, z`), optionally `radius_mm`; without a header the
    first three columns are x, y, z and an optional fourth the radius. No check of the layout
    (see `read_body_csv` for a validated `RigidBody`).
    """
    path, nos, table = _rows(path)
    header = [h.lower() for h in table[0]]
    if len(header) >= 3 and all(_is_number(h) for h in header[:3]):
        cols = {"x": 0, "y": 1, "z": 2}
        r_col = 3 if len(header) >= 4 and _is_number(header[3]) else None
        data = list(zip(nos, table))
    else:
        cols = {}
        for axis in ("x", "y", "z"):
            for key in (f"{axis}_mm", axis):
                if key in header:
                    cols[key] = header.index(key)
                    break
            else:
                raise ValueError(f"{path}: line {nos[0]}: no column {axis}_mm (or {axis}); the "
                                 f"header must name x_mm,y_mm,z_mm (found: {','.join(header)}).")
        r_col = header.index("radius_mm") if "radius_mm" in header else None
        data = list(zip(nos[1:], table[1:]))
    if not data:
        raise ValueError(f"{path}: no bead rows.")
    pts, radii = [], []
    need = max(cols.values()) + 1
    for no, row in data:
        if len(row) < need:
            raise ValueError(f"{path}: line {no}: expected at least {need} columns (x, y, z); "
                             f"got {len(row)}.")
        pts.append([_number(path, no, key, row[i]) for key, i in cols.items()])
        if r_col is not None and r_col < len(row) and row[r_col] != "":
            r = _number(path, no, "radius_mm", row[r_col])
            if r <= 0:
                raise ValueError(f"{path}: line {no}: radius_mm must be positive.")
            radii.append(r)
    if radii and len(radii) != len(pts):
        raise ValueError(f"{path}: radius_mm is given for some beads but not all.")
    return np.asarray(pts, dtype=np.float64), (np.asarray(radii) if radii else None)


def read_body_csv(path, *, name: str | None = None, radius_mm=None) -> RigidBody:
    """A `RigidBody` from a CSV of bead centres in the body frame (mm).

    Columns `x_mm, y_mm, z_mm` (or `x, y, z`), optionally `radius_mm` (per bead) and `label`;
    without a header the first three columns are x, y, z. The body's name is `name`, else the
    file's stem. `radius_mm` (scalar) overrides the file's radii; with neither, 0.5 mm (1 mm
    tantalum beads).
    """
    pts, radii = read_markers_csv(path)
    path = os.fspath(path)
    if radius_mm is not None:
        radius = float(radius_mm)
    elif radii is not None:
        radius = radii
    else:
        radius = 0.5
    if len(pts) < 4:
        raise ValueError(f"{path}: a rigid body needs at least 4 beads; the file has "
                         f"{len(pts)}.")
    body_name = name if name else os.path.splitext(os.path.basename(path))[0]
    try:
        return RigidBody(pts, radius, name=body_name)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def read_initial_csv(path, bodies) -> dict[str, np.ndarray]:
    """First-frame bead positions ("clicks") for each body.

    Columns `body, marker, u_px, v_px` (or `u, v`): one row per clicked bead; `marker` is the
    0-based index of the bead in the body's file (or its 1-based index with a `#` prefix is
    not supported: use 0-based). Beads without a row are NaN (not clicked). `bodies` is a dict
    `{name: RigidBody}` or a list of named bodies.
    """
    if not isinstance(bodies, dict):
        bodies = {b.name: b for b in bodies}
    path, nos, table = _rows(path)
    header = [h.lower() for h in table[0]]
    need = {"body": ("body",), "marker": ("marker", "bead", "index"),
            "u": ("u_px", "u"), "v": ("v_px", "v")}
    cols = {}
    for key, names in need.items():
        for n in names:
            if n in header:
                cols[key] = header.index(n)
                break
        else:
            raise ValueError(f"{path}: line {nos[0]}: missing column {names[0]}; the header "
                             f"must name body,marker,u_px,v_px (found: {','.join(header)}).")
    out = {name: np.full((b.markers_mm.shape[0], 2), np.nan) for name, b in bodies.items()}
    for no, row in zip(nos[1:], table[1:]):
        if len(row) <= max(cols.values()):
            raise ValueError(f"{path}: line {no}: expected {len(header)} columns; got "
                             f"{len(row)}.")
        name = row[cols["body"]]
        if name not in out:
            raise ValueError(f"{path}: line {no}: unknown body {name!r} (bodies: "
                             f"{', '.join(out)}).")
        try:
            m = int(row[cols["marker"]])
        except ValueError:
            raise ValueError(f"{path}: line {no}: marker = {row[cols['marker']]!r} is not an "
                             f"integer index.") from None
        n = out[name].shape[0]
        if not 0 <= m < n:
            raise ValueError(f"{path}: line {no}: marker {m} out of range for body {name!r} "
                             f"({n} beads, indices 0..{n - 1}).")
        if np.isfinite(out[name][m, 0]):
            raise ValueError(f"{path}: line {no}: body {name!r} marker {m} is given twice.")
        out[name][m] = (_number(path, no, "u_px", row[cols["u"]]),
                        _number(path, no, "v_px", row[cols["v"]]))
    for name, px in out.items():
        k = int(np.count_nonzero(np.all(np.isfinite(px), axis=1)))
        if k < 4:
            raise ValueError(f"{path}: body {name!r} has {k} initial bead position(s); at "
                             f"least 4 are needed.")
    return out


def write_initial_csv(path, initial_px: dict) -> str:
    """Write `{name: (n, 2)}` first-frame positions in the format `read_initial_csv` reads
    (NaN rows are left out)."""
    path = os.fspath(path)
    with atomic_file(path) as f:
        w = csv.writer(f)
        w.writerow(["body", "marker", "u_px", "v_px"])
        for name, px in initial_px.items():
            for m, (u, v) in enumerate(np.asarray(px, np.float64)):
                if np.isfinite(u) and np.isfinite(v):
                    w.writerow([name, m, f"{u:.4f}", f"{v:.4f}"])
    return path


def write_body_csv(path, body: RigidBody) -> str:
    """Write a body in the format `read_body_csv` reads."""
    path = os.fspath(path)
    m = np.asarray(body.markers_mm)
    r = np.asarray(body.radius_mm)
    with atomic_file(path) as f:
        w = csv.writer(f)
        w.writerow(["x_mm", "y_mm", "z_mm", "radius_mm"])
        for p, rr in zip(m, r):
            w.writerow([f"{p[0]:.6f}", f"{p[1]:.6f}", f"{p[2]:.6f}", f"{rr:.6f}"])
    return path


def _num(x) -> str:
    return f"{x:.6f}" if np.isfinite(x) else ""


def write_track_csv(path, track, geometry) -> str:
    """Per frame and body: time, statuses, pose (rotation vector rad, translation mm,
    quaternion wxyz), translation standard deviations on the detector axes (u, v,
    out-of-plane) from the final fit, RMS reprojection error and the number of beads used.
    Untracked frames have empty pose fields."""
    from ..estimate import Status
    from ..images import TrackStatus

    path = os.fspath(path)
    times = track.times_s
    header = ["frame", "time_s", "body", "track_status", "fit_status", "rx_rad", "ry_rad",
              "rz_rad", "tx_mm", "ty_mm", "tz_mm", "qw", "qx", "qy", "qz", "sd_t_u_mm",
              "sd_t_v_mm", "sd_t_out_mm", "rms_px", "num_beads"]
    with atomic_file(path) as f:
        w = csv.writer(f)
        w.writerow(header)
        per_body = {}
        for name in track.names:
            pose = track.poses[name]
            fit = track.fits[name]
            sd = (fit.std_detector(geometry) if fit is not None else None)
            per_body[name] = dict(
                rv=np.asarray(pose.rotvec), t=np.asarray(pose.translation_mm),
                q=np.asarray(pose.quaternion_wxyz),
                fit_status=None if fit is None else np.asarray(fit.status),
                sd=sd, rms=np.asarray(fit.rms_px) if fit is not None else track.rms_px[name],
                n=np.count_nonzero(np.all(np.isfinite(track.centroids_px[name]), axis=2),
                                   axis=1))
        for i in range(track.num_frames):
            for name in track.names:
                b = per_body[name]
                ts = TrackStatus(int(track.status[name][i])).name
                fs = "" if b["fit_status"] is None else Status(int(b["fit_status"][i])).name
                row = [i, "" if times is None else f"{times[i]:.6f}", name, ts, fs,
                       *(_num(x) for x in b["rv"][i]), *(_num(x) for x in b["t"][i]),
                       *(_num(x) for x in b["q"][i])]
                if b["sd"] is not None:
                    row += [_num(b["sd"][k][i]) for k in ("t_u", "t_v", "t_out")]
                else:
                    row += ["", "", ""]
                row += [_num(b["rms"][i]), int(b["n"][i])]
                w.writerow(row)
    return path
