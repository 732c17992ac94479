"""A user's own transformation of the library, three ways (issue 12, eleventh pass).

The README's gradient ``jax.value_and_grad(lambda smc: ij.loss(sc.replace(smc=smc), keys))`` at
``--seeds`` seeds, called unjitted (JAX compiles the linearised and the transposed program, each
with XLA's defaults), under ``jax.jit`` (one program, XLA's defaults) and under
``ibvs_jax.jit`` (one program, the library's options: LLVM -O1, the fusion emitters off).
Each variant runs in a fresh process with the trace cache off; printed: the first call (tracing,
compiling and running) and the best of ``--reps`` later calls. Nothing here is asserted in a test.

    python benchmarks/bench_user_jit.py [--seeds 16] [--rounds 2] [--reps 5]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

WORKER = r'''
import json, sys, time
import jax, ibvs_jax as ij
mode, B, reps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
sc = ij.default_scenario(); keys = ij.seed_keys(0, B)
f = jax.value_and_grad(lambda smc: ij.loss(sc.replace(smc=smc), keys))
f = {"unjitted": f, "jax.jit": jax.jit(f), "ij.jit": ij.jit(f)}[mode]
t = time.perf_counter(); jax.block_until_ready(f(sc.smc)); first = time.perf_counter() - t
ts = []
for _ in range(reps):
    t = time.perf_counter(); jax.block_until_ready(f(sc.smc)); ts.append(time.perf_counter() - t)
print("@@" + json.dumps(dict(first_s=first, call_s=min(ts))))
'''

MODES = ("unjitted", "jax.jit", "ij.jit")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--reps", type=int, default=5)
    a = ap.parse_args(argv)
    for name, v in (("--seeds", a.seeds), ("--rounds", a.rounds), ("--reps", a.reps)):
        if v < 1:
            ap.error(f"{name} must be >= 1; got {v}")
    env = dict(os.environ, IBVS_JAX_TRACE_CACHE="0")
    print(f"| round | variant | first call s | a call ms |  (B = {a.seeds}, the README's gradient)")
    for r in range(a.rounds):
        for mode in MODES:
            p = subprocess.run([sys.executable, "-c", WORKER, mode, str(a.seeds), str(a.reps)],
                               capture_output=True, text=True, env=env)
            line = next((x for x in p.stdout.splitlines() if x.startswith("@@")), None)
            if p.returncode or line is None:
                print(f"{mode}: failed: {(p.stderr or p.stdout)[-400:]}", file=sys.stderr)
                return 1
            out = json.loads(line[2:])
            print(f"| {r} | {mode} | {out['first_s']:.2f} | {out['call_s'] * 1e3:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
