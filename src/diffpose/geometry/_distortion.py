"""Image distortion models, applied to pixel coordinates *outside* `XrayGeometry`.

`XrayGeometry` is an ideal pinhole (point source, flat detector). A real detector adds a
smooth displacement of the image points; here it is a separate model with two directions:

- `distort`: ideal (pinhole) coordinates → where the point is actually recorded;
- `undistort`: recorded coordinates → ideal ones (an iterative inverse, fixed iteration count,
  so it is jit-able and vmap-able).

**Order of operations.** To use measured pixels with the rest of diffpose, *correct the
distortion first*, then the ideal geometry applies:
`project(geometry, X)` predicts the ideal pixel, `distort` that to compare with a raw
measurement, or `undistort` the raw measurement and compare with `project` directly.

Two models:

- [`BrownConrady`][diffpose.geometry.BrownConrady]: radial–tangential lens distortion in
  **normalised camera coordinates** `x = (u - cx)/fx`, `y = (v - cy)/fy`, exactly OpenCV's
  `projectPoints` formula with coefficients `(k1, k2, p1, p2, k3)` (OpenCV's order in its
  `distCoeffs`; the constructor here takes them by name). For optical cameras and planar
  calibration data from other toolboxes.
- [`IntensifierDistortion`][diffpose.geometry.IntensifierDistortion]: an X-ray image
  intensifier's pincushion (radial polynomial) and S-distortion (a rotation that grows with
  radius, from the Earth's and stray magnetic fields acting on the electron optics, thesis
  §1.3.1), optionally with Brown's decentering terms, about a distortion centre in **pixels**,
  with the radius normalised by a stated `radius_px`. It maps pixels to pixels and needs no
  camera intrinsics.

Both are `eqx.Module` pytrees of arrays (the coefficients are leaves, so they can be fitted and
differentiated); `parameter_names`, `to_vector` and `with_vector` give the flat parameter view
the calibration solvers use. Gradients are finite everywhere, including at the centre `r = 0`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.core
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from ._xray import camera_matrix

NEWTON_STEPS = 20


def _as_float(x):
    a = jnp.asarray(x)
    return a if jnp.issubdtype(a.dtype, jnp.floating) else a.astype(jnp.result_type(float))


def _newton_inverse(forward, target, steps: int, tol, scale=1.0):
    """Solve `forward(x) = target` per point `(…,2)` by Newton from `x = target`.

    A fixed number of steps (jit/vmap-able). Points where the final mismatch exceeds
    `tol (scale + max|target|)` (`scale`: the size of the numbers the model adds, for rounding)
    (no inverse nearby: beyond the fold of a strongly distorting model), or whose solution is
    a mirrored pre-image beyond the fold (the Jacobian there has an eigenvalue with negative
    real part), become NaN.
    """
    target = jnp.asarray(target)
    flat = target.reshape(-1, 2)

    def one(t):
        jac = jax.jacfwd(forward)
        t = t.astype(jnp.result_type(t, forward(t)))

        def step(x, _):
            f = forward(x) - t
            j = jac(x)
            det = j[0, 0] * j[1, 1] - j[0, 1] * j[1, 0]
            ok = jnp.abs(det) > 1e-300
            det_safe = jnp.where(ok, det, 1.0)
            dx = jnp.stack([j[1, 1] * f[0] - j[0, 1] * f[1],
                            -j[1, 0] * f[0] + j[0, 0] * f[1]]) / det_safe
            dx = jnp.where(ok & jnp.all(jnp.isfinite(dx)), dx, 0.0)
            return x - dx, None

        x, _ = jax.lax.scan(step, t, None, length=steps)
        j = jac(x)
        # Only the branch connected to the identity counts: beyond a fold the map has further,
        # mirrored pre-images (Jacobian eigenvalues with negative real part) that are not the
        # physical point.
        det = j[0, 0] * j[1, 1] - j[0, 1] * j[1, 0]
        good = (jnp.all(jnp.abs(forward(x) - t) <= tol * (scale + jnp.max(jnp.abs(t))))
                & (det > 0) & (j[0, 0] + j[1, 1] > 0))
        return jnp.where(good, x, jnp.nan)

    return jax.vmap(one)(flat).reshape(target.shape)


@eqx.filter_jit
def _invert(model, target, steps: int, tol: float, scale):
    # One cached executable per model structure and input shape: the eager path would trace a
    # fresh scan (a new closure) on every call.
    return _newton_inverse(model.distort, target, steps, tol, scale)


def _tol(dtype):
    return 1e-10 if dtype == jnp.float64 else 1e-5


class BrownConrady(eqx.Module):
    """Brown–Conrady radial–tangential distortion in OpenCV's convention.

    On normalised camera coordinates `(x, y)` (`x = (u - cx)/fx`, `y = (v - cy)/fy`, with the
    pixel convention `(u, v)` = (column, row), top-left pixel centre at (0, 0)):

    $$r^2 = x^2 + y^2,\\quad \\rho = 1 + k_1 r^2 + k_2 r^4 + k_3 r^6$$
    $$x_d = x\\rho + 2p_1xy + p_2(r^2 + 2x^2),\\quad y_d = y\\rho + p_1(r^2 + 2y^2) + 2p_2xy$$

    which is `cv2.projectPoints` with `distCoeffs = (k1, k2, p1, p2, k3)` (note OpenCV's order).
    The distorted pixel is `(cx + fx x_d, cy + fy y_d)`. Coefficients are scalars (leaves).
    """

    k1: jnp.ndarray
    k2: jnp.ndarray
    k3: jnp.ndarray
    p1: jnp.ndarray
    p2: jnp.ndarray

    parameter_names = ("k1", "k2", "k3", "p1", "p2")
    coordinates = "normalised"

    def __init__(self, k1: ArrayLike = 0.0, k2: ArrayLike = 0.0, k3: ArrayLike = 0.0,
                 p1: ArrayLike = 0.0, p2: ArrayLike = 0.0):
        vals = [_as_float(v) for v in (k1, k2, k3, p1, p2)]
        dtype = jnp.result_type(*vals)
        for name, v in zip(self.parameter_names, vals, strict=True):
            if v.shape != ():
                raise ValueError(f"BrownConrady: {name} must be a scalar; got shape {v.shape}.")
        self.k1, self.k2, self.k3, self.p1, self.p2 = (v.astype(dtype) for v in vals)

    @classmethod
    def from_opencv(cls, dist_coeffs) -> BrownConrady:
        """From OpenCV's `distCoeffs` `(k1, k2, p1, p2[, k3])`; longer vectors must have zero
        rational/thin-prism terms (not modelled)."""
        d = np.asarray(dist_coeffs, np.float64).ravel()
        if d.size < 4:
            raise ValueError(f"BrownConrady.from_opencv: need at least (k1, k2, p1, p2); got "
                             f"{d.size} coefficients.")
        if d.size > 5 and np.any(d[5:] != 0):
            raise ValueError("BrownConrady.from_opencv: coefficients after k3 (rational k4-k6, "
                             "thin prism, tilt) are not modelled; they must be zero.")
        k3 = d[4] if d.size > 4 else 0.0
        return cls(k1=d[0], k2=d[1], k3=k3, p1=d[2], p2=d[3])

    def to_opencv(self) -> np.ndarray:
        """OpenCV's `distCoeffs` `(k1, k2, p1, p2, k3)`."""
        return np.array([float(self.k1), float(self.k2), float(self.p1), float(self.p2),
                         float(self.k3)])

    def to_vector(self) -> jnp.ndarray:
        return jnp.stack([self.k1, self.k2, self.k3, self.p1, self.p2])

    def with_vector(self, vector) -> BrownConrady:
        v = jnp.asarray(vector)
        return BrownConrady(v[0], v[1], v[2], v[3], v[4])

    def distort(self, normalised) -> jnp.ndarray:
        """Ideal normalised coordinates `(…,2)` → distorted normalised coordinates `(…,2)`."""
        p = jnp.asarray(normalised)
        x, y = p[..., 0], p[..., 1]
        r2 = x * x + y * y
        rho = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = x * rho + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        yd = y * rho + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        return jnp.stack([xd, yd], axis=-1)

    def undistort(self, distorted, steps: int = NEWTON_STEPS) -> jnp.ndarray:
        """Distorted normalised coordinates `(…,2)` → ideal ones, by `steps` Newton iterations.

        Converges quadratically wherever the model is locally invertible; points with no
        inverse within reach (beyond the radius where the radial map folds back) come back NaN.
        """
        d = jnp.asarray(distorted)
        return _invert(self, d, int(steps), _tol(d.dtype), jnp.ones((), d.dtype))

    # pixels -----------------------------------------------------------------------------------
    def distort_projection(self, ideal_px, focal_px, principal_point_px) -> jnp.ndarray:
        """Ideal pixels `(…,2)` of a camera with `focal_px (fx, fy)` and principal point →
        distorted pixels (normalise, `distort`, back to pixels)."""
        f, c = jnp.asarray(focal_px), jnp.asarray(principal_point_px)
        return c + f * self.distort((jnp.asarray(ideal_px) - c) / f)

    def undistort_pixels(self, distorted_px, focal_px, principal_point_px,
                         steps: int = NEWTON_STEPS) -> jnp.ndarray:
        """Distorted pixels `(…,2)` → ideal pixels of the same camera."""
        f, c = jnp.asarray(focal_px), jnp.asarray(principal_point_px)
        return c + f * self.undistort((jnp.asarray(distorted_px) - c) / f, steps)


def _safe_norm(q):
    r2 = jnp.sum(q * q, axis=-1)
    pos = r2 > 0
    return r2, jnp.where(pos, jnp.sqrt(jnp.where(pos, r2, 1.0)), 0.0)


class IntensifierDistortion(eqx.Module):
    """X-ray image-intensifier distortion: pincushion, S-distortion and decentering, in pixels.

    About the distortion centre `centre_px (2,)` with radius normalised by `radius_px` (a
    scalar, typically half the field of view in pixels; not a fitted parameter), the ideal pixel
    `p` maps to the recorded pixel

    $$q = (p - c)/R,\\ r = |q|,\\ \\rho = 1 + \\sum_i k_i r^{2i},\\ \\theta = \\sum_j s_j r^j$$
    $$p_d = c + R\\,[\\mathrm{Rot}(\\theta)\\,\\rho\\,q + t(q)]$$

    with `t(q)` Brown's decentering term `(2 p1 x y + p2 (r² + 2x²), p1 (r² + 2y²) + 2 p2 x y)`.
    `k1 > 0` is pincushion (the usual XRII distortion: the convex input screen magnifies the
    rim); `θ(r)` is the S-distortion, a rotation about the centre that grows with radius
    (radians, positive from +u towards +v). A rotation or scale that is constant over the
    field is not distortion (it belongs to the pinhole geometry), so `θ` has no constant term
    and `ρ` no linear one. Coefficient vectors `k (nk,)`, `s (ns,)`, `p (2,)` may be empty
    (`nk = ns = 0`, no tangential terms): their lengths are the model's static structure.

    Why this model rather than a general 2D polynomial displacement field: its parameters are
    the physical ones, it is separable from the pinhole geometry (no gauge to fix), and with a
    handful of coefficients it extrapolates smoothly to the circular field edge where grid
    beads are missing; a degree-d polynomial needs (d+1)(d+2) coefficients, absorbs a
    homography of the grid and oscillates outside the beads. Local, non-smooth distortions
    (a dented input screen) are not modelled; the fit's residual report shows them.
    """

    centre_px: jnp.ndarray
    radius_px: jnp.ndarray
    k: jnp.ndarray
    s: jnp.ndarray
    p: jnp.ndarray

    coordinates = "pixels"

    def __init__(self, centre_px, radius_px, k=(), s=(), p=None):
        c = _as_float(centre_px)
        r = _as_float(radius_px)
        k, s = _as_float(jnp.asarray(k).reshape(-1)), _as_float(jnp.asarray(s).reshape(-1))
        dtype = jnp.result_type(c, r, k, s, *(() if p is None else (_as_float(p),)))
        p = jnp.zeros(0, dtype) if p is None else _as_float(jnp.asarray(p).reshape(-1))
        if c.shape != (2,):
            raise ValueError(f"IntensifierDistortion: centre_px must be (u, v); got shape "
                             f"{c.shape}.")
        if r.shape != ():
            raise ValueError("IntensifierDistortion: radius_px must be a scalar.")
        if p.shape not in ((0,), (2,)):
            raise ValueError("IntensifierDistortion: p must be None or (p1, p2).")
        if not isinstance(r, jax.core.Tracer) and not float(r) > 0:
            raise ValueError(f"IntensifierDistortion: radius_px must be positive; got {float(r)}.")
        self.centre_px, self.radius_px = c.astype(dtype), r.astype(dtype)
        self.k, self.s, self.p = k.astype(dtype), s.astype(dtype), p.astype(dtype)

    @classmethod
    def identity(cls, centre_px, radius_px, radial_terms: int = 2, s_terms: int = 2,
                 tangential: bool = False) -> IntensifierDistortion:
        """A zero-distortion model with the given structure (the fit's starting point)."""
        for name, n in (("radial_terms", radial_terms), ("s_terms", s_terms)):
            if int(n) != n or n < 0:
                raise ValueError(f"IntensifierDistortion.identity: {name} must be a "
                                 f"non-negative integer; got {n!r}.")
        return cls(centre_px, radius_px, np.zeros(int(radial_terms)), np.zeros(int(s_terms)),
                   np.zeros(2) if tangential else None)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return (("centre_u_px", "centre_v_px")
                + tuple(f"k{i + 1}" for i in range(self.k.shape[0]))
                + tuple(f"s{j + 1}" for j in range(self.s.shape[0]))
                + (("p1", "p2") if self.p.shape[0] else ()))

    def to_vector(self) -> jnp.ndarray:
        return jnp.concatenate([self.centre_px, self.k, self.s, self.p])

    def with_vector(self, vector) -> IntensifierDistortion:
        v = jnp.asarray(vector)
        nk, ns = self.k.shape[0], self.s.shape[0]
        return IntensifierDistortion(v[0:2], self.radius_px, v[2:2 + nk],
                                     v[2 + nk:2 + nk + ns],
                                     v[2 + nk + ns:] if self.p.shape[0] else None)

    def distort(self, pixels) -> jnp.ndarray:
        """Ideal pixels `(…,2)` → recorded (distorted) pixels `(…,2)`."""
        px = jnp.asarray(pixels)
        q = (px - self.centre_px) / self.radius_px
        r2, r = _safe_norm(q)
        rho = 1.0 + jnp.polyval(jnp.concatenate([self.k[::-1], jnp.zeros(1, q.dtype)]), r2) \
            if self.k.shape[0] else jnp.ones_like(r2)
        theta = jnp.polyval(jnp.concatenate([self.s[::-1], jnp.zeros(1, q.dtype)]), r) \
            if self.s.shape[0] else jnp.zeros_like(r)
        c, sn = jnp.cos(theta), jnp.sin(theta)
        x, y = q[..., 0] * rho, q[..., 1] * rho
        xd, yd = c * x - sn * y, sn * x + c * y
        if self.p.shape[0]:
            p1, p2 = self.p[0], self.p[1]
            qx, qy = q[..., 0], q[..., 1]
            xd = xd + 2.0 * p1 * qx * qy + p2 * (r2 + 2.0 * qx * qx)
            yd = yd + p1 * (r2 + 2.0 * qy * qy) + 2.0 * p2 * qx * qy
        return self.centre_px + self.radius_px * jnp.stack([xd, yd], axis=-1)

    def undistort(self, pixels, steps: int = NEWTON_STEPS) -> jnp.ndarray:
        """Recorded pixels `(…,2)` → ideal pixels, by `steps` Newton iterations (NaN where the
        model has no inverse within reach)."""
        px = jnp.asarray(pixels)
        scale = jnp.max(jnp.abs(self.centre_px)) + self.radius_px
        return _invert(self, px, int(steps), _tol(px.dtype), scale)

    def distort_projection(self, ideal_px, focal_px=None, principal_point_px=None):
        """Same as `distort` (the intensifier acts on pixels; the intrinsics are not used)."""
        return self.distort(ideal_px)

    def undistort_pixels(self, distorted_px, focal_px=None, principal_point_px=None,
                         steps: int = NEWTON_STEPS):
        """Same as `undistort`."""
        return self.undistort(distorted_px, steps)


class BrownConradyPixels(eqx.Module):
    """A [`BrownConrady`][diffpose.geometry.BrownConrady] lens model in pixels, for the camera
    `camera_matrix` `K`: `distort(px)` maps ideal pixels to recorded (distorted) ones and
    `undistort(px)` back, the pixel-to-pixel interface `track(distortion=...)` uses
    (`pixel_distortion` builds it from an `XrayGeometry`'s `K` when `track` or `find_bodies`
    is given a bare `BrownConrady`).

    `distort(p) = c + f ⊙ bc.distort((p - c) / f)` with `f = (K[0,0], K[1,1])`,
    `c = (K[0,2], K[1,2])` (OpenCV's `projectPoints` on normalised coordinates); pixels in
    diffpose's convention (top-left pixel centre (0, 0)), as in MayaCam / OpenCV.
    """

    model: BrownConrady
    focal_px: jnp.ndarray
    principal_point_px: jnp.ndarray

    coordinates = "pixels"

    def __init__(self, model, camera_matrix):
        if not isinstance(model, BrownConrady):
            raise TypeError(f"BrownConradyPixels: model must be a BrownConrady; got "
                            f"{type(model).__name__}.")
        k = np.asarray(camera_matrix, np.float64)
        if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] == 0 or k[1, 1] == 0:
            raise ValueError(f"BrownConradyPixels: camera_matrix must be a finite (3, 3) K with "
                             f"non-zero focal lengths; got shape {k.shape}.")
        k = k / k[2, 2]
        self.model = model
        self.focal_px = jnp.asarray([k[0, 0], k[1, 1]])
        self.principal_point_px = jnp.asarray([k[0, 2], k[1, 2]])

    def distort(self, pixels) -> jnp.ndarray:
        """Ideal pixels `(…,2)` → distorted pixels."""
        return self.model.distort_projection(pixels, self.focal_px, self.principal_point_px)

    def undistort(self, pixels, steps: int = NEWTON_STEPS) -> jnp.ndarray:
        """Distorted pixels `(…,2)` → ideal pixels (Newton, NaN where no inverse is near)."""
        return self.model.undistort_pixels(pixels, self.focal_px, self.principal_point_px,
                                           steps)


