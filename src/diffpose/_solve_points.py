"""Poses of named rigid bodies from a 2D-points file: `solve_points` and `diffpose solve`.

The single-plane counterpart of XMALab's rigid-body step: the 2D marker tracks of one camera
(XMALab / DeepXROMM 2D points CSV, DeepLabCut CSV, or arrays), a calibration (diffpose JSON,
MayaCam 2.0 or 1, XMALab DLT) and each body's marker geometry give per-frame poses with their
uncertainty (`solve_sequence`, or `solve_smoothed` with a motion prior), written in the formats
the XROMM tools read.

How a body is given (`bodies={name: spec}`; the CLI's `--body NAME=SPEC`):

- a **reference file** (XMALab rigid-body reference `A_x,A_y,A_z,…`, in `units`; or a diffpose
  body CSV `x_mm,y_mm,z_mm` with a `label` column, mm): its marker names are looked up in the
  points file;
- a **reference file and the points file's marker names**, `(path, [m1, m2, …])` (CLI
  `FILE:m1,m2,…`): the file's markers in order are those points-file markers (when its labels
  differ from the points file's names);
- **marker names only**, `[m1, m2, …]` (CLI `m1,m2,…`): the geometry comes from `markers3d`, an
  XMALab 3D points CSV (e.g. from a biplanar session or a CT model) in `units`; the body frame
  is the world frame of the first frame in which every named marker has a position, and the
  marker positions are the average over all such frames after a rigid (Kabsch) alignment to
  that first one;
- a `RigidBody` with its marker names, `(body, [m1, …])` (Python only).

Conventions: pixels `(u, v)` = (column, row), centre of the top-left pixel (0, 0); poses
world-from-body in millimetres and radians. `units` is the length unit of the XMALab files
(MayaCam/DLT calibration, reference, 3D points: XMALab's world is often cm); diffpose JSON and
body CSVs are always mm. The diffpose poses CSV is in mm; the XMALab transforms, its SD
companion and the `.tra` file are written back in `units` (mm or cm for `.tra`), so that they
drop into the user's XMALab / Maya / Autoscoper scene.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Mapping
from typing import cast

import numpy as np

from ._outputs import PLOT_LOCK, RunFolder, atomic_file, atomic_path, check_out_dir, inputs_record
from .geometry import Pose, RigidBody, XrayGeometry

__all__ = ["PointsSolution", "solve_points", "load_camera", "parse_body_spec"]

SOLVE_OWNED = ("kinematics.csv", "kinematics.png", "summary.csv")
_BAD_NAME = re.compile(r"[/\\\x00]|^\.|^$")


@dataclasses.dataclass(frozen=True, eq=False)
class PointsSolution:
    """The result of `solve_points`.

    Attributes:
        fits: `{body: PoseFit}` with batch `(T,)` (statuses, covariances, residuals).
        bodies: `{body: RigidBody}` (mm, body frame).
        markers: `{body: marker names}` in the order of the body's markers.
        geometry: the `XrayGeometry` used (world in mm).
        times_s: `(T,)` frame times or None (no frame rate given).
        moving, reference: the pair of the relative kinematics, or None.
        kinematics: `(T, 6)` the moving body in the reference body's frame (Cardan angles in
            degrees, translation mm), or None; `kinematics_valid (T,)` both frames OK.
        paths: `{output key: path}` of the files written (empty without `out_dir`).
        run: the `run.json` content, or None.
    """

    fits: dict
    bodies: dict
    markers: dict
    geometry: XrayGeometry
    times_s: np.ndarray | None
    moving: str | None = None
    reference: str | None = None
    kinematics: np.ndarray | None = None
    kinematics_valid: np.ndarray | None = None
    paths: dict = dataclasses.field(default_factory=dict)
    run: dict | None = None

    @property
    def poses(self) -> dict:
        """`{body: Pose (T,)}`."""
        return {n: f.pose for n, f in self.fits.items()}

    @property
    def num_frames(self) -> int:
        return int(next(iter(self.fits.values())).status.shape[0])

    def status_counts(self) -> dict:
        """`{body: {Status name: count}}`."""
        from .estimate import Status

        out = {}
        for n, f in self.fits.items():
            codes = np.asarray(f.status)
            out[n] = {s.name: int(np.sum(codes == s)) for s in Status if np.any(codes == s)}
        return out

    def summary(self) -> str:
        lines = []
        for n, f in self.fits.items():
            ok = int(np.sum(np.asarray(f.ok)))
            lines.append(f"{n}: {len(self.markers[n])} markers, {ok} of {self.num_frames} frames "
                         f"OK; sigma = {float(f.sigma_px):.3g} px")
            for s, k in self.status_counts()[n].items():
                if s != "OK":
                    lines.append(f"  {s:<20} {k:>7}")
        if self.moving is not None and self.kinematics_valid is not None:
            lines.append(f"kinematics: {self.moving} relative to {self.reference}, "
                         f"{int(np.sum(self.kinematics_valid))} of {self.num_frames} frames valid")
        return "\n".join(lines)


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


# --- outputs -------------------------------------------------------------------------------------
def _fmt_table(table: np.ndarray, fmt: str) -> list[str]:
    """Each row of a float table as comma-separated `fmt` numbers, non-finite values empty.
    (One `%` per row: ~20x faster than formatting value by value, which matters at 10,000
    frames.)"""
    table = np.where(np.isfinite(table), table, np.nan)
    row = ",".join([fmt] * table.shape[1])
    return [(row % tuple(r)).replace("nan", "") for r in table.tolist()]


def _write_poses_csv(path, fit, geometry, names, times_s) -> None:
    """diffpose's per-body poses CSV: frame, time, status, pose (rotation vector rad,
    translation mm, quaternion wxyz), SDs on the detector axes (deg, mm), RMS, markers used."""
    from .estimate import Status

    sd = fit.std_detector(geometry)
    pose = fit.pose
    num = np.column_stack([np.asarray(pose.rotvec), np.asarray(pose.translation_mm),
                           np.asarray(pose.quaternion_wxyz),
                           *(np.degrees(sd[k]) for k in ("rot_u", "rot_v", "rot_out")),
                           *(sd[k] for k in ("t_u", "t_v", "t_out")),
                           np.asarray(fit.rms_px)])
    cells = _fmt_table(num, "%.6f")
    status = [Status(int(c)).name for c in np.asarray(fit.status)]
    visible = np.asarray(fit.num_visible).astype(int)
    header = ["frame", "time_s", "status", "rx_rad", "ry_rad", "rz_rad", "tx_mm", "ty_mm",
              "tz_mm", "qw", "qx", "qy", "qz", "sd_rot_u_deg", "sd_rot_v_deg", "sd_rot_out_deg",
              "sd_t_u_mm", "sd_t_v_mm", "sd_t_out_mm", "rms_px", "num_markers"]
    with atomic_file(path) as f:
        f.write(f"# markers: {' '.join(names)}; world-from-body, mm and rad; SDs on the "
                "detector axes (u, v, out-of-plane)\n")
        f.write(",".join(header) + "\n")
        lines = []
        for i, row in enumerate(cells):
            t = "" if times_s is None else f"{times_s[i]:.6f}"
            lines.append(f"{i},{t},{status[i]},{row},{visible[i]}\n")
        f.write("".join(lines))


def _ok_pose(fit) -> Pose:
    """The fit's poses with every non-OK frame NaN (files without a status column)."""
    ok = np.asarray(fit.ok)[:, None]
    q = np.where(ok, np.asarray(fit.pose.quaternion_wxyz), np.nan)
    t = np.where(ok, np.asarray(fit.pose.translation_mm), np.nan)
    return Pose(q, t)


