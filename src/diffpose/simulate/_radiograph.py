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
   the primary blurred over ~17 mm), vignetting `1 − vignetting · (ρ/ρ_field)²`, circular
   field (outside: a constant level), optional image-intensifier distortion
   (a pixel-to-pixel model such as `diffpose.IntensifierDistortion`).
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

import math
import numbers
from typing import cast

import cv2
import numpy as np

from ..geometry import XrayGeometry
from ._anatomy import capsule_image, fit_affine, static_background
from ._anatomy import project_np as _project
from ._distortion import as_distortion_map
from ._imaging import ImagingParams as ImagingParams
from ._scene import BeadTruth as BeadTruth
from ._scene import SceneBody as SceneBody
from ._scene import _as_scene, _geometry_np, _pose_arrays, _sub_exposure_poses

# Patch half-sizes: every size up to 24 px (little wasted area for the common small beads),
# coarser above (few large spheres).
_BUCKETS = tuple(range(3, 25)) + (28, 32, 40, 48, 64, 80, 96, 128, 160, 192, 256)
_MARGIN_PX = 256  # canvas margin of the moving-anatomy images (bones entering the field)
# Below this expected count a pixel's quantum noise is drawn from the exact Poisson law.
_GAUSS_MIN_PHOTONS = 30.0
# Rays per pixel along each axis are raised to ceil(_SS_RADIUS_PX / radius_px) (at most 12)
# for shadows smaller than a 1 mm bead at the knee's magnification.
_SS_RADIUS_PX = 18.5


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
        if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
            raise TypeError(f"render_frames: seed must be an integer; got {seed!r}.")
        if seed < 0:
            raise ValueError(f"render_frames: seed must be non-negative; got {seed}.")
        items, scene_times = _as_scene(scene, params)
        counts = {b.num_frames for b in items if b.num_frames is not None}
        if len(counts) > 1:
            raise ValueError(f"render_frames: all bodies need the same number of frames; got "
                             f"{sorted(counts)}.")
        num_frames: int = counts.pop() if counts else 1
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
        self._dist = as_distortion_map(params.distortion)
        self._truth_uv = uv if self._dist is None else self._dist.distort(uv)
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
            self._neg_static = -static_background(
                self.shape, bg_rng, strength=params.background_strength,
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
            dt = np.diff(cast(np.ndarray, self.times_s))  # set: __init__ requires it here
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
            acc = cast(np.ndarray, acc)  # `_moving` is not empty
            a = cv2.subtract(self._neg_static, cv2.resize(acc, (cols, rows),
                                                          interpolation=cv2.INTER_LINEAR))
        else:
            a = self._neg_static.copy()
        if self._dist is not None:
            mu, mv = self._dist.remap_maps(self.shape)
            a = cv2.remap(a, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        self._add_beads(a, k)
        return a

    def _add_beads(self, a: np.ndarray, k: int) -> None:
        p, g = self.params, self._g
        rows, cols = self.shape
        centres = self._sub_centres[k]  # (S, K, 3)
        uv_s, z_s = _project(g, centres)
        ok = np.all(z_s > 1e-6, axis=0)
        dist = self._dist
        if dist is not None:
            uv_s = dist.distort(uv_s)
        mid = self._truth_uv[k]
        r_px = self._radius_px[k]
        pad = 1.0 if dist is None else dist.stretch + 0.05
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
            # (cv2's stubs want arrays for the mean and SD; OpenCV takes scalars as Scalars)
            cv2.randn(z, 0.0, 1.0)  # pyright: ignore[reportCallIssue,reportArgumentType]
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
