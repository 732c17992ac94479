"""The contour-error fallback of ``monte_carlo``: what a seed whose windowed search may have
missed costs (issue 12, seventh pass).

Seeds with ``n_contour_far > 0`` (the tip outside the ±10 knots around ξ: outliers, a lagging
arm, a lost view) get their contour errors from a global closest-point search. Until the seventh
pass that meant simulating them again with a second closed-loop program (``rollout_metrics`` with
``window=None``: the stored-rollout path); now the windowed program also returns the tip
positions it scored and only the search runs again (``batch._batched_contour``). One process,
float32, one XLA device, the same scenario for both:

* ``forward``: ``batch._batched`` (metrics only) against ``batch._batched_tip`` (what
  ``monte_carlo`` runs: the same plus the tips [B, T, 2]), alternating, minimum of ``--reps``;
* ``fallback``: compile + first call of each re-scoring for ``--far`` seeds — the old one (a
  second closed loop) and the new one (the search alone) — and their steady run time.

    python benchmarks/bench_fallback.py [--seeds 256] [--far 8] [--reps 5]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402

import ibvs_jax as ij  # noqa: E402
from ibvs_jax import _compile, batch  # noqa: E402


def _timed(f, *a):
    t = time.perf_counter()
    jax.block_until_ready(f(*a))
    return time.perf_counter() - t


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=256, help="batch of the forward (default 256)")
    p.add_argument("--far", type=int, default=8, help="seeds re-scored by the fallback (default 8)")
    p.add_argument("--reps", type=int, default=5)
    a = p.parse_args(argv)
    sc = ij.default_scenario()
    keys = ij.seed_keys(0, a.seeds)
    print(f"jax {jax.__version__}, {jax.devices()[0].device_kind}, {os.cpu_count()} CPUs; float32, B = {a.seeds}")

    c_m, c_t = _timed(batch._batched, sc, keys), _timed(batch._batched_tip, sc, keys)
    runs = {"metrics only (_batched)": [], "metrics + tips (_batched_tip)": []}
    for _ in range(a.reps):
        runs["metrics only (_batched)"].append(_timed(batch._batched, sc, keys))
        runs["metrics + tips (_batched_tip)"].append(_timed(batch._batched_tip, sc, keys))
    print("\n| forward program | first call (compile) s | run ms (min) |\n|---|---|---|")
    for (name, ts), c in zip(runs.items(), (c_m, c_t)):
        print(f"| {name} | {c:.2f} | {1e3 * min(ts):.1f} |")

    far_keys = keys[: a.far]
    _, f = batch._batched_tip(sc, keys)
    f_far = f[: a.far]
    # the previous main's batch._batched_global (same XLA options as every closed loop)
    old = _compile.jit(jax.vmap(lambda s, k: batch.rollout_metrics(s, k, None), in_axes=(None, 0)))
    new = batch._batched_contour
    c_old, c_new = _timed(old, sc, far_keys), _timed(new, sc, f_far)
    r_old = min(_timed(old, sc, far_keys) for _ in range(a.reps))
    r_new = min(_timed(new, sc, f_far) for _ in range(a.reps))
    print(f"\n| fallback for {a.far} seeds | first call (compile) s | run ms (min) |\n|---|---|---|")
    print(f"| before: simulate again, global search (second closed loop) | {c_old:.2f} | {1e3 * r_old:.1f} |")
    print(f"| now: global search on the scored tips (`_batched_contour`) | {c_new:.2f} | {1e3 * r_new:.1f} |")
    m_old, m_new = old(sc, far_keys), new(sc, f_far)
    d = max(float(np.max(np.abs(np.asarray(getattr(m_old, k)) - np.asarray(getattr(m_new, k)))))
            for k in ("contour_mean", "contour_rms", "contour_max"))
    print(f"\nlargest |difference| of the contour statistics, old vs new: {d:.3g} px (float32; the old path "
          f"re-simulates, so with encoder quantisation on a flipped count can move it)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