def _write_kinematics(path, dofs, valid, times_s, moving, reference, sequence, statuses):
    header = ["frame", "time_s", "rot1_deg", "rot2_deg", "rot3_deg", "tx_mm", "ty_mm", "tz_mm",
              "valid", f"{moving}_status", f"{reference}_status"]
    cells = _fmt_table(np.where(valid[:, None], dofs, np.nan), "%.6f")
    with atomic_file(path) as f:
        f.write(f"# {moving} relative to {reference}: Cardan '{sequence}' angles (deg), "
                f"translation along {reference}'s axes (mm); valid = both bodies OK (other "
                "frames are left empty)\n")
        f.write(",".join(header) + "\n")
        f.write("".join(
            f"{i},{'' if times_s is None else f'{times_s[i]:.6f}'},{r},"
            f"{int(valid[i])},{statuses[moving][i]},{statuses[reference][i]}\n"
            for i, r in enumerate(cells)))


def _write_summary(path, sol: PointsSolution, geometry) -> None:
    from .estimate import Status

    codes = [s.name for s in Status]
    header = ["body", "markers", "frames", *(c.lower() for c in codes), "sigma_px",
              "median_sd_t_u_mm", "median_sd_t_v_mm", "median_sd_t_out_mm",
              "median_sd_rot_out_deg", "median_rms_px"]
    with atomic_file(path) as f:
        f.write(",".join(header) + "\n")
        for n, fit in sol.fits.items():
            counts = sol.status_counts()[n]
            ok = np.asarray(fit.ok)
            sd = fit.std_detector(geometry)

            def med(x):
                x = np.asarray(x)[ok]  # noqa: B023 (called in this iteration)
                return f"{np.median(x):.6g}" if x.size else ""

            f.write(",".join([n, str(len(sol.markers[n])), str(sol.num_frames),
                              *(str(counts.get(c, 0)) for c in codes),
                              f"{float(fit.sigma_px):.6g}", med(sd["t_u"]), med(sd["t_v"]),
                              med(sd["t_out"]), med(np.degrees(sd["rot_out"])),
                              med(fit.rms_px)]) + "\n")


