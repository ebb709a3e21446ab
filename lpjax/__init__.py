"""lpjax: analytic, differentiable Lp-norm collision constraints and SE(3) planning.

Implements, on JAX in float64, Hyun, Vela and Verriest, *Bendable Cuboid Robot
Path Planning with Collision Avoidance using Generalized Lp Norms*, with the
corrections listed in README.md. Importing lpjax enables ``jax_enable_x64``.
"""

from . import _config  # noqa: F401  (x64 before anything else)
from .geometry import BentCuboid as BentCuboid
from .geometry import Cuboid as Cuboid
from .geometry import Ellipsoid as Ellipsoid
from .geometry import Shape as Shape
from .geometry import Sphere as Sphere
from .geometry import lp_norm as lp_norm
from .se3 import Pose as Pose

__version__ = "0.1.0"
