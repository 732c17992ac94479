"""Streamed, multi-process Monte Carlo (issue 16): throughput and peak memory.

Runs ``ij.monte_carlo(sc, n_seeds=N, out=DIR)`` (:mod:`ibvs_jax.stream`) on a
truncated scenario (default: 2 s of simulated time, lap 1 scored; 100 visual
steps, 2,000 joint steps per seed) in P local processes joined by
``jax.distributed`` (a localhost coordinator, as ``ibvs-jax montecarlo
--coordinator`` does), each with D CPU host devices. Each process is a fresh
worker of this script; its peak RSS is the kernel's (``os.wait4`` of the
child: JAX start-up, compilation, the run and process 0's merge into
``per_seed.csv``). Before the timed run every worker compiles its devices'
programs (one after the other, as the run does), so the throughput is the
steady state; the compile time is reported apart.

``--gather`` instead times the host-side collective the tuner uses once per
step (``cluster.allgather`` through the coordination service's key-value
store) against the compiled one (``jax.experimental.multihost_utils.
process_allgather``) on a tuning step's payload, in two processes.

Usage::

    python benchmarks/bench_stream.py --seeds 100000 --matrix       # 1 proc × 1 dev, 1 × 2, 2 × 1
    python benchmarks/bench_stream.py --seeds 1000000 --processes 2 --out /tmp/mc1e6   # the 10^6 run
    python benchmarks/bench_stream.py --seeds 1000000 --processes 2 --out /tmp/mc1e6 --resume
    python benchmarks/bench_stream.py --gather

Prints a markdown table and writes JSON (``--json``, default results/bench_stream.json).
Timings are never asserted in tests.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_JSON = ROOT / "results" / "bench_stream.json"
_RESULT = "@@RESULT "


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --------------------------------------------------------------------------- worker (one process of a run)


def worker(a) -> None:
    os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={a.devices}"
    import jax

    if a.x64:
        jax.config.update("jax_enable_x64", True)
    from ibvs_jax import cluster

    t0 = time.perf_counter()
    cluster.initialize(f"127.0.0.1:{a.port}" if a.processes > 1 else None, a.processes if a.processes > 1 else None,
                       a.pid if a.processes > 1 else None, timeout_s=300)
    import ibvs_jax as ij
    from ibvs_jax import batch

    sc = ij.default_scenario(laps=1, n_steps=int(round(a.horizon_s / 0.02)))
    t_setup = time.perf_counter() - t0
    chunk = min(a.chunk, a.seeds)
    t = time.perf_counter()
    keys = ij.seed_keys(0, chunk)

    def warm(dev):  # the run's own program (same function, shapes and device): compiled once here
        jax.block_until_ready(batch._batched(jax.device_put(sc, dev), jax.device_put(keys, dev)))

    for d in jax.local_devices():  # one after the other, as the run itself compiles (peak memory)
        warm(d)
    t_compile = time.perf_counter() - t
    t = time.perf_counter()
    s = ij.monte_carlo(sc, n_seeds=a.seeds, chunk_size=chunk, out=a.out, resume=a.resume,
                       progress=a.progress and cluster.is_main())
    wall = time.perf_counter() - t
    if cluster.is_main():
        print(_RESULT + json.dumps(dict(setup_s=t_setup, compile_s=t_compile, wall_s=wall, summary=s)), flush=True)


def gather_worker(a) -> None:
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from ibvs_jax import cluster

    cluster.initialize(f"127.0.0.1:{a.port}", 2, a.pid, timeout_s=120)
    from jax.experimental import multihost_utils as mu

    import ibvs_jax as ij

    rng = np.random.default_rng(a.pid)
    n = 8  # this process's half of a 16-seed tuning step: losses, 3 gains' gradients, the per-seed metrics
    tree = dict(loss=rng.random(n), g={"k": rng.random(n), "Ks": rng.random((n, 2)), "Kb": rng.random((n, 2))},
                m={f: rng.random(n) for f in ij.Metrics._fields})
    out = {}
    for name, fn in (("kv_store", lambda: cluster.concat(tree)),
                     ("process_allgather", lambda: mu.process_allgather(tree, tiled=True))):
        fn()  # warm-up (the collective compiles here)
        cluster.barrier("bench")
        t = time.perf_counter()
        for _ in range(a.repeats):
            fn()
        out[name] = (time.perf_counter() - t) / a.repeats
    if cluster.is_main():
        print(_RESULT + json.dumps(dict(gather_s=out, repeats=a.repeats)), flush=True)


# --------------------------------------------------------------------------- driver


def _spawn(args: list[str], n: int) -> tuple[dict | None, list[dict]]:
    """Start n workers, wait for each with os.wait4 (peak RSS), return process 0's result."""
    port = str(_free_port())
    env = dict(os.environ)
    env.setdefault("PYTHONPATH", str(ROOT))
    procs = [subprocess.Popen([sys.executable, __file__, *args, "--port", port, "--pid", str(i)], env=env,
                              stdout=subprocess.PIPE, text=True) for i in range(n)]
    usage = []
    outs = []
    for p in procs:
        out = p.stdout.read()
        _, status, ru = os.wait4(p.pid, 0)
        p.returncode = os.waitstatus_to_exitcode(status)
        usage.append({"pid": len(usage), "rc": p.returncode, "peak_rss_mb": ru.ru_maxrss / 1024.0,
                      "cpu_s": ru.ru_utime + ru.ru_stime})
        outs.append(out)
    res = None
    for out in outs:
        for line in out.splitlines():
            if line.startswith(_RESULT):
                res = json.loads(line[len(_RESULT):])
    return res, usage


