"""Anatomy-like background attenuation for the radiograph renderer (host-side NumPy + OpenCV).

The background is a *texture*, not a projection of a 3D anatomical model: it gives detection
the local gradients, edges and fine texture of real radiographs at a cost of a few milliseconds
a frame. Two parts:

- a static part (`static_background`): smooth soft-tissue-like attenuation plus band-pass
  filtered noise, drawn once per sequence;
- per body, `Capsule`s in the body frame (bone shafts with a cortical shell, condyles, the
  soft tissue around them), drawn once at a reference pose and then moved with the body in
  every frame by the 2D affine map that best carries the body's projected points from the
  reference frame to that frame (`cv2.warpAffine`). The affine map follows the in-plane motion
  exactly and out-of-plane rotations approximately, which is all a background needs.

Attenuation is dimensionless (`μ × path length`), in the convention `I = I0 · exp(−A)`.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import cv2
import numpy as np

# Approximate linear attenuation coefficients at an effective energy of about 60 keV (values
# rounded from the NIST XCOM mass attenuation coefficients times the density), per mm.
MU_PER_MM = {
    "soft_tissue": 0.021,
    "cortical_bone": 0.060,
    "trabecular_bone": 0.030,
    "tantalum": 5.7,
    "tungsten_carbide": 5.5,
    "stainless_steel": 0.95,
    "acrylic": 0.024,
}


@dataclasses.dataclass(frozen=True)
class Capsule:
    """A capsule (cylinder with hemispherical ends) in a body's frame, for the background.

    Attributes:
        start_mm, end_mm: `(3,)` axis end points in the body frame, mm (equal for a sphere).
        radius_mm: outer radius, mm.
        mu_per_mm: linear attenuation of the outer shell (e.g. cortical bone), per mm.
        inner_radius_mm: radius of the inner core (0: solid), mm.
        inner_mu_per_mm: attenuation of the core (e.g. trabecular bone / marrow), per mm.
        texture: relative amplitude of the fine (trabecular-like) texture inside the core.

    The projected path length is computed as if the axis were parallel to the detector
    (`2√(R² − d²)` at distance `d` from the axis), which is what a background texture needs.
    """

    start_mm: tuple[float, float, float]
    end_mm: tuple[float, float, float]
    radius_mm: float
    mu_per_mm: float = MU_PER_MM["cortical_bone"]
    inner_radius_mm: float = 0.0
    inner_mu_per_mm: float = MU_PER_MM["trabecular_bone"]
    texture: float = 0.0

    def __post_init__(self):
        for name in ("start_mm", "end_mm"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"Capsule: {name} must be 3 finite numbers (mm); got "
                                 f"{getattr(self, name)!r}.")
            object.__setattr__(self, name, tuple(float(x) for x in v))
        for name in ("radius_mm", "mu_per_mm", "inner_radius_mm", "inner_mu_per_mm", "texture"):
            x = getattr(self, name)
            if isinstance(x, bool) or not isinstance(x, numbers.Real) or not math.isfinite(x) \
                    or x < 0:
                raise ValueError(f"Capsule: {name} must be a non-negative finite number; got "
                                 f"{x!r}.")
        if self.radius_mm <= 0:
            raise ValueError(f"Capsule: radius_mm must be positive; got {self.radius_mm!r}.")
        if self.inner_radius_mm >= self.radius_mm:
            raise ValueError("Capsule: inner_radius_mm must be smaller than radius_mm.")


def _band_noise(rng: np.random.Generator, shape, sigma_px: float) -> np.ndarray:
    """Zero-mean, unit-SD Gaussian-filtered white noise of correlation length ~`sigma_px`."""
    rows, cols = shape
    # Draw at a lower resolution for long correlation lengths (cheaper, same statistics).
    step = max(1, int(sigma_px // 4))
    small = rng.standard_normal((rows // step + 2, cols // step + 2)).astype(np.float32)
    small = cv2.GaussianBlur(small, (0, 0), max(sigma_px / step, 0.5))
    noise = cv2.resize(small, (cols + 2 * step, rows + 2 * step), interpolation=cv2.INTER_CUBIC)
    noise = noise[step:step + rows, step:step + cols]
    sd = float(noise.std())
    return (noise - float(noise.mean())) / (sd if sd > 0 else 1.0)


def static_background(shape, rng: np.random.Generator, *, strength: float,
                      texture_sd: float) -> np.ndarray:
    """`(rows, cols)` float32 static attenuation: smooth tissue-like hills plus fine texture.

    `strength` scales the smooth part (its mean is about `strength`, e.g. 1.0 ≈ 5 cm of soft
    tissue); `texture_sd` is the SD of the fine texture (attenuation units).
    """
    rows, cols = shape
    scale = min(rows, cols)
    smooth = 0.6 * _band_noise(rng, shape, 0.15 * scale) + 0.3 * _band_noise(rng, shape,
                                                                            0.05 * scale)
    a = strength * (1.0 + 0.25 * smooth)
    if texture_sd > 0:
        a = a + texture_sd * (0.7 * _band_noise(rng, shape, 1.5) + 0.7 * _band_noise(
            rng, shape, 4.0))
    return np.maximum(a, 0.0).astype(np.float32)


def capsule_image(shape, capsules, world_from_body: np.ndarray, geometry_np: dict,
                  rng: np.random.Generator, *, margin_px: int) -> np.ndarray:
    """Attenuation of `capsules` at one pose, on a canvas enlarged by `margin_px` on each side.

    `world_from_body (4,4)`; `geometry_np` holds the NumPy geometry (see `_radiograph`). Canvas
    pixel `(i, j)` is image pixel `(u, v) = (j - margin_px, i - margin_px)`.
    """
    rows, cols = shape[0] + 2 * margin_px, shape[1] + 2 * margin_px
    # A coarse grid (every 2nd pixel) is enough for these smooth shapes; resized at the end.
    step = 2
    us = (np.arange(0, cols, step, dtype=np.float64) - margin_px)
    vs = (np.arange(0, rows, step, dtype=np.float64) - margin_px)
    uu, vv = np.meshgrid(us, vs)
    total = np.zeros(uu.shape, np.float64)
    rot, trans = world_from_body[:3, :3], world_from_body[:3, 3]
    for cap in capsules:
        ends = np.stack([rot @ np.asarray(cap.start_mm) + trans,
                         rot @ np.asarray(cap.end_mm) + trans])
        px, depth = project_np(geometry_np, ends)
        mid_depth = float(np.mean(depth))
        if mid_depth <= 0:
            continue
        mm_per_px = mid_depth / geometry_np["focal_px"]  # object-plane mm per pixel
        a, b = px[0], px[1]
        ab = b - a
        L2 = float(ab @ ab)
        du, dv = uu - a[0], vv - a[1]
        if L2 > 0:
            s = np.clip((du * ab[0] + dv * ab[1]) / L2, 0.0, 1.0)
            du, dv = du - s * ab[0], dv - s * ab[1]
        d_mm = np.hypot(du, dv) * mm_per_px
        outer = 2.0 * np.sqrt(np.maximum(cap.radius_mm ** 2 - d_mm ** 2, 0.0))
        if cap.inner_radius_mm > 0:
            inner = 2.0 * np.sqrt(np.maximum(cap.inner_radius_mm ** 2 - d_mm ** 2, 0.0))
        else:
            inner = np.zeros_like(outer)
        core = cap.inner_mu_per_mm * inner
        if cap.texture > 0:
            tex = _band_noise(rng, uu.shape, 1.5) * 0.5 + _band_noise(rng, uu.shape, 3.0) * 0.5
            core = core * (1.0 + cap.texture * tex)
        total += cap.mu_per_mm * (outer - inner) + core
    img = cv2.resize(total.astype(np.float32), (cols, rows), interpolation=cv2.INTER_LINEAR)
    return np.maximum(img, 0.0)


def project_np(geometry_np: dict, points_world: np.ndarray):
    """The renderer's projection: `(pixels (…,2), depth (…,))`, the pinhole map of
    `diffpose.geometry.projection.project_points` in NumPy (points on or behind the source
    plane get finite placeholder pixels; their depth says so).

    A NumPy twin for speed: the renderer projects arrays of a new shape for every patch-size
    bucket and sequence length, and eager JAX compiles each of its operations per new shape
    (measured: 0.41-0.45 s per new shape against 0.1-0.4 ms here; under `jax.jit` 80 ms per
    shape). Tested against `project` in `tests/test_radiograph.py`."""
    d = points_world - geometry_np["source"]
    c = d @ geometry_np["frame"].T
    z = c[..., 2]
    zs = np.where(z > 1e-6, z, 1.0)
    return geometry_np["pp"] + geometry_np["focal_uv"] * c[..., :2] / zs[..., None], z


def fit_affine(src_px: np.ndarray, dst_px: np.ndarray) -> np.ndarray:
    """Least-squares 2D affine `(2,3)` with `dst ≈ M @ [src; 1]` from `(k,2)` point pairs."""
    ok = np.all(np.isfinite(src_px), -1) & np.all(np.isfinite(dst_px), -1)
    src, dst = src_px[ok], dst_px[ok]
    if src.shape[0] < 3:
        return np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    a = np.concatenate([src, np.ones((src.shape[0], 1))], 1)
    m, *_ = np.linalg.lstsq(a, dst, rcond=None)
    return m.T


def knee_anatomy() -> dict[str, tuple[Capsule, ...]]:
    """Background capsules for the knee phantom, in the anatomical frames of `knee_phantom`.

    Femur (`x` medial-lateral, `y` anterior, `z` proximal, origin on the flexion axis): the
    shaft (cortex + textured marrow), the condyles (a capsule along the flexion axis, i.e.
    along the beam in the medial-lateral view) and the thigh's soft tissue. Tibia (origin at
    the plateau): shaft, plateau, fibula and the shank's soft tissue. Sizes are those of an
    adult knee, rounded.
    """
    soft, cort, trab = (MU_PER_MM[k] for k in ("soft_tissue", "cortical_bone",
                                                "trabecular_bone"))
    femur = (
        Capsule((0.0, 0.0, 25.0), (0.0, 0.0, 400.0), 45.0, soft),
        Capsule((0.0, 2.0, 40.0), (0.0, 6.0, 400.0), 14.0, cort, 9.5, trab, 0.08),
        Capsule((-22.0, 0.0, 0.0), (22.0, 0.0, 0.0), 23.0, cort, 21.0, trab, 0.1),
    )
    tibia = (
        Capsule((0.0, 0.0, -30.0), (0.0, 0.0, -400.0), 42.0, soft),
        Capsule((0.0, 0.0, -40.0), (0.0, -3.0, -400.0), 15.0, cort, 10.5, trab, 0.08),
        Capsule((0.0, -20.0, -14.0), (0.0, 18.0, -14.0), 13.0, cort, 11.5, trab, 0.1),
        Capsule((-8.0, -22.0, -35.0), (-8.0, -24.0, -400.0), 7.0, cort, 4.0, trab, 0.05),
    )
    return {"femur": femur, "tibia": tibia}
