"""Benchmark of the closed PH quintic spline (ibvs_jax.ph_spline).

Prints, for N ∈ {8, 100, 1000, 5000} knots on a random star-shaped closed curve
(smooth random radius, uneven angular spacing, ~1,600 px perimeter):

* fit time of :func:`~ibvs_jax.ph_spline.fit_closed` (numpy/scipy, offline;
  minimum over repeats, ms), Newton iterations and the final knot residual (px);
* throughput of the jitted ``point``, ``arc_length`` and ``parameter_at`` on
  1e5 parameters (compile timed separately; minimum over repeats).

Usage::

    python benchmarks/bench_spline.py [--float32] [--repeats 20] [--eval-points 100000]
"""

from __future__ import annotations

import argparse
import timeit

import jax
import jax.numpy as jnp
import numpy as np


def star_points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    gaps = rng.uniform(0.4, 1.6, n)
    th = np.concatenate([[0.0], np.cumsum(gaps[:-1])]) / gaps.sum() * 2 * np.pi
    amp = rng.normal(size=4) * 0.06
    ph = rng.uniform(0, 2 * np.pi, 4)
    r = 250.0 * (1.0 + sum(amp[j] * np.cos((j + 2) * th + ph[j]) for j in range(4)))
    return np.stack([320.0 + r * np.cos(th), 256.0 + r * np.sin(th)], axis=-1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--float32", action="store_true", help="evaluate in float32 (default: float64)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--eval-points", type=int, default=100_000)
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", not args.float32)

    from ibvs_jax.ph_spline import fit_closed_with_info  # after the dtype choice

    dev = jax.devices()[0]
    print(f"device: {dev.platform} ({dev.device_kind}); eval dtype: {'float32' if args.float32 else 'float64'}")
    print(
        f"{'N':>6} {'fit ms':>8} {'iters':>5} {'residual px':>12} {'length px':>10} "
        f"{'point Mpt/s':>12} {'arc Mpt/s':>10} {'param Mpt/s':>12} {'compile s':>9}"
    )
    point = jax.jit(lambda sp, s: sp.point(s))
    arc = jax.jit(lambda sp, s: sp.arc_length(s))
    param = jax.jit(lambda sp, a: sp.parameter_at(a))
    for n in (8, 100, 1000, 5000):
        pts = star_points(n)
        spline, info = fit_closed_with_info(pts)
        fit_t = min(timeit.repeat(lambda: fit_closed_with_info(pts), number=1, repeat=args.repeats))
        s = jnp.asarray(np.random.default_rng(1).uniform(0, 2 * n, args.eval_points), spline.coef.dtype)
        a = arc(spline, s)
        rates, compile_s = [], 0.0
        for fn, x in ((point, s), (arc, s), (param, a)):
            t0 = timeit.default_timer()
            fn.lower(spline, x).compile()
            compile_s += timeit.default_timer() - t0
            jax.block_until_ready(fn(spline, x))
            reps = max(3, args.repeats // 4)
            t = min(timeit.repeat(lambda: jax.block_until_ready(fn(spline, x)), number=1, repeat=reps))
            rates.append(args.eval_points / t / 1e6)
        print(
            f"{n:>6} {fit_t * 1e3:>8.2f} {info.n_iter:>5d} {info.residual:>12.2e} {float(spline.length):>10.2f} "
            f"{rates[0]:>12.1f} {rates[1]:>10.1f} {rates[2]:>12.1f} {compile_s:>9.2f}"
        )


if __name__ == "__main__":
    main()
