"""Test configuration: float64 and strict rank promotion for every test.

x64 is also enabled by importing lpjax (lpjax/_config.py); it is stated here so a
test that imports only jax still runs in float64.
"""

import os
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")
# One JAX persistent compilation cache for the whole run, shared by the xdist workers
# and by the notebook kernels and CLI subprocesses they start (all inherit the
# environment): several tests build the same paper-rigid NLP and clearance solvers,
# whose XLA compilation is most of their time. An entry is keyed by the program's HLO,
# the jax version and the compiler flags, so a hit runs the very program a miss would
# compile. Set JAX_COMPILATION_CACHE_DIR to move it, or to "" to turn it off.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax-compilation-cache"),
)
# Cache every program, not only those that took >= 1 s (JAX's default): the many
# small programs of eager array code and of the mid-sized jitted helpers cost 0.05-1 s
# each to compile and are compiled again by every worker, notebook kernel and CLI
# subprocess; reading one back is a few milliseconds.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
