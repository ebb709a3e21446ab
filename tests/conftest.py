"""Test configuration: float64 and strict rank promotion for every test.

x64 is also enabled by importing lpjax (lpjax/_config.py); it is stated here so a
test that imports only jax still runs in float64.
"""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
