"""Multi-start gradient tuner vs CMA-ES at equal wall-clock compute (issue 14, SPEC §6).

Part of the tuning study (:mod:`ibvs_jax.studies.tuning` runs its quick form at
the full level); ``experiments/tune_vs_cmaes.py`` runs it alone.

**Same problem for both.** Both minimise the same function — the mean over
training seeds of the lap-2 RMS contour error (px; ``loss="contour"``, the loss
on which CMA-ES found its best basin, 0.143 px) — of the same log-gains
(:func:`ibvs_jax.tuning.default_gains`: smc.k, smc.Ks, smc.Kb and, with the
observer, observer.k1..k3), from the same start (the hand gains), with fresh
training seeds from the same stream (``tuning.training_seeds(seed, g, n)``;
all candidates of one CMA-ES generation share theirs), scored on the same
held-out seeds of repetition ``seed``: validation (the curves, the selection
of the returned gains) and test (the final numbers).

* **Multi-start gradient**: ``ij.tune(..., starts=P, start_bounds=...)``: P
  starts in one vmapped program, Adam per start, successive halving.
* **CMA-ES**: ``cma`` with IPOP restarts (cma's default stopping rules end a
  run; the next starts from the hand gains with twice the population), the population evaluated
  as one batched program (``parallel_objective``), the distribution mean
  validated every generation (best-by-validation returned).

**Equal compute.** Both run in this process on the same devices, one after
the other, every program compiled before its clock starts (compile times are
reported apart). The multi-start tuner's clock includes its validations
(successive halving needs them); CMA-ES's clock stops while its mean is
validated (the curve only; CMA-ES does not use it), and it runs until its
budget (``--cma-budget`` × the multi-start run's time, ≥ 5 so the target
ratio can be measured) is spent. Repetition ``r`` uses tuner seed ``r`` for
both (Sobol starts and training seeds of the gradient, CMA-ES's sampling).

Writes to ``--out`` (default ``results/tune_vs_cmaes``): ``tune_vs_cmaes.json``
(everything, rewritten after every run: an interrupted comparison resumes
with ``--resume``, skipping the runs already done), ``tune_vs_cmaes.md``
(tables) and ``tune_vs_cmaes.png`` (best held-out loss so far against compute
time, every repetition).

    python experiments/tune_vs_cmaes.py --quick      # 1 repetition, default scenario: ~6 min on 2 cores
    python experiments/tune_vs_cmaes.py              # 3 repetitions, default and fixed depth: ~50 min
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

from .. import runtime as _runtime

#: Level the default scenario's comparison is scored against: the basin one CMA-ES run
#: in four found before (0.1430 px test; issue 14's goal ≤ 0.145 px).
TARGET_PX = {"observer": 0.145}
#: Elsewhere the level is this factor × the best test loss of any run (either method).
LEVEL_MARGIN = 1.02


def _parse(argv=None):
    p = argparse.ArgumentParser(prog="experiments/tune_vs_cmaes.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="results/tune_vs_cmaes")
    p.add_argument("--quick", action="store_true", help="1 repetition, default scenario only, CMA-ES budget 5x")
    p.add_argument("--depth", choices=["observer", "fixed", "both"], default=None,
                   help="scenario(s): default (observer), fixed depth, or both (default: both; quick: observer)")
    p.add_argument("--reps", type=int, default=None, help="repetitions (tuner seeds 0..reps-1; default 3, quick 1)")
    p.add_argument("--starts", type=int, default=32, help="multi-start: starting gain sets")
    p.add_argument("--start-lo", type=float, default=1e-3, help="multi-start bounds: lowest factor on the hand gains")
    p.add_argument("--start-hi", type=float, default=3.0, help="multi-start bounds: highest factor")
    p.add_argument("--steps", type=int, default=120, help="multi-start: Adam steps")
    p.add_argument("--seeds", type=int, default=4, help="multi-start: training seeds per start and step")
    p.add_argument("--lr", type=float, default=0.1, help="multi-start: Adam learning rate (log-gains)")
    p.add_argument("--val-every", type=int, default=5, help="multi-start: steps between validations")
    p.add_argument("--cma-seeds", type=int, default=4, help="CMA-ES: training seeds per candidate")
    p.add_argument("--cma-sigma", type=float, default=0.5, help="CMA-ES: initial step size (log-gain units)")
    p.add_argument("--cma-budget", type=float, default=None,
                   help="CMA-ES compute budget as a multiple of the multi-start run's (default 6; quick 5)")
    p.add_argument("--val-seeds", type=int, default=32)
    p.add_argument("--test-seeds", type=int, default=64)
    p.add_argument("--resume", action="store_true", help="keep the runs already in --out/tune_vs_cmaes.json")
    p.add_argument("--devices", type=int, default=None, help="CPU host devices (default: all cores)")
    p.add_argument("--x64", action="store_true")
    a = p.parse_args(argv)
    a.depth = a.depth or ("observer" if a.quick else "both")
    a.reps = a.reps if a.reps is not None else (1 if a.quick else 3)
    a.cma_budget = a.cma_budget if a.cma_budget is not None else (5.0 if a.quick else 6.0)
    for name in ("reps", "starts", "steps", "seeds", "val_every", "cma_seeds", "val_seeds", "test_seeds"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1; got {getattr(a, name)}")
    if not 0 < a.start_lo <= 1 <= a.start_hi:
        p.error(f"--start-lo/--start-hi must satisfy 0 < lo <= 1 <= hi; got {a.start_lo}, {a.start_hi}")
    for name in ("lr", "cma_sigma", "cma_budget"):
        if not getattr(a, name) > 0:
            p.error(f"--{name.replace('_', '-')} must be > 0; got {getattr(a, name)}")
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
    """In-process entry point (the tuning study): the comparison with the devices and
    precision JAX already has; writes to ``out_dir``, returns the result dict."""
    args = _parse(["--out", str(out_dir)] + (["--quick"] if quick else []) + list(argv))
    args.progress = bool(progress)
    return _run(args)


def _running_min(xs):
    out, m = [], float("inf")
    for x in xs:
        if x is not None and math.isfinite(x) and x < m:
            m = x
        out.append(m if math.isfinite(m) else None)
    return out


def _first_reach(times, losses, level):
    """First time at which the best-so-far loss is ≤ ``level`` (None: never)."""
    for t, v in zip(times, _running_min(losses)):
        if v is not None and v <= level:
            return t
    return None


def _ci95(np, x):
    x = np.asarray(x, np.float64)
    return float(1.96 * x.std(ddof=1) / math.sqrt(x.size))


def _multistart_run(T, np, sc, args, rep):
    """One multi-start run (tuner seed ``rep``): its curve against its own wall clock."""
    res = T.tune(sc, steps=args.steps, n_seeds=args.seeds, lr=args.lr, val_seeds=args.val_seeds,
                 test_seeds=args.test_seeds, val_every=args.val_every, seed=rep, starts=args.starts,
                 start_bounds=(args.start_lo, args.start_hi), loss="contour", progress=getattr(args, "progress", True))
    h = res.history
    a = np.asarray(res.after.contour_rms)
    return {"method": "multi-start gradient", "rep": rep, "seed": rep,
            "curve": {"time_s": [float(t) for t in h["val_wall_s"]], "val_loss": [float(v) for v in h["val_loss"]],
                      "step": list(h["val_step"])},
            "compute_s": float(h["val_wall_s"][-1]), "best_val": float(np.nanmin(h["val_loss"])),
            "test_before": float(np.mean(res.before.contour_rms)), "test_after": float(np.mean(a)),
            "test_after_ci95": _ci95(np, a),
            "tracking_after": float(np.mean(res.after.tracking_rms)),
            "gains_after": {k: np.asarray(v).tolist() for k, v in res.gains_after.items()},
            "starts": [{"best_val": s["best_val"], "eliminated_at": s["eliminated_at"]} for s in res.starts]}


def _cma_run(cma, jnp, np, T, ev, pop_loss, sc, names, args, rep, budget_s, flat, unflat):
    """One CMA-ES run with IPOP restarts until ``budget_s`` of compute is spent."""
    held = T.heldout_seeds(rep, args.val_seeds, args.test_seeds)
    (kv, uv), (kt, ut) = held["val"], held["test"]
    x0 = flat({n: jnp.log(T.get_path(sc, n)) for n in names})
    st = {"gen": 0, "paused": 0.0, "t0": None, "best": (float("inf"), x0.copy()), "restarts": 0, "popsize": [],
          "evals": 0}
    curve = {"time_s": [], "val_loss": [], "generation": [], "popsize": []}

    def compute_s():
        return time.perf_counter() - st["t0"] - st["paused"]

    def validate(x):
        t = time.perf_counter()
        v = float(ev(unflat(x), kv, uv)[0])
        st["paused"] += time.perf_counter() - t
        return v

    def objective(X):
        k, u = T.training_seeds(rep, st["gen"], args.cma_seeds)
        th = {n: jnp.stack([unflat(np.asarray(x))[n] for x in X]) for n in names}
        f = np.asarray(pop_loss(th, k, u), np.float64)
        st["gen"] += 1
        st["evals"] += len(X)
        return [float(v) if np.isfinite(v) else 1e6 for v in f]  # a diverged candidate is just bad

    def after_generation(es):
        xm = np.asarray(es.mean)
        t = compute_s()
        v = validate(xm)
        curve["time_s"].append(t)
        curve["val_loss"].append(v)
        curve["generation"].append(st["gen"])
        curve["popsize"].append(int(es.sp.popsize))
        if np.isfinite(v) and v < st["best"][0]:
            st["best"] = (v, xm.copy())

    v0 = validate(x0)
    st["paused"] = 0.0
    st["t0"] = time.perf_counter()
    curve["time_s"].append(0.0)
    curve["val_loss"].append(v0)
    curve["generation"].append(0)
    curve["popsize"].append(0)
    st["best"] = (v0, x0.copy())
    # IPOP-CMA-ES, the restart scheme of cma.fmin2(restarts=..., incpopsize=2): when a run meets
    # one of cma's own stopping rules, restart from x0 with twice the population. Written out
    # so that the compute budget is checked after every generation (fmin2 checks its
    # termination callback only every few iterations).
    popsize = 4 + int(3 * math.log(x0.size))
    stops = []
    bar = None
    if getattr(args, "progress", True):
        from tqdm.auto import tqdm

        bar = tqdm(total=round(budget_s), desc=f"CMA-ES rep {rep}", unit="s")
    while compute_s() < budget_s:
        es = cma.CMAEvolutionStrategy(list(x0), args.cma_sigma,
                                      {"popsize": popsize, "seed": 1000 * (rep + 1) + len(stops), "verbose": -9})
        while not es.stop() and compute_s() < budget_s:
            X = es.ask()
            es.tell(X, objective(X))
            after_generation(es)
            if bar is not None:
                bar.n = min(round(compute_s()), bar.total)
                bar.set_postfix(best_val=f"{st['best'][0]:.4g}", popsize=popsize)
                bar.refresh()
        if es.stop():
            stops.append({k: str(v) for k, v in dict(es.stop()).items()})
            popsize *= 2
    if bar is not None:
        bar.close()
    pops = sorted(set(p for p in curve["popsize"] if p))
    test = np.asarray(ev(unflat(st["best"][1]), kt, ut)[1].contour_rms)
    m_tr = np.asarray(ev(unflat(st["best"][1]), kt, ut)[1].tracking_rms)
    return {"method": "CMA-ES (IPOP)", "rep": rep, "seed": rep, "curve": curve, "compute_s": compute_s(),
            "budget_s": budget_s, "generations": st["gen"], "evaluations": st["evals"], "popsizes": pops,
            "restarts": max(0, len(pops) - 1), "best_val": st["best"][0], "test_after": float(np.mean(test)),
            "test_after_ci95": _ci95(np, test), "tracking_after": float(np.mean(m_tr)),
            "gains_after": {n: np.exp(np.asarray(unflat(st["best"][1])[n], np.float64)).tolist() for n in names},
            "stops": stops}


def _run(args) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from .. import _io
    from .. import sim as _sim
    from .. import tuning as T

    import cma

    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "tune_vs_cmaes.json")
    settings = {k: v for k, v in vars(args).items() if k not in ("out", "resume", "progress", "devices")}
    result = {"settings": settings, "devices": len(jax.devices()), "runs": {}, "load_start": os.getloadavg()[0]}
    if args.resume and os.path.exists(path):
        with open(path) as fh:
            old = json.load(fh)
        if old.get("settings") != settings:
            raise SystemExit(f"--resume: {path} was written with other settings; delete it to start over")
        result = old
    depths = ["observer", "fixed"] if args.depth == "both" else [args.depth]
    t_all = time.perf_counter()
    for depth in depths:
        sc = _sim.default_scenario(depth_mode=depth)
        names = T.default_gains(sc)
        shapes = {n: np.shape(T.get_path(sc, n)) for n in names}
        sizes = {n: int(np.prod(s)) for n, s in shapes.items()}
        dtype = sc.fixed_depth.dtype

        def unflat(x, shapes=shapes, sizes=sizes, names=names):
            out, i = {}, 0
            for n in names:
                out[n] = jnp.asarray(np.reshape(x[i:i + sizes[n]], shapes[n]), dtype)
                i += sizes[n]
            return out

        def flat(theta, names=names):
            return np.concatenate([np.ravel(np.asarray(theta[n], np.float64)) for n in names])

        runs = result["runs"].setdefault(depth, {"multistart": [], "cma": [], "compile_s": {}})
        if len(runs["multistart"]) >= args.reps and len(runs["cma"]) >= args.reps:  # --resume of a finished part
            runs["summary"] = _summary(runs, depth, np)
            continue
        print(f"[tune_vs_cmaes] {depth}: {len(names)} gain names, {sum(sizes.values())} log-gains, "
              f"{len(jax.devices())} devices, {jnp.dtype(dtype).name}", file=sys.stderr)
        # Compile both methods' programs before any clock starts.
        t = time.perf_counter()
        T.tune(sc, steps=1, n_seeds=args.seeds, val_seeds=args.val_seeds, test_seeds=args.test_seeds, val_every=1,
               starts=args.starts, start_bounds=(args.start_lo, args.start_hi), loss="contour", progress=False)
        runs["compile_s"]["multistart"] = time.perf_counter() - t
        _, ev = T.cached_objective(sc, names, loss="contour")
        pop_loss = jax.jit(jax.vmap(lambda th, k, u: ev(th, k, u)[0], in_axes=(0, None, None)))
        theta0 = {n: jnp.log(T.get_path(sc, n)) for n in names}
        k, u = T.training_seeds(0, 0, args.cma_seeds)
        t = time.perf_counter()
        popsize0 = 4 + int(3 * math.log(sum(sizes.values())))
        for lam in (popsize0 * 2 ** i for i in range(4)):  # the IPOP populations of the first restarts
            jax.block_until_ready(pop_loss({n: jnp.broadcast_to(theta0[n], (lam,) + shapes[n]) for n in names}, k, u))
        held = T.heldout_seeds(0, args.val_seeds, args.test_seeds)
        jax.block_until_ready(ev(theta0, *held["val"])[0])
        jax.block_until_ready(ev(theta0, *held["test"])[0])
        runs["compile_s"]["cma"] = time.perf_counter() - t
        for rep in range(args.reps):
            if rep >= len(runs["multistart"]):
                r = _multistart_run(T, np, sc, args, rep)
                runs["multistart"].append(r)
                print(f"[multi-start] {depth} rep {rep}: {r['compute_s']:.0f} s, best val {r['best_val']:.4f}, "
                      f"test {r['test_before']:.4f} -> {r['test_after']:.4f} px", file=sys.stderr)
                _io.write_json(path, result)
            if rep >= len(runs["cma"]):
                budget = args.cma_budget * runs["multistart"][rep]["compute_s"]
                c = _cma_run(cma, jnp, np, T, ev, pop_loss, sc, names, args, rep, budget, flat, unflat)
                runs["cma"].append(c)
                print(f"[cma-es] {depth} rep {rep}: {c['compute_s']:.0f} s, {c['generations']} generations, "
                      f"populations {c['popsizes']}, best val {c['best_val']:.4f}, test {c['test_after']:.4f} px",
                      file=sys.stderr)
                _io.write_json(path, result)
        runs["summary"] = _summary(runs, depth, np)
    result["wall_s"] = time.perf_counter() - t_all
    result["load_end"] = os.getloadavg()[0]
    _io.write_json(path, result)
    md = _markdown(result)
    with _io.atomic_path(os.path.join(args.out, "tune_vs_cmaes.md"), ".md") as tmp:
        with open(tmp, "w") as fh:
            fh.write(md)
    fig = os.path.join(args.out, "tune_vs_cmaes.png")
    _figure(result, fig, np)
    result["figures"] = [fig]
    result["markdown"] = md
    return result


def _summary(runs, depth, np) -> dict:
    """Target level, who reached it (test of the returned gains ≤ level), and the
    compute-time ratio CMA-ES / multi-start to reach it (validation curves)."""
    ms, cm = runs["multistart"], runs["cma"]
    # fixed depth has no level from earlier work: within 2 % of the best test loss any run reached
    level = TARGET_PX.get(depth, LEVEL_MARGIN * min(r["test_after"] for r in ms + cm))
    rows = []
    for m, c in zip(ms, cm):
        tm = _first_reach(m["curve"]["time_s"], m["curve"]["val_loss"], level)
        tc = _first_reach(c["curve"]["time_s"], c["curve"]["val_loss"], level)
        rows.append({"rep": m["rep"], "multistart_time_s": tm, "cma_time_s": tc,
                     "multistart_test": m["test_after"], "cma_test": c["test_after"],
                     "multistart_reached": bool(m["test_after"] <= level), "cma_reached": bool(c["test_after"] <= level),
                     "cma_budget_s": c["budget_s"],
                     # CMA-ES never got there: the ratio is at least its budget over the multi-start time
                     "time_ratio": (tc / tm) if (tm and tc) else None,
                     "time_ratio_at_least": (c["budget_s"] / tm) if (tm and not tc) else None})
    return {"level_px": level, "level_source": "issue 14: the CMA-ES basin, 0.1430 px" if depth in TARGET_PX
            else f"within {100 * (LEVEL_MARGIN - 1):.0f} % of the best test loss of any run", "rows": rows,
            "multistart_reached": sum(r["multistart_reached"] for r in rows),
            "cma_reached": sum(r["cma_reached"] for r in rows), "reps": len(rows)}


def _fmt(x, spec=".4f"):
    return "—" if x is None else format(x, spec)


def _markdown(r) -> str:
    s = r["settings"]
    lines = [
        "# Multi-start gradient tuner vs CMA-ES at equal compute",
        "",
        f"Loss: mean lap-2 RMS contour error (px) over training seeds; start: the hand gains. Multi-start: "
        f"{s['starts']} starts in [{s['start_lo']:g}, {s['start_hi']:g}] × hand gains (Sobol, log-uniform), "
        f"{s['steps']} Adam steps (lr {s['lr']:g}) × {s['seeds']} seeds per start, successive halving. CMA-ES: "
        f"`cma`, σ0 {s['cma_sigma']:g}, IPOP restarts, {s['cma_seeds']} seeds per candidate, budget "
        f"{s['cma_budget']:g}× the multi-start run's compute time. {s['val_seeds']} validation seeds (curves, "
        f"selection), {s['test_seeds']} test seeds (the numbers below); repetition r = tuner seed r for both. "
        f"{r['devices']} host devices.",
    ]
    for depth, runs in r["runs"].items():
        if "summary" not in runs:
            continue
        sm = runs["summary"]
        lines += ["", f"## {'default scenario (SMC-tanh + observer)' if depth == 'observer' else 'fixed depth'}", "",
                  f"Level: {sm['level_px']:.4f} px ({sm['level_source']}). Compile (before the clocks): multi-start "
                  f"{runs['compile_s']['multistart']:.0f} s, CMA-ES {runs['compile_s']['cma']:.0f} s.", "",
                  "| rep | method | compute (s) | best val (px) | test (px, returned gains) | tracking (px) | "
                  "time to level (s) | notes |", "|---|---|---|---|---|---|---|---|"]
        for m, c, row in zip(runs["multistart"], runs["cma"], sm["rows"]):
            lines.append(f"| {m['rep']} | multi-start | {m['compute_s']:.0f} | {_fmt(m['best_val'])} | "
                         f"{_fmt(m['test_after'])} ± {_fmt(m['test_after_ci95'])} | {_fmt(m['tracking_after'], '.3f')} | "
                         f"{_fmt(row['multistart_time_s'], '.0f')} | start {m['test_before']:.4f} px |")
            lines.append(f"| {c['rep']} | CMA-ES | {c['compute_s']:.0f} | {_fmt(c['best_val'])} | "
                         f"{_fmt(c['test_after'])} ± {_fmt(c['test_after_ci95'])} | {_fmt(c['tracking_after'], '.3f')} | "
                         f"{_fmt(row['cma_time_s'], '.0f')} | {c['generations']} generations, populations "
                         f"{c['popsizes']} |")
        ratios = [f"{x['time_ratio']:.1f}×" if x["time_ratio"] else
                  (f"> {x['time_ratio_at_least']:.1f}× (CMA-ES did not get there)" if x["time_ratio_at_least"]
                   else "—") for x in sm["rows"]]
        lines += ["", f"Reached the level (test): multi-start **{sm['multistart_reached']} of {sm['reps']}**, CMA-ES "
                      f"{sm['cma_reached']} of {sm['reps']}. Compute-time ratio CMA-ES / multi-start to the level "
                      f"(validation curves), per repetition: {', '.join(ratios)}."]
    return "\n".join(lines) + "\n"


def _figure(r, path, np):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker as mticker

    from .. import _io

    depths = [d for d in r["runs"] if "summary" in r["runs"][d]]
    fig, axes = plt.subplots(1, len(depths), figsize=(6.4 * len(depths), 5.0), squeeze=False)
    for ax, depth in zip(axes[0], depths):
        runs = r["runs"][depth]
        allv = []
        for key, col, lbl in (("multistart", "#1b9e77", "multi-start gradient"), ("cma", "#d95f02", "CMA-ES (IPOP)")):
            for run in runs[key]:
                t = np.asarray(run["curve"]["time_s"], float)
                v = np.asarray([np.nan if x is None else x for x in _running_min(run["curve"]["val_loss"])], float)
                t = np.maximum(t, 1.0)  # the start (t = 0) drawn at 1 s on the log axis
                ax.step(t, v, where="post", color=col, lw=1.8, alpha=0.85,
                        label=f"{lbl} ({len(runs[key])} repetitions)" if run["rep"] == 0 else None)
                ax.plot(t[-1], v[-1], "o", color=col, ms=4)
                allv += [x for x in v if np.isfinite(x)]
        lvl = runs["summary"]["level_px"]
        ax.axhline(lvl, color="0.3", ls="--", lw=1, label=f"level {lvl:.3f} px ({runs['summary']['level_source']})")
        ax.set_xscale("log")
        ax.set_yscale("log")
        lo, hi = 0.9 * min(allv + [lvl]), 1.1 * max(allv)
        ax.set_ylim(lo, hi)
        ticks = [x for x in (0.1, 0.12, 0.14, 0.16, 0.2, 0.25, 0.3, 0.4, 0.5, 0.7, 1, 2, 5) if lo <= x <= hi]
        ax.yaxis.set_major_locator(mticker.FixedLocator(ticks))
        ax.yaxis.set_major_formatter(mticker.FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(mticker.NullFormatter())
        ax.set_xlabel("compute time (s, wall, compilation excluded; log)")
        ax.set_ylabel(f"best held-out lap-2 RMS contour error so far (px, {r['settings']['val_seeds']} val. seeds)")
        ax.set_title("default scenario (SMC-tanh + observer)" if depth == "observer" else "fixed depth (SMC-tanh)",
                     fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8, loc="upper right")
    fig.suptitle("Multi-start gradient tuner vs CMA-ES on the same loss, the same machine, equal compute", fontsize=11)
    fig.tight_layout()
    _io.savefig(fig, path)
    plt.close(fig)
