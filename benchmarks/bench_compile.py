"""Compile time, run time and peak RSS of the main programs, per XLA option and cache state (issue 12).

Usage::

    python benchmarks/bench_compile.py [--rounds 2] [--levels default,1] [--programs forward,fwdgrad,reverse]
                                       [--warm]

Every configuration runs in a fresh subprocess (peak RSS is the process's own,
``ru_maxrss``: JAX start-up, the scenario, the compile and the run). Programs:
``forward`` = ``batch._batched`` at B = 256 (what ``monte_carlo`` runs);
``fwdgrad`` = the tuner's forward-mode per-seed value-and-gradient at B = 16 over
the 6 default gain names (8 scalars, the tuner's default); ``reverse`` = the same
in reverse mode at B = 256. Levels: ``IBVS_JAX_XLA_OPT_LEVEL`` (``default`` = XLA's
own, i.e. ""). ``--warm``: also a second process on the persistent cache the
first one filled (trace + lower are not cached; the compile is a cache read).
Nothing here is asserted in a test.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

WORKER = r'''
import json, os, resource, sys, time
import jax
sys.path.insert(0, os.environ["BENCH_DIR"])
from _programs import build
what = os.environ["BENCH_PROGRAM"]
prog, args = build(what)
B = args[1].shape[0]
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3
t0 = time.perf_counter(); lo = prog.trace(*args).lower(); t1 = time.perf_counter()
c = lo.compile(); t2 = time.perf_counter()
out = c(*args); jax.block_until_ready(out)
ts = []
for _ in range(5 if what == "forward" else 3):
    s = time.perf_counter(); jax.block_until_ready(c(*args)); ts.append(time.perf_counter() - s)
print("@@RESULT " + json.dumps(dict(B=B, trace_lower_s=t1 - t0, compile_s=t2 - t1, run_ms=1e3 * min(ts), rss_setup_mb=rss0,
      peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3)), flush=True)
'''


def run_one(program: str, level: str, cache: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_", "IBVS_JAX_"))}
    env.update(BENCH_PROGRAM=program, BENCH_DIR=os.path.dirname(os.path.abspath(__file__)),
               IBVS_JAX_XLA_OPT_LEVEL="" if level == "default" else level)
    if cache:
        env.update(JAX_COMPILATION_CACHE_DIR=cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    p = subprocess.run([sys.executable, "-c", WORKER], capture_output=True, text=True, env=env, timeout=900)
    line = [x for x in p.stdout.splitlines() if x.startswith("@@RESULT ")]
    if not line:
        sys.exit(f"worker failed ({program}, level {level}):\n{p.stderr[-3000:]}")
    return json.loads(line[0][len("@@RESULT "):])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds per configuration (default 2; medians)")
    ap.add_argument("--levels", default="default,1", help="IBVS_JAX_XLA_OPT_LEVEL values (default: default,1)")
    ap.add_argument("--programs", default="forward,fwdgrad,reverse")
    ap.add_argument("--warm", action="store_true", help="also a second process on a filled persistent cache")
    a = ap.parse_args(argv)
    levels, programs = a.levels.split(","), a.programs.split(",")
    rows: dict = {}
    for _ in range(a.rounds):
        for prog in programs:
            for lvl in levels:
                if a.warm:
                    with tempfile.TemporaryDirectory() as cache:
                        rows.setdefault((prog, lvl, "cold"), []).append(run_one(prog, lvl, cache))
                        rows.setdefault((prog, lvl, "warm"), []).append(run_one(prog, lvl, cache))
                else:
                    rows.setdefault((prog, lvl, "no cache"), []).append(run_one(prog, lvl, None))
    med = lambda xs: sorted(xs)[len(xs) // 2]  # noqa: E731
    print(f"{os.cpu_count()} cores; medians of {a.rounds} rounds, a fresh process each")
    print("| program | B | opt level | cache | trace+lower s | compile s | run ms | RSS after setup MB | peak RSS MB |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (prog, lvl, cache), rs in rows.items():
        print(f"| {prog} | {rs[0]['B']} | {lvl} | {cache} | {med([r['trace_lower_s'] for r in rs]):.2f} | "
              f"{med([r['compile_s'] for r in rs]):.2f} | {med([r['run_ms'] for r in rs]):.0f} | "
              f"{med([r['rss_setup_mb'] for r in rs]):.0f} | {med([r['peak_rss_mb'] for r in rs]):.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
