"""Autoscoper `.tra` pose files, and a single-plane Autoscoper trial (`.cfg`, MayaCam camera,
TIFF folder, tracking) written from a diffpose trial.

Layout as Autoscoper writes and reads them (`AutoscoperMainWindow::save_tracking_results` /
`load_tracking_results` and `CoordFrame` in `BrownBiomechanics/Autoscoper`, read, not copied):
one line per frame, no header; for each volume (bone) in turn, either

- **matrix** (the default export and the trial's `Tracking/<task>_<volume>.tra`): the 16 values of
  the volume's world-from-volume 4×4 transform, **row-major** ("save as rows": `r11,r12,r13,tx,
  r21,…,0,0,0,1`; Autoscoper's column-major variant is `row_major=False`), or
- **xyzypr**: `x,y,z,yaw,pitch,roll` — the translation and the rotation
  `R = Rz(yaw) Ry(pitch) Rx(roll)` (Autoscoper's `CoordFrame::from_xyzypr`: rotate about z, then
  the new y, then the new x), angles in degrees unless exported "in radians";

volumes concatenated on the line; comma- or space-separated; `NaN` in every value of a frame that
is not tracked. Translations are in mm, or in cm when exported with "translation in cm"
(`units="cm"`).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Sequence

import numpy as np

from .._outputs import atomic_file
from .._units import unit_scale_mm
from ..geometry import Pose
from ._cells import fail, numbers
from ._poses import _quaternion_from_matrix, pose_from_matrices, poses_dict

_SEP = re.compile(r"\s*,\s*|\s+")
LAYOUTS = ("matrix", "xyzypr")


def rotation_from_ypr(ypr_rad: np.ndarray) -> np.ndarray:
    """`(…,3,3)` rotations `Rz(yaw) Ry(pitch) Rx(roll)` from `(…,3)` yaw, pitch, roll (rad)."""
    y, p, r = (np.asarray(ypr_rad, np.float64)[..., k] for k in range(3))
    cy, sy, cp, sp, cr, sr = np.cos(y), np.sin(y), np.cos(p), np.sin(p), np.cos(r), np.sin(r)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1)], -2)


def ypr_from_rotation(rot: np.ndarray) -> np.ndarray:
    """`(…,3)` yaw, pitch, roll (rad) of `(…,3,3)` rotations, as Autoscoper's `to_xyzypr`."""
    r = np.asarray(rot, np.float64)
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    pitch = np.arctan2(-r[..., 2, 0], np.hypot(r[..., 2, 1], r[..., 2, 2]))
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    return np.stack([yaw, pitch, roll], -1)


def _read_lines(path):
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such file")
    try:
        with open(path, encoding="utf-8-sig") as f:
            text = f.read()
    except UnicodeDecodeError:
        fail(path, "not a text file (a .tra file is plain text).")
    rows = []
    for no, line in enumerate(text.splitlines(), start=1):
        line = line.strip().strip(",")
        if line:
            rows.append((no, _SEP.split(line)))
    if not rows:
        fail(path, "the file is empty.")
    return path, rows


def _looks_like_matrices(vals: np.ndarray, row_major: bool) -> bool:
    blocks = vals.reshape(-1, 4, 4)
    if not row_major:
        blocks = np.swapaxes(blocks, 1, 2)
    return bool(np.allclose(blocks[:, 3], [0, 0, 0, 1], atol=1e-6))


