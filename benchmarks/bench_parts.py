"""Where the closed loop's time goes: A/B of its parts in one process (issue 12).

Usage::

    python benchmarks/bench_parts.py [--B 256] [--cores 0]

Prints, for float32 on one XLA device (``--cores 0`` pins the process to one
core with ``os.sched_setaffinity`` so the other core's load does not leak in):

* the joint loop alone (1774 hold periods × 20 joint steps, held commands):
  ``robot.joint_hold`` (fused) vs ``robot.joint_hold_reference`` — ns per seed
  and joint step;
* the closed loop with 2 joint steps per visual step (``Tj = 10 ms``, so the
  visual step dominates): ``sim.LEAN_STEP`` on/off — ns per seed and visual step;
* per-seed cost against the batch size (B = 64 … 4096): flat means the loop is
  bound by per-element work, not by kernel launches;
* the metrics step (``metrics._evaluate`` on stored rollouts) and its contour
  search alone — ms per batch;
* ``--slope B,...``: instead, the joint step's and the visual step's cost per seed from the slope
  of 2 vs 40 joint steps per visual step, once with the noise draws (``camera.draw_measurement``)
  inside the program and once drawn outside it, and the draws alone;
* ``--grad-slope``: instead, the loss's forward and the gradient with respect to every leaf of
  the Scenario (B seeds, one process, interleaved) at 20, 10 and 5 joint steps per visual step
  (``Tj`` = 1, 2, 4 ms): the slope is the joint steps' share of each;
* ``--hlo-grad``: instead, the loop bodies of every leaf's gradient (as ``--hlo``) with the hold's
  constant nodes staged and not (``_hold.STAGE_CONSTANT_MIN_SEEDS``);
* ``--hlo``: instead, the kernels (fusions), copies and fused operations per
  iteration of each while-loop body in the optimised HLO of the B-seed
  forward: ``simulate`` with the lean and the readable step
  (``sim.LEAN_STEP``, ``sim.FUSED_JOINT_LOOP``), and ``batch.rollout_metrics``
  (what ``monte_carlo`` runs) with and without the staging of
  ``ibvs_jax._fusion.stage`` (``_lean.STAGES``, ``robot.HOLD_STAGES``).

Timings are minima of 3–5 runs after a warm-up; nothing here is asserted.
"""

from __future__ import annotations

import argparse
import os
import time


