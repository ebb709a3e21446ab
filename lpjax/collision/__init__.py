"""Collision layer: the paper's safety constraints and a batch closest-point solver.

* :mod:`lpjax.collision.constraints`: safety residuals in analytic form (paper
  section VI) for the planner, in the paper's form and the well-posed
  multiplier form (DESIGN.md item 3), vmapped over (time nodes x obstacles).
* :mod:`lpjax.collision.clearance`: ``clearance(robot, robot_pose, obstacle,
  obstacle_pose)``, the minimum of the obstacle's body function over the
  robot's solid body, batched, jit-able, differentiable by implicit
  differentiation of the KKT system.
* :mod:`lpjax.collision.bounds`: ``clearance_lower_bound``, a certified lower
  bound of the same minimum from separating planes (weak duality), for pairs
  whose Newton solve did not converge.
"""

from .bounds import clearance_lower_bound as clearance_lower_bound
from .clearance import DEFAULT_CHUNK_SIZE as DEFAULT_CHUNK_SIZE
from .clearance import Clearance as Clearance
from .clearance import clearance as clearance
from .constraints import FORMS as FORMS
from .constraints import SafetyJacobian as SafetyJacobian
from .constraints import SafetyResiduals as SafetyResiduals
from .constraints import model_corners as model_corners
from .constraints import multiplier_residuals as multiplier_residuals
from .constraints import paper_residuals as paper_residuals
from .constraints import residual_names as residual_names
from .constraints import residuals_and_jacobian as residuals_and_jacobian
from .constraints import residuals_grid as residuals_grid