def read_tra(path, *, names: Sequence[str] | None = None, num_volumes: int | None = None,
             layout: str | None = None, units: str = "mm", degrees: bool = True,
             row_major: bool = True) -> dict[str, Pose]:
    """Read an Autoscoper `.tra` file as `{volume name: Pose (T,)}` (world-from-volume).

    Args:
        names: the volumes' names (their count fixes the number of volumes); default
            `volume0`, `volume1`, ….
        num_volumes: the number of volumes when `names` is not given; default: inferred from the
            line length (16 values per volume, or 6 with `layout="xyzypr"`).
        layout: "matrix" (16 values per volume) or "xyzypr" (6); default: inferred from the
            line length and, when both fit (48 values: 3 matrices or 8 xyzypr), from whether
            the values end every block of 16 with `0,0,0,1`.
        units: "mm" (Autoscoper's default) or "cm" ("translation in cm"); result in mm.
        degrees: xyzypr angles are in degrees (Autoscoper's default); False for "radians".
        row_major: matrix values are row-major ("save as rows", the default).

    Raises:
        ValueError: a line whose length does not match (file and line named), a bad value
            (line and column), a block that is not a rigid transform, an unknown unit/layout.
    """
    scale = unit_scale_mm(units)
    if layout is not None and layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS} or None; got {layout!r}.")
    path, rows = _read_lines(path)
    width = len(rows[0][1])
    count = len(names) if names is not None else num_volumes
    if count is not None:
        count = int(count)
        if count < 1:
            raise ValueError(f"num_volumes must be >= 1; got {count}.")
    first_vals = None
    for no, cells in rows:
        v = numbers(path, no, cells)
        if np.all(np.isfinite(v)):
            first_vals = v
            break
    if layout is None:
        fits = [lay for lay, k in (("matrix", 16), ("xyzypr", 6)) if width % k == 0 and (
            count is None or width == k * count)]
        if len(fits) == 2:
            fits = ["matrix" if first_vals is not None and _looks_like_matrices(
                first_vals, row_major) else "xyzypr"]
        if not fits:
            vols = "" if count is None else f" for {count} volume(s)"
            fail(path, f"the line has {width} values: not 16 per volume (matrix) or 6 "
                       f"(x,y,z,yaw,pitch,roll){vols}.", rows[0][0])
        layout = fits[0]
    per = 16 if layout == "matrix" else 6
    if count is None:
        if width % per:
            fail(path, f"the line has {width} values, not {per} per volume ({layout}).",
                 rows[0][0])
        count = width // per
    if width != per * count:
        fail(path, f"the line has {width} values; {count} volume(s) x {per} ({layout}) = "
                   f"{per * count} expected.", rows[0][0])
    names = [f"volume{i}" for i in range(count)] if names is None else [str(n) for n in names]
    vals = np.empty((len(rows), width))
    for t, (no, cells) in enumerate(rows):
        if len(cells) != width:
            fail(path, f"the line has {len(cells)} values; every line must have {width} "
                       f"({count} volume(s) x {per}, {layout}).", no)
        vals[t] = numbers(path, no, cells, empty_is_nan=False)
    lines = [no for no, _ in rows]
    out = {}
    for i, name in enumerate(names):
        block = vals[:, per * i:per * (i + 1)]
        if layout == "matrix":
            mats = block.reshape(-1, 4, 4)
            if not row_major:
                mats = np.swapaxes(mats, 1, 2)
            mats = mats.copy()
        else:
            mats = np.full((len(rows), 4, 4), np.nan)
            ok = np.all(np.isfinite(block), axis=1)
            partial = ~ok & np.any(np.isfinite(block), axis=1)
            if np.any(partial):
                fail(path, f"volume {name!r}: some of x,y,z,yaw,pitch,roll are NaN and others "
                           "are not.", lines[int(np.flatnonzero(partial)[0])])
            ang = block[ok, 3:]
            mats[ok, :3, :3] = rotation_from_ypr(np.radians(ang) if degrees else ang)
            mats[ok, :3, 3] = block[ok, :3]
            mats[ok, 3] = (0.0, 0.0, 0.0, 1.0)
        mats[:, :3, 3] *= scale
        out[name] = pose_from_matrices(path, mats, lines, name)
    return out


def _fixed(x: float) -> str:
    return "NaN" if math.isnan(x) else f"{x:.16f}"


