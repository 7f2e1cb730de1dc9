"""Strict test defaults: every test runs on CPU, deterministic, with warnings as errors."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")
# Measured in REFERENCE.md section 12: much faster MJX kinematics on CPU with jax 0.10
# (set only where the installed jaxlib knows the flag; see experiments.xla_flags).
from experiments.xla_flags import apply_cpu_flags  # noqa: E402

apply_cpu_flags()

import jax  # noqa: E402

jax.config.update("jax_numpy_dtype_promotion", "standard")
