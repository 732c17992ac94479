"""``ij.monte_carlo`` end to end, seed blocks on and off, in one process (issue 12, twentieth pass).

The programs' own benchmarks (``bench_sim.py``, ``bench_switch.py``) time one compiled call; a user's
Monte Carlo also pays the chunking around it: slicing and placing the keys, the tips' copies to the
host, the far seeds' re-scoring, and the batch each call runs. This times the whole call, for every
combination of devices, ``chunk_size`` and :data:`ibvs_jax.stream.SEED_BLOCK` (``none``: each chunk in
one call, as before the twentieth pass), *interleaved* round after round (the minimum is kept), after
one warm-up call of each (its time, compiles included, is printed too); in every round the order is
shuffled and each configuration runs twice in a row, the second timed. Every configuration's metrics
are checked bit for bit against the first's on as many devices.

Usage::

    python benchmarks/bench_montecarlo.py --seeds 2048 --devices 1 2 --chunks 256 1024 --blocks none,128
    PYTHONPATH=/tmp/wt_prev python benchmarks/bench_montecarlo.py --blocks none --save /tmp/prev.npz  # a main without blocks
    python benchmarks/bench_montecarlo.py --against /tmp/prev.npz   # ... and this one's metrics against its

Nothing here is asserted in a test.
"""

from __future__ import annotations

import argparse
import itertools
import os
import random
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=2048)
    ap.add_argument("--devices", type=int, nargs="+", default=[1, 2], help="host devices to shard over")
    ap.add_argument("--chunks", type=int, nargs="+", default=[256, 1024], help="chunk_size values")
    ap.add_argument("--blocks", default="none,128", help="SEED_BLOCK values, comma-separated (none: off)")
    ap.add_argument("--rounds", type=int, default=3, help="timed interleaved rounds (min is reported)")
    ap.add_argument("--stream", action="store_true", help="the streamed run (out=DIR, one device per chunk)")
    ap.add_argument("--save", metavar="NPZ", help="write every configuration's metrics here (e.g. from another checkout)")
    ap.add_argument("--against", metavar="NPZ", help="compare every configuration's metrics with --save's file, bit for bit")
    a = ap.parse_args(argv)
    import ibvs_jax as ij

    ij.runtime.setup_devices(max(a.devices))
    import jax
    import numpy as np

    from ibvs_jax import stream

    blocks = [None if b.strip().lower() == "none" else int(b) for b in a.blocks.split(",")]
    if not hasattr(stream, "SEED_BLOCK") and blocks != [None]:
        print("bench_montecarlo: this ibvs_jax has no stream.SEED_BLOCK; use --blocks none", file=sys.stderr)
        return 2
    devs = jax.local_devices()
    if len(devs) < max(a.devices):
        print(f"bench_montecarlo: {len(devs)} devices, asked for {max(a.devices)}", file=sys.stderr)
        return 2
    sc = ij.default_scenario()
    steps = sc.n_steps * sc.joint_steps_per_visual
    cfgs = list(itertools.product(a.devices, a.chunks, blocks))

    def run(cfg):
        d, chunk, block = cfg
        if hasattr(stream, "SEED_BLOCK"):
            stream.SEED_BLOCK = block
        kw = dict(chunk_size=chunk, devices=devs[:d])
        if a.stream:
            import tempfile

            with tempfile.TemporaryDirectory() as tmp:
                t = time.perf_counter()
                ij.monte_carlo(sc, a.seeds, out=os.path.join(tmp, "mc"), **kw)
                dt = time.perf_counter() - t
                m = np.loadtxt(os.path.join(tmp, "mc", "per_seed.csv"), delimiter=",", skiprows=1)
            return dt, [m]
        t = time.perf_counter()
        m = ij.monte_carlo(sc, a.seeds, **kw)
        return time.perf_counter() - t, [np.asarray(x) for x in m]

    print(f"{a.seeds} seeds, default scenario ({sc.n_steps} visual × {sc.joint_steps_per_visual} joint steps), "
          f"{'streamed (out=DIR)' if a.stream else 'in memory'}; load average {os.getloadavg()[0]:.1f}; "
          f"{time.strftime('%Y-%m-%d %H:%M')}", flush=True)
    warm, ref, same = {}, {}, {}
    ref_runs = {}
    for cfg in cfgs:
        warm[cfg], m = run(cfg)
        ref_runs[cfg] = m
        r = ref.setdefault(cfg[0], m)  # against the first run on as many devices (SPMD rounds differently)
        same[cfg] = all(np.array_equal(x, y, equal_nan=True) for x, y in zip(r, m))
        print(f"  warm-up {cfg}: {warm[cfg]:.2f} s", flush=True)
    times = {c: [] for c in cfgs}
    order = random.Random(0)
    for r in range(a.rounds):
        # Shuffled, and each configuration run twice in a row with the second timed: the first call
        # after another device count's was up to 1.3x slower (an idle device's thread waking up).
        for cfg in order.sample(cfgs, len(cfgs)):
            run(cfg)
            times[cfg].append(run(cfg)[0])
        print(f"  round {r + 1}/{a.rounds} done", flush=True)
    print("\n| devices | chunk_size | SEED_BLOCK | first call s | run s | M seed·joint-steps/s | vs the first SEED_BLOCK | bitwise |")
    print("|---|---|---|---|---|---|---|---|")
    for cfg in cfgs:
        d, chunk, block = cfg
        t = min(times[cfg])
        base = min(times[(d, chunk, blocks[0])])
        print(f"| {d} | {chunk} | {block or 'none'} | {warm[cfg]:.2f} | {t:.3f} | {a.seeds * steps / t / 1e6:.1f} | "
              f"{base / t:.2f}× | {'=' if same[cfg] else '≠'} |")
    metrics = {f"{d}-{chunk}-{block}": np.stack([np.asarray(x, np.float64) for x in ref_runs[(d, chunk, block)]])
               for d, chunk, block in cfgs}
    if a.save:
        np.savez(a.save, **metrics)
    if a.against:
        with np.load(a.against) as z:
            for name, m in metrics.items():
                d, chunk, _ = name.split("-")
                other = next((z[k] for k in z.files if k.startswith(f"{d}-{chunk}-")), None)
                verdict = "no such configuration there" if other is None else (
                    "bit for bit" if np.array_equal(m, other, equal_nan=True) else
                    f"differs in {int(np.sum(~((m == other) | (np.isnan(m) & np.isnan(other)))))} values")
                print(f"{name} against {a.against}: {verdict}")
    print(f"\nload average {os.getloadavg()[0]:.1f} at the end.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
