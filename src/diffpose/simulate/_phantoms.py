"""Phantoms with their truth: stylus, skull, two-plane calibration cage, bead grid (thesis §2.2.3,
§2.2.6, §1.3.4), plus the stylus-tracking and occlusion scenes built from them.

Every phantom is host-side data (NumPy / `RigidBody`), mm, in its own frame; poses are
world-from-body. Attenuation coefficients are the approximate ~60 keV values of
`MU_PER_MM` (per mm).
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import numpy as np

from ..calibrate import CalibrationCage
from ..geometry import Pose, RigidBody, XrayGeometry
from ._anatomy import MU_PER_MM, Capsule
from ._scene import SceneBody

STYLUS_BALL_RADIUS_MM = 1.59 / 2.0
"""The stylus' five tungsten-carbide ball bearings are 1.59 mm (1/16 in) in diameter."""
STYLUS_TIP_RADIUS_MM = 3.18 / 2.0
"""The stylus tip is a 3.18 mm (1/8 in) stainless-steel ball."""
STYLUS_CUBE_MM = 20.0
STYLUS_POINTER_MM = 85.0


def _check_int(value, name, lo, hi, fn):
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not lo <= value <= hi:
        raise ValueError(f"{fn}: {name} must be an integer in [{lo}, {hi}]; got {value!r}.")
    return int(value)


def _check_real(value, name, fn, *, positive=True):
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) \
            or (positive and value <= 0):
        need = "a positive finite number" if positive else "a finite number"
        raise ValueError(f"{fn}: {name} must be {need}; got {value!r}.")
    return float(value)


@dataclasses.dataclass(frozen=True)
class StylusPhantom:
    """The stylus (pointer tool) of thesis §2.2.3 and its truth.

    An acrylic 20 mm cube with five 1.59 mm tungsten-carbide balls, four at the lower
    vertices and the fifth 10 mm above one of them (on its vertical edge), and an 85 mm acrylic
    pointer ending in a 3.18 mm stainless-steel ball, the tool tip.

    Body frame (mm): origin at the centre of the cube's lower face, `z` up through the cube,
    the pointer along `−z`. Attributes:

    - `body`: the tracked `RigidBody` (the five balls, radius 0.795 mm, name `"stylus"`);
    - `tip_mm (3,)`: the tip ball's centre in the body frame (the truth that tip-localisation
      accuracy is measured against; a ball seated in a matching hemispherical divot has its
      centre at the divot's centre);
    - `tip_radius_mm`, `ball_mu_per_mm`, `tip_mu_per_mm`: for rendering.
    """

    body: RigidBody
    tip_mm: np.ndarray
    tip_radius_mm: float = STYLUS_TIP_RADIUS_MM
    ball_mu_per_mm: float = MU_PER_MM["tungsten_carbide"]
    tip_mu_per_mm: float = MU_PER_MM["stainless_steel"]

    @property
    def anatomy(self) -> tuple[Capsule, ...]:
        """The acrylic parts as background capsules: the cube (approximated by a 10 mm-radius
        capsule through it) and the 85 mm pointer (a 3 mm-radius rod)."""
        acrylic = MU_PER_MM["acrylic"]
        h = STYLUS_CUBE_MM / 2.0
        return (Capsule((0.0, 0.0, h - 2.0), (0.0, 0.0, h + 2.0), h, acrylic),
                Capsule((0.0, 0.0, 0.0), tuple(self.tip_mm * 0.97), 3.0, acrylic))

    def scene(self, pose: Pose, *, acrylic: bool = True) -> list[SceneBody]:
        """The stylus' balls (`"stylus"`, with the acrylic cube and pointer as moving
        background when `acrylic`) and its tip ball (`"stylus_tip"`) at `pose` (T,)."""
        return [SceneBody.of(self.body, pose, mu_per_mm=self.ball_mu_per_mm,
                             anatomy=self.anatomy if acrylic else ()),
                SceneBody("stylus_tip", self.tip_mm[None], self.tip_radius_mm, pose,
                          mu_per_mm=self.tip_mu_per_mm)]

    def tip_world(self, pose: Pose) -> np.ndarray:
        """World position(s) of the tip, `(…,3)` mm, for world-from-body `pose`."""
        return np.asarray(pose.apply(self.tip_mm[None]))[..., 0, :]


