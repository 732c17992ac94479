"""Control over XLA:CPU's kernel boundaries inside the closed loop (issue 12)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def stage(values: tuple, one) -> tuple:
    """Materialise ``values`` once: each divided by ``one``, a run-time 1.0.

    XLA:CPU emits one kernel per output of the step and fuses into each the
    whole expression it needs, duplicating any producer made of "cheap"
    operations (multiply, add, select): without this, the tip projection (two
    polynomial sincos, the camera transform) was recomputed in ~20 kernels of
    every visual step (2,924 fused operations per seed and step for ~300 of
    arithmetic; ``python benchmarks/bench_parts.py --hlo``). A division is
    "expensive" to XLA's fusion heuristic, which then keeps it, and the cone
    under it, in one kernel whose output the others read.
    ``lax.optimization_barrier`` does not do this on CPU (it is expanded before
    fusion). ``x / 1.0 == x`` exactly; ``one`` carries no gradient.
    """
    return tuple(v / one if jnp.issubdtype(jnp.result_type(v), jnp.floating) else v for v in values)


def runtime_one(x) -> jax.Array:
    """Exactly 1.0 (dtype of ``x``), computed from a program input ``x`` so that XLA
    cannot fold it into a constant (a division by a constant 1.0 would be simplified
    away). ``x / x`` is exactly 1 for finite ``x > 0``; any other ``x`` gives 1.0 too. No gradient."""
    x = jax.lax.stop_gradient(jnp.asarray(x))
    return jnp.where(jnp.isfinite(x) & (x > 0), x / jnp.where(x > 0, x, 1.0), jnp.ones_like(x))


__all__ = ["runtime_one", "stage"]
