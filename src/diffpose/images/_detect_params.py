"""What `detect_markers` and `detect_blobs` take and return: the detection parameters
(`DetectionParams`: the thesis' criteria, polarity, method) and the per-marker result
(`Detections`) with its reasons."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

_REASONS = ("found", "outside image", "no candidate", "rejected by area/shape",
            "taken by another marker", "invalid prediction")


@dataclasses.dataclass(frozen=True)
class DetectionParams:
    """Parameters of the marker identification and measurement module (thesis Table 2-1).

    Attributes:
        window_px: side `s` of the square search window, pixels; `None` → `2·ceil(4·r) + 1`
            with `r` the projected bead radius (at least 15).
        log_sigma_px: σ of the inverted LoG kernel (eqs. 5–6), pixels (Table 2-1: 2.2).
        kernel_scale: the kernel side is `2·ceil(kernel_scale · max(r, σ)) + 1` pixels:
            proportional to the magnified bead radius as in the thesis (never smaller than the
            kernel's own σ would allow).
        gamma: threshold scale γ of eq. 7 (Table 2-1: 0.5).
        w_dist, w_intensity, w_area: ranking weights of eq. 10 (Table 2-1: 0.6, 0.2, 0.2).
        polarity: "bright" or "dark" beads.
        min_area_ratio, max_area_ratio: the area criterion. A component's area must lie in
            `[min_area_ratio · A, max_area_ratio · A]` with `A = π (r + σ/2)²`, the area of the
            LoG-thresholded blob of a bead of radius `r` (a 4-px bead's blob is wider than the
            bead because the kernel smooths it).
        shape_margin_px: the shape criterion. Every outermost pixel of a component must lie
            within `r + σ/2 + shape_margin_px` of its centroid (the thesis' "no farther than
            the magnified radius", widened by the kernel's blur).
        centroid: "fit" (the default of method "tophat") — a least-squares fit of a bead
            profile (a generalised Gaussian spot `A exp(−(ρ²/2s²)^β)` of free amplitude, width
            and flatness on a local plane) to the
            original image over a disc of radius `r + 3`, started from the component's
            centroid; unlike moments it is not pulled by a bone edge or a background slope
            crossing the bead, which the plane absorbs (a bead whose fit fails or wanders
            more than `r + 1` keeps its component centroid). "refined" (the default of method
            "thesis") — the intensity-weighted centroid of eqs. 8–9 computed
            over a disc of radius `r + 1` around the component, with the local background
            (median of a ring around the bead) subtracted, iterated `refine_steps` times; or
            "component" — eqs. 8–9 over the component's pixels with the intensities of the
            original image (after subtracting the component's minimum so the weights are
            non-negative for either polarity).
        refine_steps: iterations of the "refined" centroid.
        min_snr: a significance criterion the thesis does not have: a component's peak LoG
            response must exceed the window's median response by `min_snr` robust SDs
            (1.4826 · MAD), so that a window with no bead (occluded, out of the field) returns
            nothing instead of a noise blob. 0 turns it off.
        median_px: 3 or 5: a median prefilter of the search windows (and of the centroid
            patches) against impulse noise — saturated or dead pixels, the log of zero
            photon counts in very low-dose frames; 0 (default): none, as in the thesis.
        method: "tophat" (default) or "thesis". "thesis" filters the raw search window with
            the LoG (eqs. 5–7), as the thesis does; next to a strong intensity step (a bright
            bone edge in an image-intensifier frame) the step's LoG ridge is thresholded
            together with the bead and the merged component fails the area/shape criteria.
            "tophat" first removes the local background with a morphological top-hat (the
            window minus its grey opening by a disc of radius `tophat_radius_px`, in the
            beads' polarity): structures wider than the disc — edges, ramps, vignetting,
            cortical bone — are left out exactly for any slope, a bead (narrower than the disc)
            is kept whole; the LoG, eq. 7, the criteria and the refined centroid then work on
            that residual.
        tophat_radius_px: radius of the top-hat's disc, pixels; `None` → `ceil(r + 1.5)` with
            `r` the projected bead radius (the blurred bead must not fit inside it).
    """

    window_px: int | None = None
    log_sigma_px: float = 2.2
    kernel_scale: float = 2.0
    gamma: float = 0.5
    w_dist: float = 0.6
    w_intensity: float = 0.2
    w_area: float = 0.2
    polarity: str = "bright"
    min_area_ratio: float = 0.15
    max_area_ratio: float = 3.0
    shape_margin_px: float = 1.5
    centroid: str | None = None
    refine_steps: int = 2
    min_snr: float = 5.0
    median_px: int = 0
    method: str = "tophat"
    tophat_radius_px: float | None = None

    def __post_init__(self):
        if self.method not in ("tophat", "thesis"):
            raise ValueError(f"DetectionParams: method must be 'tophat' or 'thesis'; got "
                             f"{self.method!r}.")
        if self.tophat_radius_px is not None and not (np.isfinite(self.tophat_radius_px)
                                                      and 1 <= self.tophat_radius_px <= 256):
            raise ValueError(f"DetectionParams: tophat_radius_px must lie in [1, 256] or be "
                             f"None; got {self.tophat_radius_px!r}.")
        if self.polarity not in ("bright", "dark"):
            raise ValueError(f"DetectionParams: polarity must be 'bright' or 'dark'; got "
                             f"{self.polarity!r}.")
        if self.centroid is None:  # the method's own: the thesis' moments, or the fit
            object.__setattr__(self, "centroid", "refined" if self.method == "thesis" else "fit")
        if self.centroid not in ("refined", "component", "fit"):
            raise ValueError(f"DetectionParams: centroid must be 'fit', 'refined' or "
                             f"'component'; got {self.centroid!r}.")
        if self.window_px is not None and (int(self.window_px) != self.window_px
                                           or self.window_px < 5):
            raise ValueError(f"DetectionParams: window_px must be an integer ≥ 5; got "
                             f"{self.window_px!r}.")
        for name in ("log_sigma_px", "kernel_scale", "max_area_ratio"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"DetectionParams: {name} must be positive; got {v!r}.")
        if not 0.0 < self.gamma < 1.0:
            raise ValueError(f"DetectionParams: gamma must lie in (0, 1); got {self.gamma!r}.")
        ws = (self.w_dist, self.w_intensity, self.w_area)
        if min(ws) < 0 or not math.isclose(sum(ws), 1.0, rel_tol=1e-9, abs_tol=1e-9):
            raise ValueError(f"DetectionParams: the ranking weights must be non-negative and "
                             f"sum to 1; got {ws}.")
        if not 0 <= self.min_area_ratio < self.max_area_ratio:
            raise ValueError("DetectionParams: need 0 ≤ min_area_ratio < max_area_ratio.")
        if self.median_px not in (0, 3, 5):
            raise ValueError(f"DetectionParams: median_px must be 0, 3 or 5; got "
                             f"{self.median_px!r}.")
        if not (np.isfinite(self.min_snr) and self.min_snr >= 0):
            raise ValueError("DetectionParams: min_snr must be ≥ 0.")
        if not self.shape_margin_px >= 0:
            raise ValueError("DetectionParams: shape_margin_px must be ≥ 0.")
        if int(self.refine_steps) != self.refine_steps or self.refine_steps < 0:
            raise ValueError("DetectionParams: refine_steps must be a non-negative integer.")

    def window_for(self, radius_px: float) -> int:
        if self.window_px is not None:
            return int(self.window_px) | 1
        return max(15, 2 * math.ceil(4.0 * radius_px) + 1)

    def kernel_size_for(self, radius_px: float) -> int:
        return 2 * math.ceil(self.kernel_scale * max(radius_px, self.log_sigma_px)) + 1

    def tophat_for(self, radius_px: float) -> int:
        """Radius (px) of the top-hat's disc for beads of `radius_px`; 0 for the thesis
        method (no background removal)."""
        if self.method == "thesis":
            return 0
        if self.tophat_radius_px is not None:
            return int(math.ceil(self.tophat_radius_px))
        return max(int(math.ceil(radius_px + 1.5)), 2)


@dataclasses.dataclass(frozen=True)
class Detections:
    """Result of `detect_markers` for one image, in the order of the predicted markers.

    Attributes:
        centroids_px: `(n, 2)` measured `(u, v)`; NaN where the marker was not found.
        found: `(n,)` bool.
        area_px: `(n,)` area of the chosen component (pixels); NaN where not found.
        mean_intensity: `(n,)` mean original-image intensity over the component.
        score: `(n,)` the eq. 10 total rank of the chosen component (0–1).
        num_candidates: `(n,)` components that passed the area and shape criteria.
        reason: `(n,)` int code: 0 found, 1 window outside the image, 2 no component,
            3 all components rejected by the area/shape criteria, 4 its only blobs were taken
            by a marker that ranked them higher, 5 the prediction was not finite.
    """

    centroids_px: np.ndarray
    found: np.ndarray
    area_px: np.ndarray
    mean_intensity: np.ndarray
    score: np.ndarray
    num_candidates: np.ndarray
    reason: np.ndarray

    @property
    def num_found(self) -> int:
        return int(np.count_nonzero(self.found))

    def messages(self) -> list[str]:
        return [_REASONS[int(r)] for r in self.reason]



