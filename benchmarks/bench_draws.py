"""The image-noise draws: JAX's threefry words against both words of each hash (issue 12, twelfth pass).

Per seed and frame the loop draws six 32-bit words (``camera.draw_measurement``: 2 Gaussian pixel
noises, the drop and outlier uniforms, an outlier's 2-D direction). With JAX's partitionable threefry
(the default) each word is a whole ``threefry2x32`` hash whose two output words are XORed into one.
The design measured here ("paired") uses both output words of a hash, as JAX does for 64-bit draws:
3 hashes per frame instead of 6, the same uniform and ``erf_inv`` transforms. It would change every
seed's noise realisation, so the library does not use it; this script says what it would buy.

Printed per round, each variant in a fresh process: the draws alone (``vmap`` over B seeds of T
frames, the minimum of ``--reps`` calls, ns per seed and frame; compiled like the library's loops,
``ij.jit``: XLA's own options draw at another speed), and with ``--forward`` the B-seed
forward (``batch._batched``, the library's draws or the paired ones patched in; ms, and ns per seed
and visual step). Also the paired draws' sample moments (a check that the design is a generator,
not a speed trick). Nothing here is asserted in a test.

    python benchmarks/bench_draws.py [--seeds 256] [--frames 2000] [--rounds 3] [--reps 7] [--forward]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

WORKER = r'''
import json, sys, time
import numpy as np
import jax, jax.numpy as jnp
from jax.extend.random import threefry2x32_p
import ibvs_jax as ij
from ibvs_jax import batch, camera

variant, B, T, reps, forward = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5] == "1"
F32 = jnp.float32


def unit(bits):  # [0, 1) from the top 23 bits, as jax.random.uniform
    return jax.lax.bitcast_convert_type((bits >> 9) | jnp.uint32(0x3F800000), F32) - 1.0


def normal(bits):  # sqrt(2) erfinv(u), u in (-1, 1), as jax.random.normal
    u = jnp.maximum(np.nextafter(np.float32(-1), np.float32(0)), unit(bits) * 2.0 - 1.0)
    return np.float32(np.sqrt(2.0)) * jax.lax.erf_inv(u)


def paired(key, n, dtype=None):
    dtype = dtype or F32
    kd = jax.random.key_data(key)
    count = jax.lax.iota(jnp.uint32, 3 * n).reshape(n, 3)
    b1, b2 = threefry2x32_p.bind(kd[0], kd[1], jnp.zeros_like(count), count)
    return camera.MeasurementDraws(
        gauss=jnp.stack([normal(b1[:, 0]), normal(b2[:, 0])], -1).astype(dtype),
        drop_u=unit(b1[:, 2]).astype(dtype), outlier_u=unit(b2[:, 2]).astype(dtype),
        outlier_dir=jnp.stack([normal(b1[:, 1]), normal(b2[:, 1])], -1).astype(dtype))


draw = camera.draw_measurement if variant == "threefry" else paired
if variant == "paired":
    camera.draw_measurement = paired  # what sim._loop calls


def best(f, *a):
    jax.block_until_ready(f(*a))
    ts = []
    for _ in range(reps):
        t = time.perf_counter(); jax.block_until_ready(f(*a)); ts.append(time.perf_counter() - t)
    return min(ts)


keys = ij.seed_keys(0, B)
sums = ij.jit(jax.vmap(lambda k: jax.tree.map(jnp.sum, draw(k, T, F32))), seeds_arg=0)  # the loops' options
out = dict(draws_ns=best(sums, keys) / (B * T) * 1e9)
d = draw(jax.random.key(3), 200_000, F32)
g = np.asarray(d.gauss)
out.update(gauss_mean=float(g.mean()), gauss_std=float(g.std()), corr=float(np.corrcoef(g[:, 0], g[:, 1])[0, 1]),
           uniform_mean=float(np.mean(np.asarray(d.drop_u))))
if forward:
    sc = ij.make_scenario()
    t = best(batch._batched, sc, keys)
    out.update(forward_ms=t * 1e3, forward_ns=t / (B * sc.n_steps) * 1e9)
print("@@" + json.dumps(out))
'''

VARIANTS = ("threefry", "paired")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=256)
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--forward", action="store_true", help="also time the B-seed forward with each variant")
    a = ap.parse_args(argv)
    for name, v in (("--seeds", a.seeds), ("--frames", a.frames), ("--rounds", a.rounds), ("--reps", a.reps)):
        if v < 1:
            ap.error(f"{name} must be >= 1; got {v}")
    env = dict(os.environ, IBVS_JAX_TRACE_CACHE="0")
    print(f"| round | draws | ns per seed·frame | forward ms | forward ns per seed·visual step | "
          f"N(0,1) mean / std, corr | U mean |  (B = {a.seeds}, T = {a.frames})")
    for r in range(a.rounds):
        for v in VARIANTS:
            p = subprocess.run([sys.executable, "-c", WORKER, v, str(a.seeds), str(a.frames), str(a.reps),
                                "1" if a.forward else "0"], capture_output=True, text=True, env=env)
            line = next((x for x in p.stdout.splitlines() if x.startswith("@@")), None)
            if p.returncode or line is None:
                print(f"{v}: failed: {(p.stderr or p.stdout)[-400:]}", file=sys.stderr)
                return 1
            o = json.loads(line[2:])
            fw = (f"{o['forward_ms']:.0f} | {o['forward_ns']:.0f}") if a.forward else "– | –"
            print(f"| {r} | {v} | {o['draws_ns']:.1f} | {fw} | {o['gauss_mean']:+.4f} / {o['gauss_std']:.4f}, "
                  f"{o['corr']:+.4f} | {o['uniform_mean']:.4f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
