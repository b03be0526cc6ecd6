"""Figures, with matplotlib (host-side; the Agg backend, written to files, never shown).

- [`plot_kinematics`][diffpose.plots.plot_kinematics]: joint angles and translations against
  time (optionally against the truth).
- [`plot_pose_uncertainty`][diffpose.plots.plot_pose_uncertainty]: per-DOF pose SDs in the
  detector frame along a sequence.
- [`plot_comparison`][diffpose.plots.plot_comparison]: Bland–Altman per DOF and the error
  series of a [`Comparison`][diffpose.analysis.Comparison] (also `Comparison.plot`).
- [`corner_plot`][diffpose.plots.corner_plot]: pairwise marginals of posterior samples.
- [`plot_error_budget`][diffpose.plots.plot_error_budget]: the Cramér–Rao SD per DOF against
  each lever of an [`ErrorBudget`][diffpose.analysis.ErrorBudget].
- [`plot_design`][diffpose.plots.plot_design]: a marker layout before and after
  [`design_markers`][diffpose.analysis.design_markers].

The numbers behind every figure come from `diffpose.analysis` and `diffpose.estimate`; this
package only draws them (matplotlib is imported when a figure is made).
"""

from ._budget import plot_error_budget as plot_error_budget
from ._corner import DETECTOR_LABELS as DETECTOR_LABELS
from ._corner import corner_plot as corner_plot
from ._design import plot_design as plot_design
from ._sequence import DEFAULT_KINEMATICS_LABELS as DEFAULT_KINEMATICS_LABELS
from ._sequence import plot_comparison as plot_comparison
from ._sequence import plot_kinematics as plot_kinematics
from ._sequence import plot_pose_uncertainty as plot_pose_uncertainty