def write_tra(path, poses, *, layout: str = "matrix", units: str = "mm", degrees: bool = True,
              row_major: bool = True, separator: str = ",") -> str:
    """Write poses as an Autoscoper `.tra` file (read back by `read_tra` and by Autoscoper's
    "Load tracking data" with the same options).

    Args:
        poses: `{volume name: Pose (T,)}` (volumes concatenated on each line in dict order), or
            one batched `Pose`.
        layout: "matrix" (16 values per volume, world-from-volume) or "xyzypr".
        units: translation unit written, "mm" (default) or "cm".
        degrees: xyzypr angles in degrees (default) or radians.
        row_major: matrix values row-major ("save as rows", default).
        separator: "," (default) or " ".

    Frames whose pose is NaN are written as NaN in every value. Numbers are written as
    Autoscoper writes them (fixed, 16 decimals). Written to a temporary name, then renamed.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}; got {layout!r}.")
    if separator not in (",", " "):
        raise ValueError(f"separator must be ',' or ' '; got {separator!r}.")
    scale = unit_scale_mm(units)
    mats = poses_dict(poses)
    blocks = []
    for m in mats.values():
        m = m.copy()
        m[:, :3, 3] /= scale
        if layout == "matrix":
            blocks.append((m if row_major else np.swapaxes(m, 1, 2)).reshape(m.shape[0], 16))
        else:
            ypr = ypr_from_rotation(m[:, :3, :3])
            blocks.append(np.column_stack([m[:, :3, 3], np.degrees(ypr) if degrees else ypr]))
    table = np.concatenate(blocks, axis=1)
    with atomic_file(path) as f:
        for row in table:
            f.write(separator.join(_fixed(x) for x in row) + "\n")
    return os.fspath(path)


# --- single-plane trial -------------------------------------------------------------------------
def _volume_spec(name, spec, folder):
    try:
        vol_path, voxel = spec
    except (TypeError, ValueError):
        raise TypeError(f"volumes[{name!r}] must be (volume file, voxel size mm); got "
                        f"{spec!r}.") from None
    vol_path = os.path.abspath(os.fspath(vol_path))
    if not os.path.exists(vol_path):
        raise FileNotFoundError(f"volumes[{name!r}]: {vol_path}: no such file (Autoscoper needs "
                                "the bone's CT volume, a TIFF stack)")
    v = np.broadcast_to(np.asarray(voxel, np.float64), (3,))
    if not (np.all(np.isfinite(v)) and np.all(v > 0)):
        raise ValueError(f"volumes[{name!r}]: voxel size must be positive mm (scalar or 3); got "
                         f"{voxel!r}.")
    return os.path.relpath(vol_path, folder), v


def _frames_arg(frames, geometry):
    from ._radiographs import Radiographs

    if isinstance(frames, Radiographs):
        frames = frames.frames
    shape = getattr(frames, "shape", None)
    dtype = getattr(frames, "dtype", None)
    if shape is None or dtype is None:
        frames = np.asarray(frames)
        shape, dtype = frames.shape, frames.dtype
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"frames must be (T, H, W); got {tuple(shape)}.")
    if np.dtype(dtype) not in (np.dtype(np.uint8), np.dtype(np.uint16)):
        raise TypeError(f"frames must be uint8 or uint16 (Autoscoper reads 8/16-bit TIFF); got "
                        f"{dtype}.")
    if tuple(int(s) for s in shape[1:]) != tuple(int(s) for s in geometry.shape):
        raise ValueError(f"frames are {tuple(shape[1:])} (rows, cols) but the geometry's image "
                         f"is {tuple(geometry.shape)}.")
    return frames, int(shape[0])


def write_autoscoper_trial(folder, frames, geometry, volumes, poses=None, *,
                           name: str | None = None, volume_from_body=None,
                           render_resolution=(512, 512),
                           optimization_offsets=(0.1, 0.1, 0.1, 0.1, 0.1, 0.1)) -> str:
    """Write a single-plane Autoscoper trial so that a tracked trial can be refined there.

    Creates `folder` (which must not exist, or be empty) holding, as Autoscoper's
    `Trial::save` / `Trial::Trial` (`libautoscoper/src/Trial.cpp`) lay it out:

    - `<name>.cfg`: `Version 1.1`, `FilterFolder xParameters`, `TrackingFolder Tracking`,
      `mayaCam_csv cam01_MayaCam.txt`, `CameraRootDir cam01`, per volume `VolumeFile`,
      `VolumeFlip 0 0 0`, `VoxelSize`, then `RenderResolution`, `OptimizationOffsets` (paths
      relative to the cfg, as version 1.1 resolves them);
    - `cam01_MayaCam.txt`: the geometry as MayaCam 2.0 (`write_mayacam`), world in mm;
    - `cam01/`: the frames as 8/16-bit TIFF files `<name>_cam01_00000.tif`, … (sorted = frame
      order);
    - `Tracking/<name>_<volume>.tra` per volume when `poses` are given: what Autoscoper loads on
      opening the trial (row-major matrices, commas, mm).

    Everything is written into a hidden staging folder next to `folder` and renamed onto it at
    the end, so a failure leaves no half-written trial.

    Args:
        folder: the trial folder to create.
        frames: `(T, H, W)` uint8/uint16 frames (array, `LazyFrames` or `Radiographs`); `H, W`
            must be the geometry's image size.
        geometry: the calibrated `XrayGeometry` (world in mm).
        volumes: `{volume name: (CT volume file, voxel size mm (scalar or (3,)))}`, in the order
            Autoscoper should list them (Autoscoper needs a volume per tracked bone).
        poses: optional `{volume name: Pose (T,)}`, world-from-body (NaN frames untracked).
        name: the task name (default: the folder's name).
        volume_from_body: optional `{volume name: Pose}` mapping body (bead) coordinates to the
            CT volume's coordinates; the `.tra` then holds world-from-volume
            `= world_from_body ∘ volume_from_body⁻¹`. Without it the body frame is taken to be
            the volume's frame.
        render_resolution, optimization_offsets: written to the cfg as given.

    Returns:
        the path of the `.cfg` file.
    """
    import shutil
    import tempfile

    from PIL import Image

    from ..calibrate import write_mayacam
    from ..geometry import XrayGeometry

    if not isinstance(geometry, XrayGeometry):
        raise TypeError(f"geometry must be a diffpose.XrayGeometry; got "
                        f"{type(geometry).__name__}.")
    folder = os.path.abspath(os.fspath(folder))
    if os.path.exists(folder) and (not os.path.isdir(folder) or os.listdir(folder)):
        raise ValueError(f"{folder}: exists and is not an empty folder; choose a new trial "
                         "folder.")
    name = name or os.path.basename(folder.rstrip(os.sep))
    if not name or any(c in name for c in "/\\ "):
        raise ValueError(f"name must be a non-empty task name without spaces or slashes; got "
                         f"{name!r}.")
    if not isinstance(volumes, dict) or not volumes:
        raise ValueError("volumes must be a non-empty dict {name: (CT volume file, voxel size "
                         "mm)}: Autoscoper registers a CT volume per bone.")
    specs = {str(k): _volume_spec(k, v, folder) for k, v in volumes.items()}
    frames, count = _frames_arg(frames, geometry)
    tra = {}
    if poses is not None:
        mats = poses_dict(poses)
        unknown = [k for k in mats if k not in specs]
        if unknown:
            raise ValueError(f"poses names {unknown} that are not in volumes "
                             f"({', '.join(specs)}).")
        for k, m in mats.items():
            if m.shape[0] != count:
                raise ValueError(f"poses[{k!r}] has {m.shape[0]} frames, the trial {count}.")
            if volume_from_body is not None and k in volume_from_body:
                vb = poses_dict({k: volume_from_body[k]}, "volume_from_body")[k]
                if vb.shape[0] != 1 or not np.all(np.isfinite(vb)):
                    raise ValueError(f"volume_from_body[{k!r}] must be one finite Pose.")
                m = m @ np.linalg.inv(vb[0])
            q = np.full((count, 4), np.nan)
            t = np.full((count, 3), np.nan)
            ok = np.all(np.isfinite(m), axis=(1, 2))
            if ok.any():
                q[ok] = _quaternion_from_matrix(m[ok, :3, :3])
                t[ok] = m[ok, :3, 3]
            tra[k] = Pose(q, t)
    parent = os.path.dirname(folder)
    os.makedirs(parent, exist_ok=True)
    stage = tempfile.mkdtemp(prefix=f".{os.path.basename(folder)}.", dir=parent)
    try:
        cam = "cam01"
        write_mayacam(os.path.join(stage, f"{cam}_MayaCam.txt"), geometry)
        os.makedirs(os.path.join(stage, cam))
        width = max(5, len(str(count - 1)))
        for i in range(count):
            frame = np.ascontiguousarray(frames[i])
            out = os.path.join(stage, cam, f"{name}_{cam}_{i:0{width}d}.tif")
            Image.fromarray(frame).save(out, format="TIFF")
        if tra:
            os.makedirs(os.path.join(stage, "Tracking"))
            for k, pose in tra.items():
                write_tra(os.path.join(stage, "Tracking", f"{name}_{k}.tra"), {k: pose})
        lines = ["Version 1.1", "FilterFolder xParameters", "TrackingFolder Tracking",
                 f"mayaCam_csv {cam}_MayaCam.txt", f"CameraRootDir {cam}"]
        for vol_rel, vox in specs.values():
            rel = vol_rel.replace(os.sep, "/")
            if " " in rel:
                raise ValueError(f"the volume path {rel!r} contains a space, which Autoscoper's "
                                 "cfg cannot hold.")
            lines += [f"VolumeFile {rel}", "VolumeFlip 0 0 0",
                      "VoxelSize " + " ".join(f"{x:.12g}" for x in vox)]
        rw, rh = (int(x) for x in render_resolution)
        off = [float(x) for x in optimization_offsets]
        if len(off) != 6:
            raise ValueError(f"optimization_offsets must be 6 numbers; got {len(off)}.")
        lines += [f"RenderResolution {rw} {rh}",
                  "OptimizationOffsets " + " ".join(f"{x:.12g}" for x in off)]
        cfg = os.path.join(stage, f"{name}.cfg")
        with open(cfg, "w", newline="\n") as f:
            f.write("\n".join(lines) + "\n")
        if os.path.isdir(folder):
            os.rmdir(folder)  # empty (checked above)
        os.replace(stage, folder)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return os.path.join(folder, f"{name}.cfg")
