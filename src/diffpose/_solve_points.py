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

import numpy as np

from ._outputs import RunFolder, check_out_dir, inputs_record
from ._points_bodies import _load_body, _select, parse_body_spec
from ._points_inputs import _load_points, _undistort, load_camera
from ._points_outputs import _write_outputs
from .geometry import XrayGeometry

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
