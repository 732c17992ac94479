"""The programs the compile and cache benchmarks time, built the same way for both.

``build(what)`` → ``(program, args)``: ``forward`` = ``batch._batched`` at B = 256 (what
``monte_carlo`` runs); ``fwdgrad`` = the tuner's forward-mode per-seed value-and-gradient at
B = 16 over the default gain names; ``reverse`` = the same in reverse mode at B = 256.
Imported by the benchmark workers (``benchmarks/`` on their ``sys.path``).
"""

import jax
import jax.numpy as jnp

import ibvs_jax as ij
from ibvs_jax import batch
from ibvs_jax import tuning as T

PROGRAMS = ("forward", "fwdgrad", "reverse")


def build(what: str, B: int | None = None):
    """``(program, args)``; ``B`` overrides the batch (default 256, ``fwdgrad`` 16)."""
    if what not in PROGRAMS and not what.startswith("leaves:"):
        raise SystemExit(f"program must be one of {PROGRAMS} or leaves:GROUP; got {what!r}")
    sc = ij.make_scenario()
    if what.startswith("leaves:"):
        group, keys = what[7:], ij.seed_keys(0, B or 64)
        if group == "all":
            return ij.jit(jax.value_and_grad(batch._loss), seeds_arg=1), (sc, keys)
        part = {f: getattr(sc, f) for f in group.split("+")}
        return ij.jit(jax.value_and_grad(lambda p, k: batch._loss(sc.replace(**p), k)), seeds_arg=1), (part, keys)
    if what == "forward":
        return batch._batched, (sc, ij.seed_keys(0, B or 256))
    B = B or (16 if what == "fwdgrad" else 256)
    names = T.default_gains(sc)
    theta = {n: jnp.log(T.get_path(sc, n)) for n in names}
    keys, ukeys = ij.seed_keys(0, B), jax.random.split(jax.random.key(1), B)
    vg, _ = T.make_objective(sc, names, None, "mean", 0.25, grad_mode="forward" if what == "fwdgrad" else "reverse")
    return vg.per_seed, (theta, keys, ukeys)
