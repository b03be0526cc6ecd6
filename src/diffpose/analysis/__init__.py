"""Analysis: joint kinematics, error budgets and marker design, posteriors and propagation."""

from ._kinematics import cardan_angles as cardan_angles
from ._kinematics import relative_pose as relative_pose
from ._kinematics import rotation_from_cardan as rotation_from_cardan
from ._budget import DOF_NAMES as DOF_NAMES
from ._budget import BudgetSweep as BudgetSweep
from ._budget import ErrorBudget as ErrorBudget
from ._budget import MonteCarloSD as MonteCarloSD
from ._budget import at_depth as at_depth
from ._budget import bead_subsets as bead_subsets
from ._budget import detector_sd as detector_sd
from ._budget import error_budget as error_budget
from ._budget import monte_carlo_sd as monte_carlo_sd
from ._budget import out_of_plane_sd as out_of_plane_sd
from ._budget import plot_error_budget as plot_error_budget
from ._budget import rotate_view as rotate_view
from ._design import Design as Design
from ._design import DesignCheck as DesignCheck
from ._design import DesignHistory as DesignHistory
from ._design import design_markers as design_markers
from ._design import plot_design as plot_design
from ._design import verify_design as verify_design
