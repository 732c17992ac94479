"""Tracing-time help for ``vmap`` and ``jvp`` over the closed loop's scans (issue 12).

Both transformations decide what a ``lax.scan`` (or ``fori_loop``) carries by a fixpoint:
``vmap`` batches the body with the carries batched *at entry* and, whenever a carry comes out
batched that went in unbatched, batches the whole body again; ``jvp`` does the same with the
carries whose tangent is non-zero. The closed loop's initial state depends on neither the seed
(the noise enters through the draws) nor the tuned gains, so every vmapped rollout traced its
~2,000-equation step twice, its joint loop (statistics starting at zero) two or three times per
pass, and a gradient linearised the step four times, a forward-mode gradient batched it over
the directions four times more: ~1/4 of the forward program's tracing, more of the gradients'.
:func:`batched_like` ties such an initial value to a reference that is batched and
differentiated wherever the rollout is (:func:`loop_ref`: the seed's key and the scenario),
so that the first pass is the last.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def seed_scalar(key: jax.Array) -> jax.Array:
    """A uint32 scalar of the PRNG ``key`` (typed, or raw uint32 ``(2,)``): a value that is
    batched wherever the key is."""
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return jnp.ravel(key)[0]


def loop_ref(key: jax.Array, params, dtype) -> jax.Array:
    """A ``dtype`` scalar batched wherever ``key`` is, with a tangent wherever any inexact
    leaf of the pytree ``params`` has one, and that tangent batched like the key too: the
    seed (as a number) times the sum of all their elements. The reference
    :func:`batched_like` ties the closed loop's initial values to; its value is never used
    (a select never picks it, so an overflow to inf is harmless)."""
    seed = seed_scalar(key).astype(dtype)
    # One equation or two per leaf (most are scalars): the sum of each leaf, in its dtype.
    parts = [x if jnp.ndim(x) == 0 else jnp.sum(x) for x in jax.tree_util.tree_leaves(params)
             if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
    parts = [p if p.dtype == dtype else p.astype(dtype) for p in map(jnp.asarray, parts)]
    return seed * sum(parts[1:], parts[0]) if parts else seed


def batched_like(tree, ref):
    """``tree`` with every array leaf unchanged in value and in tangent, but seen by ``vmap``
    as batched wherever ``ref`` (a scalar, or an array of the leaves' shape) is, and by ``jvp``
    as differentiated wherever ``ref`` is.

    Each leaf ``x`` becomes ``select(True, x, ref)``: exactly ``x``, whose tangent is exactly
    ``x``'s (the select picks it; ``ref``'s is only *there*, for the fixpoints in the module
    docstring) and whose cotangent reaches ``ref`` as an exact 0 (no ``0 · inf``: a select,
    not a product). XLA folds the constant select away, so the compiled program is the one
    without it."""
    r = jnp.asarray(ref)
    as_dtype = {}  # one conversion of ref per dtype (the leaves are mostly scalars of two or three dtypes)

    def tie(x):
        x = jnp.asarray(x)
        if x.dtype not in as_dtype:
            as_dtype[x.dtype] = r.astype(x.dtype)
        rx = as_dtype[x.dtype]
        if rx.shape != x.shape:
            rx = jnp.broadcast_to(rx, x.shape)
        return jax.lax.select(np.ones(x.shape, bool), x, rx)

    return jax.tree_util.tree_map(tie, tree)


__all__ = ["batched_like", "loop_ref", "seed_scalar"]
