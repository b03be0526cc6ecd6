"""Robust scale and the outlier rule, host side (NumPy), for every fit that flags outliers
(the cage, intensifier and multi-view calibrations) and the detector's noise floor."""

from __future__ import annotations

import numpy as np

# σ of a normal sample from its median absolute deviation: 1 / Φ⁻¹(3/4)
MAD_TO_SIGMA = 1.4826


def robust_sigma(values, axis=None):
    """`1.4826 · median(|x − median(x)|)` along `axis` (all entries when None): the standard
    deviation of normal data, unmoved by a minority of outliers. Keeps the input's float
    dtype."""
    x = np.asarray(values)
    med = np.median(x, axis=axis, keepdims=True)
    return MAD_TO_SIGMA * np.median(np.abs(x - med), axis=axis)


def outlier_flags(distance, components, sigma):
    """The calibrations' outlier rule: threshold `max(5 σ_rob, 3 σ̂, 1e-6)`, with `σ_rob` the
    robust σ of the finite residual `components` of the points in the fit and `σ̂` the fit's
    own noise estimate `sigma`; returns `(flags, threshold)` where `flags` marks the points
    whose residual `distance` is finite and beyond it."""
    comps = np.asarray(components, np.float64).ravel()
    comps = comps[np.isfinite(comps)]
    sigma_rob = float(robust_sigma(comps)) if comps.size else 0.0
    threshold = max(5.0 * sigma_rob, 3.0 * float(sigma), 1e-6)
    dist = np.asarray(distance, np.float64)
    return np.where(np.isfinite(dist), dist > threshold, False), threshold
