"""The XLA options of the simulation programs (ibvs_jax/_compile.py).

LLVM -O1 on the CPU is a compile-time choice: the same HLO, so every metric
must equal XLA's default (-O2) build to round-off (float64, encoder quantisation
off: 1e-10 relative; 7e-13 observed in tau_peak, LLVM contracts or orders a few
operations differently; with quantisation on, a flipped encoder count moves
tau_peak by ~2 %, as any change of the compiled program does), and the
override switch must restore the default.
"""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ibvs_jax as ij
from ibvs_jax import _compile, batch


@pytest.mark.long  # ~13 s (two compiles of the loop); `pytest -m long` runs it
def test_cpu_programs_get_the_options_and_equal_the_default_build():
    assert _compile.cpu_compiler_options() == {"xla_backend_optimization_level": 1, "xla_cpu_use_fusion_emitters": True}
    sc = ij.make_scenario(feed_rate=240.0, laps=1, n_steps=120, quantize_encoders=False)  # a short lap, scored
    keys = ij.seed_keys(3, 4)
    ours = batch._batched.lower(sc, keys)
    default = jax.jit(jax.vmap(batch.rollout_metrics, in_axes=(None, 0))).lower(sc, keys)
    assert ours.as_text() == default.as_text()  # same program; only LLVM's optimisation level differs
    a, b = ours.compile()(sc, keys), default.compile()(sc, keys)
    for f in a._fields:
        np.testing.assert_allclose(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), rtol=1e-10, atol=1e-12,
                                   err_msg=f)
    assert float(jnp.mean(a.contour_rms)) > 0


@pytest.mark.parametrize("value, expected", [("", {}), ("2", {"xla_backend_optimization_level": 2, "xla_cpu_use_fusion_emitters": True})])
def test_the_environment_switch(value, expected, monkeypatch):
    monkeypatch.setenv("IBVS_JAX_XLA_OPT_LEVEL", value)  # read when a program is first built
    assert _compile.cpu_compiler_options() == expected


def test_a_bad_level_is_one_line_from_the_cli(tmp_path):
    env = dict(os.environ, IBVS_JAX_XLA_OPT_LEVEL="fast")
    p = subprocess.run([sys.executable, "-m", "ibvs_jax.cli", "simulate", "--json", "--out", str(tmp_path)],
                       env=env, capture_output=True, text=True)
    assert p.returncode == 2, p.stderr
    assert "IBVS_JAX_XLA_OPT_LEVEL must be 0, 1, 2, 3 or empty" in p.stderr and "'fast'" in p.stderr
    assert "Traceback" not in p.stderr
