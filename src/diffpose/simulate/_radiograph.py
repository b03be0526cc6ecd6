"""Radiographs of spherical beads over an anatomy-like background, with their truth.

Host-side NumPy + OpenCV (no JAX inside: the renderer feeds experiments, it is not
differentiated). Physics per frame, for every pixel of the detector:

1. **Beads** are spheres. The attenuation line integral of a ray through a sphere of radius
   `r` whose centre lies at perpendicular distance `d` from the ray is `μ · 2√(r² − d²)` (the
   chord length); a ray through the detector at `ρ` pixels from the bead's projected centre
   passes at `d = ρ · z / f` (`z` the bead's depth, `f` the focal length in pixels: the
   magnified radius is `r f / z`). Each pixel averages the transmitted intensity
   `exp(−μ · chord)` over `supersample × supersample` rays spread over the pixel
   (partial-volume edges), and over the exposure (motion blur, below). Only a small patch
   around each bead is rendered. Overlapping beads multiply their pixel transmissions.
2. **Background**: `exp(−A)` with `A` the anatomy-like attenuation of `_anatomy` (a static
   texture plus bone/soft-tissue capsules that move with the bodies).
3. **Detector**: Gaussian PSF (`psf_sigma_px`, applied to the beads' ray samples before the
   pixels integrate them; the background is smooth), scatter / veiling glare (a fraction of
   the primary blurred over ~17 mm), vignetting `1 − vignetting · (ρ/ρ_field)²`, circular field (outside:
   a constant level), optional image-intensifier distortion (`IntensifierDistortion`).
4. **Noise**: quantum noise with variance equal to the expected photon count (Poisson; drawn as
   a Gaussian with the Poisson variance where a pixel expects ≥ 30 photons, unless
   `exact_poisson`) plus Gaussian electronic noise.
5. **Response**: linear in the photon count (`polarity="dark"`: beads dark, the raw
   intensifier/camera image) or inverted (`polarity="bright"`: beads bright, as flat-panel
   displays show them); optional log response; quantised to `bit_depth` bits.

**Motion blur.** An exposure of `exposure_s` seconds centred on each frame time is split into
`S` sub-exposures; the bead centres at each sub-time come from the poses interpolated (or, at
the ends, extrapolated) with the body's velocity between neighbouring frames (rotation along
the geodesic, translation linearly).

**Truth.** `BeadTruth.centres_px` is the perspective projection (`project`) of each bead
centre at the frame time (mid-exposure), passed through the distortion when there is one. The
centroid of a rendered sphere differs from the projection of its centre by less than 1e-4 px
at these magnifications (second-order perspective terms, `~ f x r² / z³`) plus the ray
quadrature error (< 0.006 px for radii of 1.5-6 px with the default PSF, measured by
`tests/test_radiograph.py`); under motion blur with
constant velocity the blurred bead's centroid is the mid-exposure position. With an
intensifier distortion the distortion's Jacobian varies across the bead, which moves the
centroid of a 1 mm bead by up to ~0.02 px near the edge of a 6 % pincushion.

Conventions: mm, radians, seconds; pixels `(u, v)` = (column, row), the centre of the
top-left pixel at (0, 0); poses world-from-body.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Sequence

import cv2
import numpy as np

from ..geometry import Pose, RigidBody, XrayGeometry
from ._anatomy import MU_PER_MM, Capsule, capsule_image, fit_affine, knee_anatomy, \
    static_background
from ._distortion import IntensifierDistortion
from ._knee import KneeSequence

_BIT_DEPTHS = (8, 10, 12, 16)
# Patch half-sizes: every size up to 24 px (little wasted area for the common small beads),
# coarser above (few large spheres).
_BUCKETS = tuple(range(3, 25)) + (28, 32, 40, 48, 64, 80, 96, 128, 160, 192, 256)
_MARGIN_PX = 256
# Below this expected count a pixel's quantum noise is drawn from the exact Poisson law.
_GAUSS_MIN_PHOTONS = 30.0
# Rays per pixel along each axis are raised to ceil(_SS_RADIUS_PX / radius_px) (at most 12)
# for shadows smaller than a 1 mm bead at the knee's magnification.
_SS_RADIUS_PX = 18.5  # canvas margin of the moving-anatomy images (bones entering the field)


def _real(value, name: str, *, lo=None, hi=None, lo_open=False) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"ImagingParams: {name} must be a number; got {value!r}.")
    v = float(value)
    bad = not math.isfinite(v)
    if lo is not None:
        bad |= v <= lo if lo_open else v < lo
    if hi is not None:
        bad |= v > hi
    if bad:
        rng = f"{'(' if lo_open else '['}{lo}, {hi if hi is not None else '∞'}]"
        raise ValueError(f"ImagingParams: {name} must be finite and in {rng}; got {value!r}.")
    return v


@dataclasses.dataclass(frozen=True)
class ImagingParams:
    """How radiographs are formed (see the module docstring for the physics).

    Attributes:
        polarity: `"bright"` (beads bright: inverted, flat-panel display style) or `"dark"`
            (beads dark: the raw intensity, image-intensifier / camera style).
        bit_depth: 8, 10, 12 or 16 bits; frames are `uint8` for 8 bits, else `uint16`.
        photons_per_pixel: expected photon count per pixel of the unattenuated beam at the
            field centre (the dose; quantum noise SD is its square root).
        electronic_noise: SD of the additive electronic noise, in photon-equivalent units.
        exact_poisson: draw exact Poisson counts everywhere (about 10× slower). By default
            pixels expecting 30 photons or more get a Gaussian with the Poisson variance
            (indistinguishable from Poisson there) and the others exact Poisson counts.
        exposure_s: exposure time per frame, seconds (motion blur); 0 for none.
        motion_samples: sub-exposures per frame; `None` picks one per 0.5 px of the fastest
            bead's motion during the exposure (1 to 16).
        psf_sigma_px: SD of the detector's Gaussian point-spread function, pixels (0: none).
        supersample: rays per pixel along each axis (partial-volume edges), 1 to 8; shadows
            smaller than 3.7 px in radius get more (`ceil(18.5 / radius_px)`, at most 12),
            which keeps the centroid of a noise-free bead within 0.006 px of its projected
            centre for radii of 1.5-6 px (with the default PSF; without a PSF the pixels'
            own sampling biases spots under 2 px radius by up to 0.016 px).
        bead_mu_per_mm: default bead attenuation, per mm (tantalum ≈ 5.7 at ~60 keV).
        background: `"anatomy"` (static texture + moving bone capsules), `"texture"`
            (static texture only) or `"flat"` (no background attenuation).
        background_strength: mean attenuation of the static soft-tissue-like part.
        texture_sd: SD of the fine static texture (attenuation units).
        scatter_fraction: scatter / veiling glare as a fraction of the local primary
            intensity (the primary blurred by a ~17 mm Gaussian; a scatter-to-primary ratio;
            lowers bead contrast).
        vignetting: relative intensity loss at the field radius (0: none; intensifiers ~0.3).
        field_radius_px: radius of a circular field of view (intensifier), pixels; `None`:
            the whole rectangular detector.
        field_centre_px: `(u, v)` centre of the circular field; default the image centre.
        outside_level: pixel value outside the circular field, as a fraction of full scale.
        distortion: an `IntensifierDistortion` or `None`.
        response: `"log"` (default: pixel ∝ `ln(I0 / I) + log_offset`, the
            flat-field-corrected line integral, full scale at `log_range`; what flat panels
            display) or `"linear"`
            (pixel ∝ photon count: an intensifier's camera).
        log_range: line integral mapped to full scale by the log response.
        log_offset: line integral shown as pixel 0 is `−log_offset` (scatter makes air
            regions slightly negative; without an offset their noise would be clipped).
        fill_fraction: fraction of full scale that the unattenuated beam reaches (linear);
            `None` (default) leaves 6 noise SDs of headroom below full scale, so that noise
            is not clipped: `photons / (photons + 6·√(photons + electronic_noise²))`.
    """

    polarity: str = "bright"
    bit_depth: int = 12
    photons_per_pixel: float = 4000.0
    electronic_noise: float = 5.0
    exact_poisson: bool = False
    exposure_s: float = 0.003
    motion_samples: int | None = None
    psf_sigma_px: float = 0.5
    supersample: int = 5
    bead_mu_per_mm: float = MU_PER_MM["tantalum"]
    background: str = "anatomy"
    background_strength: float = 0.3
    texture_sd: float = 0.01
    scatter_fraction: float = 0.1
    vignetting: float = 0.0
    field_radius_px: float | None = None
    field_centre_px: tuple[float, float] | None = None
    outside_level: float = 0.0
    distortion: IntensifierDistortion | None = None
    response: str = "log"
    log_range: float = 8.0
    log_offset: float = 0.3
    fill_fraction: float | None = None

    def __post_init__(self):
        if self.polarity not in ("bright", "dark"):
            raise ValueError(f"ImagingParams: polarity must be 'bright' or 'dark'; got "
                             f"{self.polarity!r}.")
        if self.bit_depth not in _BIT_DEPTHS or isinstance(self.bit_depth, bool):
            raise ValueError(f"ImagingParams: bit_depth must be one of {_BIT_DEPTHS}; got "
                             f"{self.bit_depth!r}.")
        if self.background not in ("anatomy", "texture", "flat"):
            raise ValueError("ImagingParams: background must be 'anatomy', 'texture' or "
                             f"'flat'; got {self.background!r}.")
        if self.response not in ("linear", "log"):
            raise ValueError(f"ImagingParams: response must be 'linear' or 'log'; got "
                             f"{self.response!r}.")
        _real(self.photons_per_pixel, "photons_per_pixel", lo=0, lo_open=True)
        _real(self.electronic_noise, "electronic_noise", lo=0)
        _real(self.exposure_s, "exposure_s", lo=0)
        _real(self.psf_sigma_px, "psf_sigma_px", lo=0, hi=20)
        _real(self.bead_mu_per_mm, "bead_mu_per_mm", lo=0)
        _real(self.background_strength, "background_strength", lo=0)
        _real(self.texture_sd, "texture_sd", lo=0)
        _real(self.scatter_fraction, "scatter_fraction", lo=0)
        _real(self.vignetting, "vignetting", lo=0, hi=0.95)
        _real(self.outside_level, "outside_level", lo=0, hi=1)
        _real(self.log_range, "log_range", lo=0, lo_open=True)
        _real(self.log_offset, "log_offset", lo=0)
        if self.fill_fraction is not None:
            _real(self.fill_fraction, "fill_fraction", lo=0, hi=1, lo_open=True)
        if not isinstance(self.exact_poisson, bool):
            raise TypeError("ImagingParams: exact_poisson must be True or False.")
        if (isinstance(self.supersample, bool) or not isinstance(self.supersample, numbers.Integral)
                or not 1 <= self.supersample <= 8):
            raise ValueError(f"ImagingParams: supersample must be an integer in [1, 8]; got "
                             f"{self.supersample!r}.")
        if self.motion_samples is not None and (
                isinstance(self.motion_samples, bool)
                or not isinstance(self.motion_samples, numbers.Integral)
                or not 1 <= self.motion_samples <= 64):
            raise ValueError("ImagingParams: motion_samples must be None or an integer in "
                             f"[1, 64]; got {self.motion_samples!r}.")
        if self.field_radius_px is not None:
            _real(self.field_radius_px, "field_radius_px", lo=0, lo_open=True)
        if self.field_centre_px is not None:
            c = tuple(self.field_centre_px)
            if len(c) != 2:
                raise ValueError("ImagingParams: field_centre_px must be (u, v).")
            for x in c:
                _real(x, "field_centre_px")
        if self.distortion is not None and not isinstance(self.distortion,
                                                          IntensifierDistortion):
            raise TypeError("ImagingParams: distortion must be an IntensifierDistortion or "
                            "None.")

    # --- presets ------------------------------------------------------------------------------
    @classmethod
    def flat_panel(cls, **overrides) -> "ImagingParams":
        """A clinical flat panel (thesis §3.2.3: GE Innova 4100, 12 bits at ≤ 7.5 fps): bright
        beads, no distortion, no vignetting, 4000 photons a pixel unattenuated, 3 ms pulses."""
        return dataclasses.replace(cls(), **overrides)

    @classmethod
    def fluoroscopy(cls, **overrides) -> "ImagingParams":
        """Low-dose cine on the flat panel (thesis §2.2.6: 0.1 mAs, 15 fps, 8 bits).

        0.1 mAs is 1/30 of the 3 mAs of the static images; with 4000 photons a pixel at 3 mAs
        that is about 130 photons a pixel unattenuated (quantum SNR ≈ 11 in air, ≈ 5 behind
        the anatomy), 8-bit output, 10 ms pulses.
        """
        base = cls(bit_depth=8, photons_per_pixel=130.0, electronic_noise=3.0, exposure_s=0.01)
        return dataclasses.replace(base, **overrides)

    @classmethod
    def image_intensifier(cls, shape, **overrides) -> "ImagingParams":
        """An image-intensifier frame (thesis §1.3.1, §2.2.5): dark beads, 10 bits, a circular
        field inscribed in `shape`, 30 % vignetting, 4 % pincushion + 0.01 rad S-distortion,
        strong veiling glare (lower bead contrast), a wider PSF and more texture. The camera's
        automatic brightness control is modelled by the log response (air white, anatomy
        grey, beads dark)."""
        rows, cols = (int(s) for s in shape)
        base = cls(polarity="dark", response="log", log_range=6.0, bit_depth=10,
                   photons_per_pixel=1500.0,
                   electronic_noise=4.0, psf_sigma_px=0.8, scatter_fraction=0.25,
                   texture_sd=0.03, background_strength=0.6, vignetting=0.3,
                   field_radius_px=0.48 * min(rows, cols),
                   distortion=IntensifierDistortion.typical((rows, cols)))
        return dataclasses.replace(base, **overrides)

    @property
    def full_scale(self) -> int:
        """The largest pixel value, `2**bit_depth − 1`."""
        return (1 << self.bit_depth) - 1

    @property
    def digital_per_photon(self) -> float:
        """Pixel value per detected photon in the linear response."""
        fill = self.fill_fraction
        if fill is None:
            n = self.photons_per_pixel
            fill = n / (n + 6.0 * math.sqrt(n + self.electronic_noise ** 2))
        return fill * self.full_scale / self.photons_per_pixel

    @property
    def dtype(self):
        return np.uint8 if self.bit_depth <= 8 else np.uint16


@dataclasses.dataclass(frozen=True)
class SceneBody:
    """One body in a scene: beads (spheres) that move with a pose, and optional anatomy.

    Attributes:
        name: the key of this body's truth.
        markers_mm: `(n,3)` bead centres in the body frame (any `n ≥ 1`; a `RigidBody`
            needs 4, a stylus tip or an occluding ball does not).
        radius_mm: `(n,)` bead radii, mm.
        pose: world-from-body `Pose`, batched over the `T` frames (or unbatched: static).
        mu_per_mm: `(n,)` bead attenuation per mm, or `None` for `ImagingParams.bead_mu_per_mm`.
        anatomy: background `Capsule`s in the body frame, moving with it.
        occluder: its beads hide the beads of other bodies behind them (e.g. a metal ball):
            such beads are flagged not visible in the truth.

    Build with `SceneBody.of(body, pose, ...)` from a `RigidBody`.
    """

    name: str
    markers_mm: np.ndarray
    radius_mm: np.ndarray
    pose: Pose
    mu_per_mm: np.ndarray | None = None
    anatomy: tuple[Capsule, ...] = ()
    occluder: bool = False

    def __post_init__(self):
        m = np.asarray(self.markers_mm, dtype=np.float64)
        if m.ndim != 2 or m.shape[1] != 3 or m.shape[0] < 1 or not np.all(np.isfinite(m)):
            raise ValueError(f"SceneBody {self.name!r}: markers_mm must be finite (n, 3), n ≥ 1; "
                             f"got shape {m.shape}.")
        r = np.broadcast_to(np.asarray(self.radius_mm, dtype=np.float64), (m.shape[0],)).copy()
        if not np.all(np.isfinite(r)) or np.any(r <= 0):
            raise ValueError(f"SceneBody {self.name!r}: radius_mm must be positive.")
        object.__setattr__(self, "markers_mm", m)
        object.__setattr__(self, "radius_mm", r)
        if self.mu_per_mm is not None:
            mu = np.broadcast_to(np.asarray(self.mu_per_mm, dtype=np.float64),
                                 (m.shape[0],)).copy()
            if not np.all(np.isfinite(mu)) or np.any(mu < 0):
                raise ValueError(f"SceneBody {self.name!r}: mu_per_mm must be non-negative.")
            object.__setattr__(self, "mu_per_mm", mu)
        if not isinstance(self.pose, Pose):
            raise TypeError(f"SceneBody {self.name!r}: pose must be a Pose; got "
                            f"{type(self.pose).__name__}.")
        if len(self.pose.batch_shape) > 1:
            raise ValueError(f"SceneBody {self.name!r}: pose must be batched over frames (T,) "
                             f"or unbatched; got batch shape {self.pose.batch_shape}.")
        anatomy = tuple(self.anatomy)
        if not all(isinstance(c, Capsule) for c in anatomy):
            raise TypeError(f"SceneBody {self.name!r}: anatomy must be Capsule objects.")
        object.__setattr__(self, "anatomy", anatomy)

    @classmethod
    def of(cls, body: RigidBody, pose: Pose, *, mu_per_mm=None, anatomy=(), occluder=False,
           name: str | None = None) -> "SceneBody":
        """From a `RigidBody` (its markers and radii) and its pose(s)."""
        if not isinstance(body, RigidBody):
            raise TypeError(f"SceneBody.of: body must be a RigidBody; got {type(body).__name__}.")
        return cls(name if name is not None else body.name, np.asarray(body.markers_mm),
                   np.asarray(body.radius_mm), pose, mu_per_mm, tuple(anatomy), occluder)

    @property
    def num_frames(self) -> int | None:
        return self.pose.batch_shape[0] if self.pose.batch_shape else None


@dataclasses.dataclass(frozen=True)
class BeadTruth:
    """The truth of one body's beads in a rendered sequence (see the module docstring).

    Attributes:
        centres_px: `(T,n,2)` projected bead centres at the frame times (distorted where the
            imaging has an intensifier distortion), pixels `(u, v)`.
        radius_px: `(T,n)` projected (magnified) bead radius, pixels.
        visible: `(T,n)` the whole bead disc lies on the detector (and inside the circular
            field), in front of the source, and no occluder covers any part of it.
        overlapped: `(T,n)` the bead's disc touches another (non-occluder) bead's disc.
    """

    centres_px: np.ndarray
    radius_px: np.ndarray
    visible: np.ndarray
    overlapped: np.ndarray


# --- small NumPy SO(3) helpers -------------------------------------------------------------

def _so3_exp(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    k = np.zeros(w.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    k[..., 1, 0], k[..., 2, 0], k[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    return np.eye(3) + a * k + b * (k @ k)


def _so3_log(r: np.ndarray) -> np.ndarray:
    cos = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(cos)
    v = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                  r[..., 1, 0] - r[..., 0, 1]], -1)
    small = th < 1e-6
    scale = np.where(small, 0.5 + th ** 2 / 12.0, th / (2.0 * np.sin(np.where(small, 1.0, th))))
    return scale[..., None] * v


def _geometry_np(geometry: XrayGeometry) -> dict:
    g = {
        "source": np.asarray(geometry.source_mm, dtype=np.float64),
        "origin": np.asarray(geometry.detector_origin_mm, dtype=np.float64),
        "u": np.asarray(geometry.detector_u, dtype=np.float64),
        "v": np.asarray(geometry.detector_v, dtype=np.float64),
        "spacing": np.asarray(geometry.pixel_spacing_mm, dtype=np.float64),
        "frame": np.asarray(geometry.detector_frame(), dtype=np.float64),
        "pp": np.asarray(geometry.principal_point_px, dtype=np.float64),
        "focal_uv": np.asarray(geometry.focal_length_px(), dtype=np.float64),
    }
    g["focal_px"] = float(np.mean(g["focal_uv"]))
    return g


def _project(g: dict, points: np.ndarray):
    d = points - g["source"]
    c = d @ g["frame"].T
    z = c[..., 2]
    zs = np.where(z > 1e-6, z, 1.0)
    return g["pp"] + g["focal_uv"] * c[..., :2] / zs[..., None], z


def _pose_arrays(pose: Pose, num_frames: int):
    m = np.asarray(pose.as_matrix(), dtype=np.float64)
    if m.ndim == 2:
        m = np.broadcast_to(m, (num_frames, 4, 4))
    return m[:, :3, :3], m[:, :3, 3]


def _sub_exposure_poses(rot, trans, times_s, offsets_s):
    """Poses at `times_s[k] + offsets_s[j]`: `(rot (T,S,3,3), trans (T,S,3))`.

    Velocity between frame `k` and its neighbour on the side of the offset (the other side at
    the ends of the sequence); rotation along the geodesic, translation linear.
    """
    t_count = rot.shape[0]
    s_count = offsets_s.shape[0]
    if t_count == 1 or np.all(offsets_s == 0):
        return (np.broadcast_to(rot[:, None], (t_count, s_count, 3, 3)),
                np.broadcast_to(trans[:, None], (t_count, s_count, 3)))
    idx = np.arange(t_count)
    fwd = np.where(idx < t_count - 1, idx + 1, idx - 1)
    bwd = np.where(idx > 0, idx - 1, idx + 1)
    out_r = np.empty((t_count, s_count, 3, 3))
    out_t = np.empty((t_count, s_count, 3))
    for side, nb in ((1, fwd), (-1, bwd)):
        dt = times_s[nb] - times_s
        w = _so3_log(np.einsum("tji,tjk->tik", rot, rot[nb])) / dt[:, None]
        v = (trans[nb] - trans) / dt[:, None]
        sel = np.flatnonzero(offsets_s >= 0) if side == 1 else np.flatnonzero(offsets_s < 0)
        for j in sel:
            d = offsets_s[j]
            out_r[:, j] = rot @ _so3_exp(w * d)
            out_t[:, j] = trans + v * d
    return out_r, out_t


def _as_scene(scene, params: ImagingParams) -> tuple[list[SceneBody], np.ndarray | None]:
    times = None
    if isinstance(scene, KneeSequence):
        anatomy = knee_anatomy() if params.background == "anatomy" else {}
        items = [SceneBody.of(scene.femur, scene.femur_pose, anatomy=anatomy.get("femur", ())),
                 SceneBody.of(scene.tibia, scene.tibia_pose, anatomy=anatomy.get("tibia", ()))]
        return items, np.asarray(scene.times_s, dtype=np.float64)
    if isinstance(scene, (SceneBody, tuple)) and not (
            isinstance(scene, tuple) and scene and isinstance(scene[0], (SceneBody, tuple))):
        scene = [scene]
    if not isinstance(scene, Sequence) or isinstance(scene, str) or len(scene) == 0:
        raise TypeError("render_frames: scene must be a KneeSequence or a non-empty list of "
                        "SceneBody / (RigidBody, Pose) pairs.")
    items = []
    for item in scene:
        if isinstance(item, SceneBody):
            items.append(item)
        elif (isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], RigidBody)
              and isinstance(item[1], Pose)):
            items.append(SceneBody.of(item[0], item[1]))
        else:
            raise TypeError("render_frames: each scene item must be a SceneBody or a "
                            f"(RigidBody, Pose) pair; got {type(item).__name__}.")
    names = [b.name for b in items]
    if len(set(names)) != len(names):
        raise ValueError(f"render_frames: body names must be unique (they key the truth); got "
                         f"{names}. Give each RigidBody a name.")
    return items, times


def _bucket(h: int) -> int:
    for b in _BUCKETS:
        if h <= b:
            return b
    return int(math.ceil(h / 64.0) * 64)


class Renderer:
    """Frame-by-frame renderer of a scene (`render_frames` wraps it; use it to stream long
    sequences without holding every frame in memory).

    `Renderer(geometry, scene, params, seed, times_s=None)`; `len(renderer)` frames;
    `renderer.frame(k)` the `(rows, cols)` image of frame `k` (deterministic given `seed`,
    in any order); `renderer.truth` the `{name: BeadTruth}`; `renderer.expected(k)` the
    noise-free expected photon counts (float32) of frame `k`.
    """

    def __init__(self, geometry: XrayGeometry, scene, params: ImagingParams | None = None,
                 seed: int = 0, *, times_s=None):
        if not isinstance(geometry, XrayGeometry):
            raise TypeError(f"render_frames: geometry must be an XrayGeometry; got "
                            f"{type(geometry).__name__}.")
        params = ImagingParams() if params is None else params
        if not isinstance(params, ImagingParams):
            raise TypeError("render_frames: params must be an ImagingParams.")
        if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
            raise TypeError(f"render_frames: seed must be a non-negative integer; got {seed!r}.")
        items, scene_times = _as_scene(scene, params)
        counts = {b.num_frames for b in items} - {None}
        if len(counts) > 1:
            raise ValueError(f"render_frames: all bodies need the same number of frames; got "
                             f"{sorted(counts)}.")
        num_frames = counts.pop() if counts else 1
        if times_s is None:
            times_s = scene_times
        if times_s is not None:
            times_s = np.asarray(times_s, dtype=np.float64).reshape(-1)
            if times_s.shape != (num_frames,) or not np.all(np.isfinite(times_s)):
                raise ValueError(f"render_frames: times_s must be {num_frames} finite times; got "
                                 f"shape {times_s.shape}.")
            if num_frames > 1 and np.any(np.diff(times_s) <= 0):
                raise ValueError("render_frames: times_s must increase strictly.")
        elif num_frames > 1 and params.exposure_s > 0:
            raise ValueError("render_frames: motion blur needs the frame times: pass times_s "
                             "(seconds) or set ImagingParams(exposure_s=0).")
        self.geometry, self.params, self.items = geometry, params, items
        self.num_frames = num_frames
        self.times_s = times_s
        self.shape = geometry.shape
        g = self._g = _geometry_np(geometry)
        rows, cols = self.shape
        ss_seed = np.random.SeedSequence(int(seed))
        bg_seed, noise_seed = ss_seed.spawn(2)
        self._noise_seeds = np.random.default_rng(noise_seed).integers(
            0, 2 ** 31 - 1, size=num_frames)
        self._noise_rng_seed = noise_seed

        # Bead table over all bodies.
        self._body_slices, start = {}, 0
        radius, mu, occl = [], [], []
        for b in items:
            n = b.markers_mm.shape[0]
            self._body_slices[b.name] = slice(start, start + n)
            start += n
            radius.append(b.radius_mm)
            mu.append(b.mu_per_mm if b.mu_per_mm is not None else np.full(
                n, params.bead_mu_per_mm))
            occl.append(np.full(n, b.occluder))
        self._radius = np.concatenate(radius)
        self._mu = np.concatenate(mu)
        self._occluder = np.concatenate(occl)
        poses = [_pose_arrays(b.pose, num_frames) for b in items]
        self._poses = poses

        # Bead centres at mid-exposure and over the sub-exposures.
        self._centres = np.concatenate([
            np.einsum("tij,nj->tni", r, b.markers_mm) + t[:, None]
            for (r, t), b in zip(poses, items)], axis=1)  # (T, K, 3)
        uv, z = _project(g, self._centres)
        rad_px = self._radius * g["focal_px"] / np.where(z > 1e-6, z, np.inf)
        self._offsets = self._exposure_offsets(uv)
        sub = []
        for (r, t), b in zip(poses, items):
            rr, tt = _sub_exposure_poses(r, t, times_s if times_s is not None else
                                         np.arange(num_frames, dtype=np.float64),
                                         self._offsets)
            sub.append(np.einsum("tsij,nj->tsni", rr, b.markers_mm) + tt[:, :, None])
        self._sub_centres = np.concatenate(sub, axis=2)  # (T, S, K, 3)
        self._depth_ok = z > 1e-6
        self._truth_uv = uv if params.distortion is None else params.distortion.distort(uv)
        self._radius_px = rad_px
        self.truth = self._make_truth()

        # Static per-pixel maps.
        field = np.ones(self.shape, np.float32)
        vv, uu = np.mgrid[0:rows, 0:cols].astype(np.float32)
        fc = params.field_centre_px or ((cols - 1) / 2.0, (rows - 1) / 2.0)
        rho = np.hypot(uu - fc[0], vv - fc[1])
        if params.field_radius_px is not None:
            field = np.clip(params.field_radius_px + 0.5 - rho, 0.0, 1.0).astype(np.float32)
            norm_r = params.field_radius_px
        else:
            norm_r = float(np.hypot(cols / 2.0, rows / 2.0))
        gain = field * np.float32(params.photons_per_pixel)
        if params.vignetting > 0:
            gain *= (1.0 - params.vignetting * np.minimum(rho / norm_r, 1.0) ** 2)
        self._gain = gain.astype(np.float32)
        self._log_gain = np.log(np.maximum(self._gain, np.float32(1e-6))).astype(np.float32)
        self._outside = np.flatnonzero(field.ravel() < 0.5)
        self._inside_u8 = (field > 0).astype(np.uint8)
        self._inside_flat = field.ravel() >= 0.5

        bg_rng = np.random.default_rng(bg_seed)
        if params.background == "flat":
            self._neg_static = np.zeros(self.shape, np.float32)
        else:
            self._neg_static = -static_background(self.shape, bg_rng,
                                             strength=params.background_strength,
                                             texture_sd=params.texture_sd)
        self._moving = []
        if params.background == "anatomy":
            for (r, t), b in zip(poses, items):
                if not b.anatomy:
                    continue
                ref = np.eye(4)
                ref[:3, :3], ref[:3, 3] = r[0], t[0]
                canvas = capsule_image(self.shape, b.anatomy, ref, g, bg_rng,
                                       margin_px=_MARGIN_PX)
                # Warped at half resolution (4x cheaper; the capsules are smooth), then one
                # upsampling of the sum: half-res pixel x_h = (x + 0.5) / 2 - 0.5.
                half = cv2.resize(canvas, ((canvas.shape[1] + 1) // 2,
                                           (canvas.shape[0] + 1) // 2),
                                  interpolation=cv2.INTER_AREA)
                aff = self._anatomy_affines(b, r, t)
                aff_h = aff.copy()
                aff_h[:, :, 2] = (aff[:, :, :2] @ np.array([0.5, 0.5]) + aff[:, :, 2] - 0.5) / 2
                self._moving.append((half, aff_h))
        self._z = np.empty(self.shape, np.float32)

    # --- set-up helpers ---------------------------------------------------------------------
    def _exposure_offsets(self, uv) -> np.ndarray:
        p = self.params
        if p.exposure_s == 0 or self.num_frames == 1:
            return np.zeros(1)
        if p.motion_samples is not None:
            s = p.motion_samples
        else:
            dt = np.diff(self.times_s)
            step = np.linalg.norm(np.diff(uv, axis=0), axis=-1) / dt[:, None]  # px/s
            step = step[np.isfinite(step)]
            speed = float(step.max()) if step.size else 0.0
            s = int(np.clip(math.ceil(speed * p.exposure_s / 0.5), 1, 16))
        return ((np.arange(s) + 0.5) / s - 0.5) * p.exposure_s

    def _anatomy_affines(self, b: SceneBody, rot, trans) -> np.ndarray:
        pts = [b.markers_mm]
        for c in b.anatomy:
            for e in (np.asarray(c.start_mm), np.asarray(c.end_mm)):
                pts.append(e + c.radius_mm * np.concatenate([np.eye(3), -np.eye(3)]))
        pts = np.concatenate(pts)
        world = np.einsum("tij,nj->tni", rot, pts) + trans[:, None]
        uv, z = _project(self._g, world)
        uv = np.where((z > 1e-6)[..., None], uv, np.nan)
        m = _MARGIN_PX
        out = np.empty((self.num_frames, 2, 3))
        for k in range(self.num_frames):
            a = fit_affine(uv[0], uv[k])
            # canvas pixel x_c = reference image pixel + m
            out[k, :, :2] = a[:, :2]
            out[k, :, 2] = a[:, 2] - a[:, :2] @ np.array([m, m], dtype=np.float64)
        return out

    def _make_truth(self) -> dict[str, BeadTruth]:
        rows, cols = self.shape
        uv, r = self._truth_uv, self._radius_px
        ok = self._depth_ok & np.all(np.isfinite(uv), -1)
        inside = ok & (uv[..., 0] - r >= -0.5) & (uv[..., 0] + r <= cols - 0.5) \
            & (uv[..., 1] - r >= -0.5) & (uv[..., 1] + r <= rows - 0.5)
        p = self.params
        if p.field_radius_px is not None:
            fc = p.field_centre_px or ((cols - 1) / 2.0, (rows - 1) / 2.0)
            inside &= np.hypot(uv[..., 0] - fc[0], uv[..., 1] - fc[1]) + r <= p.field_radius_px
        dist = np.linalg.norm(uv[:, :, None] - uv[:, None, :], axis=-1)
        touch = dist < r[:, :, None] + r[:, None, :]
        body_of = np.empty(uv.shape[1], np.int64)
        for i, sl in enumerate(self._body_slices.values()):
            body_of[sl] = i
        other_body = body_of[:, None] != body_of[None, :]
        occluded = np.any(touch & self._occluder[None, None, :] & other_body[None], axis=-1)
        k_idx = np.arange(uv.shape[1])
        not_self = k_idx[:, None] != k_idx[None, :]
        overlapped = np.any(touch & ~self._occluder[None, None, :] & not_self[None], axis=-1)
        visible = inside & ~occluded
        out = {}
        for name, sl in self._body_slices.items():
            out[name] = BeadTruth(centres_px=np.where(ok[:, sl, None], uv[:, sl], np.nan),
                                  radius_px=r[:, sl], visible=visible[:, sl],
                                  overlapped=overlapped[:, sl])
        return out

    def __len__(self) -> int:
        return self.num_frames

    # --- per frame ----------------------------------------------------------------------------
    def _log_transmission(self, k: int) -> np.ndarray:
        """`−A`, minus the total attenuation (background and beads) of frame `k`."""
        rows, cols = self.shape
        if self._moving:
            size_h = ((cols + 1) // 2, (rows + 1) // 2)
            acc = None
            for canvas, affines in self._moving:
                warped = cv2.warpAffine(canvas, affines[k], size_h, flags=cv2.INTER_LINEAR,
                                        borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
                acc = warped if acc is None else cv2.add(acc, warped)
            a = cv2.subtract(self._neg_static, cv2.resize(acc, (cols, rows),
                                                          interpolation=cv2.INTER_LINEAR))
        else:
            a = self._neg_static.copy()
        if self.params.distortion is not None and not self.params.distortion.is_identity:
            mu, mv = self.params.distortion.remap_maps(self.shape)
            a = cv2.remap(a, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        self._add_beads(a, k)
        return a

    def _add_beads(self, a: np.ndarray, k: int) -> None:
        p, g = self.params, self._g
        rows, cols = self.shape
        centres = self._sub_centres[k]  # (S, K, 3)
        uv_s, z_s = _project(g, centres)
        ok = np.all(z_s > 1e-6, axis=0)
        dist = p.distortion if (p.distortion is not None
                                and not p.distortion.is_identity) else None
        if dist is not None:
            uv_s = dist.distort(uv_s)
        mid = self._truth_uv[k]
        r_px = self._radius_px[k]
        pad = 1.0 if dist is None else 1.0 + abs(dist.k1) + abs(dist.k2) + 0.05
        spread = np.max(np.linalg.norm(uv_s - mid[None], axis=-1), axis=0)
        half = np.ceil(r_px * pad * 1.05 + spread + 4.0 * p.psf_sigma_px + 1.5)
        centre_px = np.rint(mid)
        ok &= np.all(np.isfinite(mid), -1) & (self._mu > 0)
        ok &= (centre_px[:, 0] + half >= 0) & (centre_px[:, 0] - half <= cols - 1) \
            & (centre_px[:, 1] + half >= 0) & (centre_px[:, 1] - half <= rows - 1)
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            return
        buckets = np.array([_bucket(int(h)) for h in half[idx]])
        for h in np.unique(buckets):
            sel = idx[buckets == h]
            # Small shadows need finer rays for a sub-0.01 px centroid (see `supersample`).
            r_min = float(np.min(r_px[sel]))
            ss = max(p.supersample, min(12, int(math.ceil(_SS_RADIUS_PX / max(r_min, 1e-3)))))
            sub = (np.arange(ss) + 0.5) / ss - 0.5
            trans = self._patch_transmission(centres[:, sel], centre_px[sel], int(h), sub, dist,
                                             self._radius[sel], self._mu[sel])
            log_t = np.log(np.clip(trans, 1e-12, 1.0)).astype(np.float32)
            for j, bead in enumerate(sel):
                u0, v0 = int(centre_px[bead, 0]) - h, int(centre_px[bead, 1]) - h
                u1, v1 = u0 + 2 * h + 1, v0 + 2 * h + 1
                cu0, cv0, cu1, cv1 = max(u0, 0), max(v0, 0), min(u1, cols), min(v1, rows)
                if cu0 >= cu1 or cv0 >= cv1:
                    continue
                a[cv0:cv1, cu0:cu1] += log_t[j, cv0 - v0:cv1 - v0, cu0 - u0:cu1 - u0]

    def _patch_transmission(self, centres, centre_px, h, sub, dist, radius, mu):
        """Pixel-averaged transmission `(k, P, P)` of `k` beads on `P = 2h+1` pixel patches.

        The shadow of a sphere is the circle of the magnified radius around its projected
        centre: a ray at detector distance `ρ` (pixels) from the projected centre passes at
        `d = ρ · z / f` from the sphere's centre (`z` its depth, `f` the focal length in
        pixels) and its chord is `2√(r² − d²)`. (The exact perspective shadow is an ellipse
        elongated by `1/cos θ` off-axis, < 0.6 % at the 6° half-angle of a 20 cm field at
        1100 mm, and symmetric about the projected centre to ~1e-4 px.)
        """
        g, p = self._g, self.params
        ss = sub.shape[0]
        size = 2 * h + 1
        off = (np.arange(-h, h + 1)[:, None] + sub[None, :]).reshape(-1)  # (P·ss,)
        uv_s, z_s = _project(g, centres)  # (S, k, 2), (S, k)
        mm_u = (z_s / g["focal_uv"][0])[..., None]  # object-plane mm per pixel at the bead
        mm_v = (z_s / g["focal_uv"][1])[..., None]
        r2 = (radius ** 2)[None, :, None, None]
        if dist is None:
            qu = centre_px[:, 0, None] + off[None]  # (k, P·ss)
            qv = centre_px[:, 1, None] + off[None]
            du = ((qu[None] - uv_s[..., 0:1]) * mm_u).astype(np.float32)  # (S, k, P·ss)
            dv = ((qv[None] - uv_s[..., 1:2]) * mm_v).astype(np.float32)
            rem = r2.astype(np.float32) - dv[..., :, None] ** 2 - du[..., None, :] ** 2
        else:
            # The distortion is smooth: over a bead's patch its inverse is a quadratic in the
            # offset from the patch centre to ~1e-4 px (the cubic terms of a few-percent
            # pincushion over ±h pixels), fitted to a 5 × 5 lattice of exact inverses.
            o5 = np.linspace(-h, h, 5)
            ou, ov = (x.ravel() for x in np.meshgrid(o5, o5))
            design = np.stack([np.ones_like(ou), ou, ov, ou * ou, ou * ov, ov * ov], 1)
            pts = centre_px[:, None, :] + np.stack([ou, ov], 1)[None]
            ideal = dist.undistort(pts) - centre_px[:, None, :]  # (k, 25, 2), relative
            coef = np.einsum("pq,kqc->kpc", np.linalg.pinv(design), ideal)  # (k, 6, 2)
            du_, dv_ = off[None, None, :], off[None, :, None]  # ray offsets along u, v
            rem = r2.astype(np.float32)
            for c, mm in ((0, mm_u), (1, mm_v)):
                a = coef[:, :, c, None, None]
                ideal_c = (a[:, 0] + a[:, 1] * du_ + a[:, 2] * dv_ + a[:, 3] * du_ * du_
                           + a[:, 4] * du_ * dv_ + a[:, 5] * dv_ * dv_)  # (k, v, u)
                d = ((ideal_c[None] - (uv_s[..., c] - centre_px[None, :, c])[..., None, None])
                     * mm[..., None]).astype(np.float32)
                rem = rem - d * d
        np.maximum(rem, np.float32(0.0), out=rem)
        np.sqrt(rem, out=rem)
        rem *= (-2.0 * mu)[None, :, None, None].astype(np.float32)
        np.exp(rem, out=rem)
        tr = rem.mean(axis=0) if rem.shape[0] > 1 else rem[0]  # (k, P·ss, P·ss)
        if p.psf_sigma_px > 0:
            # The PSF acts on the continuous image, before the pixels integrate it: blur the
            # supersampled absorption, then average over each pixel. (Blurring the pixel
            # image instead would keep the pixel-sampling bias of spots of 1-2 px radius.)
            # All beads' patches stacked into one tall image and blurred at once: each patch
            # has a margin of > 4 PSF SDs + 1.5 px where the absorption is zero, so what
            # leaks between neighbours is a Gaussian tail of < 1e-4 of the bead's edge.
            k, n = tr.shape[0], off.size
            sigma = p.psf_sigma_px * ss  # in ray samples
            ksize = 2 * int(math.ceil(4.0 * sigma)) + 1
            a = np.ascontiguousarray(1.0 - tr, dtype=np.float32).reshape(k * n, n)
            a = cv2.GaussianBlur(a, (ksize, ksize), sigma, sigmaY=sigma,
                                 borderType=cv2.BORDER_CONSTANT)
            tr = 1.0 - a.reshape(k, n, n)
        else:
            tr = tr.astype(np.float32)
        # Average the rays of each pixel: an exact ss × ss block mean (INTER_AREA, integer
        # factor) over all beads' patches at once.
        k, n = tr.shape[0], off.size
        tr = cv2.resize(np.ascontiguousarray(tr).reshape(k * n, n), (size, k * size),
                        interpolation=cv2.INTER_AREA).reshape(k, size, size)
        return tr.astype(np.float64)

    def expected(self, k: int) -> np.ndarray:
        """Noise-free expected photon counts `(rows, cols)` float32 of frame `k`."""
        k = self._check_index(k)
        a = self._log_transmission(k)
        cv2.exp(a, a)
        if self.params.scatter_fraction > 0:
            cv2.add(a, self._scatter(a), dst=a)
        return cv2.multiply(a, self._gain, dst=a)

    def _scatter(self, transmission: np.ndarray) -> np.ndarray:
        """Scatter / veiling glare: `scatter_fraction` × the primary blurred by a broad
        Gaussian (SD 1/12 of the image's smaller side, ~17 mm on a 20 cm detector), computed
        on an 8× coarser grid."""
        rows, cols = self.shape
        f = 8
        small = cv2.resize(transmission, (max(1, cols // f), max(1, rows // f)),
                           interpolation=cv2.INTER_AREA)
        sigma = min(rows, cols) / 12.0 / f
        # reflect at the image edges so that the scatter level does not drop there
        small = cv2.GaussianBlur(small, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
        cv2.multiply(small, self.params.scatter_fraction, dst=small)
        return cv2.resize(small, (cols, rows), interpolation=cv2.INTER_LINEAR)

    def _check_index(self, k) -> int:
        if isinstance(k, bool) or not isinstance(k, numbers.Integral):
            raise TypeError(f"Renderer: frame index must be an integer; got {k!r}.")
        k = int(k)
        if not -self.num_frames <= k < self.num_frames:
            raise IndexError(f"Renderer: frame {k} out of range for {self.num_frames} frames.")
        return k % self.num_frames

    def frame(self, k: int) -> np.ndarray:
        """The quantised image `(rows, cols)` of frame `k` (`uint8` or `uint16`)."""
        k = self._check_index(k)
        p = self.params
        lam = self.expected(k)
        if p.exact_poisson:
            rng = np.random.default_rng(int(self._noise_seeds[k]))
            counts = rng.poisson(lam).astype(np.float32)
            if p.electronic_noise > 0:
                counts += (p.electronic_noise * rng.standard_normal(
                    lam.shape, dtype=np.float32))
        else:
            cv2.setRNGSeed(int(self._noise_seeds[k]))
            z = self._z
            cv2.randn(z, 0.0, 1.0)
            lam_min = cv2.minMaxLoc(lam, mask=self._inside_u8)[0]
            low = None
            if lam_min < _GAUSS_MIN_PHOTONS:
                low = np.flatnonzero(lam.ravel() < _GAUSS_MIN_PHOTONS)
                low = low[self._inside_flat[low]]  # outside the field is overwritten anyway
                low_lam = lam.ravel()[low]
            sd = cv2.add(lam, p.electronic_noise ** 2)
            cv2.sqrt(sd, sd)
            counts = cv2.add(lam, cv2.multiply(sd, z, dst=sd), dst=lam)
            if low is not None and low.size:
                # Exact Poisson where the Gaussian approximation is poor (few photons).
                rng = np.random.default_rng(int(self._noise_seeds[k]))
                counts.ravel()[low] = (rng.poisson(low_lam)
                                       + np.float32(p.electronic_noise) * z.ravel()[low])
        full = float(p.full_scale)
        depth = cv2.CV_8U if p.dtype == np.uint8 else cv2.CV_16U
        # pixel = offset + scale · x with x the count (linear) or ln(I0 / count) (log); one
        # OpenCV pass computes, rounds and saturates below 0 (and above 255 for 8 bits).
        inverted = (p.polarity == "bright") == (p.response == "linear")
        offset = full if inverted else 0.0
        if p.response == "linear":
            scale = -p.digital_per_photon if inverted else p.digital_per_photon
            val = cv2.addWeighted(counts, scale, counts, 0.0, offset, dtype=depth)
        else:
            cv2.max(counts, 1e-3, dst=counts)
            cv2.log(counts, counts)
            scale = full / (p.log_range + p.log_offset)
            if inverted:
                scale = -scale
            # scale · (ln I0 − ln count + log_offset) + offset
            val = cv2.addWeighted(self._log_gain, scale, counts, -scale,
                                  offset + scale * p.log_offset, dtype=depth)
        if depth == cv2.CV_16U and p.bit_depth < 16:
            cv2.min(val, full, dst=val)
        if self._outside.size:
            val.ravel()[self._outside] = int(round(p.outside_level * full))
        return val


def render_frames(geometry: XrayGeometry, scene, params: ImagingParams | None = None,
                  seed: int = 0, *, times_s=None) -> tuple[np.ndarray, dict[str, BeadTruth]]:
    """Render a radiograph sequence of beads: `(frames (T,rows,cols), {name: BeadTruth})`.

    Args:
        geometry: the `XrayGeometry` (its `shape` is the frame size).
        scene: a `KneeSequence` (femur and tibia with the knee's moving anatomy and its frame
            times), or a list of `SceneBody` / `(RigidBody, Pose)` pairs with poses batched
            over the same `T` frames (or unbatched, static).
        params: `ImagingParams` (default: the flat panel).
        seed: seeds the background texture and the noise (frames are reproducible).
        times_s: `(T,)` frame times in seconds (for motion blur; taken from a `KneeSequence`).

    Returns the frames (`uint8` for 8 bits, else `uint16`) and, per body name, the
    [`BeadTruth`][diffpose.simulate.BeadTruth]. See the module docstring for the physics and
    what the truth means. About 10-20 ms a 1000 × 1000 frame with 16 beads
    (`benchmarks/bench_render.py`).
    """
    r = Renderer(geometry, scene, params, seed, times_s=times_s)
    rows, cols = r.shape
    frames = np.empty((len(r), rows, cols), dtype=r.params.dtype)
    for k in range(len(r)):
        frames[k] = r.frame(k)
    return frames, r.truth
