"""Test configuration: float64 everywhere (checks against references need it).

float32 behaviour is tested explicitly in subprocesses / with explicit dtypes.
"""

import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
