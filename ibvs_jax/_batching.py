"""Tracing-time help for ``jax.vmap`` over the closed loop's scans (issue 12).

``vmap``'s rule for ``lax.scan`` (and ``fori_loop``) finds which carries are batched by a
fixpoint: it batches the body with the carries batched *at entry*, and when a carry comes
out batched that went in unbatched it batches the whole body again. The closed loop's
initial state depends on the scenario only (the noise enters through the draws), so every
vmapped rollout traced its ~2,000-equation step twice, and the joint loop inside it (whose
statistics start at zero) two or three times per outer pass: ~1/4 of the forward program's
tracing (``python benchmarks/bench_phases.py --programs forward``).
:func:`batched_like` ties such an initial value to a value that is batched (the seed's key,
the joint state), so that the first pass is the last.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def seed_scalar(key: jax.Array) -> jax.Array:
    """A uint32 scalar of the PRNG ``key`` (typed, or raw uint32 ``(2,)``): a value that is
    batched wherever the key is, for :func:`batched_like`."""
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return jnp.ravel(key)[0]


def batched_like(tree, ref):
    """``tree`` with every array leaf unchanged in value, but batched under ``vmap`` wherever
    the scalar ``ref`` is.

    Each leaf ``x`` becomes ``select(True, x, ref)``: exactly ``x`` (no arithmetic, so no
    ``0 · inf`` and no rounding), no gradient into ``ref``, and XLA folds the constant
    select away, so the compiled program is the one without it. What changes is only
    how ``vmap`` sees the leaf: batched from the start (see the module docstring)."""
    r = jax.lax.stop_gradient(jnp.asarray(ref))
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


__all__ = ["batched_like", "seed_scalar"]
