"""The metrics accumulated inside the loop (``batch.rollout_metrics``, issue 12)
equal the reference: ``metrics._evaluate`` of the stored rollout.

Same values to round-off in float64 (the order of summation differs), same
dtypes, integer counts exactly — for a measured lap, an empty one, the
far-from-command flag and faults. The gradient through the online path is
checked against central differences in tests/test_sim.py (which runs
``batch.rollout_metrics``).
"""

import jax
import numpy as np
import pytest

import ibvs_jax as ij
from ibvs_jax import batch, metrics
from conftest import under_switch

# One static configuration (one compile per path) run on two scenarios that differ in traced values
# only: drops, outliers, a bad start and a delayed measured-input observer exercise the counters,
# the far-from-command flag and every signal; at 240 px/s lap 2 is reached within the 300 steps, at
# 60 px/s it is not (the n = 0 branches).
BASE = dict(n_steps=300, init_offset_px=(12.0, -9.0), observer_input="measured",
            noise=ij.make_noise(sigma_px=0.5, drop_prob=0.1, outlier_prob=0.05, outlier_px=20.0, delay_steps=2))
FEEDS = {"lap-2-reached": 240.0, "empty-lap": 60.0}


@pytest.fixture(scope="module")
def program():
    """Both paths in one program: one compile, the shared setup once."""
    both = under_switch(batch, "ONLINE_METRICS", jax.vmap(batch.rollout_metrics, in_axes=(None, 0)))
    sc = ij.make_scenario(feed_rate=FEEDS["lap-2-reached"], **BASE)
    return jax.jit(both).lower(sc, ij.seed_keys(3, 3)).compile()


@pytest.mark.parametrize("case", list(FEEDS))
def test_online_metrics_equal_evaluate(case, program):
    sc = ij.make_scenario(feed_rate=FEEDS[case], **BASE)
    keys = ij.seed_keys(3, 3)
    on, ref = program(sc, keys)
    for name in metrics.Metrics._fields:
        a, b = np.asarray(getattr(on, name)), np.asarray(getattr(ref, name))
        assert a.dtype == b.dtype, (name, a.dtype, b.dtype)
        if a.dtype.kind in "biu":
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-13, err_msg=name)
    assert int(np.sum(on.n_dropped)) > 0 and int(np.sum(on.n_outliers)) > 0
    if case == "empty-lap":
        assert int(np.sum(on.lap2_steps)) == 0
    else:
        assert np.all(np.asarray(on.lap2_steps) > 10)
        assert int(np.sum(on.n_contour_far)) > 0  # the window's edge was hit
