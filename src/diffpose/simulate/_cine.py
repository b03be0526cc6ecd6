"""Simulated cine acquisitions (frames + geometry + timing + truth) of the built-in scenes.

A [`SimulatedCine`][diffpose.simulate.SimulatedCine] holds what a DICOM writer needs (frames,
pixel spacing, frame time, SID, SOD, bit depth) and what a test compares against (the bead
truth per body, the true poses). Scenes: the knee flexion sequence (optionally with a bead
hidden behind a dense ball for a few frames), the stylus localising targets on the skull at
15 fps (thesis §2.2.6), and single images of the calibration cage and of a bead grid.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import numpy as np

from ..geometry import Pose, RigidBody, XrayGeometry
from ._anatomy import MU_PER_MM, knee_anatomy
from ._anatomy import project_np as _project
from ._imaging import ImagingParams
from ._knee import KneeSequence, knee_flexion_sequence
from ._phantoms import (
    GridPhantom,
    StylusPhantom,
    cage_scene,
    cage_view_geometry,
    calibration_cage_phantom,
    grid_phantom,
    skull_phantom,
    stylus_phantom,
)
from ._radiograph import render_frames
from ._scene import BeadTruth, SceneBody, _geometry_np


@dataclasses.dataclass(frozen=True)
class SimulatedCine:
    """Rendered frames with their acquisition metadata and truth.

    Attributes:
        frames: `(T, rows, cols)` `uint8`/`uint16` images.
        geometry: the `XrayGeometry` the frames were rendered with (world = lab/cage frame).
        times_s: `(T,)` frame times, seconds.
        truth: `{name: BeadTruth}` for every body in the scene (tracked bodies and extras such
            as a stylus tip or an occluder).
        bodies: `{name: RigidBody}` of the tracked bodies.
        poses: `{name: Pose}` true world-from-body poses, batched over `T` (or unbatched for a
            static body).
        params: the `ImagingParams`.
        extras: scene-specific truth (e.g. `"tip_world_mm" (T,3)` for the stylus).

    Pixels `(u, v)` = (column, row), top-left pixel centre at (0, 0); mm, seconds.
    """

    frames: np.ndarray
    geometry: XrayGeometry
    times_s: np.ndarray
    truth: dict[str, BeadTruth]
    bodies: dict[str, RigidBody]
    poses: dict[str, Pose]
    params: ImagingParams
    extras: dict = dataclasses.field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def pixel_spacing_mm(self) -> tuple[float, float]:
        """`(du, dv)`: column and row pitch on the detector, mm (DICOM's PixelSpacing is the
        reverse order, `(row, column)`)."""
        s = np.asarray(self.geometry.pixel_spacing_mm, dtype=np.float64)
        return float(s[0]), float(s[1])

    @property
    def frame_time_s(self) -> float | None:
        """The nominal time between frames (median difference), `None` for a single frame."""
        if self.times_s.shape[0] < 2:
            return None
        return float(np.median(np.diff(self.times_s)))

    @property
    def sid_mm(self) -> float:
        """Source-to-image (detector) distance, mm."""
        return float(self.geometry.sid_mm)

    @property
    def sod_mm(self) -> float:
        """Source-to-object distance: the mean depth of the tracked bodies' beads along the
        detector normal over the sequence, mm."""
        g = _geometry_np(self.geometry)
        depths = []
        for name, body in self.bodies.items():
            pts = np.asarray(self.poses[name].apply(body.markers_mm))
            depths.append(np.ravel(_project(g, pts)[1]))
        return float(np.mean(np.concatenate(depths)))

    def dicom_metadata(self, *, geometry_tags: bool = True) -> dict:
        """The acquisition as DICOM attribute values (keywords of the XA / enhanced XA IODs):
        `PixelSpacing` `[row, column]` mm, `ImagerPixelSpacing` (the same: the detector
        pitch), `FrameTime` ms, `NumberOfFrames`, `Rows`, `Columns`, `BitsAllocated`,
        `BitsStored`, `HighBit`, `PhotometricInterpretation`, `DistanceSourceToDetector` mm,
        `DistanceSourceToPatient` mm (the SOD), `CineRate` (frames/s).

        `geometry_tags=False` leaves out the spacing and distance attributes, as many real
        XA exports do (a reader must then report them missing, never guess them)."""
        du, dv = self.pixel_spacing_mm
        rows, cols = self.frames.shape[1:]
        bits = self.params.bit_depth
        meta = {
            "PixelSpacing": [dv, du],
            "ImagerPixelSpacing": [dv, du],
            "NumberOfFrames": self.num_frames,
            "Rows": int(rows),
            "Columns": int(cols),
            "BitsAllocated": 8 if bits <= 8 else 16,
            "BitsStored": bits,
            "HighBit": bits - 1,
            "PhotometricInterpretation": "MONOCHROME2",
            "DistanceSourceToDetector": self.sid_mm,
            "DistanceSourceToPatient": self.sod_mm,
        }
        if not geometry_tags:
            for key in ("PixelSpacing", "ImagerPixelSpacing", "DistanceSourceToDetector",
                        "DistanceSourceToPatient"):
                del meta[key]
        ft = self.frame_time_s
        if ft is not None:
            meta["FrameTime"] = 1000.0 * ft
            meta["CineRate"] = 1.0 / ft
        return meta


def _params(params, default: ImagingParams) -> ImagingParams:
    if params is None:
        return default
    if not isinstance(params, ImagingParams):
        raise TypeError("params must be an ImagingParams.")
    return params


# --- knee ----------------------------------------------------------------------------------

def knee_occluder(seq: KneeSequence, bead: int = 0, num_frames: int = 4, *,
                  depth_mm: float = 600.0) -> SceneBody:
    """A static dense (stainless-steel) ball that hides femur bead `bead` for about
    `num_frames` frames of `seq`.

    It sits on the projection line of that bead at the frame where the bead moves fastest (in
    the image) in the first half of the sequence, `depth_mm` from the source; its radius makes
    the bead's disc touch the ball's shadow for `num_frames` consecutive frames of that pass.
    (A periodic motion brings the bead back behind it on later passes, e.g. on the way back
    and in every cycle.) Name `"occluder"`; it is an occluder (`BeadTruth.visible` is False
    behind it).
    """
    if not isinstance(seq, KneeSequence):
        raise TypeError("knee_occluder: seq must be a KneeSequence.")
    n_beads = seq.femur.num_markers
    bead = int(bead)
    if not 0 <= bead < n_beads:
        raise ValueError(f"knee_occluder: bead must be in [0, {n_beads}); got {bead}.")
    if isinstance(num_frames, bool) or not isinstance(num_frames, numbers.Integral) \
            or num_frames < 1:
        raise ValueError(f"knee_occluder: num_frames must be a positive integer; got "
                         f"{num_frames!r}.")
    t_count = seq.num_frames
    if t_count < 3:
        raise ValueError("knee_occluder: the sequence needs at least 3 frames.")
    g = _geometry_np(seq.geometry)
    world_t = np.asarray(seq.femur_pose.apply(seq.femur.markers_mm))[:, bead]  # (T, 3)
    uv, z = _project(g, world_t)
    speed = np.linalg.norm(np.diff(uv, axis=0), axis=-1)  # px per frame
    half = max(2, t_count // 2)
    m = int(np.argmax(speed[:half - 1])) + 1 if half > 2 else 1
    direction = world_t[m] - g["source"]
    centre = g["source"] + direction * (float(depth_mm) / float(z[m]))
    # The ball's shadow is centred on the bead's image at frame m; the bead counts as hidden
    # while its disc touches the shadow, |uv_t − uv_m| − r_t < R. R is set midway between the
    # num_frames-th and the next smallest such gap in this pass of the bead.
    gap = np.linalg.norm(uv - uv[m], axis=-1) - float(seq.femur.radius_mm[bead]) * \
        g["focal_px"] / z
    lo, hi = max(0, m - 2 * num_frames), min(t_count, m + 2 * num_frames + 1)
    order = np.sort(gap[lo:hi])
    n = min(int(num_frames), order.size)
    nxt = order[n] if n < order.size else order[n - 1] + 1.0
    r_px = max(0.5 * (order[n - 1] + nxt), 0.5)
    radius_mm = r_px * float(depth_mm) / g["focal_px"]
    return SceneBody("occluder", centre[None], radius_mm, Pose.identity(),
                     mu_per_mm=MU_PER_MM["stainless_steel"], occluder=True)


def simulate_knee_cine(seq: KneeSequence | None = None, params: ImagingParams | None = None,
                       seed: int = 0, *, occlusion: bool = False, occluded_bead: int = 0,
                       occlusion_frames: int = 4, geometry: XrayGeometry | None = None,
                       intensifier: bool = False) -> SimulatedCine:
    """Render a knee flexion sequence (default `knee_flexion_sequence()`: 30 fps, 3 cycles).

    `params` default to the flat panel of thesis §3.2.3 (`ImagingParams.flat_panel()`; use
    `bit_depth=8` for its 15/30 fps mode). With `occlusion=True` a dense ball
    (`knee_occluder`) hides femur bead `occluded_bead` for about `occlusion_frames` frames;
    the truth flags it (`truth["femur"].visible`). Truth keys: `"femur"`, `"tibia"` (and
    `"occluder"`).

    `geometry` replaces the sequence's detector (same world frame). `intensifier=True` is the
    image-intensifier version of the same motion: a 500 × 500 detector of 0.4 mm pixels at
    the same SID (unless `geometry` is given) and `ImagingParams.image_intensifier` (unless
    `params` is given): dark beads of about 3.7 px diameter on textured anatomy inside a
    circular field, with pincushion/S-distortion and vignetting.
    """
    seq = knee_flexion_sequence() if seq is None else seq
    if not isinstance(seq, KneeSequence):
        raise TypeError("simulate_knee_cine: seq must be a KneeSequence.")
    if geometry is None and intensifier:
        geometry = XrayGeometry.from_sid(float(seq.geometry.sid_mm), 0.4, (500, 500))
    if geometry is not None:
        if not isinstance(geometry, XrayGeometry):
            raise TypeError("simulate_knee_cine: geometry must be an XrayGeometry.")
        seq = dataclasses.replace(seq, geometry=geometry)
    default = (ImagingParams.image_intensifier(seq.geometry.shape) if intensifier
               else ImagingParams.flat_panel())
    params = _params(params, default)
    anatomy = knee_anatomy() if params.background == "anatomy" else {}
    scene = [SceneBody.of(seq.femur, seq.femur_pose, anatomy=anatomy.get("femur", ())),
             SceneBody.of(seq.tibia, seq.tibia_pose, anatomy=anatomy.get("tibia", ()))]
    if occlusion:
        scene.append(knee_occluder(seq, occluded_bead, occlusion_frames))
    frames, truth = render_frames(seq.geometry, scene, params, seed, times_s=seq.times_s)
    return SimulatedCine(frames, seq.geometry, np.asarray(seq.times_s), truth,
                         dict(seq.bodies), dict(seq.poses), params,
                         {"true_dofs": seq.true_dofs, "relative_pose": seq.relative_pose})


# --- stylus and skull (§2.2.6) -----------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class StylusSequence:
    """The stylus localising targets on the static skull phantom (thesis §2.2.6), with truth.

    Attributes:
        geometry: flat panel, 1000 × 1000 pixels of 0.2 mm, SID 1100 mm.
        times_s: `(T,)` frame times (15 fps by default).
        stylus: the `StylusPhantom`; `stylus_pose (T,)` its true world-from-body poses.
        tip_world_mm: `(T,3)` true tip positions.
        skull: the skull `RigidBody`, `skull_anatomy` its background capsules and
            `skull_pose` its (static, unbatched) pose.
        targets_world_mm: `(k,3)` the targets, visited in order.
        dwell: `(T,)` bool, the tip rests on a target (True) or moves between targets.
    """

    geometry: XrayGeometry
    times_s: np.ndarray
    stylus: StylusPhantom
    stylus_pose: Pose
    tip_world_mm: np.ndarray
    skull: RigidBody
    skull_anatomy: tuple
    skull_pose: Pose
    targets_world_mm: np.ndarray
    dwell: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.times_s.shape[0])


def _rotation_pointing(direction: np.ndarray, roll: float) -> np.ndarray:
    """World-from-body rotation whose body `−z` (the pointer) points along `direction`."""
    z = -direction / np.linalg.norm(direction)
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    return np.stack([x, y, z], axis=1)


def stylus_sequence(fps: float = 15.0, num_targets: int = 5, dwell_s: float = 2.0,
                    move_s: float = 1.5, tremor_mm: float = 0.1, seed: int = 0
                    ) -> StylusSequence:
    """The dynamic tracking scene of thesis §2.2.6 (stylus + skull, 15 fps cine).

    The skull (six 1 mm tantalum beads) is static, its centre 780 mm from the source and
    100 mm off the beam axis. The stylus'
    tip visits `num_targets` (seeded) points on the skull's surface near its beads, resting
    `dwell_s` on each (with a hand tremor of SD `tremor_mm`, smoothed over ~0.3 s) and moving
    between them in `move_s` along minimum-jerk paths, while the pointer's direction (tilted
    ~30° from the beam, so that the whole stylus stays in the 20 cm field) and its
    roll change smoothly. (The pointer comes from the source side, 30° off the beam towards
    +x; the cube never enters the skull.) Returns a
    [`StylusSequence`][diffpose.simulate.StylusSequence].
    """
    fn = "stylus_sequence"
    fps = float(fps) if isinstance(fps, numbers.Real) and not isinstance(fps, bool) else fps
    if not isinstance(fps, float) or not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"{fn}: fps must be a positive number; got {fps!r}.")
    if isinstance(num_targets, bool) or not isinstance(num_targets, numbers.Integral) \
            or not 1 <= num_targets <= 20:
        raise ValueError(f"{fn}: num_targets must be an integer in [1, 20]; got "
                         f"{num_targets!r}.")
    for name, v in (("dwell_s", dwell_s), ("move_s", move_s)):
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (v > 0
                                                                         and math.isfinite(v)):
            raise ValueError(f"{fn}: {name} must be positive; got {v!r}.")
    if isinstance(tremor_mm, bool) or not isinstance(tremor_mm, numbers.Real) or not (
            tremor_mm >= 0 and math.isfinite(tremor_mm)):
        raise ValueError(f"{fn}: tremor_mm must be non-negative; got {tremor_mm!r}.")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"{fn}: seed must be an integer; got {seed!r}.")
    rng = np.random.default_rng(seed)
    geometry = XrayGeometry.from_sid(1100.0, 0.2, (1000, 1000))
    skull, anatomy = skull_phantom(seed)
    skull_pose = Pose.from_rotvec(np.zeros(3), np.array([100.0, 0.0, 780.0]))
    # Targets on the skull surface (radius 80 mm) in the cap that faces -x.
    targets = []
    while len(targets) < num_targets:
        d = rng.normal(size=3)
        d[0] = -abs(d[0]) - 2.0
        d /= np.linalg.norm(d)
        p = 80.0 * d
        if np.all(np.abs(p[1:]) < 35.0):
            targets.append(p + np.asarray(skull_pose.translation_mm))
    targets = np.array(targets)
    # Pointer direction (cube → tip): 30° from the beam towards +x, so the cube stays outside
    # the skull, in front of it (nearer the source) and inside the field.
    base_dir = np.array([math.sin(math.radians(30)), 0.0, math.cos(math.radians(30))])

    def random_dir():
        tilt = rng.normal(scale=math.radians(8.0), size=2)
        d = base_dir + np.array([tilt[0], tilt[1], 0.0])
        return d / np.linalg.norm(d)

    dirs = [random_dir() for _ in range(num_targets)]
    rolls = rng.uniform(-0.6, 0.6, num_targets)
    period = dwell_s + move_s
    duration = num_targets * period - move_s
    t = np.arange(int(math.floor(duration * fps)) + 1) / fps
    seg = np.minimum((t // period).astype(int), num_targets - 1)
    local = t - seg * period
    moving = (local > dwell_s) & (seg < num_targets - 1)
    s = np.clip((local - dwell_s) / move_s, 0.0, 1.0)
    s = np.where(moving, 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5, 0.0)  # minimum jerk
    nxt = np.minimum(seg + 1, num_targets - 1)
    tip = targets[seg] * (1 - s[:, None]) + targets[nxt] * s[:, None]
    if tremor_mm > 0:
        k = max(1, int(round(0.3 * fps)))
        noise = rng.normal(size=(t.size + 2 * k, 3))
        kernel = np.hanning(2 * k + 1)
        kernel /= np.sqrt(np.sum(kernel ** 2))
        smooth = np.stack([np.convolve(noise[:, i], kernel, mode="same") for i in range(3)],
                          1)[k:k + t.size]
        tip = tip + tremor_mm * smooth
    dir_t = np.array([dirs[a] * (1 - b) + dirs[c] * b for a, b, c in zip(seg, s, nxt)])
    roll_t = rolls[seg] * (1 - s) + rolls[nxt] * s
    stylus = stylus_phantom()
    rot = np.stack([_rotation_pointing(d, r) for d, r in zip(dir_t, roll_t)])
    trans = tip - np.einsum("tij,j->ti", rot, stylus.tip_mm)
    m = np.zeros((t.size, 4, 4))
    m[:, :3, :3], m[:, :3, 3], m[:, 3, 3] = rot, trans, 1.0
    pose = Pose.from_matrix(m)
    return StylusSequence(geometry, t, stylus, pose, tip, skull, anatomy, skull_pose, targets,
                          ~moving)


def simulate_stylus_cine(seq: StylusSequence | None = None, params: ImagingParams | None = None,
                         seed: int = 0) -> SimulatedCine:
    """Render a `StylusSequence` (default `stylus_sequence()`) as the §2.2.6 low-dose cine.

    `params` default to `ImagingParams.fluoroscopy()` (0.1 mAs, 8 bits). Truth keys:
    `"stylus"` (the five balls), `"stylus_tip"`, `"skull"`; `extras["tip_world_mm"]` is the
    true tip track.
    """
    seq = stylus_sequence() if seq is None else seq
    if not isinstance(seq, StylusSequence):
        raise TypeError("simulate_stylus_cine: seq must be a StylusSequence.")
    params = _params(params, ImagingParams.fluoroscopy())
    anatomy = seq.skull_anatomy if params.background == "anatomy" else ()
    scene = seq.stylus.scene(seq.stylus_pose, acrylic=params.background == "anatomy") + [
        SceneBody.of(seq.skull, seq.skull_pose, anatomy=anatomy)]
    frames, truth = render_frames(seq.geometry, scene, params, seed, times_s=seq.times_s)
    return SimulatedCine(frames, seq.geometry, seq.times_s, truth,
                         {"stylus": seq.stylus.body, "skull": seq.skull},
                         {"stylus": seq.stylus_pose, "skull": seq.skull_pose}, params,
                         {"tip_world_mm": seq.tip_world_mm,
                          "targets_world_mm": seq.targets_world_mm, "dwell": seq.dwell})


# --- single images -----------------------------------------------------------------------------

def simulate_cage_image(cage=None, geometry: XrayGeometry | None = None,
                        params: ImagingParams | None = None, seed: int = 0) -> SimulatedCine:
    """One radiograph of a calibration cage (default `calibration_cage_phantom()` seen by
    `cage_view_geometry()`), static, flat background. Truth keys `"fiducial"`, `"control"`,
    in the cage's bead order (the order `calibrate_cage` expects)."""
    cage = calibration_cage_phantom() if cage is None else cage
    geometry = cage_view_geometry() if geometry is None else geometry
    params = _params(params, ImagingParams.flat_panel(background="texture", exposure_s=0.0))
    frames, truth = render_frames(geometry, cage_scene(cage), params, seed)
    return SimulatedCine(frames, geometry, np.zeros(1), truth, {}, {}, params,
                         {"cage": cage})


