"""The renderer's view of a pixel-to-pixel distortion model.

The simulator distorts with the same model the calibration fits and `track` corrects with:
[`diffpose.IntensifierDistortion`][diffpose.geometry.IntensifierDistortion] (pincushion,
S-distortion and decentering, thesis §1.3.1), or any other pixel-to-pixel model (`distort(px)`:
ideal → recorded pixels, `undistort(px)` back, `coordinates = "pixels"`, a `centre_px` and a
`radius_px`). `typical_intensifier` builds the preset of `ImagingParams.image_intensifier`.

Host-side: the renderer needs NumPy arrays, a cached `cv2.remap` pair per image shape and a
bound on the map's local stretch (for its patch sizes). `DistortionMap` adapts a model to that;
the maths stays the model's own (`distort` is called through one `jax.jit`, compiled once per
model structure and point shape, so rendering a frame costs one dispatch, not a retrace).

Pixels are `(u, v)` = (column, row) with the centre of the top-left pixel at (0, 0).
"""

from __future__ import annotations

import jax
import numpy as np

from ..geometry import IntensifierDistortion


def typical_intensifier(shape, *, k1: float = 0.04, k2: float = 0.0,
                        s_rad: float = 0.01) -> IntensifierDistortion:
    """A typical image intensifier for an image of `shape (rows, cols)`: centred, normalising
    radius half the smaller side, `k1` = 4 % pincushion at that radius and an S-distortion of
    `s_rad` = 0.01 rad (0.6°) there (`θ = s_rad ρ²`: the model's `k = (k1, k2)`,
    `s = (0, s_rad)`)."""
    rows, cols = _shape(shape)
    return IntensifierDistortion(((cols - 1) / 2.0, (rows - 1) / 2.0), min(rows, cols) / 2.0,
                                 k=(float(k1), float(k2)), s=(0.0, float(s_rad)))


@jax.jit
def _distort(model, points):
    return model.distort(points)


class DistortionMap:
    """Host-side adapter of a pixel-to-pixel distortion model to what the renderer needs:
    NumPy `distort`, `undistort` (fixed-point iteration on the model's own `distort`),
    `remap_maps(shape)` cached per shape, `stretch` (a bound on the local magnification within
    the normalising radius, for patch sizes) and `is_identity`."""

    def __init__(self, model):
        self.model = model
        c = np.asarray(model.centre_px, dtype=np.float64)
        r0 = float(np.asarray(model.radius_px))
        self.centre_px = (float(c[0]), float(c[1]))
        self.radius_px = r0
        # rings out to the normalising radius: for a radial model the largest radial
        # magnification there is 1 + k1 + k2 + ... (the rotation keeps the radius)
        ang = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
        unit = np.stack([np.cos(ang), np.sin(ang)], 1)
        radii = np.array([0.25, 0.5, 0.75, 1.0])
        ring = c + r0 * (radii[:, None, None] * unit[None])
        moved = np.linalg.norm(self.distort(ring) - c, axis=-1) / (r0 * radii[:, None])
        self.stretch = float(np.max(np.abs(moved - 1.0))) + 1.0
        self.is_identity = bool(np.allclose(self.distort(ring), ring, rtol=0.0, atol=1e-12))
        self._maps: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def distort(self, points_px) -> np.ndarray:
        """Ideal pixel coordinates `(…,2)` → distorted (recorded) ones."""
        p = _points(points_px)
        if p.size == 0:
            return p.copy()
        if isinstance(self.model, IntensifierDistortion):
            return np.asarray(_distort(self.model, p), dtype=np.float64)
        return np.asarray(self.model.distort(p), dtype=np.float64)

    def undistort(self, points_px, *, max_iterations: int = 200, tol_px: float = 1e-9
                  ) -> np.ndarray:
        """Distorted pixel coordinates `(…,2)` → ideal ones, by fixed-point iteration on
        `distort`; `RuntimeError` if it does not converge (no inverse near these points)."""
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
        """`(map_u, map_v)`, read-only float32 `(rows, cols)`: the ideal coordinate seen at each
        pixel, so that `cv2.remap(ideal_image, map_u, map_v, cv2.INTER_LINEAR)` is the distorted
        image. Computed once per shape."""
        shape = _shape(shape)
        if shape not in self._maps:
            rows, cols = shape
            uu, vv = np.meshgrid(np.arange(cols, dtype=np.float64),
                                 np.arange(rows, dtype=np.float64))
            grid = np.stack([uu, vv], -1)
            try:  # the model's own (vectorised Newton) inverse, once per shape
                ideal = np.asarray(self.model.undistort(grid), dtype=np.float64)
                if not np.all(np.isfinite(ideal)):
                    raise FloatingPointError
            except (AttributeError, TypeError, FloatingPointError):
                ideal = self.undistort(grid)
            maps = tuple(np.ascontiguousarray(ideal[..., i], dtype=np.float32) for i in (0, 1))
            for m in maps:
                m.setflags(write=False)
            self._maps[shape] = (maps[0], maps[1])
        return self._maps[shape]


def as_distortion_map(distortion) -> DistortionMap | None:
    """The renderer's view of `ImagingParams.distortion`; `None` for no (or an identity)
    distortion."""
    if distortion is None:
        return None
    out = DistortionMap(distortion)
    return None if out.is_identity else out


def is_pixel_distortion_model(obj) -> bool:
    """A model the renderer accepts: pixel-to-pixel `distort` and `undistort`, `centre_px` and
    `radius_px` (like `diffpose.geometry.IntensifierDistortion`)."""
    return (getattr(obj, "coordinates", None) == "pixels"
            and callable(getattr(obj, "distort", None))
            and callable(getattr(obj, "undistort", None)) and hasattr(obj, "centre_px")
            and hasattr(obj, "radius_px"))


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
        raise ValueError(f"distortion: points must have shape (..., 2) = (u, v); got "
                         f"{p.shape}.")
    return p