def _loop_bodies(hlo: str) -> list:
    """'fusions + copies (fused ops)' per while-loop body of an optimised HLO
    module, largest first; fused ops = the arithmetic inside the body's fusions
    (parameters, constants, broadcasts and bitcasts not counted): what XLA
    computes per element and iteration, recomputation included."""
    import re

    comps, cur = {}, None
    for line in hlo.splitlines():
        if not line.startswith(" ") and line.rstrip().endswith("{"):
            cur = re.match(r"^(ENTRY )?%?([\w.\-]+) ", line).group(2)
            comps[cur] = []
        elif cur and line.startswith("  "):
            comps[cur].append(line)
    op = re.compile(r"\s*(?:ROOT )?%[\w.\-]+ = \S+ ([\w\-]+)\(")
    skip = {"parameter", "constant", "broadcast", "bitcast", "get-tuple-element", "tuple"}

    def fused_ops(comp):
        return sum(1 for x in comps.get(comp, []) for m in [op.match(x)] if m and m.group(1) not in skip)

    bodies = {m.group(1) for ls in comps.values() for x in ls if " while(" in x
              for m in [re.search(r"body=%?([\w.\-]+)", x)] if m}
    out = []
    for b in bodies:
        ops = [m.group(1) for x in comps[b] for m in [op.match(x)] if m]
        work = sum(fused_ops(c.group(1)) for x in comps[b] if " fusion(" in x for c in [re.search(r"calls=%([\w.\-]+)", x)] if c)
        out.append((ops.count("fusion"), ops.count("copy"), work))
    return [f"{f} fusions + {c} copies ({w} fused ops)" for f, c, w in sorted(set(out), reverse=True)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--B", type=int, default=256)
    ap.add_argument("--cores", type=int, nargs="*", default=None, help="pin to these cores (default: no pinning)")
    ap.add_argument("--hlo", action="store_true", help="count kernels per loop iteration instead of timing")
    ap.add_argument("--slope", default=None, metavar="B,B,...",
                    help="instead: joint-step and visual-step cost for these batch sizes (2 vs 40 joint steps "
                         "per visual step, 200 visual steps, simulate only), with the noise draws in the "
                         "program and drawn outside it, and the draws alone")
    ap.add_argument("--grad-slope", action="store_true",
                    help="instead: the loss and every leaf's gradient at 20, 10 and 5 joint steps per visual step")
    ap.add_argument("--hlo-grad", action="store_true",
                    help="instead: loop bodies of every leaf's gradient, the hold's constant nodes staged and not")
    a = ap.parse_args(argv)
    if a.cores:
        os.sched_setaffinity(0, set(a.cores))
    import jax
    import jax.numpy as jnp
    import numpy as np

    import ibvs_jax as ij
    from ibvs_jax import metrics, robot, sim

    B = a.B
    keys = ij.seed_keys(0, B)

    def best(c, *args, n=5):
        jax.block_until_ready(c(*args))
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            jax.block_until_ready(c(*args))
            ts.append(time.perf_counter() - t0)
        return min(ts)

    sc = ij.make_scenario()
    if a.slope:
        from ibvs_jax import camera

        print(f"float32, {len(jax.devices())} device(s), affinity {sorted(os.sched_getaffinity(0))}")
        draw = camera.draw_measurement

        def given_draws(s, d):  # the same rollout with its noise draws computed outside the program
            sim._camera.draw_measurement = lambda key, n, dtype, noise=None: d  # benchmark-only: read while tracing
            try:
                return jnp.sum(sim._simulate(s, jax.random.key(0)).q)
            finally:
                sim._camera.draw_measurement = draw

        for b in [int(x) for x in a.slope.split(",")]:
            kb = ij.seed_keys(0, b)
            for rng in ("in the program", "outside"):
                pts = []
                for tj in (0.01, 0.0005):  # 2 and 40 joint steps per 20 ms visual step
                    s2 = ij.make_scenario(Tj=tj, n_steps=200)
                    if rng == "outside":
                        args = (s2, jax.jit(jax.vmap(lambda k: draw(k, s2.n_steps, jnp.float32, s2.noise)))(kb))
                        fn = given_draws
                    else:
                        args, fn = (s2, kb), (lambda s, k: jnp.sum(sim._simulate(s, k).q))
                    c = jax.jit(jax.vmap(fn, in_axes=(None, 0))).lower(*args).compile()
                    pts.append((s2.joint_steps_per_visual, best(c, *args) / s2.n_steps))
                (n1, t1), (n2, t2) = pts
                tj_ = (t2 - t1) / (n2 - n1)
                tv = t1 - n1 * tj_
                print(f"B = {b:5d}, noise drawn {rng}: joint step {tj_ * 1e9:7.0f} ns ({tj_ / b * 1e9:5.1f} ns/seed), "
                      f"visual step {tv * 1e9:8.0f} ns ({tv / b * 1e9:5.0f} ns/seed)")
            d = jax.jit(jax.vmap(lambda k: draw(k, 200, jnp.float32, sc.noise))).lower(kb).compile()
            print(f"B = {b:5d}, the noise draws alone (camera.draw_measurement for the scenario's noise, threefry): "
                  f"{best(d, kb) / 200 / b * 1e9:5.0f} ns per seed and visual step")
        return 0
    if a.grad_slope or a.hlo_grad:
        from ibvs_jax import _hold, batch

        def programs(scn):
            return (ij.jit(batch._loss, seeds_arg=1).lower(scn, keys).compile(),
                    ij.jit(jax.value_and_grad(batch._loss), seeds_arg=1).lower(scn, keys).compile())

        if a.hlo_grad:
            for on in (False, True):
                _hold.STAGE_CONSTANT_MIN_SEEDS = 64 if on else 10**9
                txt = programs(sc)[1].as_text()
                print(f"every leaf's gradient, B = {B}, constant nodes staged = {on}: " + "; ".join(_loop_bodies(txt)))
            return 0
        cases = {}
        for tj in (1e-3, 2e-3, 4e-3):
            scn = ij.make_scenario(Tj=tj)
            cases[scn.joint_steps_per_visual] = (scn, *programs(scn))
        res = {}
        for _ in range(4):  # interleaved, min
            for n, (scn, f, g) in cases.items():
                for name, c in (("loss", f), ("grad", g)):
                    res[n, name] = min(res.get((n, name), np.inf), best(c, scn, keys, n=1))
        for n in cases:
            print(f"B = {B}, {n:2d} joint steps per visual step: loss {res[n, 'loss'] * 1e3:7.1f} ms, every leaf's "
                  f"gradient {res[n, 'grad'] * 1e3:7.1f} ms ({res[n, 'grad'] / res[n, 'loss']:.2f}x)")
        (n0, n1) = (min(cases), max(cases))
        for name in ("loss", "grad"):
            per = (res[n1, name] - res[n0, name]) / (n1 - n0)
            print(f"{name}: {per * 1e3:.2f} ms per joint step of the rollout; at {n1} joint steps {per * n1 * 1e3:.0f} ms "
                  f"of joint steps and {(res[n1, name] - per * n1) * 1e3:.0f} ms of the rest")
        return 0
    if a.hlo:
        from ibvs_jax import _lean, batch

        for lean in (False, True):
            sim.LEAN_STEP = sim.FUSED_JOINT_LOOP = lean
            txt = jax.jit(jax.vmap(sim._simulate, in_axes=(None, 0))).lower(sc, keys).compile().as_text()
            print(f"simulate, LEAN_STEP = FUSED_JOINT_LOOP = {lean}: " + "; ".join(_loop_bodies(txt)))
        for staged in (False, True):  # what monte_carlo runs: simulate with the metrics inside the scan
            _lean.STAGES = robot.HOLD_STAGES = staged
            txt = jax.jit(jax.vmap(batch.rollout_metrics, in_axes=(None, 0))).lower(sc, keys).compile().as_text()
            print(f"rollout_metrics (lean), _lean.STAGES = robot.HOLD_STAGES = {staged}: " + "; ".join(_loop_bodies(txt)))
        return 0
    p, dtype = sc.robot, sc.fixed_depth.dtype
    n_vis = sc.n_steps

    def joint_only(hold):
        def one(key):
            js = robot.init_joint_state(p, jnp.array([0.3, 1.2], dtype) + 0.01 * jax.random.normal(key, (2,), dtype))

            def outer(c, k):
                js, tp = c
                cmd = 0.3 * jnp.stack([jnp.sin(k * 0.05), jnp.cos(k * 0.03)]).astype(dtype)
                js, st = hold(p, js, tp, cmd, sc.Tj, 20)
                return (js, st.tau_last), st.tau_mean
            return jax.lax.scan(outer, (js, jnp.zeros(2, dtype)), jnp.arange(n_vis, dtype=dtype))[1]
        return jax.jit(jax.vmap(one)).lower(keys).compile()

    print(f"float32, B = {B}, {len(jax.devices())} device(s), affinity {sorted(os.sched_getaffinity(0))}\n")
    for name, hold in (("joint_hold (fused)", robot.joint_hold), ("joint_hold_reference", robot.joint_hold_reference)):
        t = best(joint_only(hold), keys, n=3)
        print(f"joint loop alone, {name:22s}: {t / (B * n_vis * 20) * 1e9:6.1f} ns per seed·joint-step")

    sc2 = ij.make_scenario(Tj=0.01, n_steps=400)
    for lean in (True, False):
        sim.LEAN_STEP = lean
        c = jax.jit(jax.vmap(sim._simulate, in_axes=(None, 0))).lower(sc2, keys).compile()
        t = best(c, sc2, keys, n=3)
        print(f"visual step (2 joint steps), LEAN_STEP={lean!s:5s}: {t / (B * sc2.n_steps) * 1e9:6.0f} ns per seed·visual-step")
    sim.LEAN_STEP = True

    for b in (64, 256, 1024, 4096):
        kb = ij.seed_keys(0, b)
        c = jax.jit(jax.vmap(sim._simulate, in_axes=(None, 0))).lower(sc2, kb).compile()
        t = best(c, sc2, kb, n=3)
        print(f"B = {b:5d}: {t / (b * sc2.n_steps) * 1e9:6.0f} ns per seed·visual-step (2 joint steps)")

    rolls = jax.jit(jax.vmap(sim._simulate, in_axes=(None, 0)))(sc, keys)
    shared = ("t", "xi", "f_star", "f_star_dot", "f_ref")  # not seed-dependent: unbatched, as inside monte_carlo
    axes = sim.Rollout(**{k: (None if k in shared else 0) for k in sim.Rollout._fields})
    r1 = rolls._replace(**{k: getattr(rolls, k)[0] for k in shared})
    ev = jax.jit(jax.vmap(lambda r: metrics._evaluate(sc, r), in_axes=(axes,))).lower(r1).compile()
    cd = jax.jit(jax.vmap(lambda r: metrics.contour_distance(sc.path, r.f, r.xi), in_axes=(axes,))).lower(r1).compile()
    fw = jax.jit(jax.vmap(sim._simulate, in_axes=(None, 0))).lower(sc, keys).compile()
    print(f"\nsimulate, default scenario: {best(fw, sc, keys) * 1e3:7.1f} ms per batch")
    print(f"evaluate (lap-2 metrics):   {best(ev, r1) * 1e3:7.1f} ms per batch")
    print(f"  of which contour distance: {best(cd, r1) * 1e3:6.1f} ms")
    del np
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