def stylus_phantom() -> StylusPhantom:
    """The thesis' stylus phantom (§2.2.3); see
    [`StylusPhantom`][diffpose.simulate.StylusPhantom]."""
    h = STYLUS_CUBE_MM / 2.0
    balls = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0],
                      [-h, -h, 10.0]])
    body = RigidBody(balls, STYLUS_BALL_RADIUS_MM, name="stylus")
    tip = np.array([0.0, 0.0, -STYLUS_POINTER_MM])
    return StylusPhantom(body, tip)


def skull_phantom(seed: int = 0) -> tuple[RigidBody, tuple[Capsule, ...]]:
    """The skull phantom of §2.2.6: six 1 mm tantalum beads and a cranium-like background.

    Returns `(body, anatomy)`: the `RigidBody` (name `"skull"`, radius 0.5 mm) with its beads
    spread (seeded) over the cranial vault on the side facing the stylus, within ±45 mm of the
    origin so that they stay in a 20 cm flat-panel field at 750 mm; and `Capsule`s for the
    background (a 6 mm bone shell of 80 mm radius around the origin, 4 mm inner soft tissue).
    Body frame: origin at the centre of the cranium, mm.
    """
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"skull_phantom: seed must be an integer; got {seed!r}.")
    rng = np.random.default_rng(seed)
    for _ in range(10_000):
        # beads implanted in the outer table of the vault: radius 74-80 mm, in a cap of the
        # sphere facing -x (towards the stylus), within ±45 mm of the centre in y and z
        d = rng.normal(size=(6, 3))
        d[:, 0] = -np.abs(d[:, 0]) - 1.2
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        pts = d * rng.uniform(74.0, 80.0, (6, 1))
        if np.any(np.abs(pts[:, 1:]) > 45.0):
            continue
        dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)[np.triu_indices(6, 1)]
        sv = np.linalg.svd(pts - pts.mean(0), compute_uv=False)
        if dist.min() >= 12.0 and sv[2] / sv[0] >= 0.2:
            break
    else:  # pragma: no cover - the acceptance region is large
        raise RuntimeError("skull_phantom: could not place the beads.")
    body = RigidBody(pts, 0.5, name="skull")
    cort = MU_PER_MM["cortical_bone"]
    anatomy = (Capsule((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 84.0, MU_PER_MM["soft_tissue"], 80.0,
                       0.0),
               Capsule((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 80.0, cort, 74.0,
                       MU_PER_MM["soft_tissue"], 0.0),
               Capsule((-10.0, 0.0, -45.0), (20.0, 0.0, -60.0), 30.0, cort, 25.0,
                       MU_PER_MM["trabecular_bone"], 0.4))
    return body, anatomy


def calibration_cage_phantom(**two_plane_kwargs) -> CalibrationCage:
    """A two-plane calibration cage (thesis §1.3.4): `CalibrationCage.two_plane_grid(...)`.

    Default: a 10 × 10 fiducial grid of 10 mm pitch in the plane `z = 0` and a 6 × 5 control
    grid of 15 mm pitch at `z = −100` mm (towards the source), offset so that no control bead
    hides a fiducial bead. Keyword arguments go to
    [`CalibrationCage.two_plane_grid`][diffpose.calibrate.CalibrationCage.two_plane_grid].
    Render it with [`cage_scene`][diffpose.simulate.cage_scene] and `render_frames`.
    """
    return CalibrationCage.two_plane_grid(**two_plane_kwargs)


def cage_scene(cage: CalibrationCage, *, bead_radius_mm: float = 0.5,
               mu_per_mm: float = MU_PER_MM["tantalum"]) -> list[SceneBody]:
    """The cage's beads as two static `SceneBody`s, `"fiducial"` and `"control"`, in world
    (cage) coordinates (identity pose), with 1 mm tantalum beads by default."""
    if not isinstance(cage, CalibrationCage):
        raise TypeError("cage_scene: cage must be a CalibrationCage.")
    r = _check_real(bead_radius_mm, "bead_radius_mm", "cage_scene")
    ident = Pose.identity()
    return [SceneBody("fiducial", np.asarray(cage.fiducial_mm), r, ident, mu_per_mm=mu_per_mm),
            SceneBody("control", np.asarray(cage.control_mm), r, ident, mu_per_mm=mu_per_mm)]


def cage_view_geometry(source_to_fiducial_mm: float = 900.0, sid_mm: float = 1100.0,
                       pixel_spacing_mm: float = 0.2, shape=(1000, 1000)) -> XrayGeometry:
    """A geometry in cage coordinates that views a `two_plane_grid` cage face-on.

    The source lies on the cage's `z` axis at `z = −source_to_fiducial_mm` (the control plate,
    at `z = −100`, is nearer the source), the detector is parallel to the plates at
    `sid_mm` from the source, `u` along `+x` and `v` along `+y`, principal point at the image
    centre.
    """
    d = _check_real(source_to_fiducial_mm, "source_to_fiducial_mm", "cage_view_geometry")
    sid = _check_real(sid_mm, "sid_mm", "cage_view_geometry")
    if sid <= d:
        raise ValueError("cage_view_geometry: the detector must lie beyond the fiducial plate "
                         f"(sid_mm > source_to_fiducial_mm); got {sid} and {d}.")
    g = XrayGeometry.from_sid(sid, pixel_spacing_mm, shape)
    source = np.array([0.0, 0.0, -d])
    origin = np.asarray(g.detector_origin_mm) + source
    return XrayGeometry(source, origin, np.asarray(g.detector_u), np.asarray(g.detector_v),
                        np.asarray(g.pixel_spacing_mm), g.shape)


@dataclasses.dataclass(frozen=True)
class GridPhantom:
    """A planar grid of beads (image-intensifier distortion correction), with its truth.

    Attributes:
        points_mm: `(rows·cols, 3)` bead centres in the grid's frame (the plane `z = 0`,
            centred on the origin, row-major: `x` fastest), mm.
        radius_mm: bead radius, mm.
        spacing_mm: grid pitch, mm.
        shape: `(rows, cols)` of the grid.
        mu_per_mm: bead attenuation per mm.
    """

    points_mm: np.ndarray
    radius_mm: float
    spacing_mm: float
    shape: tuple[int, int]
    mu_per_mm: float

    def scene_body(self, pose: Pose | None = None, name: str = "grid") -> SceneBody:
        """The grid as a `SceneBody` at `pose` (default identity: grid frame = world)."""
        return SceneBody(name, self.points_mm, self.radius_mm,
                         Pose.identity() if pose is None else pose, mu_per_mm=self.mu_per_mm)


def grid_phantom(shape=(15, 15), spacing_mm: float = 10.0, bead_radius_mm: float = 0.5,
                 mu_per_mm: float = MU_PER_MM["tantalum"]) -> GridPhantom:
    """A regular `(rows, cols)` bead grid of pitch `spacing_mm` in the plane `z = 0`.

    Placed against an intensifier (e.g. `Pose.from_rotvec(0, (0, 0, z))` near the detector)
    its image measures the distortion: the truth is the undistorted projection of
    `points_mm`, the rendered beads land on `IntensifierDistortion.distort` of it. (The
    thesis' accuracy grid, §2.2.3, is the same layout with 3.18 mm divots at 20 mm: use
    `grid_phantom((4, 4), 20.0, 1.59)` for its targets.)
    """
    try:
        rows, cols = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise TypeError(f"grid_phantom: shape must be (rows, cols); got {shape!r}.") from None
    if rows < 2 or cols < 2:
        raise ValueError(f"grid_phantom: the grid needs at least 2 × 2 beads; got {shape!r}.")
    pitch = _check_real(spacing_mm, "spacing_mm", "grid_phantom")
    r = _check_real(bead_radius_mm, "bead_radius_mm", "grid_phantom")
    if 2 * r >= pitch:
        raise ValueError("grid_phantom: beads overlap (2 · bead_radius_mm ≥ spacing_mm).")
    x = (np.arange(cols) - (cols - 1) / 2.0) * pitch
    y = (np.arange(rows) - (rows - 1) / 2.0) * pitch
    xx, yy = np.meshgrid(x, y)
    pts = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
    return GridPhantom(pts, r, pitch, (rows, cols), float(mu_per_mm))
