"""Forward against reverse mode for the tuner's gradient: what ``grad_mode="auto"`` picks
(``tuning.FORWARD_MAX_WORK``; issue 12, eighth pass).

For each seed count B and number of scalar gains P (1: ``smc.k``; 2: + ``observer.k1``; 4: + the
other observer gains; 8: the tuner's default gains, K_s and K_b two each), the tuner's per-seed
value-and-gradient (``tuning.make_objective(...).per_seed``, the default scenario, float32, one
XLA device) in both modes, in one process: first call (trace + compile + run) and the minimum of
``--reps`` calls, with the forward pass of the same B (``batch._batched``) as the unit.

    python benchmarks/bench_gradmode.py [--seeds 1,4,16] [--params 1,2,4,8] [--reps 5]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import ibvs_jax as ij  # noqa: E402  (first: it sets XLA's small-loop option before JAX starts)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from ibvs_jax import batch  # noqa: E402
from ibvs_jax._io import write_json  # noqa: E402
from ibvs_jax import tuning as T  # noqa: E402

GAIN_SETS = {1: ["smc.k"], 2: ["smc.k", "observer.k1"],
             4: ["smc.k", "observer.k1", "observer.k2", "observer.k3"]}


def _best(f, *a, reps):
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(f(*a))
        ts.append(time.perf_counter() - t)
    return min(ts)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="1,4,16", help="comma-separated seed counts B")
    p.add_argument("--params", default="1,2,4,8", help="comma-separated gain counts P (1, 2, 4, 8)")
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--out", default="results/bench_gradmode.json")
    a = p.parse_args(argv)
    sc = ij.make_scenario()
    sets = {**GAIN_SETS, 8: list(T.default_gains(sc))}
    Bs, Ps = [int(x) for x in a.seeds.split(",")], [int(x) for x in a.params.split(",")]
    bad = [x for x in Ps if x not in sets]
    if bad:
        raise SystemExit(f"--params must be among {sorted(sets)}; got {bad}")
    rows = []
    print(f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}, float32, one device, "
          f"auto picks forward when P x B <= {T.FORWARD_MAX_WORK}\n")
    print("| B | P | forward pass ms | forward mode ms (x fwd) | reverse mode ms (x fwd) | faster | auto picks |")
    print("|---|---|---|---|---|---|---|")
    for B in Bs:
        keys, ukeys = ij.seed_keys(0, B), jax.random.split(jax.random.key(1), B)
        jax.block_until_ready(batch._batched(sc, keys))
        fwd = _best(batch._batched, sc, keys, reps=a.reps)
        for P in Ps:
            names = sets[P]
            assert T.n_scalar_params(sc, names) == P, names
            theta = {n: jnp.log(T.get_path(sc, n)) for n in names}
            r = dict(B=B, P=P, forward_pass_s=fwd)
            for mode in ("forward", "reverse"):
                vg, _ = T.make_objective(sc, names, None, "mean", 0.25, grad_mode=mode)
                t = time.perf_counter()
                jax.block_until_ready(vg.per_seed(theta, keys, ukeys))
                r[f"{mode}_first_s"] = time.perf_counter() - t
                r[f"{mode}_s"] = _best(vg.per_seed, theta, keys, ukeys, reps=a.reps)
            r["faster"] = "forward" if r["forward_s"] < r["reverse_s"] else "reverse"
            r["auto"] = T.resolve_grad_mode("auto", P, B)
            rows.append(r)
            print(f"| {B} | {P} | {fwd * 1e3:.1f} | {r['forward_s'] * 1e3:.1f} ({r['forward_s'] / fwd:.1f}x) | "
                  f"{r['reverse_s'] * 1e3:.1f} ({r['reverse_s'] / fwd:.1f}x) | {r['faster']} | {r['auto']} |", flush=True)
    write_json(a.out, dict(machine=platform.machine(), cores=os.cpu_count(), jax=jax.__version__,
                           forward_max_work=T.FORWARD_MAX_WORK, rows=rows))
    print(f"\nwrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
