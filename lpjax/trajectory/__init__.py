"""Trajectory layer: B-spline bases, flat SE(3) kinematics, the planning NLP, initial guesses.

* :mod:`lpjax.trajectory.bspline`: clamped B-splines of any degree over tau in [0, 1]
  (banded bases and derivatives, convex-hull bounds).
* :mod:`lpjax.trajectory.kinematics`: body velocity and rates of a (position,
  unnormalised quaternion) spline pair, slerp.
* :mod:`lpjax.trajectory.transcription`: :class:`Transcription`, the planning NLP of a
  scenario (an :class:`lpjax.solvers.nlp.NLP` with exact sparsity patterns).
* :mod:`lpjax.trajectory.initial`: detour candidates, the optax penalty phase, closest
  points for the first NLP iterate.
"""

from .bspline import BandedBasis as BandedBasis
from .bspline import BSpline as BSpline
from .bspline import basis_matrix as basis_matrix
from .bspline import clamped_knots as clamped_knots
from .bspline import convex_hull_bounds as convex_hull_bounds
from .transcription import SplineGuess as SplineGuess
from .transcription import Transcription as Transcription
