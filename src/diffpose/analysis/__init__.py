"""Analysis: joint kinematics, error budgets and marker design, posteriors and propagation.

Numbers only; their figures are in [`diffpose.plots`][diffpose.plots]."""

from ._agreement import ErrorStatistics as ErrorStatistics
from ._agreement import LagCheck as LagCheck
from ._agreement import check_lag as check_lag
from ._agreement import error_statistics as error_statistics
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
from ._budget import rotate_view as rotate_view
from ._compare import compare_poses as compare_poses
from ._comparison import Comparison as Comparison
from ._design import Design as Design
from ._design import DesignCheck as DesignCheck
from ._design import DesignHistory as DesignHistory
from ._design import design_markers as design_markers
from ._design import verify_design as verify_design
from ._dofs import pose_dofs as pose_dofs
from ._kinematics import cardan_angles as cardan_angles
from ._kinematics import relative_pose as relative_pose
from ._kinematics import rotation_from_cardan as rotation_from_cardan
from ._posterior import LaplaceMove as LaplaceMove
from ._posterior import PosePrior as PosePrior
from ._posterior import Posterior as Posterior
from ._posterior import ShortChainWarning as ShortChainWarning
from ._posterior import check_laplace as check_laplace
from ._posterior import sample_posterior as sample_posterior
from ._propagation import CalibrationBudget as CalibrationBudget
from ._propagation import budget_from_monte_carlo as budget_from_monte_carlo
from ._propagation import draw_geometries as draw_geometries
from ._propagation import monte_carlo_calibration as monte_carlo_calibration
from ._propagation import propagate_calibration as propagate_calibration
from ._propagation import propagate_relative as propagate_relative
