"""`ImagingParams`: how the simulator forms a radiograph (detector, dose, noise, display).

Host-side, frozen dataclass; see `_radiograph` for the physics. Conventions: mm, seconds;
pixels `(u, v)` = (column, row), the centre of the top-left pixel at (0, 0).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any

import numpy as np

from ._anatomy import MU_PER_MM
from ._distortion import is_pixel_distortion_model, typical_intensifier

_BIT_DEPTHS = (8, 10, 12, 16)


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
        distortion: `None` or a pixel-to-pixel model: `diffpose.IntensifierDistortion` (the
            model the calibration fits and `track` corrects with, so simulated and fitted
            distortions can be compared) or any model with `distort(px)`/`undistort(px)`,
            `coordinates = "pixels"`, `centre_px` and `radius_px`.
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
    distortion: Any = None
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
        if self.distortion is not None and not is_pixel_distortion_model(self.distortion):
            raise TypeError("ImagingParams: distortion must be None or a pixel-to-pixel model "
                            "such as diffpose.IntensifierDistortion; got "
                            f"{type(self.distortion).__name__}.")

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
                   distortion=typical_intensifier((rows, cols)))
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
