"""lpjax: analytic, differentiable Lp-norm collision constraints and SE(3) planning.

Implements, on JAX in float64, Hyun, Vela and Verriest, *Bendable Cuboid Robot
Path Planning with Collision Avoidance using Generalized Lp Norms*, with the
corrections listed in README.md. Importing lpjax enables ``jax_enable_x64``.

Public names (DESIGN.md "Public names"): the shapes, :class:`Pose`,
:func:`clearance`, :func:`load_scenario`, :func:`plan`. The planner is imported
lazily (it pulls in OSQP and the solver layer), so ``import lpjax`` stays light.
"""

from typing import Any

from . import _config  # noqa: F401  (x64 before anything else)
from .collision import Clearance as Clearance
from .collision import clearance as clearance
from .geometry import BentCuboid as BentCuboid
from .geometry import Cuboid as Cuboid
from .geometry import Ellipsoid as Ellipsoid
from .geometry import Shape as Shape
from .geometry import Sphere as Sphere
from .geometry import lp_norm as lp_norm
from .scenarios import Scenario as Scenario
from .scenarios import ScenarioError as ScenarioError
from .scenarios import load_scenario as load_scenario
from .se3 import Pose as Pose

__version__ = "0.1.0"

_LAZY = {"plan": "planner", "PlanResult": "planner"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'lpjax' has no attribute {name!r}")


__all__ = [
    "BentCuboid",
    "Clearance",
    "Cuboid",
    "Ellipsoid",
    "PlanResult",
    "Pose",
    "Scenario",
    "ScenarioError",
    "Shape",
    "Sphere",
    "clearance",
    "load_scenario",
    "lp_norm",
    "plan",
]
