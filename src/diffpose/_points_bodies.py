"""The rigid bodies of `solve_points` (`diffpose solve`): the CLI's `--body` specs
(`parse_body_spec`); a body from an XMALab reference file, a diffpose body CSV or the
Kabsch-averaged positions of an XMALab 3D points CSV, with its marker names; and each body's
pixels picked from the points by those names. The spec forms are listed in
`diffpose._solve_points`."""

from __future__ import annotations

import os
from typing import cast

import numpy as np

from ._points_inputs import _first_line
from .geometry import RigidBody


# --- bodies --------------------------------------------------------------------------------------
def parse_body_spec(text: str):
    """The CLI's `--body [NAME=]SPEC` → `(name, spec)`: SPEC is a reference file, `FILE:m1,m2,…`
    or a comma-separated list of marker names (geometry from `--markers3d`)."""
    name, sep, spec = text.partition("=")
    if not sep:
        name, spec = "", text
    name, spec = name.strip(), spec.strip()
    if not spec:
        raise ValueError(f"--body {text!r}: give NAME=FILE, NAME=FILE:m1,m2,... or "
                         "NAME=m1,m2,...")
    if os.path.isfile(spec):
        return name or os.path.splitext(os.path.basename(spec))[0], spec
    file, colon, names = spec.rpartition(":")
    if colon and os.path.isfile(file):
        return (name or os.path.splitext(os.path.basename(file))[0],
                (file, [m.strip() for m in names.split(",") if m.strip()]))
    if "," in spec:
        if not name:
            raise ValueError(f"--body {text!r}: a marker-name list needs a body name "
                             "(NAME=m1,m2,...).")
        return name, [m.strip() for m in spec.split(",") if m.strip()]
    raise ValueError(f"--body {text!r}: {spec} is not a file (and not a comma-separated list "
                     "of marker names).")


def _is_diffpose_body(path) -> bool:
    cells = [c.strip().lower() for c in _first_line(path).split(",")]
    return "x_mm" in cells or cells[:3] == ["x", "y", "z"] or (
        len(cells) >= 3 and all(_isnum(c) for c in cells[:3]))


def _isnum(text) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def _diffpose_body(path, name):
    from .io import read_body_csv, read_csv_rows

    body = read_body_csv(path, name=name)
    table = read_csv_rows(path, comments=True)[1]
    header = [c.lower() for c in table[0][1]]
    col = next((header.index(k) for k in ("label", "marker", "name") if k in header), None)
    if col is None:
        return body, None
    labels = [r[col] if col < len(r) else "" for _, r in table[1:]]
    if any(not lab for lab in labels) or len(set(labels)) != len(labels):
        raise ValueError(f"{path}: the {header[col]} column must name every bead once.")
    return body, tuple(labels)


def _kabsch_mean(points):
    """`(T, n, 3)` complete frames → the mean shape in the first frame's coordinates."""
    ref = points[0]
    acc = np.zeros_like(ref)
    rc = ref.mean(axis=0)
    for p in points:
        pc = p.mean(axis=0)
        h = (p - pc).T @ (ref - rc)
        u, _, vt = np.linalg.svd(h)
        d = np.sign(np.linalg.det(vt.T @ u.T))
        r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
        acc += (p - pc) @ r.T + rc
    return acc / points.shape[0]


def _body_from_3d(name, names, markers3d, units):
    from .io import MarkerPoints3D, read_xmalab_points3d

    if markers3d is None:
        raise ValueError(f"body {name!r} is given as marker names ({', '.join(names)}); give "
                         "markers3d (CLI: --markers3d FILE), an XMALab 3D points CSV with their "
                         "positions.")
    if isinstance(markers3d, MarkerPoints3D):
        missing = [m for m in names if m not in markers3d.names]
        if missing:
            raise ValueError(f"body {name!r}: markers3d has no marker(s) {', '.join(missing)}.")
        idx = [markers3d.names.index(m) for m in names]
        pts = markers3d.points_mm[:, idx]
        where = "markers3d"
    else:
        pts = read_xmalab_points3d(markers3d, markers=list(names), units=units).points_mm
        where = os.fspath(markers3d)
    complete = np.all(np.isfinite(pts), axis=(1, 2))
    if not np.any(complete):
        raise ValueError(f"{where}: no frame has a position for every marker of body {name!r} "
                         f"({', '.join(names)}).")
    shape = _kabsch_mean(pts[complete])
    try:
        return RigidBody(shape, 0.5, name=name)
    except ValueError as err:
        raise ValueError(f"{where}: body {name!r}: {err}") from None


def _load_body(name, spec, *, markers3d, units, radius_mm):
    """`(RigidBody, marker names, input file or None)`."""
    from .io import read_xmalab_reference

    if isinstance(spec, tuple) and len(spec) == 2 and isinstance(spec[0], RigidBody):
        body, names = spec
        return body, tuple(str(n) for n in names), None
    if isinstance(spec, RigidBody):
        raise ValueError(f"body {name!r}: give (RigidBody, marker names) so that its markers "
                         "can be found in the points.")
    explicit = None
    if isinstance(spec, tuple) and len(spec) == 2 and isinstance(spec[1], (list, tuple)):
        spec, explicit = spec[0], tuple(str(n) for n in spec[1])
    if isinstance(spec, (str, os.PathLike)):
        path = os.fspath(spec)
        if not os.path.isfile(path):
            raise ValueError(f"body {name!r}: {path}: no such file.")
        if _is_diffpose_body(path):
            body, labels = _diffpose_body(path, name)
        else:
            body, labels = cast("tuple[RigidBody, tuple[str, ...]]",
                                read_xmalab_reference(path, name=name, units=units,
                                                      return_names=True))
        if explicit is not None:
            n = body.markers_mm.shape[0]
            if len(explicit) != n:
                raise ValueError(f"body {name!r}: {path} has {n} markers but {len(explicit)} "
                                 f"marker names were given ({', '.join(explicit)}).")
            labels = explicit
        if labels is None:
            raise ValueError(f"body {name!r}: {path} does not name its markers; give the "
                             "points file's names too (CLI: FILE:m1,m2,...).")
        if radius_mm is not None:
            body = RigidBody(body.markers_mm, radius_mm, name=name)
        return body, tuple(labels), path
    if isinstance(spec, (list, tuple)) and all(isinstance(m, str) for m in spec):
        names = tuple(spec)
        if len(names) < 4:
            raise ValueError(f"body {name!r}: a rigid body needs at least 4 markers; got "
                             f"{len(names)} ({', '.join(names)}).")
        if len(set(names)) != len(names):
            raise ValueError(f"body {name!r}: a marker is named twice ({', '.join(names)}).")
        return _body_from_3d(name, names, markers3d, units), names, None
    raise TypeError(f"body {name!r}: expected a reference file, (file, marker names), marker "
                    f"names or (RigidBody, marker names); got {type(spec).__name__}.")


def _select(points, name, names):
    have = list(points.names)
    missing = [m for m in names if m not in have]
    if missing:
        import difflib

        hints = []
        for m in missing:
            close = difflib.get_close_matches(m, have, n=1)
            hints.append(f"{m!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
        where = points.path or "points"
        raise ValueError(f"{where}: body {name!r}: no marker(s) {', '.join(hints)} in the "
                         f"points (markers: {', '.join(have)}).")
    return points.pixels[:, [have.index(m) for m in names]]
