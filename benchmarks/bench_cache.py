"""A second process on the persistent caches: setup time of the first call (issue 12).

Usage::

    python benchmarks/bench_cache.py [--rounds 1] [--programs forward,fwdgrad,reverse] [--cli] [--old WORKTREE]

For each program and each state of the package's cache of traced programs
(``IBVS_JAX_TRACE_CACHE=0`` = off, i.e. JAX's compilation cache alone; on =
``ibvs_jax._trace_cache`` beside it), two fresh processes share a new, empty
cache directory: the first ("cold") traces, compiles and fills the caches, the
second ("warm") is what a user's second run is. Each process times the first
call of the program (trace or load, lower, compile or cache read, one run), then
a second call (the run alone); **setup = first − second**. Programs:
``forward`` = ``batch._batched`` at B = 256 (what ``monte_carlo`` runs);
``fwdgrad`` = the tuner's forward-mode per-seed value-and-gradient at B = 16 (the
6 default gain names, 8 scalars: the tuner's default); ``reverse`` = the same in
reverse mode at B = 256. Peak RSS is the process's ``ru_maxrss``. ``--cli``: also
the wall time of ``ibvs-jax montecarlo`` and ``ibvs-jax tune --steps 2`` as
subprocesses, cold and warm. ``--old WORKTREE``: the same cells for another
checkout (e.g. the previous main in a ``git worktree``) first, with its own
caches, in the same run (a checkout without the trace cache runs "off" only).
Nothing here is asserted in a test.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

WORKER = r'''
import json, os, resource, sys, time
t_start = time.perf_counter()
from ibvs_jax import runtime
runtime.setup_devices(1)
import jax
jax.config.update("jax_compilation_cache_dir", os.environ["BENCH_CACHE"])
runtime.enable_compile_cache()
sys.path.insert(0, os.environ["BENCH_DIR"])
from _programs import build
prog, args = build(os.environ["BENCH_PROGRAM"])
t0 = time.perf_counter(); jax.block_until_ready(prog(*args)); t1 = time.perf_counter()
jax.block_until_ready(prog(*args)); t2 = time.perf_counter()
out = dict(first_s=t1 - t0, run_s=t2 - t1, setup_s=(t1 - t0) - (t2 - t1), process_s=time.perf_counter() - t_start,
           rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
print("@@RESULT " + json.dumps(out), flush=True)
'''

CLI = {
    "montecarlo": ["montecarlo", "--seeds", "256", "--json"],
    "tune --steps 2": ["tune", "--steps", "2", "--val-seeds", "16", "--json"],
}


_CHECKOUT = {"dir": None}


def _env(cache, trace_cache):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_", "IBVS_JAX_"))}
    env.update(BENCH_CACHE=cache, IBVS_JAX_CACHE_DIR=cache, IBVS_JAX_TRACE_CACHE="1" if trace_cache else "0",
               JAX_PLATFORMS="cpu", MPLBACKEND="Agg")
    if _CHECKOUT["dir"]:
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [_CHECKOUT["dir"], env.get("PYTHONPATH")]))
    return env


def _worker(program, cache, trace_cache):
    env = dict(_env(cache, trace_cache), BENCH_PROGRAM=program, BENCH_DIR=os.path.dirname(os.path.abspath(__file__)))
    p = subprocess.run([sys.executable, "-c", WORKER], capture_output=True, text=True, env=env, timeout=900)
    line = [x for x in p.stdout.splitlines() if x.startswith("@@RESULT ")]
    if not line:
        raise SystemExit(f"worker failed ({program}): {p.stderr[-2000:]}")
    return json.loads(line[0][len("@@RESULT "):])


def _cli(args, cache, trace_cache):
    t0 = time.perf_counter()  # python -m: the checkout on PYTHONPATH, not the installed entry point's
    p = subprocess.run([sys.executable, "-m", "ibvs_jax.cli", *args], capture_output=True, text=True,
                       env=_env(cache, trace_cache), timeout=900)
    if p.returncode:
        raise SystemExit(f"ibvs-jax {' '.join(args)} failed: {p.stderr[-2000:]}")
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=1, help="repeats of every cell (median reported)")
    ap.add_argument("--programs", default="forward,fwdgrad,reverse")
    ap.add_argument("--cli", action="store_true", help="also time two ibvs-jax commands end to end")
    ap.add_argument("--old", default=None, help="another checkout to run first (e.g. a git worktree of main)")
    ap.add_argument("--out", default="results/bench_cache.json")
    a = ap.parse_args(argv)
    checkouts = ([("old", os.path.abspath(a.old))] if a.old else []) + [("this", None)]
    rows = {}
    for _ in range(a.rounds):
        for who, path in checkouts:
            _CHECKOUT["dir"] = path
            modes = (False, True) if path is None or os.path.exists(os.path.join(path, "ibvs_jax", "_trace_cache.py")) \
                else (False,)
            for program in a.programs.split(","):
                for tc in modes:
                    with tempfile.TemporaryDirectory() as cache:
                        for state in ("cold", "warm"):
                            rows.setdefault((who, program, tc, state), []).append(_worker(program, cache, tc))
            if a.cli:
                for name, args in CLI.items():
                    for tc in modes:
                        with tempfile.TemporaryDirectory() as cache:
                            for state in ("cold", "warm"):
                                rows.setdefault((who, f"cli {name}", tc, state), []).append(
                                    {"process_s": _cli(args, cache, tc)})
    med = {k: {f: statistics.median(r[f] for r in v) for f in v[0]} for k, v in rows.items()}
    print(f"{time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores, 1 XLA device, float32, "
          f"medians of {a.rounds} round(s)\n")
    print("| checkout | program | trace cache | process | setup of the first call s | run s | whole process s "
          "| peak RSS MB |")
    print("|---|---|---|---|---|---|---|---|")
    for (who, program, tc, state), r in sorted(med.items(), key=lambda kv: (kv[0][1], kv[0][0] != "old", kv[0][2])):
        cells = [f"{r[f]:.2f}" if f in r else "–" for f in ("setup_s", "run_s")]
        rss = f"{r['rss_mb']:.0f}" if "rss_mb" in r else "–"
        print(f"| {who} | {program} | {'on' if tc else 'off'} | {state} | {cells[0]} | {cells[1]} | "
              f"{r['process_s']:.2f} | {rss} |")
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    with open(a.out, "w") as fh:
        json.dump([{"checkout": k[0], "program": k[1], "trace_cache": k[2], "state": k[3], **v}
                   for k, v in med.items()], fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
