"""Image-intensifier geometric distortion (pincushion + S-distortion) as a pixel-coordinate map.

Host-side NumPy. The model maps *ideal* pixel coordinates `p` (where the perspective projection
of [`project`][diffpose.project] lands on a flat detector) to *distorted* pixel coordinates `q`
(where an image intensifier shows that point), thesis §1.3.1:

$$ q = c + R\\big(\\phi(\\rho)\\big)\\,(p - c)\\,\\big(1 + k_1 \\rho^2 + k_2 \\rho^4\\big),
   \\qquad \\rho = |p - c| / r_0, \\quad \\phi(\\rho) = s\\,\\rho^2 $$

- pincushion: `k1 > 0` stretches the periphery (the curved input phosphor);
- S-distortion: a rotation by an angle `s ρ²` (radians) that grows with the radius, which bends
  every straight line through the centre into an "S" (the Earth's magnetic field acting on the
  electron optics);
- `c = centre_px` and `r0 = radius_px` (the normalising radius, e.g. the field radius).

Pixels are `(u, v)` = (column, row) with the centre of the top-left pixel at (0, 0).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers

import numpy as np


def _finite(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(
            float(value)):
        raise ValueError(f"IntensifierDistortion: {name} must be a finite number; got {value!r}.")
    return float(value)


@dataclasses.dataclass(frozen=True)
class IntensifierDistortion:
    """Pincushion + S-distortion of an X-ray image intensifier (see the module docstring).

    Attributes:
        centre_px: `(u, v)` centre of the distortion, pixels.
        radius_px: normalising radius `r0`, pixels (positive).
        k1, k2: radial polynomial coefficients (`k1 > 0` is pincushion); at `ρ = 1` a point
            moves outwards by `(k1 + k2) · r0` pixels.
        s_rad: S-distortion angle at `ρ = 1`, radians.

    `distort` maps ideal → distorted pixels; `undistort` inverts it numerically (fixed-point
    iteration, accurate to 1e-9 px for the distortion levels of real intensifiers, i.e. a few
    percent); `remap_maps(shape)` gives the `cv2.remap` maps that turn an ideal image into the
    distorted one. The inverse must exist: the model must be monotonic in the radius over the
    region used (`1 + 3 k1 ρ² + 5 k2 ρ⁴ > 0`), which holds for `|k1|, |k2| ≲ 0.2`.
    """

    centre_px: tuple[float, float]
    radius_px: float
    k1: float = 0.0
    k2: float = 0.0
    s_rad: float = 0.0

    def __post_init__(self):
        try:
            c = tuple(float(x) for x in self.centre_px)
        except (TypeError, ValueError):
            raise TypeError("IntensifierDistortion: centre_px must be (u, v) numbers; got "
                            f"{self.centre_px!r}.") from None
        if len(c) != 2 or not all(math.isfinite(x) for x in c):
            raise ValueError(f"IntensifierDistortion: centre_px must be finite (u, v); got "
                             f"{self.centre_px!r}.")
        object.__setattr__(self, "centre_px", c)
        r0 = _finite(self.radius_px, "radius_px")
        if r0 <= 0:
            raise ValueError(f"IntensifierDistortion: radius_px must be positive; got {r0}.")
        for name in ("radius_px", "k1", "k2", "s_rad"):
            object.__setattr__(self, name, _finite(getattr(self, name), name))
        if abs(self.k1) > 0.3 or abs(self.k2) > 0.3 or abs(self.s_rad) > 0.5:
            raise ValueError("IntensifierDistortion: |k1|, |k2| must be at most 0.3 and |s_rad| "
                             "at most 0.5 rad (real intensifiers distort by a few percent); got "
                             f"k1={self.k1}, k2={self.k2}, s_rad={self.s_rad}.")

    @classmethod
    def typical(cls, shape, *, k1: float = 0.04, k2: float = 0.0,
                s_rad: float = 0.01) -> "IntensifierDistortion":
        """A typical intensifier for an image of `shape (rows, cols)`: centred, `r0` = half the
        smaller side, 4 % pincushion at `r0` and 0.01 rad (0.6°) of S-distortion."""
        rows, cols = _shape(shape)
        return cls(((cols - 1) / 2.0, (rows - 1) / 2.0), min(rows, cols) / 2.0, k1, k2, s_rad)

    @property
    def is_identity(self) -> bool:
        return self.k1 == 0.0 and self.k2 == 0.0 and self.s_rad == 0.0

    @property
    def stretch(self) -> float:
        """A bound on the local magnification of the map near the field (for patch sizes)."""
        return 1.0 + abs(self.k1) + abs(self.k2)

    def to_model(self):
        """The same distortion as a `diffpose.geometry.IntensifierDistortion` (radial
        `k = (k1, k2)`, S-distortion `s = (0, s_rad)`: θ = s_rad ρ²), the model the
        calibration code fits; `distort` agrees to rounding."""
        from ..geometry import IntensifierDistortion as Model

        return Model(np.asarray(self.centre_px), self.radius_px, k=(self.k1, self.k2),
                     s=(0.0, self.s_rad))

    def _factors(self, rho2):
        scale = 1.0 + self.k1 * rho2 + self.k2 * rho2 * rho2
        phi = self.s_rad * rho2
        return scale * np.cos(phi), scale * np.sin(phi)

    def distort(self, points_px) -> np.ndarray:
        """Ideal pixel coordinates `(…,2)` → distorted (observed) pixel coordinates `(…,2)`."""
        p = _points(points_px)
        c = np.asarray(self.centre_px)
        d = p - c
        rho2 = (d[..., 0] ** 2 + d[..., 1] ** 2) / self.radius_px ** 2
        a, b = self._factors(rho2)
        out = np.empty_like(d)
        out[..., 0] = a * d[..., 0] - b * d[..., 1]
        out[..., 1] = b * d[..., 0] + a * d[..., 1]
        return out + c

    def undistort(self, points_px, *, max_iterations: int = 100, tol_px: float = 1e-10
                  ) -> np.ndarray:
        """Distorted pixel coordinates `(…,2)` → ideal ones (`distort`'s inverse).

        Fixed-point iteration `p ← c + M(p)⁻¹ (q − c)`; raises `RuntimeError` if it does not
        converge (distortion too strong for the region asked about).
        """
        q = _points(points_px)
        c = np.asarray(self.centre_px)
        dq = q - c
        if self.is_identity:
            return q.copy()
        d = dq.copy()
        r02 = self.radius_px ** 2
        for _ in range(max_iterations):
            rho2 = (d[..., 0] ** 2 + d[..., 1] ** 2) / r02
            a, b = self._factors(rho2)
            det = a * a + b * b
            new = np.empty_like(d)
            # inverse of [[a, -b], [b, a]] is [[a, b], [-b, a]] / det
            new[..., 0] = (a * dq[..., 0] + b * dq[..., 1]) / det
            new[..., 1] = (-b * dq[..., 0] + a * dq[..., 1]) / det
            step = np.max(np.abs(new - d)) if new.size else 0.0
            d = new
            if step < tol_px:
                return d + c
        raise RuntimeError("IntensifierDistortion.undistort did not converge: the distortion is "
                           "too strong for these points (is the model monotonic there?).")

    def remap_maps(self, shape) -> tuple[np.ndarray, np.ndarray]:
        """`(map_u, map_v)`, float32 `(rows, cols)`: the ideal coordinate seen at each pixel.

        `cv2.remap(ideal_image, map_u, map_v, cv2.INTER_LINEAR)` is the distorted image (pixel
        `(u, v)` of the result samples the ideal image at `undistort((u, v))`). Cached per shape.
        """
        return _remap_maps(self, _shape(shape))


def _shape(shape) -> tuple[int, int]:
    try:
        rows, cols = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise TypeError(f"shape must be (rows, cols) integers; got {shape!r}.") from None
    if rows <= 0 or cols <= 0:
        raise ValueError(f"shape must be positive; got {shape!r}.")
    return rows, cols


def _points(points_px) -> np.ndarray:
    p = np.asarray(points_px, dtype=np.float64)
    if p.shape[-1:] != (2,):
        raise ValueError(f"IntensifierDistortion: points must have shape (..., 2) = (u, v); got "
                         f"{p.shape}.")
    return p


@functools.lru_cache(maxsize=8)
def _remap_maps(dist: IntensifierDistortion, shape: tuple[int, int]):
    rows, cols = shape
    uu, vv = np.meshgrid(np.arange(cols, dtype=np.float64), np.arange(rows, dtype=np.float64))
    ideal = dist.undistort(np.stack([uu, vv], -1))
    map_u = np.ascontiguousarray(ideal[..., 0], dtype=np.float32)
    map_v = np.ascontiguousarray(ideal[..., 1], dtype=np.float32)
    map_u.setflags(write=False)
    map_v.setflags(write=False)
    return map_u, map_v


class _ModelMap:
    """Host-side adapter of a pixel-to-pixel distortion model (e.g.
    `diffpose.geometry.IntensifierDistortion`) to what the renderer needs: NumPy `distort`,
    `undistort` (fixed-point iteration on the model's own `distort`, no recompilation per
    shape), cached `remap_maps` and a bound on its local stretch."""

    def __init__(self, model):
        self.model = model
        c = np.asarray(model.centre_px, dtype=np.float64)
        r0 = float(np.asarray(model.radius_px))
        self.centre_px = (float(c[0]), float(c[1]))
        self.radius_px = r0
        ang = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
        ring = c + 1.5 * r0 * np.stack([np.cos(ang), np.sin(ang)], 1)
        moved = np.linalg.norm(self.distort(ring) - c, axis=1) / (1.5 * r0)
        self.stretch = float(np.max(np.abs(moved - 1.0))) + 1.0
        self.is_identity = bool(np.allclose(self.distort(ring), ring, atol=1e-12))
        self._maps = {}

    def distort(self, points_px) -> np.ndarray:
        p = _points(points_px)
        return np.asarray(self.model.distort(p), dtype=np.float64)

    def undistort(self, points_px, *, max_iterations: int = 200, tol_px: float = 1e-9
                  ) -> np.ndarray:
        q = _points(points_px)
        p = q.copy()
        for _ in range(max_iterations):
            step = q - self.distort(p)
            p = p + step
            if step.size == 0 or np.max(np.abs(step)) < tol_px:
                return p
        raise RuntimeError("undistort did not converge: the distortion model is too strong "
                           "for these points (is it monotonic there?).")

    def remap_maps(self, shape) -> tuple[np.ndarray, np.ndarray]:
        shape = _shape(shape)
        if shape not in self._maps:
            rows, cols = shape
            uu, vv = np.meshgrid(np.arange(cols, dtype=np.float64),
                                 np.arange(rows, dtype=np.float64))
            grid = np.stack([uu, vv], -1)
            try:  # the model's own (jitted, vectorised) inverse, once per shape
                ideal = np.asarray(self.model.undistort(grid), dtype=np.float64)
                if not np.all(np.isfinite(ideal)):
                    raise FloatingPointError
            except (AttributeError, TypeError, FloatingPointError):
                ideal = self.undistort(grid)
            maps = tuple(np.ascontiguousarray(ideal[..., i], dtype=np.float32) for i in (0, 1))
            for m in maps:
                m.setflags(write=False)
            self._maps[shape] = maps
        return self._maps[shape]


def as_distortion_map(distortion):
    """The renderer's view of `ImagingParams.distortion` (`None`, an `IntensifierDistortion`
    of this module, or a pixel-to-pixel model such as `diffpose.geometry.IntensifierDistortion`);
    `None` for no (or an identity) distortion."""
    if distortion is None:
        return None
    if isinstance(distortion, IntensifierDistortion):
        return None if distortion.is_identity else distortion
    out = _ModelMap(distortion)
    return None if out.is_identity else out


def is_pixel_distortion_model(obj) -> bool:
    """A model the renderer accepts besides `IntensifierDistortion`: pixel-to-pixel `distort`
    and `undistort`, `centre_px` and `radius_px` (like
    `diffpose.geometry.IntensifierDistortion`)."""
    return (getattr(obj, "coordinates", None) == "pixels"
            and callable(getattr(obj, "distort", None))
            and callable(getattr(obj, "undistort", None)) and hasattr(obj, "centre_px")
            and hasattr(obj, "radius_px"))
