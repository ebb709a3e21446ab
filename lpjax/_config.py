"""Numerical configuration shared by every lpjax module.

lpjax computes in float64: Lp norms with p up to 1000 and the closest-point
Newton iterations lose too much in float32. Importing any lpjax module turns on
``jax_enable_x64`` once, here. Users who need float32 elsewhere in the same
process should know that this flag is global to JAX.
"""

import jax

jax.config.update("jax_enable_x64", True)

DTYPE = "float64"
