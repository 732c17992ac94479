"""XLA:CPU flags against the closed loop's run time, a fresh process per cell (issue 12, eighth pass).

XLA reads ``XLA_FLAGS`` once, when JAX starts its backend, so every (flags, program) cell runs in
its own subprocess, rounds alternating. ``IBVS_JAX_SMALL_LOOP_BYTES=""`` is set in every cell, so
``import ibvs_jax`` adds nothing and the cell's flags are exactly what XLA gets (``""``: XLA's
defaults — the thunk runtime for our loops). Programs: ``fwdB`` = ``batch._batched`` at B seeds
(what ``monte_carlo`` runs; sharded over ``--devices`` host devices), ``reverse`` / ``fwdgrad`` =
the tuner's per-seed value-and-gradient (``benchmarks/_programs.py``: B = 256 reverse mode, B = 16
forward mode). Prints first call (trace + compile + run), minimum of ``--reps`` runs and peak RSS.

    python benchmarks/bench_flags.py [--programs fwd1,fwd256,reverse] [--rounds 2] [--devices 1] \\
        [--flags "|--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000"]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

from ibvs_jax._io import write_json  # the driver only; each cell imports ibvs_jax afresh

HERE = Path(__file__).resolve().parent
DEFAULT_FLAGS = "|--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000"

WORKER = r'''
import json, os, resource, sys, time
sys.path.insert(0, os.environ["BENCH_DIR"])
import ibvs_jax as ij
import jax
from ibvs_jax import batch
what = sys.argv[1]
if what.startswith("fwd") and what[3:].isdigit():
    sc, keys = ij.make_scenario(), ij.seed_keys(0, int(what[3:]))
    if jax.device_count() > 1:
        from jax.sharding import NamedSharding, PartitionSpec as P
        keys = jax.device_put(keys, NamedSharding(batch.seed_mesh(), P("seed")))
    f, args = batch._batched, (sc, keys)
else:
    from _programs import build
    f, args = build(what)
t = time.perf_counter(); jax.block_until_ready(f(*args)); first = time.perf_counter() - t
ts = []
for _ in range(int(os.environ["BENCH_REPS"])):
    t = time.perf_counter(); jax.block_until_ready(f(*args)); ts.append(time.perf_counter() - t)
text = jax.jit(f.__wrapped__ if hasattr(f, "__wrapped__") else f).lower(*args).compile().as_text() if what.startswith("fwd") else ""
print("@@" + json.dumps(dict(first_s=first, run_s=min(ts), small_calls=text.count("xla_cpu_small_call"),
                             peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)))
'''


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--flags", default=DEFAULT_FLAGS, help="'|'-separated XLA_FLAGS values ('' = XLA's defaults)")
    p.add_argument("--programs", default="fwd1,fwd256,reverse", help="fwdB (any B), reverse, fwdgrad")
    p.add_argument("--devices", type=int, default=1, help="host devices (the fwdB seeds are sharded over them)")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--out", default="results/bench_flags.json")
    a = p.parse_args(argv)
    flags, programs = a.flags.split("|"), a.programs.split(",")
    for w in programs:
        if not ((w.startswith("fwd") and w[3:].isdigit()) or w in ("reverse", "fwdgrad")):
            raise SystemExit(f"--programs: each must be fwdB (B an integer), reverse or fwdgrad; got {w!r}")
    print(f"{platform.machine()}, {os.cpu_count()} cores, {a.devices} host device(s), float32; "
          f"first = trace + compile + run, run = min of {a.reps}\n")
    print("| program | XLA_FLAGS | round | first s | run ms | small calls | peak RSS MB |")
    print("|---|---|---|---|---|---|---|")
    rows = []
    for r in range(a.rounds):
        for w in programs:
            for fl in flags:
                dev = f" --xla_force_host_platform_device_count={a.devices}" if a.devices > 1 else ""
                env = dict(os.environ, XLA_FLAGS=(fl + dev).strip(), IBVS_JAX_SMALL_LOOP_BYTES="",
                           JAX_PLATFORMS="cpu", BENCH_DIR=str(HERE), BENCH_REPS=str(a.reps))
                out = subprocess.run([sys.executable, "-c", WORKER, w], env=env, capture_output=True, text=True)
                line = [x for x in out.stdout.splitlines() if x.startswith("@@")]
                if out.returncode or not line:
                    print(f"| {w} | `{fl or '(default)'}` | {r + 1} | failed: {out.stderr.strip().splitlines()[-1:]} | | | |")
                    continue
                d = dict(json.loads(line[-1][2:]), program=w, flags=fl, round=r + 1)
                rows.append(d)
                print(f"| {w} | `{fl or '(default)'}` | {r + 1} | {d['first_s']:.2f} | {d['run_s'] * 1e3:.1f} | "
                      f"{d['small_calls'] if w.startswith('fwd') else '–'} | {d['peak_rss_mb']:.0f} |", flush=True)
    write_json(a.out, dict(machine=platform.machine(), cores=os.cpu_count(), devices=a.devices, rows=rows))
    print(f"\nwrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
