"""A corner plot (pairwise marginals) of posterior samples, with matplotlib alone."""

from __future__ import annotations

import numpy as np

DETECTOR_LABELS = ("rot u (deg)", "rot v (deg)", "rot out (deg)", "t u (mm)", "t v (mm)",
                   "t out (mm)")
"""Labels of `Posterior.samples_detector` columns as `corner_plot(..., degrees=True)` shows
them."""


def corner_plot(samples, *, labels=None, truths=None, gaussian=None, degrees_columns=(),
                bins: int = 30, levels=(0.393, 0.865), figsize=None, fig=None):
    """Histograms of every column on the diagonal and 2-D histograms of every pair below it.

    Arguments:
        samples: `(S, d)` array (e.g. `Posterior.samples` or `Posterior.samples_detector(g)`),
            or a `Posterior` (its `samples`).
        labels: `d` axis labels.
        truths: optional `(d,)` values marked with lines (e.g. the true pose's tangent).
        gaussian: optional `(mean (d,), covariance (d, d))` drawn over the samples: the
            Laplace approximation's 1σ and 2σ ellipses (2-D Gaussian levels 0.393, 0.865) and
            its marginal densities.
        degrees_columns: indices of columns given in radians to be shown in degrees (samples,
            truths and the Gaussian are converted together).
        bins: histogram bins per axis.
        levels: probability mass inside the sample contours (2-D highest-density levels).
        fig: an existing matplotlib figure to draw into (else one is made).

    Returns the matplotlib `Figure`. Host-side (NumPy + matplotlib), never jit-ed.
    """
    import matplotlib.pyplot as plt

    if hasattr(samples, "samples") and not isinstance(samples, np.ndarray):
        samples = samples.samples
    x = np.array(samples, np.float64)
    if x.ndim != 2 or x.shape[0] < 2 or x.shape[1] < 1:
        raise ValueError(f"corner_plot: samples must be (S, d) with S >= 2; got {x.shape}.")
    if not np.all(np.isfinite(x)):
        raise ValueError("corner_plot: samples contain NaN or inf.")
    d = x.shape[1]
    if labels is not None and len(labels) != d:
        raise ValueError(f"corner_plot: {len(labels)} labels for {d} columns.")
    if isinstance(bins, bool) or not isinstance(bins, (int, np.integer)) or bins < 2:
        raise ValueError(f"corner_plot: bins must be an integer >= 2; got {bins!r}.")
    scale = np.ones(d)
    for i in degrees_columns:
        scale[i] = 180.0 / np.pi
    x = x * scale
    tr = None if truths is None else np.asarray(truths, np.float64) * scale
    if tr is not None and tr.shape != (d,):
        raise ValueError(f"corner_plot: truths must have shape ({d},); got {tr.shape}.")
    gm = gc = None
    if gaussian is not None:
        gm = np.asarray(gaussian[0], np.float64) * scale
        gc = np.asarray(gaussian[1], np.float64) * np.outer(scale, scale)
        if gm.shape != (d,) or gc.shape != (d, d):
            raise ValueError(f"corner_plot: gaussian must be (mean ({d},), covariance ({d}, "
                             f"{d})).")

    if fig is None:
        fig = plt.figure(figsize=figsize or (1.9 * d + 0.5, 1.9 * d + 0.5))
    axes = fig.subplots(d, d, squeeze=False)
    lo, hi = np.quantile(x, [0.002, 0.998], axis=0)
    span = np.where(hi > lo, hi - lo, 1.0)
    lo, hi = lo - 0.1 * span, hi + 0.1 * span
    for i in range(d):
        for j in range(d):
            ax = axes[i, j]
            if j > i:
                ax.set_axis_off()
                continue
            if i == j:
                ax.hist(x[:, i], bins=bins, range=(lo[i], hi[i]), density=True,
                        histtype="step", color="k")
                if gm is not None and gc is not None and gc[i, i] > 0:
                    g = np.linspace(lo[i], hi[i], 200)
                    s = np.sqrt(gc[i, i])
                    ax.plot(g, np.exp(-0.5 * ((g - gm[i]) / s) ** 2) / (s * np.sqrt(2 * np.pi)),
                            color="C1")
                ax.set_yticks([])
            else:
                h, xe, ye = np.histogram2d(x[:, j], x[:, i], bins=bins,
                                           range=[[lo[j], hi[j]], [lo[i], hi[i]]])
                ax.imshow(h.T, origin="lower", extent=(xe[0], xe[-1], ye[0], ye[-1]),
                          aspect="auto", cmap="Greys")
                _contours(ax, h, xe, ye, levels)
                if gm is not None and gc is not None:
                    _ellipses(ax, gm[[j, i]], gc[np.ix_([j, i], [j, i])])
            if tr is not None:
                ax.axvline(tr[j], color="C0", lw=0.8)
                if i != j:
                    ax.axhline(tr[i], color="C0", lw=0.8)
            if i == d - 1 and labels is not None:
                ax.set_xlabel(labels[j])
            elif i != d - 1:
                ax.set_xticklabels([])
            if j == 0 and i > 0 and labels is not None:
                ax.set_ylabel(labels[i])
            elif j > 0 and i != j:
                ax.set_yticklabels([])
            ax.tick_params(labelsize=7)
    return fig


def _contours(ax, h, xe, ye, levels):
    flat = np.sort(h.ravel())[::-1]
    cum = np.cumsum(flat) / max(flat.sum(), 1.0)
    thresholds = sorted({float(flat[min(np.searchsorted(cum, q), flat.size - 1)])
                         for q in levels})
    thresholds = [t for t in thresholds if 0 < t < flat[0]]
    if thresholds:
        xc, yc = 0.5 * (xe[1:] + xe[:-1]), 0.5 * (ye[1:] + ye[:-1])
        ax.contour(xc, yc, h.T, levels=thresholds, colors="k", linewidths=0.7)


def _ellipses(ax, mean, cov):
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    if np.any(w <= 0):
        return
    t = np.linspace(0, 2 * np.pi, 100)
    circle = np.stack([np.cos(t), np.sin(t)])
    for k in (1.0, 2.0):
        pts = mean[:, None] + (v * np.sqrt(w)) @ circle * k
        ax.plot(pts[0], pts[1], color="C1", lw=0.8)
