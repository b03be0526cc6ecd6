"""The error budget's figure: the Cramér–Rao SD per DOF against each lever."""

from __future__ import annotations

import numpy as np

from ..analysis import DOF_NAMES, ErrorBudget

_LEVER_LABELS = {"bead_count": "beads", "spread": "layout scale", "depth_mm":
                 "source-object distance (mm)", "view_rad": "view rotation (deg)",
                 "sigma_px": "centroid noise (px)"}


def plot_error_budget(budget: ErrorBudget, *, monte_carlo: dict | None = None, path=None):
    """One column per lever of `budget`: translation SDs (µm, top row) and rotation SDs
    (millidegrees, bottom row), log scale, against the lever; out-of-plane in red.

    `monte_carlo` optionally maps a lever name to `(values, rmse (k, 6))` from `monte_carlo_sd`
    runs, drawn as open circles. Returns the matplotlib `Figure` (saved to `path` if given).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    if not isinstance(budget, ErrorBudget):
        raise TypeError("plot_error_budget: budget must be an ErrorBudget from error_budget.")
    if not budget.sweeps:
        raise ValueError("plot_error_budget: the budget has no sweeps; pass at least one lever "
                         "to error_budget.")
    names = list(budget.sweeps)
    fig, axes = plt.subplots(2, len(names), figsize=(3.3 * len(names), 5.4), squeeze=False,
                             sharex="col")
    colours = ("C0", "C1", "C3")
    for col, name in enumerate(names):
        sw = budget.sweeps[name]
        x = np.degrees(sw.values) if name == "view_rad" else sw.values
        mc = None
        if monte_carlo and name in monte_carlo:
            mv, mr = monte_carlo[name]
            mc = (np.degrees(mv) if name == "view_rad" else np.asarray(mv), np.asarray(mr))
        for row, (offset, unit, scale) in enumerate(((3, "µm", 1e3),
                                                     (0, "mdeg", np.degrees(1.0) * 1e3))):
            ax = axes[row][col]
            for k in range(3):
                i = offset + k
                ax.plot(x, sw.sd[:, i] * scale, "-", color=colours[k], label=DOF_NAMES[i])
                if mc is not None:
                    ax.plot(mc[0], mc[1][:, i] * scale, "o", color=colours[k], mfc="none")
            ax.set_yscale("log")
            ax.grid(alpha=0.3, which="both")
            if col == 0:
                ax.set_ylabel(f"{'translation' if offset else 'rotation'} SD ({unit})")
            if row == 1:
                ax.set_xlabel(_LEVER_LABELS.get(name, name))
            if col == 0:
                ax.legend(fontsize=7)
    fig.suptitle(f"Cramér–Rao SD per DOF (detector axes), sigma = {budget.sigma_px:g} px"
                 + ("; circles: Monte Carlo" if monte_carlo else ""), fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig
