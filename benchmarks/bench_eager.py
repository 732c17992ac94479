"""XLA:CPU flags against the compile time of small eager programs, and what the closed loop
keeps (issue 12, seventh pass: why the tests turn the fusion emitters off).

The test suite compiles ~2300 small programs (eager ``jnp`` ops at new shapes, short scans,
setup code) besides its ~60 closed loops. Each configuration below runs in a fresh process with
its ``XLA_FLAGS``:

* ``eager``: seconds to run ``--shapes`` rounds of six eager ops at a new shape each round (so
  every op compiles: ~6 × shapes compilations);
* ``loop``: the B = 256 float32 forward (``jax.vmap`` of the closed loop under ``jax.jit``)
  compiled with ``ibvs_jax._compile.cpu_compiler_options()`` — the library's options at this size,
  which set the fusion emitters whatever the flags (off up to 2048 seeds per device since the tenth
  pass; on in the seventh) — and with ``-O1`` only (the emitters follow the flags): compile s and
  run ms (minimum of 4).

    python benchmarks/bench_eager.py [--shapes 60] [--skip-loop]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

CONFIGS = {
    "XLA default": "",
    "fusion emitters off (the tests)": "--xla_cpu_use_fusion_emitters=false",
    "fusion emitters off, LLVM -O0": "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0",
    "parallel codegen split 1": "--xla_cpu_parallel_codegen_split_count=1",
}

_CHILD = r"""
import json, sys, time
import jax, jax.numpy as jnp
what, n = sys.argv[1], int(sys.argv[2])
if what == "eager":
    t = time.perf_counter()
    for k in range(1, n + 1):
        x = jnp.ones((k, 3)); y = x * 2.0 + 1.0; z = jnp.sin(y) / 3.0; jnp.sum(z).block_until_ready()
    print(json.dumps({"eager_s": time.perf_counter() - t}))
else:
    import ibvs_jax as ij
    from ibvs_jax import _compile, sim
    sc, keys = ij.default_scenario(), ij.seed_keys(0, 256)
    # unpinned: -O1 only, so the emitters follow XLA_FLAGS
    opts = {"xla_backend_optimization_level": 1} if what == "loop-unpinned" else _compile.cpu_compiler_options()
    f = jax.jit(jax.vmap(lambda k: sim._simulate(sc, k).f[-1]), compiler_options=opts or None)
    lowered = f.lower(keys)
    t = time.perf_counter(); c = lowered.compile(); comp = time.perf_counter() - t
    c(keys).block_until_ready()
    runs = []
    for _ in range(4):
        t = time.perf_counter(); c(keys).block_until_ready(); runs.append(time.perf_counter() - t)
    print(json.dumps({"compile_s": comp, "run_ms": 1e3 * min(runs)}))
"""


def _child(flags, what, n):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", _CHILD, what, str(n)], env=env, capture_output=True, text=True)
    if p.returncode:
        raise SystemExit(p.stderr[-2000:])
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shapes", type=int, default=60, help="eager rounds (new shapes), default 60")
    p.add_argument("--skip-loop", action="store_true", help="only the eager column")
    a = p.parse_args(argv)
    print(f"{os.cpu_count()} CPUs; a fresh process per cell\n")
    print("| XLA_FLAGS | eager s | loop compile s (pinned) | loop run ms (pinned) | loop compile s (-O1 only) | "
          "loop run ms (-O1 only) |\n|---|---|---|---|---|---|")
    for name, flags in CONFIGS.items():
        e = _child(flags, "eager", a.shapes)["eager_s"]
        cells = ["–"] * 4
        if not a.skip_loop and name in ("XLA default", "fusion emitters off (the tests)"):
            pin, unp = _child(flags, "loop", 0), _child(flags, "loop-unpinned", 0)
            cells = [f"{pin['compile_s']:.2f}", f"{pin['run_ms']:.0f}", f"{unp['compile_s']:.2f}", f"{unp['run_ms']:.0f}"]
        print(f"| {name} (`{flags or '—'}`) | {e:.2f} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
