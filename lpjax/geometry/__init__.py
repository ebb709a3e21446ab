"""Lp geometry kernel: weighted Lp norms, cuboid and bent-cuboid bodies, paper objects."""

from . import bent as bent
from . import paper as paper
from .lp import lp_norm as lp_norm
from .lp import lp_norm_and_grad as lp_norm_and_grad
from .lp import lp_norm_grad as lp_norm_grad
from .lp import lp_norm_hess as lp_norm_hess
from .projections import P_bent as P_bent
from .projections import P_regular as P_regular
from .projections import Q_bar as Q_bar
from .projections import U as U
from .projections import V_polar as V_polar
from .projections import V_regular as V_regular
from .projections import W as W
from .shapes import BentCuboid as BentCuboid
from .shapes import Cuboid as Cuboid
from .shapes import Ellipsoid as Ellipsoid
from .shapes import Shape as Shape
from .shapes import Sphere as Sphere
from .shapes import check_bend_validity as check_bend_validity
from .shapes import max_valid_curvature as max_valid_curvature