def simulate_grid_image(grid: GridPhantom | None = None, geometry: XrayGeometry | None = None,
                        params: ImagingParams | None = None, *, depth_mm: float | None = None,
                        seed: int = 0) -> SimulatedCine:
    """One image-intensifier radiograph of a bead grid for distortion correction.

    Defaults: `grid_phantom()` (15 × 15 beads, 10 mm), a 480 × 480 intensifier of 0.45 mm
    pixels at SID 1000 mm, `ImagingParams.image_intensifier` (dark beads, pincushion +
    S-distortion), the grid face-on at `depth_mm` = 950 mm from the source (against the
    intensifier's input). Truth key `"grid"`: the *distorted* bead centres; the undistorted
    ones are `extras["ideal_px"]`, the distortion `params.distortion`.
    """
    grid = grid_phantom() if grid is None else grid
    if not isinstance(grid, GridPhantom):
        raise TypeError("simulate_grid_image: grid must be a GridPhantom.")
    geometry = XrayGeometry.from_sid(1000.0, 0.45, (480, 480)) if geometry is None else geometry
    params = _params(params, ImagingParams.image_intensifier(geometry.shape, exposure_s=0.0,
                                                             background="texture"))
    depth = 950.0 if depth_mm is None else float(depth_mm)
    centre = np.asarray(geometry.source_mm) + depth * np.asarray(geometry.detector_normal)
    frame = np.asarray(geometry.detector_frame())
    m = np.eye(4)
    m[:3, :3] = frame.T  # grid x, y along the detector's u, v
    m[:3, 3] = centre
    pose = Pose.from_matrix(m)
    frames, truth = render_frames(geometry, [grid.scene_body(pose)], params, seed)
    ideal = _project(_geometry_np(geometry), np.asarray(pose.apply(grid.points_mm)))[0]
    return SimulatedCine(frames, geometry, np.zeros(1), truth, {}, {"grid": pose}, params,
                         {"ideal_px": ideal, "grid": grid})