def pixel_distortion(distortion, geometry):
    """`distortion` as a pixel-to-pixel model (`distort(px)`: ideal → recorded pixels,
    `undistort(px)` back), the one interface the image pipeline uses.

    - `None` → `None`;
    - a [`BrownConrady`][diffpose.geometry.BrownConrady] (normalised camera coordinates, as
      OpenCV and MayaCam store it) → [`BrownConradyPixels`][diffpose.geometry.BrownConradyPixels]
      with `geometry`'s `K` (`camera_matrix`); feeding it pixels directly would be wrong by
      orders of magnitude;
    - any other object with `distort` and `undistort` methods (`IntensifierDistortion`,
      `BrownConradyPixels`, XMALab's `LookupDistortion`, a user's own model) is taken to work
      in pixels and returned as it is (an object whose `coordinates` attribute says otherwise
      is refused).

    Raises `TypeError` for anything else."""
    if distortion is None:
        return None
    if isinstance(distortion, BrownConrady):
        return BrownConradyPixels(distortion, camera_matrix(geometry))
    coords = getattr(distortion, "coordinates", "pixels")
    if not (callable(getattr(distortion, "distort", None))
            and callable(getattr(distortion, "undistort", None))):
        raise TypeError("distortion must be a BrownConrady or a pixel-to-pixel model with "
                        f"distort(px) and undistort(px) methods; got {type(distortion).__name__}.")
    if coords != "pixels":
        raise TypeError(f"distortion {type(distortion).__name__} works in {coords!r} "
                        "coordinates; wrap it as a pixel-to-pixel model (distort(px), "
                        "undistort(px)) for the image pipeline.")
    return distortion
