"""The marker-layout design's figure: the layouts before and after, and the objective."""

from __future__ import annotations

from ..analysis import Design


def plot_design(design: Design, path=None):
    """Before/after figure: the layouts in the body frame (three projections) and the
    objective history. Returns the matplotlib `Figure` (saved to `path` if given)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    if not isinstance(design, Design):
        raise TypeError("plot_design: design must be a Design from design_markers.")
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.8))
    lo, hi = design.box_mm
    for ax, (a, b) in zip(axes[:3], ((0, 1), (0, 2), (1, 2)), strict=True):
        ax.add_patch(Rectangle((lo[a], lo[b]), hi[a] - lo[a], hi[b] - lo[b], fill=False,
                               ls=":", color="grey"))
        ax.plot(design.initial_markers_mm[:, a], design.initial_markers_mm[:, b], "o",
                mfc="none", color="grey", label="start")
        ax.plot(design.markers_mm[:, a], design.markers_mm[:, b], "o", color="C3",
                label="design")
        if design.fixed.any():
            ax.plot(design.markers_mm[design.fixed, a], design.markers_mm[design.fixed, b], "kx",
                    label="fixed")
        ax.set_xlabel("xyz"[a] + " (mm, body)")
        ax.set_ylabel("xyz"[b] + " (mm, body)")
        ax.set_aspect("equal")
        ax.set_xlim(lo[a] - 3, hi[a] + 3)
        ax.set_ylim(lo[b] - 3, hi[b] + 3)
    axes[0].legend(fontsize=7, loc="upper right")
    h = design.history
    axes[3].plot(h.mean_sd_mm * 1e3, label="mean")
    axes[3].plot(h.worst_sd_mm * 1e3, label="worst")
    axes[3].set_xlabel("iteration")
    axes[3].set_ylabel("out-of-plane SD bound (µm)")
    axes[3].legend(fontsize=7)
    axes[3].grid(alpha=0.3)
    fig.suptitle(f"out-of-plane SD {design.mean_sd_before_mm * 1e3:.0f} -> "
                 f"{design.mean_sd_after_mm * 1e3:.0f} µm (mean over poses, "
                 f"sigma = {design.sigma_px:g} px)", fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig
