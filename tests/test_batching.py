"""ibvs_jax._batching: initial values tied to the seed and the scenario so that vmap batches,
and jvp differentiates, a scan body in one pass.

What is checked: the values are exactly the inputs (every dtype), their tangents and
cotangents are exactly the inputs' (the reference gets an exact 0), vmap sees a tied value as
batched (``out_axes=None`` refuses it) and its tangent as batched over the seeds and the
directions, XLA folds the tie away (no select left in the optimised program), and the closed
loop's initial state goes into its scan batched."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ibvs_jax as ij
from ibvs_jax import _batching, sim


def _leaves():
    return {"f": jnp.asarray([1.5, -jnp.inf, jnp.nan], jnp.float32), "i": jnp.asarray(-7, jnp.int32),
            "b": jnp.asarray([True, False]), "s": jnp.asarray(2.0, jnp.float32)}


def test_values_and_dtypes_are_unchanged():
    x = _leaves()
    y = _batching.batched_like(x, jnp.uint32(123456789))
    for k in x:
        assert y[k].dtype == x[k].dtype and y[k].shape == x[k].shape
        np.testing.assert_array_equal(np.asarray(y[k]), np.asarray(x[k]))  # nan and inf kept as they are


def test_tangents_and_cotangents_are_the_values_own():
    def f(x, r):
        return _batching.batched_like(x, r) ** 2

    x, r = jnp.asarray([1.0, -2.0, 3.0]), jnp.asarray(5.0)
    gx, gr = jax.grad(lambda x, r: jnp.sum(f(x, r)), argnums=(0, 1))(x, r)
    np.testing.assert_array_equal(np.asarray(gx), 2 * np.asarray(x))
    assert float(gr) == 0.0
    # A NaN cotangent does not leak into the reference (a select, not a product with 0).
    assert float(jax.grad(lambda r: jnp.sum(_batching.batched_like(x, r) * jnp.nan))(r)) == 0.0
    _, t = jax.jvp(f, (x, r), (jnp.ones(3), jnp.asarray(7.0)))
    np.testing.assert_array_equal(np.asarray(t), 2 * np.asarray(x))  # d(x²) along dx = 1; dr ignored


def test_loop_ref_is_batched_and_differentiated_like_the_seed_and_the_params():
    keys = ij.seed_keys(0, 3)
    params = {"k": jnp.asarray(2.0), "K": jnp.asarray([1.0, 4.0]), "n": jnp.asarray(3, jnp.int32)}

    def tangent_of_tied_zero(key, p, v):
        fn = lambda p: _batching.batched_like(jnp.zeros(()), _batching.loop_ref(key, p, jnp.float32))  # noqa: E731
        return jax.jvp(fn, (p,), (v,))

    v = {"k": jnp.asarray(1.0), "K": jnp.zeros(2), "n": np.zeros((), jax.dtypes.float0)}
    y, t = jax.vmap(tangent_of_tied_zero, in_axes=(0, None, None))(keys, params, v)
    np.testing.assert_array_equal(np.asarray(y), 0.0)
    np.testing.assert_array_equal(np.asarray(t), 0.0)  # the value's own (zero) tangent
    # ... but vmap sees the tangent batched over the seeds (it carries the seed's dependence).
    with pytest.raises(ValueError, match="out_axes"):
        jax.vmap(tangent_of_tied_zero, in_axes=(0, None, None), out_axes=(0, None))(keys, params, v)


def test_vmap_sees_the_tied_value_as_batched():
    keys = ij.seed_keys(0, 4)

    def untied(k):
        return jnp.zeros(())

    def tied(k):
        return _batching.batched_like(jnp.zeros(()), _batching.seed_scalar(k))

    assert jax.vmap(untied, out_axes=None)(keys).shape == ()  # unbatched: allowed
    with pytest.raises(ValueError, match="out_axes"):
        jax.vmap(tied, out_axes=None)(keys)
    assert jax.vmap(tied)(keys).shape == (4,)
    # Raw uint32 keys (jax.random.PRNGKey) work the same.
    raw = jax.random.key_data(keys)
    assert jax.vmap(tied)(raw).shape == (4,)


def test_xla_folds_the_tie_away():
    def f(x, r):
        return _batching.batched_like(x, r) * 3.0

    hlo = jax.jit(f).lower(jnp.ones((5,)), jnp.uint32(1)).compile().as_text()
    assert "select" not in hlo


def test_the_closed_loops_state_enters_its_scan_batched(monkeypatch):
    """Under vmap every leaf of the loop's initial state depends on the key, so the first
    batching pass of the step is the last; without the tie the state is the scenario's alone
    (unbatched: what made vmap batch the step twice)."""
    sc = ij.make_scenario()
    keys = ij.seed_keys(0, 2)
    carry0 = lambda k: sim._loop(sc, k).carry0  # noqa: E731
    for leaf in jax.tree_util.tree_leaves(jax.eval_shape(jax.vmap(carry0), keys)):
        assert leaf.shape[0] == 2
    with pytest.raises(ValueError, match="out_axes"):
        jax.eval_shape(jax.vmap(carry0, out_axes=None), keys)
    monkeypatch.setattr(_batching, "batched_like", lambda tree, ref: tree)
    untied = jax.eval_shape(jax.vmap(carry0, out_axes=None), keys)  # allowed: nothing depends on the key
    assert len(jax.tree_util.tree_leaves(untied)) > 10
