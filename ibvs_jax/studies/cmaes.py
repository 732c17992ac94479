"""Gradient tuner vs CMA-ES on the same loss and the same rollout budget (issue 5, SPEC §6).

Part of the tuning study (:mod:`ibvs_jax.studies.tuning` runs it at the full level);
``experiments/tune_vs_cmaes.py`` runs it alone.

Both optimise the same function: :func:`ibvs_jax.tuning.make_objective`'s
``evaluate`` — mean over training seeds of the lap-2 RMS contour error (px) —
of the same gains (default: smc.k, smc.Ks, smc.Kb and, with the observer,
observer.k1..k3; 9 numbers) in log space, from the same start, with the same
stream of fresh training seeds (step / generation ``g`` uses
``tuning.training_seeds(seed, g, n)``; all candidates of one CMA-ES generation
share that set: common random numbers). Both are scored on the same held-out
seeds: ``validation`` (32) every few steps / every generation — the curves
of the figure, and the selection of the returned gains — and ``test`` (64),
used once for the final gains of each method.

Budgets are counted in *training rollouts* (seeds × objective evaluations;
validation is not counted for either method). One gradient step costs
``n_seeds`` rollouts but about ``ratio`` times the wall time of a forward
rollout (reverse mode through the whole horizon); the script measures that
ratio and also plots against modelled compute time (steps × time of one
gradient step; generations × time of one batched population evaluation),
which is robust to the load of a shared machine. CMA-ES gets
``--cma-budget`` times the gradient tuner's rollouts (default: enough for
at least equal compute time), so "the same budget" is a point on its curve.

Writes to ``--out`` (default ``results/tune_vs_cmaes``): ``tune_vs_cmaes.json``
(everything), ``tune_vs_cmaes.md`` (tables), ``tune_vs_cmaes.png`` (held-out
loss vs rollouts and vs compute time, log-y) and ``gradient_loss.png`` (the
gradient tuner's training/validation curve).

    python experiments/tune_vs_cmaes.py --quick          # ~4 min on 2 shared cores
    python experiments/tune_vs_cmaes.py                  # full: ~25 min (+ lr 0.2 and 4-seed gradient runs)
    python experiments/tune_vs_cmaes.py --start poor --depth fixed --skip-cma   # target (b)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

from .. import runtime as _runtime


def _parse(argv=None):
    p = argparse.ArgumentParser(prog="experiments/tune_vs_cmaes.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="results/tune_vs_cmaes")
    p.add_argument("--quick", action="store_true", help="30 gradient steps, one CMA-ES run (~4 min)")
    p.add_argument("--steps", type=int, default=None, help="gradient steps (default 100; quick 30)")
    p.add_argument("--seeds", type=int, default=16, help="training seeds per objective evaluation (both methods)")
    p.add_argument("--cma-seeds", type=int, nargs="+", default=None,
                   help="training seeds per CMA-ES candidate, one run each (default: --seeds; full adds 4)")
    p.add_argument("--cma-budget", type=float, default=None,
                   help="CMA-ES rollouts as a multiple of the gradient tuner's (default: equal compute time, >= 4)")
    p.add_argument("--cma-sigma", type=float, default=0.5, help="CMA-ES initial step size in log-gain units")
    p.add_argument("--cma-popsize", type=int, default=None, help="CMA-ES population (default 4 + 3 ln d)")
    p.add_argument("--cma-repeats", type=int, default=None, help="CMA-ES runs (random seeds) per setting (full 2)")
    p.add_argument("--lr", type=float, default=0.05, help="Adam learning rate (log-gains)")
    p.add_argument("--val-seeds", type=int, default=32)
    p.add_argument("--test-seeds", type=int, default=64)
    p.add_argument("--val-every", type=int, default=2, help="gradient steps between validations")
    p.add_argument("--start", choices=["default", "poor"], default="default",
                   help="starting gains: hand-tuned defaults, or SMC gains divided by 10")
    p.add_argument("--depth", choices=["observer", "fixed"], default="observer")
    p.add_argument("--controller", choices=["smc_tanh", "pi"], default="smc_tanh")
    p.add_argument("--skip-cma", action="store_true", help="gradient tuner only (targets a and b)")
    p.add_argument("--grad-variants", nargs="*", default=None, metavar="LR:SEEDS[:STEPS]",
                   help="extra gradient runs (Adam learning rate, seeds per step, steps; default steps: the same "
                        "rollout budget as the main run). Full mode default: 0.2:16 0.05:4; quick: none")
    p.add_argument("--reuse-cma", default=None, metavar="JSON",
                   help="take the CMA-ES runs from an earlier tune_vs_cmaes.json (same scenario, seeds, start)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--devices", type=int, default=None, help="CPU host devices (default: all cores)")
    p.add_argument("--x64", action="store_true")
    a = p.parse_args(argv)
    a.steps = a.steps or (30 if a.quick else 100)
    a.cma_seeds = a.cma_seeds or ([a.seeds] if a.quick else [a.seeds, 4])
    a.cma_repeats = a.cma_repeats or (1 if a.quick else 2)
    if a.grad_variants is None:  # full mode: a larger step size, and the gradient tuner at CMA-ES's 4 seeds
        a.grad_variants = [] if a.quick else ["0.2:16", "0.05:4"]
    variants = []
    for v in a.grad_variants:
        try:
            parts = v.split(":")
            lr, n = float(parts[0]), int(parts[1])
            steps = int(parts[2]) if len(parts) > 2 else max(1, round(a.steps * a.seeds / n))
        except (ValueError, IndexError):
            p.error(f"--grad-variants: expected LR:SEEDS[:STEPS], got {v!r}")
        if not (lr > 0 and n >= 1 and steps >= 1):
            p.error(f"--grad-variants: need LR > 0, SEEDS >= 1, STEPS >= 1; got {v!r}")
        variants.append((lr, n, steps))
    a.grad_variants = variants
    for name in ("steps", "seeds", "val_seeds", "test_seeds", "val_every"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if min(a.cma_seeds) < 1:
        p.error("--cma-seeds must be >= 1")
    return a


def main(argv=None) -> int:
    """``python experiments/tune_vs_cmaes.py [options]``: the comparison on its own (prints the tables)."""
    args = _parse(argv)
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    _runtime.setup_devices(args.devices)  # before JAX starts: one host device per core
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    print(_run(args)["markdown"])
    return 0


def run(out_dir: str, quick: bool = True, progress: bool = True, argv=()) -> dict:
    """In-process entry point (the tuning study): the comparison with the
    devices and precision JAX already has; writes to ``out_dir``, returns the
    result dict (also in ``out_dir/tune_vs_cmaes.json``)."""
    args = _parse(["--out", str(out_dir)] + (["--quick"] if quick else []) + list(argv))
    args.progress = bool(progress)
    return _run(args)


def _run(args) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from .. import _io
    from .. import sim as _sim
    from .. import tuning as T

    os.makedirs(args.out, exist_ok=True)
    load0 = os.getloadavg()
    t_all = time.perf_counter()
    sc = _sim.default_scenario(depth_mode=args.depth, controller=args.controller)
    if args.start == "poor":
        if args.controller != "smc_tanh":
            raise SystemExit("--start poor divides the SMC gains: use --controller smc_tanh")
        sc = sc.replace(smc=sc.smc.replace(k=sc.smc.k / 10, Ks=sc.smc.Ks / 10, Kb=sc.smc.Kb / 10))
    names = T.default_gains(sc)
    shapes = {n: np.shape(T.get_path(sc, n)) for n in names}
    sizes = {n: int(np.prod(s)) for n, s in shapes.items()}
    dim = sum(sizes.values())
    dtype = sc.fixed_depth.dtype

    def unflat(x):
        out, i = {}, 0
        for n in names:
            out[n] = jnp.asarray(np.reshape(x[i:i + sizes[n]], shapes[n]), dtype)
            i += sizes[n]
        return out

    def flat(theta):
        return np.concatenate([np.ravel(np.asarray(theta[n], np.float64)) for n in names])

    theta0 = {n: jnp.log(T.get_path(sc, n)) for n in names}
    x0 = flat(theta0)
    vg, ev = T.cached_objective(sc, names)
    held = T.heldout_seeds(args.seed, args.val_seeds, args.test_seeds)
    (kv, uv), (kt, ut) = held["val"], held["test"]
    print(f"[tune_vs_cmaes] {args.controller}/{args.depth}, start={args.start}, {sc.n_steps} visual steps, "
          f"{len(jax.devices())} devices, {jnp.dtype(dtype).name}, load {load0[0]:.1f}", file=sys.stderr)

    def best_of(f, reps=3):
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            jax.block_until_ready(f())
            ts.append(time.perf_counter() - t)
        return min(ts)

    # ------------------------------------------------------------------ gradient tuner(s)
    def gradient_run(lr, n, steps, figure):
        t = time.perf_counter()
        res = T.tune(sc, steps=steps, n_seeds=n, lr=lr, val_seeds=args.val_seeds, test_seeds=args.test_seeds,
                     val_every=args.val_every, seed=args.seed, progress=getattr(args, "progress", True))
        wall = time.perf_counter() - t
        if figure:
            T.loss_curve_figure(res, os.path.join(args.out, figure),
                                title=f"gradient tuner (Adam, lr {lr}, {n} seeds/step): {args.controller}/"
                                      f"{args.depth}, start: {args.start}")
        h = res.history
        kk, uu = T.training_seeds(args.seed, 0, n)
        t_grad = best_of(lambda: vg(theta0, kk, uu))
        t_fwd = best_of(lambda: ev(theta0, kk, uu)[0])
        b, a_ = np.asarray(res.before.contour_rms), np.asarray(res.after.contour_rms)
        out = {"steps": steps, "n_seeds": n, "lr": lr, "wall_s": wall, "rollouts": steps * n,
               "best_step": res.best_step,
               "curve": {"rollouts": [int(s_) * n for s_ in h["val_step"]], "steps": list(h["val_step"]),
                         "val_loss": list(h["val_loss"])},
               "test_before": float(b.mean()), "test_after": float(a_.mean()),
               "test_before_ci95": float(1.96 * b.std(ddof=1) / math.sqrt(len(b))),
               "test_after_ci95": float(1.96 * a_.std(ddof=1) / math.sqrt(len(a_))),
               "gains_before": {k: np.asarray(v).tolist() for k, v in res.gains_before.items()},
               "gains_after": {k: np.asarray(v).tolist() for k, v in res.gains_after.items()},
               "grad_step_s": t_grad, "forward_s": t_fwd, "load_end": os.getloadavg()[0]}
        print(f"[gradient] lr {lr}, {steps} steps x {n} seeds in {wall:.0f} s (incl. compile): test "
              f"{out['test_before']:.4f} -> {out['test_after']:.4f} px "
              f"({100 * (1 - out['test_after'] / out['test_before']):.1f} % lower, "
              f"{out['test_before'] / out['test_after']:.2f}x); gradient step {t_grad:.3f} s, forward {t_fwd:.3f} s "
              f"({t_grad / t_fwd:.1f}x)", file=sys.stderr)
        return out

    gradient = gradient_run(args.lr, args.seeds, args.steps, "gradient_loss.png")
    t_grad, t_fwd = gradient["grad_step_s"], gradient["forward_s"]
    timing = {"grad_step_s": t_grad, "forward_s": t_fwd, "grad_over_forward": t_grad / t_fwd,
              "n_seeds": args.seeds, "load": os.getloadavg()[0]}
    variants = []
    for i, (lr, n, steps) in enumerate(args.grad_variants):
        variants.append(gradient_run(lr, n, steps, f"gradient_loss_variant{i + 1}.png"))

    result = {"scenario": T.scenario_settings(sc), "start": args.start, "gains": list(names), "dim": dim,
              "devices": len(jax.devices()), "dtype": jnp.dtype(dtype).name, "load_start": load0[0],
              "val_seeds": args.val_seeds, "test_seeds": args.test_seeds, "gradient": gradient,
              "gradient_variants": variants, "timing": timing, "args": vars(args)}

    if args.reuse_cma:
        with open(args.reuse_cma) as fh:
            old = json.load(fh)
        same = {k: (old.get(k), result[k]) for k in ("start", "val_seeds", "test_seeds", "gains")}
        same["scenario"] = (old["scenario"]["fingerprint"], result["scenario"]["fingerprint"])
        same["seed"] = (old["args"]["seed"], args.seed)
        same["dtype"] = (old["dtype"], result["dtype"])
        bad = {k: v for k, v in same.items() if v[0] != v[1]}
        if bad or "cma" not in old:
            raise SystemExit(f"--reuse-cma {args.reuse_cma}: not comparable (differs: {bad or 'no CMA-ES runs'})")
        result["cma"] = old["cma"]
        result["cma_reused_from"] = args.reuse_cma
        timing.update({k: v for k, v in old["timing"].items() if k.startswith(("cma_", "equal_time"))})
        result["comparison"] = _compare(result, np)
        args.skip_cma = True

    # ------------------------------------------------------------------ CMA-ES
    if not args.skip_cma:
        import cma

        popsize = args.cma_popsize or (4 + int(3 * math.log(dim)))
        pop_loss = jax.jit(jax.vmap(lambda th, k, u: ev(th, k, u)[0], in_axes=(0, None, None)))
        # equal compute time: CMA-ES rollouts whose batched forward costs what the gradient run cost
        kp, up = T.training_seeds(args.seed, 0, args.seeds)
        th_pop = {n: jnp.broadcast_to(theta0[n], (popsize,) + shapes[n]) for n in names}
        jax.block_until_ready(pop_loss(th_pop, kp, up))  # compile
        t_pop16 = best_of(lambda: pop_loss(th_pop, kp, up))
        per_rollout = t_pop16 / (popsize * args.seeds)
        eq_time_factor = (t_grad / args.seeds) / per_rollout
        budget_factor = args.cma_budget or max(4.0, math.ceil(eq_time_factor))
        budget = int(round(budget_factor * args.steps * args.seeds))
        timing.update(cma_popsize=popsize, cma_generation_s=t_pop16, cma_rollout_s=per_rollout,
                      equal_time_factor=eq_time_factor, cma_budget_factor=budget_factor, cma_budget_rollouts=budget)
        print(f"[timing] CMA-ES generation ({popsize} x {args.seeds} rollouts) {t_pop16:.3f} s; one gradient step "
              f"= {eq_time_factor:.1f}x its rollouts in batched forward time; CMA-ES budget {budget} rollouts "
              f"({budget_factor:g}x)", file=sys.stderr)
        runs = []
        for n_cma in args.cma_seeds:
            t_gen = t_pop16 if n_cma == args.seeds else None
            for rep in range(args.cma_repeats):
                runs.append(_cma_run(cma, jax, jnp, np, T, ev, pop_loss, unflat, flat, x0, names, shapes,
                                     args, n_cma, rep, popsize, budget, kv, uv, kt, ut, t_gen, best_of))
        result["cma"] = runs
        result["comparison"] = _compare(result, np)

    result["wall_s"] = time.perf_counter() - t_all
    result["load_end"] = os.getloadavg()[0]
    _io.write_json(os.path.join(args.out, "tune_vs_cmaes.json"), result)
    md = _markdown(result)
    with _io.atomic_path(os.path.join(args.out, "tune_vs_cmaes.md"), ".md") as tmp:
        with open(tmp, "w") as fh:
            fh.write(md)
    result["figures"] = [os.path.join(args.out, "gradient_loss.png")]
    if "cma" in result:
        _figure(result, os.path.join(args.out, "tune_vs_cmaes.png"), np)
        result["figures"].append(os.path.join(args.out, "tune_vs_cmaes.png"))
    result["markdown"] = md
    return result


def _cma_run(cma, jax, jnp, np, T, ev, pop_loss, unflat, flat, x0, names, shapes, args, n_cma, rep, popsize,
             budget, kv, uv, kt, ut, t_gen, best_of):
    """One CMA-ES run: ask/tell on fresh training seeds per generation, the
    distribution mean validated every generation (best-by-validation kept)."""
    opts = {"popsize": popsize, "seed": 1000 * (rep + 1) + n_cma, "verbose": -9, "tolfun": 0, "tolfunhist": 0,
            "tolx": 0, "tolstagnation": 10 ** 9, "tolflatfitness": 10 ** 9, "maxfevals": float("inf")}
    es = cma.CMAEvolutionStrategy(list(x0), args.cma_sigma, opts)
    th0 = unflat(x0)
    v0 = float(ev(th0, kv, uv)[0])
    curve = {"rollouts": [0], "generations": [0], "val_loss": [v0], "train_best": [None]}
    best = (v0, x0.copy(), 0)
    used, g, t_start = 0, 0, time.perf_counter()
    if t_gen is None:  # time one generation at this seed count
        k, u = T.training_seeds(args.seed, 0, n_cma)
        th = {n: jnp.broadcast_to(th0[n], (popsize,) + shapes[n]) for n in names}
        jax.block_until_ready(pop_loss(th, k, u))
        t_gen = best_of(lambda: pop_loss(th, k, u))
    stop_reason = "budget"
    # validate about every popsize x (gradient seeds) training rollouts, whatever the seeds per candidate
    val_gens = max(1, round(args.seeds / n_cma))
    while used + popsize * n_cma <= budget:
        X = es.ask()
        k, u = T.training_seeds(args.seed, g, n_cma)
        cands = [unflat(np.asarray(x)) for x in X]
        th = {n: jnp.stack([c[n] for c in cands]) for n in names}
        f = np.asarray(pop_loss(th, k, u), np.float64)
        f = np.where(np.isfinite(f), f, 1e6)  # a diverged candidate is just bad
        es.tell(X, f.tolist())
        used += popsize * n_cma
        g += 1
        last = used + popsize * n_cma > budget or bool(es.stop())
        if g % val_gens and not last:
            continue
        xm = np.asarray(es.mean)
        v = float(ev(unflat(xm), kv, uv)[0])
        curve["rollouts"].append(used)
        curve["generations"].append(g)
        curve["val_loss"].append(v)
        curve["train_best"].append(float(np.min(f)))
        if np.isfinite(v) and v < best[0]:
            best = (v, xm.copy(), g)
        if es.stop():
            stop_reason = f"cma stop: {dict(es.stop())}"
            break
    wall = time.perf_counter() - t_start
    test = np.asarray(ev(unflat(best[1]), kt, ut)[1].contour_rms)
    gains = {n: np.exp(np.asarray(unflat(best[1])[n], np.float64)).tolist() for n in names}
    out = {"n_seeds": n_cma, "repeat": rep, "popsize": popsize, "sigma0": args.cma_sigma, "generations": g,
           "rollouts": used, "wall_s": wall, "generation_s": t_gen, "validate_every_generations": val_gens, "stop": stop_reason, "curve": curve,
           "best_generation": best[2], "best_val": best[0], "test_after": float(np.mean(test)),
           "test_after_ci95": float(1.96 * np.std(test, ddof=1) / math.sqrt(len(test))), "gains_after": gains}
    print(f"[cma-es] {n_cma} seeds/candidate, run {rep}: {g} generations, {used} rollouts, {wall:.0f} s; best val "
          f"{best[0]:.4f} (gen {best[2]}), test {out['test_after']:.4f} px", file=sys.stderr)
    return out


def _first_reach(rollouts, losses, level):
    for r, v in zip(rollouts, losses):
        if v is not None and v <= level:
            return r
    return None


def _compare(result, np):
    """The issue's target: rollouts each gradient run needs to reach each CMA-ES
    run's best held-out (validation) loss, against the rollouts CMA-ES needed
    (and the same in modelled compute time)."""
    rows = []
    for g in [result["gradient"]] + result.get("gradient_variants", []):
        gr, gv = g["curve"]["rollouts"], g["curve"]["val_loss"]
        for run in result["cma"]:
            level = run["best_val"]
            r_cma = _first_reach(run["curve"]["rollouts"], run["curve"]["val_loss"], level)
            r_grad = _first_reach(gr, gv, level)
            cr, cv = run["curve"]["rollouts"], run["curve"]["val_loss"]
            at_equal = min(v for r, v in zip(cr, cv) if r <= g["rollouts"])  # CMA-ES at the gradient's budget
            t_cma = r_cma / (run["popsize"] * run["n_seeds"]) * run["generation_s"]
            rows.append({
                "gradient": f"lr {g['lr']}, {g['n_seeds']} seeds", "cma_seeds": run["n_seeds"],
                "repeat": run["repeat"], "cma_best_val": level, "cma_rollouts_to_best": r_cma,
                "grad_rollouts_to_cma_best": r_grad,
                "rollout_ratio": (r_cma / r_grad) if r_grad else None,
                "time_ratio": (t_cma / (r_grad / g["n_seeds"] * g["grad_step_s"])) if r_grad else None,
                "cma_best_val_at_equal_rollouts": at_equal, "grad_best_val": float(np.min(gv)),
            })
    return rows


def _fmt(x, spec=".4f"):
    return "—" if x is None else format(x, spec)


def _markdown(r) -> str:
    g, t = r["gradient"], r["timing"]
    s = r["scenario"]
    lines = [
        f"# Gradient tuner vs CMA-ES — {s['controller']}/{s['depth_mode']}, start: {r['start']}",
        "",
        f"Loss: mean over training seeds of the lap-2 RMS contour error (px); {r['dim']} log-gains "
        f"({', '.join(r['gains'])}); {s['n_steps']} visual steps per rollout, {r['devices']} host devices, "
        f"{r['dtype']}. Held-out: {r['val_seeds']} validation seeds (curves, selection), {r['test_seeds']} test "
        f"seeds (final numbers). Load average {r['load_start']:.1f} at start, {r.get('load_end', 0):.1f} at end "
        f"(2 shared cores).",
        "",
        f"Cost: one gradient step on {t['n_seeds']} seeds {t['grad_step_s']:.2f} s, one forward evaluation "
        f"{t['forward_s']:.3f} s: **gradient/forward = {t['grad_over_forward']:.1f}**.",
    ]
    if "cma_generation_s" in t:
        lines += [
            f"One CMA-ES generation ({t['cma_popsize']} candidates × {t['n_seeds']} seeds, batched) "
            f"{t['cma_generation_s']:.2f} s, i.e. {1e3 * t['cma_rollout_s']:.1f} ms per rollout: a gradient step "
            f"costs as much compute as **{t['equal_time_factor']:.1f}×** its {t['n_seeds']} rollouts in batched "
            f"forward rollouts. CMA-ES budget: {t['cma_budget_factor']:g}× the gradient tuner's rollouts "
            f"({t['cma_budget_rollouts']}).",
        ]
    lines += [
        "",
        "| method | seeds/eval | rollouts | steps / generations | compute (s, modelled) | wall (s, measured) | "
        "best val loss (px) | test loss of returned gains (px) |",
        "|---|---|---|---|---|---|---|---|",
        f"| start gains | — | 0 | 0 | 0 | — | {_fmt(g['curve']['val_loss'][0])} | "
        f"{_fmt(g['test_before'])} ± {_fmt(g['test_before_ci95'])} |",
        f"| gradient (Adam, lr {g['lr']}) | {g['n_seeds']} | {g['rollouts']} | {g['steps']} | "
        f"{g['steps'] * t['grad_step_s']:.0f} | {g['wall_s']:.0f} (incl. compile) | "
        f"{_fmt(min(g['curve']['val_loss']))} | {_fmt(g['test_after'])} ± {_fmt(g['test_after_ci95'])} |",
    ]
    for v in r.get("gradient_variants", []):
        lines.append(
            f"| gradient (Adam, lr {v['lr']}) | {v['n_seeds']} | {v['rollouts']} | {v['steps']} | "
            f"{v['steps'] * v['grad_step_s']:.0f} | {v['wall_s']:.0f} (incl. compile) | "
            f"{_fmt(min(v['curve']['val_loss']))} | {_fmt(v['test_after'])} ± {_fmt(v['test_after_ci95'])} |")
    for c in r.get("cma", []):
        lines.append(
            f"| CMA-ES (σ0 {c['sigma0']}, λ {c['popsize']}, run {c['repeat']}) | {c['n_seeds']} | {c['rollouts']} | "
            f"{c['generations']} | {c['generations'] * c['generation_s']:.0f} | {c['wall_s']:.0f} | "
            f"{_fmt(c['best_val'])} | {_fmt(c['test_after'])} ± {_fmt(c['test_after_ci95'])} |")
    lines += ["", "Held-out (validation) loss of the current iterate (Adam's θ, CMA-ES's mean) at a number of "
              "training rollouts (last evaluation at or below it):", ""]
    marks = sorted({m for m in (80, 160, 320, 640, 1280, 2560, 5120, 10240, 20480, 40960)
                    if m <= max([g["rollouts"]] + [v["rollouts"] for v in r.get("gradient_variants", [])]
                                + [c["rollouts"] for c in r.get("cma", [])])})

    def at(curve, m):
        vals = [v for x, v in zip(curve["rollouts"], curve["val_loss"]) if x <= m]
        return vals[-1] if vals and max(curve["rollouts"]) >= m else None

    cols = [(f"gradient (lr {v['lr']}, {v['n_seeds']} seeds)", v["curve"]) for v in [g] + r.get("gradient_variants", [])]
    cols += [(f"CMA-ES {c['n_seeds']} seeds (run {c['repeat']})", c["curve"]) for c in r.get("cma", [])]
    lines += ["| rollouts | " + " | ".join(name for name, _ in cols) + " |", "|---|" + "---|" * len(cols)]
    for m in marks:
        lines.append(f"| {m} | " + " | ".join(_fmt(at(curve, m)) for _, curve in cols) + " |")
    if r.get("comparison"):
        lines += ["", "Target: the gradient tuner reaches CMA-ES's best held-out loss with ≥ 5× fewer rollouts.", "",
                  "| gradient run | CMA-ES run | its best val loss | CMA-ES rollouts to it | gradient rollouts to it | "
                  "rollout ratio | compute ratio | CMA-ES at the gradient's budget | gradient best |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for c in r["comparison"]:
            reach = c["grad_rollouts_to_cma_best"]
            lines.append(
                f"| {c['gradient']} | {c['cma_seeds']} seeds, run {c['repeat']} | {_fmt(c['cma_best_val'])} | "
                f"{c['cma_rollouts_to_best']} | {reach if reach is not None else 'not reached'} | "
                f"{_fmt(c['rollout_ratio'], '.1f')} | {_fmt(c['time_ratio'], '.1f')} | "
                f"{_fmt(c['cma_best_val_at_equal_rollouts'])} | {_fmt(c['grad_best_val'])} |")
    return "\n".join(lines) + "\n"


def _figure(r, path, np):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker as mticker

    from .. import _io

    g, t = r["gradient"], r["timing"]
    fig, axes = plt.subplots(1, 2, figsize=(12.5, 5.4), sharey=True)
    colors = {16: "#d95f02", 4: "#7570b3", 8: "#e7298a", 32: "#66a61e"}
    for ax, xkey in zip(axes, ("rollouts", "time")):
        for v, col, mk in zip([g] + r.get("gradient_variants", []), ("#1b9e77", "#1f78b4", "#a6761d", "#e6ab02"),
                              ("o", "s", "^", "D")):
            gx = np.asarray(v["curve"]["rollouts"], float)
            gxs = gx / v["n_seeds"] * v["grad_step_s"] if xkey == "time" else gx
            ax.plot(np.maximum(gxs, gxs[1] / 2 if len(gxs) > 1 else 1), v["curve"]["val_loss"], mk + "-", color=col,
                    ms=3.5, lw=2, markevery=max(1, len(gxs) // 25),
                    label=f"gradient (Adam lr {v['lr']}), {v['n_seeds']} seeds/step", zorder=5)
        for c in r["cma"]:
            cx = np.asarray(c["curve"]["rollouts"], float)
            cxs = cx / (c["popsize"] * c["n_seeds"]) * c["generation_s"] if xkey == "time" else cx
            lbl = f"CMA-ES, {c['n_seeds']} seeds/candidate" + (" (repeats)" if c["repeat"] == 0 and any(
                d["repeat"] > 0 for d in r["cma"]) else "")
            ax.plot(np.maximum(cxs, cxs[1] / 2 if len(cxs) > 1 else 1), c["curve"]["val_loss"], "-",
                    color=colors.get(c["n_seeds"], "0.4"), lw=1.4, alpha=0.9 if c["repeat"] == 0 else 0.55,
                    label=lbl if c["repeat"] == 0 else None)
        best_cma = min(c["best_val"] for c in r["cma"])
        ax.axhline(best_cma, color="0.35", ls="--", lw=1, label=f"best CMA-ES held-out loss ({best_cma:.3f} px)")
        ax.axhline(g["curve"]["val_loss"][0], color="0.6", ls=":", lw=1, label="start gains")
        if xkey == "rollouts":
            ax.axvline(g["rollouts"], color="#1b9e77", ls=":", lw=1, label="gradient tuner's budget")
            ax.set_xlabel("training rollouts (seeds × objective evaluations), log scale\n"
                          "(the first point, at 0, is drawn at half the second's x)")
            ax.set_ylabel(f"held-out lap-2 RMS contour error (px, {r['val_seeds']} validation seeds)")
        else:
            ax.axvline(g["steps"] * t["grad_step_s"], color="#1b9e77", ls=":", lw=1)
            ax.set_xlabel("compute time (s, modelled: steps × gradient time, generations × population time)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        allv = [x for c in [g] + r.get("gradient_variants", []) + r["cma"] for x in c["curve"]["val_loss"]
                if x is not None and np.isfinite(x)]
        lo, hi = 0.95 * min(allv), 1.05 * max(v for v in allv if v <= 1.5 * g["curve"]["val_loss"][0])
        ax.set_ylim(lo, hi)
        ticks = [x for x in (0.01, 0.02, 0.03, 0.05, 0.07, 0.1, 0.12, 0.14, 0.15, 0.16, 0.17, 0.18, 0.2, 0.25, 0.3,
                             0.4, 0.5, 0.7, 1, 1.5, 2, 3, 5, 7, 10, 20) if lo <= x <= hi]
        ax.yaxis.set_major_locator(mticker.FixedLocator(ticks))
        ax.yaxis.set_major_formatter(mticker.FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(mticker.NullFormatter())
        ax.grid(alpha=0.3, which="both")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8.5, loc="lower center", ncol=min(len(labels), 4), frameon=False,
               bbox_to_anchor=(0.5, -0.01))
    s = r["scenario"]
    fig.suptitle(f"Gradient tuner vs CMA-ES on the same loss ({s['controller']}/{s['depth_mode']}, "
                 f"start: {r['start']}; {r['dim']} log-gains; gradient step = {t['grad_over_forward']:.1f} forward "
                 f"evaluations)", fontsize=10)
    fig.tight_layout(rect=(0, 0.09, 1, 1))
    _io.savefig(fig, path)
    plt.close(fig)

