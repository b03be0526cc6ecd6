"""Point-source X-ray projection geometry for any source position and detector pose."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.core
import jax.numpy as jnp
import numpy as np

from .projection import project_points


def _concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def _image_shape(shape, where: str) -> tuple[int, int]:
    """`(rows, cols)` as two positive Python ints, or a clear error naming `shape`.

    Whole numbers given as floats (`1000.0`, e.g. read from a JSON file) are accepted; a
    fractional size (`1000.7`) is an error rather than silently truncated.
    """
    if isinstance(shape, (str, bytes)) or not hasattr(shape, "__len__"):
        raise TypeError(f"{where}: shape must be (rows, cols) integers; got {shape!r}.")
    if len(shape) != 2:
        raise ValueError(f"{where}: shape must be (rows, cols), two integers; got {shape!r} "
                         f"({len(shape)} entries).")
    out = []
    for s in shape:
        if isinstance(s, (bool, np.bool_)) or np.ndim(s) != 0:
            raise TypeError(f"{where}: shape must be (rows, cols) integers; got {shape!r}.")
        try:
            f = float(s)
        except (TypeError, ValueError):
            raise TypeError(f"{where}: shape must be (rows, cols) integers; got {shape!r}.") \
                from None
        if not np.isfinite(f) or f != int(f):
            raise ValueError(f"{where}: shape must be whole numbers of pixels (rows, cols); got "
                             f"{shape!r}.")
        if f <= 0:
            raise ValueError(f"{where}: shape must be positive; got {shape!r}.")
        out.append(int(f))
    return out[0], out[1]


class XrayGeometry(eqx.Module):
    """Single-plane X-ray imaging geometry: a point focal spot and a flat detector.

    All positions are in the world (lab / calibration-cage) frame, in millimetres.

    - `source_mm (3,)`: the focal spot (perspective centre).
    - `detector_origin_mm (3,)`: world position of the *centre* of the top-left pixel, i.e. of
      pixel `(u, v) = (0, 0)`.
    - `detector_u (3,)`, `detector_v (3,)`: orthonormal unit vectors along increasing column
      `u` and increasing row `v`.
    - `pixel_spacing_mm (2,)`: `(du, dv)`, the size of one pixel along `u` and along `v`.
    - `shape (rows, cols)`: static image size.

    A world point `p` projects along the line from the source through `p` onto the detector
    plane (thesis eqs. 1–2, generalised: `u = u0 + D (d·û)/(d·n̂) / du` with `d = p - source`,
    `D` the source-to-image distance and `n̂` the detector normal). No lens-style distortion is
    modelled here: correct image-intensifier distortion in the pixel coordinates first.
    """

    source_mm: jnp.ndarray
    detector_origin_mm: jnp.ndarray
    detector_u: jnp.ndarray
    detector_v: jnp.ndarray
    pixel_spacing_mm: jnp.ndarray
    shape: tuple[int, int] = eqx.field(static=True)

    def __init__(self, source_mm, detector_origin_mm, detector_u, detector_v, pixel_spacing_mm,
                 shape):
        arrays = [jnp.asarray(a) for a in (source_mm, detector_origin_mm, detector_u,
                                            detector_v, pixel_spacing_mm)]
        dtype = jnp.result_type(*arrays, jnp.float32)
        self.source_mm, self.detector_origin_mm, self.detector_u, self.detector_v, \
            self.pixel_spacing_mm = (a.astype(dtype) for a in arrays)
        self.shape = _image_shape(shape, "XrayGeometry")
        self._validate()

    def _validate(self):
        names = ("source_mm", "detector_origin_mm", "detector_u", "detector_v")
        for name in names:
            if getattr(self, name).shape != (3,):
                raise ValueError(f"XrayGeometry: {name} must have shape (3,); got "
                                 f"{getattr(self, name).shape}.")
        if self.pixel_spacing_mm.shape != (2,):
            raise ValueError("XrayGeometry: pixel_spacing_mm must have shape (2,) = (du, dv); "
                             f"got {self.pixel_spacing_mm.shape}.")
        fields = [getattr(self, n) for n in names] + [self.pixel_spacing_mm]
        if not _concrete(*fields):
            return
        vals = {n: np.asarray(getattr(self, n), dtype=np.float64) for n in names}
        spacing = np.asarray(self.pixel_spacing_mm, dtype=np.float64)
        for n, v in list(vals.items()) + [("pixel_spacing_mm", spacing)]:
            if not np.all(np.isfinite(v)):
                raise ValueError(f"XrayGeometry: {n} contains NaN or inf: {v}.")
        if np.any(spacing <= 0):
            raise ValueError(f"XrayGeometry: pixel_spacing_mm must be positive; got {spacing}.")
        u, v = vals["detector_u"], vals["detector_v"]
        tol = 1e-6 if self.detector_u.dtype == jnp.float64 else 1e-4
        if abs(np.linalg.norm(u) - 1) > tol or abs(np.linalg.norm(v) - 1) > tol:
            raise ValueError("XrayGeometry: detector_u and detector_v must be unit vectors; got "
                             f"norms {np.linalg.norm(u):.6g} and {np.linalg.norm(v):.6g}.")
        if abs(u @ v) > tol:
            raise ValueError("XrayGeometry: detector_u and detector_v must be orthogonal "
                             f"(u·v = {u @ v:.3g}); skewed detector axes are not supported.")
        n = np.cross(u, v)
        sid = (vals["detector_origin_mm"] - vals["source_mm"]) @ n
        if abs(sid) < 1e-6:
            raise ValueError("XrayGeometry: the source lies in the detector plane "
                             "(source-to-image distance 0).")

    # --- constructors -------------------------------------------------------------------------
    @classmethod
    def from_sid(cls, sid_mm, pixel_spacing_mm, shape, principal_point_px=None) -> "XrayGeometry":
        """The thesis' set-up: source at the world origin, detector plane at `z = sid_mm`.

        The detector normal is +z, `u` runs along +x and `v` along +y, so that a point
        `(x, y, z)` projects to `u = u0 + x·D/z / du`, `v = v0 + y·D/z / dv` (eqs. 1–2). The
        principal point `(u0, v0)` defaults to the image centre `((cols-1)/2, (rows-1)/2)`
        (pixel centres at integer coordinates, top-left pixel centre at (0, 0)).
        `pixel_spacing_mm` is a scalar or `(du, dv)`; `sid_mm` a scalar (mm); `shape` two
        whole numbers. Anything else raises a `ValueError`/`TypeError` naming the argument.
        """
        where = "XrayGeometry.from_sid"
        if np.ndim(sid_mm) != 0:
            raise ValueError(f"{where}: sid_mm must be a scalar (mm); got shape "
                             f"{np.shape(sid_mm)}.")
        if _concrete(sid_mm):
            try:
                sid = float(sid_mm)
            except (TypeError, ValueError):
                raise TypeError(f"{where}: sid_mm must be a number (mm); got {sid_mm!r}.") \
                    from None
            if not (np.isfinite(sid) and sid > 0):
                raise ValueError(f"{where}: sid_mm must be positive and finite; got "
                                 f"{sid_mm!r}.")
        if np.ndim(pixel_spacing_mm) > 1 or np.size(pixel_spacing_mm) not in (1, 2):
            raise ValueError(f"{where}: pixel_spacing_mm must be a scalar or (du, dv); got "
                             f"shape {np.shape(pixel_spacing_mm)}.")
        if _concrete(pixel_spacing_mm):
            ps = np.asarray(pixel_spacing_mm)
            if not (np.issubdtype(ps.dtype, np.floating) or np.issubdtype(ps.dtype, np.integer)) \
                    or ps.dtype == np.bool_:
                raise TypeError(f"{where}: pixel_spacing_mm must hold numbers (mm); got dtype "
                                f"{ps.dtype}.")
        rows, cols = _image_shape(shape, where)
        x64 = jax.config.jax_enable_x64  # pyright: ignore[reportAttributeAccessIssue]
        spacing = jnp.broadcast_to(
            jnp.asarray(pixel_spacing_mm, dtype=jnp.float64 if x64 else jnp.float32), (2,))
        if principal_point_px is None:
            pp = jnp.array([(cols - 1) / 2.0, (rows - 1) / 2.0], dtype=spacing.dtype)
        else:
            pp = jnp.asarray(principal_point_px, dtype=spacing.dtype)
            if pp.shape != (2,):
                raise ValueError(f"{where}: principal_point_px must be (u0, v0); got shape "
                                 f"{np.shape(principal_point_px)}.")
        origin = jnp.stack([-pp[0] * spacing[0], -pp[1] * spacing[1],
                            jnp.asarray(sid_mm, dtype=spacing.dtype)])
        one, zero = jnp.ones((), spacing.dtype), jnp.zeros((), spacing.dtype)
        return cls(
            source_mm=jnp.zeros(3, spacing.dtype),
            detector_origin_mm=origin,
            detector_u=jnp.stack([one, zero, zero]),
            detector_v=jnp.stack([zero, one, zero]),
            pixel_spacing_mm=spacing,
            shape=(rows, cols),
        )

    # --- derived quantities ------------------------------------------------------------------
    @property
    def detector_normal(self) -> jnp.ndarray:
        """Unit normal of the detector plane, pointing from the source towards the detector.

        This is the out-of-plane direction of every per-DOF report.
        """
        n = jnp.cross(self.detector_u, self.detector_v)
        n = n / jnp.linalg.norm(n)
        return jnp.where(jnp.dot(self.detector_origin_mm - self.source_mm, n) < 0, -n, n)

    @property
    def sid_mm(self) -> jnp.ndarray:
        """Source-to-image distance: the perpendicular distance from the source to the detector."""
        return jnp.dot(self.detector_origin_mm - self.source_mm, self.detector_normal)

    @property
    def principal_point_px(self) -> jnp.ndarray:
        """`(u0, v0)`: the foot of the perpendicular from the source on the detector, in pixels."""
        rel = self.source_mm - self.detector_origin_mm
        return jnp.stack([jnp.dot(rel, self.detector_u), jnp.dot(rel, self.detector_v)]) / \
            self.pixel_spacing_mm

    def detector_frame(self) -> jnp.ndarray:
        """`(3,3)` matrix whose rows are `detector_u`, `detector_v` and `detector_normal`.

        Multiplying a world-frame vector by it gives its (in-plane u, in-plane v, out-of-plane)
        components.
        """
        return jnp.stack([self.detector_u, self.detector_v, self.detector_normal])

    def focal_length_px(self) -> jnp.ndarray:
        """`(fu, fv)`: the source-to-image distance in pixel units along u and v."""
        return self.sid_mm / self.pixel_spacing_mm


def camera_matrix(geometry: XrayGeometry) -> np.ndarray:
    """OpenCV's pinhole `K (3, 3)` of `geometry` in pixels: focal lengths `SID / spacing`,
    the principal point (the foot of the source's perpendicular on the detector), top-left
    pixel centre at (0, 0). A mirrored read-out (`detector_u × detector_v` pointing back to the
    source) gets `K[1,1] = -SID/dv`, the `K` that goes with a proper camera rotation (see
    `diffpose.calibrate.geometry_to_camera_matrix`), as OpenCV and MayaCam store it."""
    f = np.asarray(geometry.focal_length_px(), np.float64)
    c = np.asarray(geometry.principal_point_px, np.float64)
    fv = -f[1] if np.linalg.det(np.asarray(geometry.detector_frame(), np.float64)) < 0 else f[1]
    return np.array([[f[0], 0.0, c[0]], [0.0, fv, c[1]], [0.0, 0.0, 1.0]])


def geometry_to_camera_matrix(geometry: XrayGeometry):
    """OpenCV `(K (3,3), R (3,3), t (3,))` with the same projection as `geometry`.

    `x_cam = R X_world + t`, pixel `= K x_cam / z`, centre of the top-left pixel at (0, 0) (as
    in diffpose). `R`'s rows are `detector_u`, `detector_v` and the detector normal;
    `K = [[SID/du, 0, u0], [0, SID/dv, v0], [0, 0, 1]]`; `t = -R source`. A mirrored read-out
    (`detector_u × detector_v` pointing back to the source) cannot have a proper rotation with
    positive focal lengths: its `R` has row 1 `-detector_v` and `K[1,1] = -SID/dv` (valid for
    OpenCV's arithmetic; tools that assume positive focal lengths may not accept it).
    """
    if not isinstance(geometry, XrayGeometry):
        raise TypeError(f"geometry must be a diffpose.XrayGeometry; got "
                        f"{type(geometry).__name__}.")
    frame = np.asarray(geometry.detector_frame(), np.float64)
    if np.linalg.det(frame) < 0:
        frame = frame * np.array([[1.0], [-1.0], [1.0]])
    k = camera_matrix(geometry)
    t = -frame @ np.asarray(geometry.source_mm, np.float64)
    return k, frame, t


def depth_mm(geometry: XrayGeometry, points_world) -> jnp.ndarray:
    """Distance of points `(…,3)` from the source along the detector normal, mm."""
    d = jnp.asarray(points_world) - geometry.source_mm
    return jnp.einsum("...i,i->...", d, geometry.detector_normal)


def project_with_depth(geometry: XrayGeometry, points_world, min_depth_mm=1e-6):
    """Projection that never produces NaN: returns `(pixels (…,2), valid (…,))`.

    Points whose depth along the detector normal is not above `min_depth_mm` (on or behind
    the source plane) get `valid = False` and finite placeholder pixels; both the values and the
    gradients stay finite, so solvers can use this inside `jit`.
    """
    uv, _, valid = project_points(geometry.detector_frame(), geometry.source_mm,
                                  geometry.principal_point_px, geometry.focal_length_px(),
                                  points_world, min_depth_mm)
    return uv, valid


def project(geometry: XrayGeometry, points_world) -> jnp.ndarray:
    """Perspective projection of world points `(…,3)` mm to pixels `(…,2)` = `(u, v)`.

    Pixel `(0, 0)` is the centre of the top-left pixel. Points on or behind the source plane
    have no projection and come back as NaN (with finite gradients); use
    [`project_with_depth`][diffpose.project_with_depth] to get an explicit validity flag.
    """
    uv, valid = project_with_depth(geometry, points_world)
    return jnp.where(valid[..., None], uv, jnp.nan)


def backproject(geometry: XrayGeometry, pixels):
    """Projection lines through pixels `(…,2)`: `(origins (…,3), directions (…,3))`.

    Every line starts at the focal spot and its unit direction points towards the pixel's
    position on the detector.
    """
    pixels = jnp.asarray(pixels)
    on_detector = (
        geometry.detector_origin_mm
        + (pixels[..., :1] * geometry.pixel_spacing_mm[0]) * geometry.detector_u
        + (pixels[..., 1:2] * geometry.pixel_spacing_mm[1]) * geometry.detector_v
    )
    d = on_detector - geometry.source_mm
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    return jnp.broadcast_to(geometry.source_mm, d.shape), d