def run_config(a, processes: int, devices: int, out: str) -> dict:
    args = ["--worker", "--seeds", str(a.seeds), "--chunk", str(a.chunk), "--processes", str(processes),
            "--devices", str(devices), "--out", out, "--horizon-s", str(a.horizon_s)]
    args += ["--x64"] * a.x64 + ["--resume"] * a.resume + ["--progress"] * a.progress
    t = time.perf_counter()
    res, usage = _spawn(args, processes)
    if res is None:
        raise SystemExit(f"run failed: {usage}")
    s = res["summary"]
    return dict(processes=processes, devices=devices, seeds=a.seeds, chunk=min(a.chunk, a.seeds), x64=a.x64,
                horizon_s=a.horizon_s, total_s=time.perf_counter() - t, run_wall_s=res["wall_s"],
                compile_s=res["compile_s"], setup_s=res["setup_s"], merge_s=s["merge_s"],
                seeds_per_s=a.seeds / (res["wall_s"] - s["merge_s"]) if not a.resume else None,
                per_process=s["per_process"], usage=usage, chunks=s["chunks"],
                csv_mb=os.path.getsize(os.path.join(out, "per_seed.csv")) / 2**20,
                contour_rms=s["metrics"]["contour_rms"])


def _table(rows) -> str:
    lines = ["| processes × devices | seeds | chunk | seeds/s (all) | seeds/s per process | compile (s) | run (s) "
             "| merge (s) | peak RSS per process (MB) | per_seed.csv (MB) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        pp = " / ".join(f"{p['seeds_per_s']:.0f}" if p["seeds_per_s"] else "-" for p in r["per_process"])
        rss = " / ".join(f"{u['peak_rss_mb']:.0f}" for u in r["usage"])
        sps = f"{r['seeds_per_s']:.0f}" if r["seeds_per_s"] else "-"
        lines.append(f"| {r['processes']} × {r['devices']} | {r['seeds']:,} | {r['chunk']} | {sps} | {pp} "
                     f"| {r['compile_s']:.1f} | {r['run_wall_s']:.1f} | {r['merge_s']:.1f} | {rss} "
                     f"| {r['csv_mb']:.0f} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=100_000)
    p.add_argument("--chunk", type=int, default=1024)
    p.add_argument("--processes", type=int, default=1)
    p.add_argument("--devices", type=int, default=1, help="CPU host devices per process")
    p.add_argument("--horizon-s", type=float, default=2.0, help="simulated time per seed, s (lap 1 scored)")
    p.add_argument("--x64", action="store_true")
    p.add_argument("--out", default=None, help="output directory (default: a temporary one, deleted)")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--progress", action="store_true")
    p.add_argument("--matrix", action="store_true", help="1 process × 1 device, 1 × 2, 2 × 1, back to back")
    p.add_argument("--gather", action="store_true", help="time the tuner's per-step gather, 2 processes")
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--json", default=str(DEFAULT_JSON))
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--pid", type=int, default=0, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker:
        return gather_worker(a) if a.gather else worker(a)
    meta = dict(cpu_count=os.cpu_count(), load_avg_start=os.getloadavg(), date=time.strftime("%Y-%m-%d %H:%M"))
    if a.gather:
        res, _ = _spawn(["--worker", "--gather", "--repeats", str(a.repeats)], 2)
        print("| gather of a 16-seed tuning step (2 processes) | ms per call |\n|---|---|")
        for k, v in res["gather_s"].items():
            print(f"| {k} | {1e3 * v:.2f} |")
        result = dict(meta, gather=res)
    else:
        configs = [(1, 1), (1, 2), (2, 1)] if a.matrix else [(a.processes, a.devices)]
        rows = []
        for procs, devs in configs:
            tmp = None
            out = a.out
            if out is None or a.matrix:
                tmp = tempfile.mkdtemp(prefix="bench_stream-")
                out = os.path.join(tmp, "mc")
            try:
                rows.append(run_config(a, procs, devs, out))
            finally:
                if tmp:
                    shutil.rmtree(tmp, ignore_errors=True)
            print(_table(rows[-1:]).splitlines()[-1], file=sys.stderr, flush=True)
        print(_table(rows))
        result = dict(meta, runs=rows)
    result["load_avg_end"] = os.getloadavg()
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