def _tra_units(units):
    return units.strip().lower() if units.strip().lower() in ("mm", "cm") else "mm"


def _write_outputs(run: RunFolder, sol: PointsSolution, units: str, sequence: str,
                   plots: bool) -> dict:
    from .estimate import Status
    from .io import write_pose_sd, write_tra, write_xmalab_transforms

    rel = {}
    times = sol.times_s
    for n, fit in sol.fits.items():
        _write_poses_csv(run.path(f"{n}_poses.csv"), fit, sol.geometry, sol.markers[n], times)
        write_xmalab_transforms(run.path(f"{n}_transforms.csv"), {n: _ok_pose(fit)},
                                units=units)
        write_pose_sd(run.path(f"{n}_transforms_sd.csv"), {n: fit}, sol.geometry, units=units)
        write_tra(run.path(f"{n}.tra"), {n: _ok_pose(fit)}, units=_tra_units(units))
        rel.update({f"{n}_poses": f"{n}_poses.csv", f"{n}_transforms": f"{n}_transforms.csv",
                    f"{n}_transforms_sd": f"{n}_transforms_sd.csv", f"{n}_tra": f"{n}.tra"})
        if plots:
            from .plots import plot_pose_uncertainty

            t = times if times is not None else np.arange(sol.num_frames, dtype=float)
            with PLOT_LOCK, atomic_path(run.path(f"{n}_pose.png")) as tmp:
                plot_pose_uncertainty(t, fit, sol.geometry, tmp,
                                      title=f"{n}: pose on the detector axes, ±2 SD")
            rel[f"{n}_pose_png"] = f"{n}_pose.png"
    if sol.moving is not None:
        statuses = {n: [Status(int(c)).name for c in np.asarray(f.status)]
                    for n, f in sol.fits.items()}
        _write_kinematics(run.path("kinematics.csv"), sol.kinematics, sol.kinematics_valid,
                          times, sol.moving, sol.reference, sequence, statuses)
        rel["kinematics"] = "kinematics.csv"
        if plots:
            from .plots import plot_kinematics

            t = times if times is not None else np.arange(sol.num_frames, dtype=float)
            labels = (f"rotation 1 ({sequence[0]})", f"rotation 2 ({sequence[1]})",
                      f"rotation 3 ({sequence[2]})", "t_x", "t_y", "t_z")
            with PLOT_LOCK, atomic_path(run.path("kinematics.png")) as tmp:
                plot_kinematics(t, sol.kinematics, None, labels, tmp, degrees=True,
                                valid=sol.kinematics_valid,
                                title=f"{sol.moving} relative to {sol.reference}")
            rel["kinematics_png"] = "kinematics.png"
    _write_summary(run.path("summary.csv"), sol, sol.geometry)
    rel["summary"] = "summary.csv"
    return rel


