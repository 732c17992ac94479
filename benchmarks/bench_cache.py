"""Compile time with JAX's persistent compilation cache: a cold and a warm process (issue 12).

Usage::

    python benchmarks/bench_cache.py [--B 256]

Runs the same worker twice in fresh subprocesses sharing a new, empty cache
directory: each times ``lower().compile()`` of the B-seed forward
(``batch._batched``, what ``monte_carlo`` runs) and of the tuner's per-seed
value-and-gradient (forward mode, the tuner's default at 16 seeds). The
first process compiles and fills the cache; the second reads it. Nothing
here is asserted in a test.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

WORKER = r'''
import json, os, sys, time
t_start = time.perf_counter()
import jax
jax.config.update("jax_compilation_cache_dir", os.environ["BENCH_CACHE"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
import jax.numpy as jnp
import ibvs_jax as ij
from ibvs_jax import batch, tuning as T
B = int(os.environ["BENCH_B"])
sc = ij.make_scenario()
keys = ij.seed_keys(0, B)
out = {}
t0 = time.perf_counter(); batch._batched.lower(sc, keys).compile(); out["forward_s"] = time.perf_counter() - t0
names = T.default_gains(sc)
theta = {n: jnp.log(T.get_path(sc, n)) for n in names}
k16, u16 = ij.seed_keys(0, 16), jax.random.split(jax.random.key(1), 16)
vg, _ = T.make_objective(sc, names, None, "mean", 0.25, grad_mode="forward")
t0 = time.perf_counter(); vg.per_seed.lower(theta, k16, u16).compile(); out["gradient_s"] = time.perf_counter() - t0
out["process_s"] = time.perf_counter() - t_start
print("@@RESULT " + json.dumps(out), flush=True)
'''


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--B", type=int, default=256, help="seeds of the forward (default 256)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as cache:
        env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
        env.update(BENCH_CACHE=cache, BENCH_B=str(a.B), IBVS_JAX_CACHE_DIR="")
        rows = []
        for which in ("cold (empty cache)", "warm (second process)"):
            p = subprocess.run([sys.executable, "-c", WORKER], capture_output=True, text=True, env=env, timeout=900)
            line = [x for x in p.stdout.splitlines() if x.startswith("@@RESULT ")]
            if not line:
                raise SystemExit(f"worker failed: {p.stderr[-2000:]}")
            rows.append((which, json.loads(line[0][len("@@RESULT "):])))
    print(f"{time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores; lower + compile, s\n")
    print(f"| process | forward, B = {a.B} | tuner gradient (forward mode, 16 seeds) | whole process |")
    print("|---|---|---|---|")
    for which, r in rows:
        print(f"| {which} | {r['forward_s']:.2f} | {r['gradient_s']:.2f} | {r['process_s']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
