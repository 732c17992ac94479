"""A/B of one module-level switch of the package, in one process (issue 12, thirteenth pass).

On a shared machine two processes run minutes apart see different loads; here each variant of a
program is compiled once in the same process (the switch set before it is traced: the package reads
its upper-case switches at trace time), then all are timed *interleaved*, round after round, and the
minimum of each is kept, so a drift of the machine's load hits every variant alike. Also printed:
each variant's compile time, its outputs' largest difference from the first variant (relative to
each output's peak: a switch that should not change the maths shows round-off only, in float64
~1e-15), and, for gradients, the ratio to the forward pass (``batch._batched``) of the same batch,
timed in the same rounds.

Programs (``--programs``, comma-separated):

* ``forward``: ``vmap(batch.rollout_metrics)`` under ``ij.jit`` (``batch._batched``, what ``monte_carlo``
  runs, built anew for each value);
* ``tuner`` / ``tuner-forward``: the tuner's per-seed value and gradient over the 8 default gains
  (``tuning.make_objective``), reverse / forward mode;
* ``leaves:GROUP``: ``jax.value_and_grad(batch._loss)`` with respect to the Scenario fields
  ``GROUP`` (``robot``, ``smc+pi``, ...; ``all``: every leaf), jitted with ``ij.jit``.

Usage::

    python benchmarks/bench_switch.py --switch robot.REMAT_JOINT_STEP=0,1 --programs tuner,leaves:robot --B 16
    python benchmarks/bench_switch.py --switch _lean.STAGES=1,0 --programs forward --B 256 --x64
    python benchmarks/bench_switch.py --switch robot.HOLD_STEP_JVP=0,1,1 --switch robot.REMAT_JOINT_STEP=1,1,0
    python benchmarks/bench_switch.py --switch env:IBVS_JAX_VECTOR_WIDTH=256,512 --programs forward,tuner --B 256

``--switch env:NAME=V1,V2`` sets an environment variable that the package reads when it builds a
program instead (e.g. ``env:IBVS_JAX_VECTOR_WIDTH=256,512``; eighteenth pass).

Several ``--switch`` options are set together: the i-th variant sets every switch to its i-th value
(each must list as many values). A value may repeat (``=0,1,0,1``): each is its own build and row,
compiled in the order given — compile times of one program in one process move by seconds with the
order and the load, so an A/B of compile times repeats the builds both ways round.

Nothing here is asserted in a test.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/_programs.py


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--switch", required=True, action="append", metavar="MODULE.NAME=V1,V2,...",
                    help="a module-level switch of ibvs_jax and its values (0/1 for booleans); repeat it to "
                         "set several together (the i-th values form the i-th variant)")
    ap.add_argument("--programs", default="tuner", help="forward, tuner, tuner-forward, leaves:GROUP")
    ap.add_argument("--B", type=int, default=16, help="seeds")
    ap.add_argument("--rounds", type=int, default=12, help="interleaved timing rounds (min is reported)")
    ap.add_argument("--x64", action="store_true", help="float64")
    a = ap.parse_args(argv)
    import jax

    if a.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import ibvs_jax as ij
    from ibvs_jax import batch

    if a.B < 1 or a.rounds < 1:
        ap.error(f"--B and --rounds must be >= 1; got {a.B} and {a.rounds}")
    switches = []  # (module, attribute, current value, values)
    for sw in a.switch:
        target, _, values = sw.partition("=")
        if target.startswith("env:"):  # an environment variable the package reads when it builds a program
            name = target[4:]
            if not name or not values:
                ap.error(f"--switch: env:NAME=V1,V2,... needs a name and values ({sw!r})")
            switches.append((os.environ, name, os.environ.get(name), values.split(",")))
            continue
        modname, _, attr = target.rpartition(".")
        try:
            mod = importlib.import_module(f"ibvs_jax.{modname}")
        except ImportError:
            ap.error(f"--switch: no module ibvs_jax.{modname} ({sw!r}; e.g. robot.REMAT_JOINT_STEP=0,1)")
        if not hasattr(mod, attr) or not values:
            ap.error(f"--switch: ibvs_jax.{modname} has no switch {attr!r}, or no values given ({sw!r})")
        cur = getattr(mod, attr)
        conv = (lambda s: s.lower() in ("1", "true", "on")) if isinstance(cur, bool) else type(cur)
        try:
            switches.append((mod, attr, cur, [conv(v) for v in values.split(",")]))
        except ValueError:
            ap.error(f"--switch: {values!r} are not values of {attr} (a {type(cur).__name__})")
    if len({len(s[3]) for s in switches}) != 1:
        ap.error(f"--switch: every switch needs as many values; got {[len(s[3]) for s in switches]} ({a.switch})")
    vals = [" ".join(str(s[3][i]) for s in switches) for i in range(len(switches[0][3]))]

    def set_variant(i):  # i = None: every switch back to its current value
        for mod, attr, cur, vs in switches:
            if mod is os.environ:
                v = cur if i is None else vs[i]
                if v is None:
                    os.environ.pop(attr, None)
                else:
                    os.environ[attr] = v
            else:
                setattr(mod, attr, cur if i is None else vs[i])

    from _programs import build as _build  # the programs the other benchmarks time

    sc, keys = ij.make_scenario(), ij.seed_keys(0, a.B)
    names = {"forward": "forward", "tuner": "reverse", "tuner-forward": "fwdgrad"}

    def build(prog):
        if prog not in names and not prog.startswith("leaves:"):
            ap.error(f"--programs: unknown program {prog!r} (forward, tuner, tuner-forward, leaves:GROUP)")
        f, args = _build(names.get(prog, prog), a.B)
        if prog == "forward":  # a new function per value: batch._batched (and a jit of the same
            # function) would reuse its first trace, made under the first value
            f = ij.jit(jax.vmap(batch.rollout_metrics, in_axes=(None, 0)), seeds_arg=1)
        return f, args

    set_variant(None)
    fwd = batch._batched.lower(sc, keys).compile()
    progs = {}
    for prog in a.programs.split(","):
        for i, v in enumerate(vals):
            set_variant(i)
            f, args = build(prog)
            t = time.perf_counter()
            c = f.lower(*args).compile()
            progs[(prog, i)] = (c, args, time.perf_counter() - t)  # by index: a value may repeat (0,1,0,1)
    set_variant(None)

    diff = {}
    for prog in a.programs.split(","):
        ref = jax.tree.leaves(progs[(prog, 0)][0](*progs[(prog, 0)][1]))
        for i in range(len(vals)):
            out = jax.tree.leaves(progs[(prog, i)][0](*progs[(prog, i)][1]))
            d = [float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)))
                       / max(float(np.max(np.abs(np.asarray(y, np.float64)))), 1e-300))
                 for x, y in zip(out, ref) if jnp.issubdtype(jnp.result_type(y), jnp.floating) and np.size(y)]
            diff[(prog, i)] = max(d) if d else 0.0

    best = {k: np.inf for k in progs}
    best_fwd = np.inf
    for _ in range(a.rounds):
        t = time.perf_counter()
        jax.block_until_ready(fwd(sc, keys))
        best_fwd = min(best_fwd, time.perf_counter() - t)
        for k, (c, args, _) in progs.items():
            t = time.perf_counter()
            jax.block_until_ready(c(*args))
            best[k] = min(best[k], time.perf_counter() - t)

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\n{'float64' if a.x64 else 'float32'}, B = {a.B}, one process, {a.rounds} interleaved rounds (min); "
          f"load average {load:.1f}; {time.strftime('%Y-%m-%d %H:%M')}. Forward (batch._batched): "
          f"{best_fwd * 1e3:.1f} ms.\n")
    print(f"| program | {' '.join(s[1] for s in switches)} | compile s | run ms | / forward | vs first value | max diff / peak |")
    print("|---|---|---|---|---|---|---|")
    for (prog, i), (_, _, ct) in progs.items():
        first, b = best[(prog, 0)], best[(prog, i)]
        print(f"| {prog} | {vals[i]} | {ct:.1f} | {b * 1e3:.1f} | {b / best_fwd:.2f}× | "
              f"{first / b:.2f}× | {diff[(prog, i)]:.1e} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