# --- the job -------------------------------------------------------------------------------------
def _times(times_s, fps, num_frames):
    if times_s is not None and fps is not None:
        raise ValueError("give fps or times_s, not both.")
    if fps is not None:
        if isinstance(fps, bool) or not np.isfinite(fps) or not fps > 0:
            raise ValueError(f"fps must be positive and finite; got {fps!r}.")
        return np.arange(num_frames, dtype=np.float64) / float(fps)
    if times_s is None:
        return None
    t = np.asarray(times_s, dtype=np.float64)
    if t.shape != (num_frames,):
        raise ValueError(f"times_s must have shape ({num_frames},) (one per frame); got "
                         f"{t.shape}.")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise ValueError("times_s must be finite and strictly increasing.")
    return t


def solve_points(points, bodies: Mapping, calibration, *, camera: int = 1, units: str = "mm",
                 fps=None, times_s=None, smooth: bool = False, smoothing=None, sigma_px=None,
                 markers3d=None, moving=None, reference=None, sequence: str = "xyz",
                 one_based: bool = False, y_up: bool = False, likelihood_threshold=None,
                 points_distorted: bool = False, image_size=None, pixel_spacing_mm=None,
                 radius_mm=None, out_dir=None, plots: bool = True,
                 run_info: dict | None = None) -> PointsSolution:
    """Poses of named rigid bodies from one camera's 2D marker tracks (what `diffpose solve`
    runs).

    Arguments:
        points: an XMALab / DeepXROMM 2D points CSV (`camera` picks its columns; `one_based`,
            `y_up` undo XMALab's export options, with the image height from the calibration),
            a DeepLabCut CSV (recognised by its `scorer` header row; `likelihood_threshold`
            masks unconfident points), a `diffpose.io.MarkerPoints`, `(pixels (T, m, 2), names)`
            or `{name: (T, 2)}` (NumPy or JAX; NaN = not tracked). Pixels `(u, v)` = (column,
            row), top-left pixel centre (0, 0).
        bodies: `{name: spec}`, spec as in the module docstring (reference file,
            `(file, marker names)`, marker names with `markers3d`, or `(RigidBody, names)`).
        calibration: `XrayGeometry`, diffpose JSON, MayaCam 2.0/1 or XMALab DLT file
            (`load_camera` in `diffpose._solve_points`). With a MayaCam undistortion
            section, the points are taken as undistorted (XMALab's default export) unless
            `points_distorted=True`, which undistorts them with OpenCV's model first.
        units: length unit of the XMALab files ("mm", "cm", "m").
        fps / times_s: frame rate or per-frame times (s); neither: frames are only numbered.
        smooth: `solve_smoothed` (one least-squares problem with a motion prior, `smoothing`
            its strength, None = from the data) instead of the per-frame `solve_sequence`.
        sigma_px: centroid noise for the covariances (default: estimated from the residuals).
        moving, reference: report `moving` relative to `reference` (both or neither).
        sequence: Cardan sequence of the relative kinematics.
        out_dir: write the outputs there (see `docs/cli.md`): per body `<body>_poses.csv`,
            `<body>_transforms.csv` (XMALab), `<body>_transforms_sd.csv`, `<body>.tra`,
            `<body>_pose.png` (6-DOF plot with ±2 SD bands, when `plots`); `kinematics.csv`
            and `.png` with `moving`/`reference`; `summary.csv`; `run.json` last. All are
            written together or not at all.
        run_info: extra entries for `run.json` (`diffpose batch` records its inputs' hash).

    Returns a [`PointsSolution`][diffpose.pipeline.PointsSolution].

    Every argument is checked before the first solve: unknown marker names (with the closest
    name), fewer than 4 markers, a camera not in the file, unknown units, `moving`/`reference`
    not among the bodies, the output folder.
    """
    from ._units import unit_scale_mm
    from .estimate import solve_sequence, solve_smoothed
    from .pipeline import CARDAN_SEQUENCES, joint_kinematics, resolve_pair

    unit_scale_mm(units)
    if sequence not in CARDAN_SEQUENCES:
        raise ValueError(f"sequence must be one of {', '.join(CARDAN_SEQUENCES)}; got "
                         f"{sequence!r}.")
    if out_dir is not None:
        check_out_dir(out_dir, label="out_dir")
    if not isinstance(bodies, Mapping) or not bodies:
        raise TypeError("bodies must be a non-empty dict {name: spec}.")
    for n in bodies:
        if not isinstance(n, str) or _BAD_NAME.search(n):
            raise ValueError(f"body name {n!r} must be a non-empty file-name-safe string.")
    if moving is not None or reference is not None:  # relative kinematics only when asked
        moving, reference = resolve_pair(list(bodies), moving, reference)
    if sigma_px is not None and not (np.isfinite(sigma_px) and sigma_px > 0):
        raise ValueError(f"sigma_px must be positive and finite; got {sigma_px!r}.")
    geometry, distortion = load_camera(calibration, units=units, image_size=image_size,
                                       pixel_spacing_mm=pixel_spacing_mm, camera=camera)
    pts = _load_points(points, camera=camera, one_based=one_based, y_up=y_up,
                       image_height=int(geometry.shape[0]),
                       likelihood_threshold=likelihood_threshold)
    loaded, markers, files = {}, {}, {}
    for name, spec in bodies.items():
        body, names, file = _load_body(name, spec, markers3d=markers3d, units=units,
                                       radius_mm=radius_mm)
        loaded[name], markers[name], files[name] = body, names, file
    pixels = {n: _select(pts, n, markers[n]) for n in loaded}
    if distortion is not None and points_distorted:
        pixels = {n: _undistort(p, distortion) for n, p in pixels.items()}
    times = _times(times_s, fps, pts.num_frames)
    inputs = None
    if out_dir is not None:
        inputs = inputs_record({
            "points": os.fspath(points) if isinstance(points, (str, os.PathLike))
            else "in memory",
            "calibration": os.fspath(calibration) if isinstance(calibration,
                                                                (str, os.PathLike))
            else "in memory",
            "bodies": {n: (f if f is not None else list(markers[n])) for n, f in files.items()},
            "markers3d": os.fspath(markers3d) if isinstance(markers3d, (str, os.PathLike))
            else None})
        inputs["bodies"] = {n: inputs_record({"b": v})["b"] for n, v in inputs["bodies"].items()}

    fits = {}
    for name, body in loaded.items():
        if smooth:
            fits[name] = solve_smoothed(body, pixels[name], geometry, times_s=times,
                                        smoothing=smoothing, sigma_px=sigma_px)
        else:
            fits[name] = solve_sequence(body, pixels[name], geometry, sigma_px=sigma_px)
    dofs = valid = None
    if moving is not None:
        dofs = joint_kinematics(fits[reference].pose, fits[moving].pose, sequence)
        valid = (np.asarray(fits[moving].ok) & np.asarray(fits[reference].ok)
                 & np.all(np.isfinite(dofs), axis=1))
    sol = PointsSolution(fits=fits, bodies=loaded, markers=markers, geometry=geometry,
                         times_s=times, moving=moving, reference=reference, kinematics=dofs,
                         kinematics_valid=valid)
    if out_dir is None:
        return sol
    options = {"camera": camera, "units": units, "fps": fps, "smooth": bool(smooth),
               "sigma_px": sigma_px, "moving": moving, "reference": reference,
               "sequence": sequence, "one_based": bool(one_based), "y_up": bool(y_up),
               "likelihood_threshold": likelihood_threshold,
               "points_distorted": bool(points_distorted), "plots": bool(plots),
               "times_s": None if times_s is None else "given"}
    with RunFolder(out_dir, kind="solve", owned=SOLVE_OWNED) as run:
        rel = _write_outputs(run, sol, units, sequence, plots)
        record = run.commit(
            **(run_info or {}), inputs=inputs, options=options, num_frames=sol.num_frames,
            bodies={n: {"markers": list(markers[n]), "status_counts": c,
                        "sigma_px": float(fits[n].sigma_px)}
                    for n, c in sol.status_counts().items()},
            kinematics=None if valid is None else {  # valid is set exactly when moving is
                "moving": moving, "reference": reference, "valid_frames": int(np.sum(valid))})
    paths = {k: run.final(v) for k, v in rel.items()}
    paths["run"] = run.final("run.json")
    return dataclasses.replace(sol, paths=paths, run=record)
