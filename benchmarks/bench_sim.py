"""Benchmark of the closed loop (ibvs_jax.sim / ibvs_jax.batch; issue 4, item 7).

Measures, on the default scenario (2 laps, ~35 s, Tv = 20 ms, Tj = 1 ms):

* forward throughput, in seed·joint-steps/s (seeds × n_steps ×
  joint_steps_per_visual / wall time), of the jitted, seed-vmapped
  ``simulate`` + ``evaluate`` (``batch._batched``) for B seeds, in float32 and
  float64, on one XLA device and with the seed axis sharded over N host devices
  (``--xla_force_host_platform_device_count=N``, a 1-D ``"seed"`` mesh as in
  ``batch.monte_carlo``);
* the gradient ``jax.value_and_grad`` of the training loss (``batch._loss``,
  the jitted internals of ``batch.loss``) over B seeds and the full horizon:
  compile time, run time, gradient/forward ratio, peak RSS, with and without
  ``jax.checkpoint`` on the inner (joint-rate) scan, and the sharded variant
  ``batch.sharded_value_and_grad`` on N devices.

Every program is jitted with ``ibvs_jax.jit`` (``ij.jit``: ``jax.jit`` with the XLA options of the
library's own programs — on the CPU LLVM -O1 and XLA:CPU's fusion emitters off up to 2048 seeds per
device; on other backends exactly ``jax.jit``), i.e. what ``monte_carlo`` runs and what the README
tells users to wrap their own transformations in; ``--plain-jit`` uses ``jax.jit`` with XLA's
defaults instead (what this script measured until the twelfth pass of issue 12). Compile time is
timed on its own (``jit(f).lower(*args).compile()``, as in MJX); the run time is the minimum over
``timeit.repeat`` calls with ``block_until_ready`` after one warm-up call (diffrax); a gradient and
its forward are timed in interleaved rounds (one call of each per round, the minimum of each and every
round's ratio; ``--sequential``: the forward's calls, then the gradient's, as before the twenty-first
pass of issue 12, which let the load of a shared machine move the ratio). Each configuration
runs in a fresh subprocess of this script (the dtype, the host-device count
and the checkpoint switch are fixed when JAX starts), which also makes its
peak RSS (``getrusage(RUSAGE_SELF).ru_maxrss``) its own; RSS includes the
compiler's memory. The targets of the issue are printed next to the numbers;
they are not assertions.

Usage::

    python benchmarks/bench_sim.py --quick          # float32, B ≤ 256, gradient at B = 32 (~3–4 min on 2 cores)
    python benchmarks/bench_sim.py                  # full: f32+f64, B up to 1024, gradient at B = 256
    python benchmarks/bench_sim.py --devices 2 --dtype f32 --out results/bench_sim.json

Writes a JSON file (``--out``) and prints ready-to-paste markdown tables.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
import timeit
from pathlib import Path

DEFAULT_OUT = Path(__file__).resolve().parent.parent / "results" / "bench_sim.json"
_RESULT = "@@RESULT "

#: Targets of issue 12 (printed, not asserted).
TARGET_FWD_RATE = 60e6  # seed·joint-steps/s, float32, B = 256, all cores
TARGET_GRAD_RATIO = 3.0  # gradient time / forward time, B = 256, full horizon
TARGET_GRAD_RSS_MB = 600.0
TARGET_COMPILE_FWD_S = 3.0
TARGET_COMPILE_GRAD_S = 8.0

#: Gradient configurations: value_and_grad on 1 device / sharded_value_and_grad on
#: --devices, each with and without jax.checkpoint on the inner scan.
GRAD_VARIANTS = ("single", "single-nockpt", "sharded", "sharded-nockpt")


# --------------------------------------------------------------------------- worker (one configuration)


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KB on Linux


def _set_inner_checkpoint(sim, on: bool) -> str:
    """Rematerialisation on (the library default: ``jax.checkpoint`` on each
    visual step) or off (store every residual). Read at trace time."""
    sim.CHECKPOINT_OUTER = bool(on)
    sim.CHECKPOINT_INNER = False
    return "sim.CHECKPOINT_OUTER" if on else "off"


def _log(msg: str) -> None:
    print(f"[worker {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _time(fn, repeats: int) -> float:
    import jax

    return min(timeit.repeat(lambda: jax.block_until_ready(fn()), number=1, repeat=repeats))


def _time_pair(fwd, grad, rounds: int) -> tuple[float, float, list[float]]:
    """Both programs timed in the same rounds, one call of each per round (forward first): the
    minimum of each over the rounds and each round's gradient/forward ratio. Timed this way a
    drift of a shared machine's load hits both alike; timed one after the other, the forward's
    minimum over more calls in one stretch and the gradient's over fewer in another set the ratio."""
    import jax

    tf, tg = [], []
    for _ in range(rounds):
        for fn, ts in ((fwd, tf), (grad, tg)):
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            ts.append(time.perf_counter() - t0)
    return min(tf), min(tg), [g / f for f, g in zip(tf, tg)]


def _compile(jitted, *args):
    """(executable, compile seconds, XLA buffer sizes in MB of its per-device program)."""
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    dt = time.perf_counter() - t0
    mem = {}
    try:
        m = compiled.memory_analysis()
        mem = {k: getattr(m, f"{k}_size_in_bytes") / 2**20 for k in ("temp", "argument", "output")}
    except Exception:  # not every backend reports it
        pass
    return compiled, dt, mem


def _worker(cfg: dict) -> dict:
    import jax

    if cfg["dtype"] == "f64":
        jax.config.update("jax_enable_x64", True)  # before any array is created
    import jax.numpy as jnp
    from jax.sharding import NamedSharding, PartitionSpec as P

    import ibvs_jax as ij
    from ibvs_jax import batch, sim

    ckpt_how = _set_inner_checkpoint(sim, cfg.get("checkpoint", True))
    # The seeds are argument 1 of every program below (they decide XLA:CPU's fusion emitters).
    jit = jax.jit if cfg.get("plain_jit") else functools.partial(ij.jit, seeds_arg=1)
    t0 = time.perf_counter()
    sc = ij.default_scenario()
    setup_s = time.perf_counter() - t0
    devs = jax.devices()
    res = dict(
        cfg=cfg, backend=jax.default_backend(), n_devices=len(devs), device_kind=devs[0].device_kind,
        dtype=str(sc.fixed_depth.dtype), n_steps=sc.n_steps, joint_steps_per_visual=sc.joint_steps_per_visual,
        checkpoint_switch=ckpt_how, setup_s=setup_s, rss_setup_mb=_rss_mb(),
    )
    joint_steps = sc.n_steps * sc.joint_steps_per_visual
    mesh = batch.seed_mesh()
    seed_sh, repl = NamedSharding(mesh, P("seed")), NamedSharding(mesh, P())
    n_dev = len(devs)

    if cfg["kind"] == "fwd":
        sc_r = jax.device_put(sc, repl)
        f = jit(jax.vmap(batch.rollout_metrics, in_axes=(None, 0)))
        rows = []
        for B in cfg["batches"]:
            if B % n_dev:
                rows.append(dict(B=B, skipped=f"B not a multiple of {n_dev} devices"))
                continue
            keys = jax.device_put(batch.seed_keys(0, B), seed_sh)
            compiled, compile_s, mem = _compile(f, sc_r, keys)
            rss_compile = _rss_mb()
            m = jax.block_until_ready(compiled(sc_r, keys))  # warm-up
            run_s = _time(lambda: compiled(sc_r, keys), cfg["repeats"])
            rows.append(dict(
                B=B, compile_s=compile_s, run_s=run_s, rate=B * joint_steps / run_s,
                all_finite=bool(jnp.all(m.all_finite)), contour_rms_mean=float(jnp.mean(m.contour_rms)),
                rss_compile_mb=rss_compile, rss_mb=_rss_mb(), xla_mb=mem,
            ))
        res["rows"] = rows
    else:
        B = cfg["B"]
        keys1 = batch.seed_keys(0, B)
        if cfg["sharded"]:
            keys = jax.device_put(keys1, seed_sh)
            sc_r = jax.device_put(sc, repl)
            fwd = jit(batch._loss)
            fwd_c, fwd_compile, fwd_mem = _compile(fwd, sc_r, keys)
            # The program and argument layout of batch.sharded_value_and_grad, so
            # that its own call below hits this compiled executable.
            _, grad_compile, grad_mem = _compile(batch._vg_partial_sums(mesh), sc_r, keys)
            call_fwd = lambda: fwd_c(sc_r, keys)  # noqa: E731
            call_grad = lambda: batch.sharded_value_and_grad(sc, keys1)  # noqa: E731
        else:
            keys, sc_r = keys1, sc
            fwd_c, fwd_compile, fwd_mem = _compile(jit(batch._loss), sc, keys)
            vg_c, grad_compile, grad_mem = _compile(jit(jax.value_and_grad(batch._loss)), sc, keys)
            call_fwd = lambda: fwd_c(sc, keys)  # noqa: E731
            call_grad = lambda: vg_c(sc, keys)  # noqa: E731
        rss_compile = _rss_mb()
        _log(f"compiled (fwd {fwd_compile:.1f} s, grad {grad_compile:.1f} s); running forward")
        loss0 = float(jax.block_until_ready(call_fwd()))
        val, g = jax.block_until_ready(call_grad())  # warm-up of both
        if cfg.get("sequential"):  # the forward's repeats, then the gradient's (this script until the 21st pass)
            fwd_s = _time(call_fwd, cfg["repeats"])
            _log("running gradient")
            grad_s = _time(call_grad, cfg["grad_repeats"])
            per_round = []
        else:
            _log(f"running forward and gradient, {cfg['grad_repeats']} interleaved rounds")
            fwd_s, grad_s, per_round = _time_pair(call_fwd, call_grad, cfg["grad_repeats"])
        _log("done")
        leaves = jax.tree_util.tree_leaves(g)
        res.update(
            B=B, fwd_compile_s=fwd_compile, grad_compile_s=grad_compile, fwd_s=fwd_s, grad_s=grad_s,
            ratio=grad_s / fwd_s, ratio_rounds=per_round, loss=loss0, loss_vg=float(val), fwd_xla_mb=fwd_mem, grad_xla_mb=grad_mem,
            rss_compile_mb=rss_compile,
            grad_finite=bool(all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)),
            grad_smc_k=float(g.smc.k),  # a spot check that both variants agree
        )
    res["rss_mb"] = _rss_mb()
    return res


# --------------------------------------------------------------------------- orchestration


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _default_devices() -> int:
    """All cores (as forced host devices) where JAX's default backend is the CPU; otherwise the
    accelerator's own device count, since forcing host devices changes nothing there and the
    multi-device rows would repeat the one-device ones. Asked of a subprocess: this driver does not
    start JAX (its workers set the device flags before JAX starts)."""
    probe = "import jax; print(jax.default_backend(), jax.device_count())"
    try:
        out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300).stdout.split()
        backend, count = out[-2], int(out[-1])
    except (subprocess.TimeoutExpired, ValueError, IndexError):
        backend, count = "cpu", 0
    return (os.cpu_count() or 1) if backend == "cpu" else max(count, 1)


def _env(n_dev: int) -> dict:
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith("--xla_force_host_platform_device_count")]
    env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={n_dev}"])
    env.pop("JAX_ENABLE_X64", None)  # the worker sets the dtype itself
    return env


def _run(cfg: dict, n_dev: int, timeout: float) -> dict:
    desc = " ".join(f"{k}={v}" for k, v in cfg.items())
    print(f"[bench_sim] devices={n_dev} {desc} ...", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    try:
        p = subprocess.run(
            [sys.executable, os.path.abspath(__file__), "--worker", json.dumps(cfg)],
            env=_env(n_dev), capture_output=True, text=True, timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        return dict(cfg=cfg, error=f"timed out after {timeout:.0f} s")
    wall = time.perf_counter() - t0
    for line in p.stdout.splitlines():
        if line.startswith(_RESULT):
            res = json.loads(line[len(_RESULT):])
            res["wall_s"] = wall
            print(f"[bench_sim]   done in {wall:.0f} s (peak RSS {res['rss_mb']:.0f} MB)", file=sys.stderr, flush=True)
            return res
    err = [ln for ln in (p.stderr or "").strip().splitlines() if not ln.startswith("    @")]  # drop C++ frames
    if any("rendezvous" in ln for ln in err):
        why = "XLA collective rendezvous timeout (a device thread never reached the all-reduce)"
    elif p.returncode < 0:
        why = f"signal {-p.returncode} (killed; out of memory?)"
    else:
        why = f"exit {p.returncode}"
    tail = err[-8:]
    print(f"[bench_sim]   FAILED: {why}\n" + "\n".join(tail), file=sys.stderr, flush=True)
    return dict(cfg=cfg, error=why, stderr_tail=tail)


def _temp(mem: dict) -> str:
    return f"{mem['temp']:.0f}" if "temp" in mem else "–"


def _mark(ok: bool) -> str:
    return "✓" if ok else "✗"


def _fmt_fwd(results: list[dict]) -> list[str]:
    lines = [
        "| dtype | devices | B | compile s | run s | M seed·joint-steps/s | peak RSS MB | XLA temp MB | target |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        if "error" in r:
            c = r["cfg"]
            lines.append(f"| {c['dtype']} | {c.get('devices', '?')} | – | – | – | failed: {r['error']} "
                         "| – | – | |")
            continue
        for row in r["rows"]:
            if "skipped" in row:
                continue
            tgt = [f"compile ≤ {TARGET_COMPILE_FWD_S:g} s {_mark(row['compile_s'] <= TARGET_COMPILE_FWD_S)}"]
            if r["cfg"]["dtype"] == "f32" and row["B"] == 256 and r["n_devices"] > 1:
                tgt.insert(0, f"≥ {TARGET_FWD_RATE / 1e6:g} M {_mark(row['rate'] >= TARGET_FWD_RATE)}")
            lines.append(
                f"| {r['dtype']} | {r['n_devices']} | {row['B']} | {row['compile_s']:.2f} | {row['run_s']:.4f} "
                f"| {row['rate'] / 1e6:.2f} | {row['rss_mb']:.0f} | {_temp(row['xla_mb'])} | {'; '.join(tgt)} |"
            )
    return lines


def _rounds(ratios) -> str:
    """`` (rounds: median M, lo–hi)`` of the per-round ratios, or nothing (sequential timing)."""
    if not ratios or len(ratios) < 2:
        return ""
    return f" (rounds: median {statistics.median(ratios):.2f}, {min(ratios):.2f}–{max(ratios):.2f})"


def _fmt_grad(results: list[dict]) -> list[str]:
    lines = [
        "| dtype | devices | variant | inner checkpoint | B | compile fwd / grad s | fwd s | grad s | grad/fwd "
        "| RSS MB setup / compiled / peak | XLA temp MB (grad) | targets |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        c = r["cfg"]
        variant = "sharded_value_and_grad" if c["sharded"] else "value_and_grad"
        if "error" in r:
            lines.append(f"| {c['dtype']} | {c.get('devices', '?')} | {variant} | {c['checkpoint']} | {c['B']} "
                         f"| – | – | – | – | – | – | failed: {r['error']} |")
            continue
        tgt = [
            f"≤ {TARGET_GRAD_RATIO:g}× {_mark(r['ratio'] <= TARGET_GRAD_RATIO)}",
            f"≤ {TARGET_GRAD_RSS_MB:g} MB {_mark(r['rss_mb'] <= TARGET_GRAD_RSS_MB)}",
            f"compile ≤ {TARGET_COMPILE_GRAD_S:g} s {_mark(r['grad_compile_s'] <= TARGET_COMPILE_GRAD_S)}",
        ]
        ck = "on" if c["checkpoint"] else "off"
        lines.append(
            f"| {r['dtype']} | {r['n_devices']} | {variant} | {ck} | {r['B']} "
            f"| {r['fwd_compile_s']:.1f} / {r['grad_compile_s']:.1f} | {r['fwd_s']:.3f} | {r['grad_s']:.3f} "
            f"| {r['ratio']:.2f}{_rounds(r.get('ratio_rounds'))} | {r['rss_setup_mb']:.0f} / {r['rss_compile_mb']:.0f} / {r['rss_mb']:.0f} "
            f"| {_temp(r['grad_xla_mb'])} | {'; '.join(tgt)} |"
        )
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="float32 only, B ∈ {1, 16, 256}, 2 repeats, gradient at B = 32 (single, sharded)")
    ap.add_argument("--devices", type=int, default=None,
                    help="devices for the multi-device runs (default: all cores as host devices on a CPU "
                         "backend; on an accelerator, its devices)")
    ap.add_argument("--dtype", choices=("f32", "f64", "both"), default=None,
                    help="forward dtypes (default: both; --quick: f32)")
    ap.add_argument("--grad-dtype", choices=("f32", "f64", "both"), default="f32", help="gradient dtypes")
    ap.add_argument("--batches", type=int, nargs="+", default=None, help="forward batch sizes B")
    ap.add_argument("--grad-seeds", type=int, default=None, help="gradient batch (default 256; --quick: 32)")
    ap.add_argument("--repeats", type=int, default=None, help="timing repeats (default 5; --quick: 2)")
    ap.add_argument("--grad-variants", nargs="+", choices=GRAD_VARIANTS, default=None,
                    help="gradient configurations (default: all; --quick: single sharded)")
    ap.add_argument("--only", choices=("fwd", "grad"), default=None, help="run only one part")
    ap.add_argument("--timeout", type=float, default=1800.0, help="per-configuration timeout, s")
    ap.add_argument("--grad-rounds", type=int, default=None,
                    help="rounds of one forward and one gradient call, interleaved (default 5; --quick: 2)")
    ap.add_argument("--sequential", action="store_true",
                    help="time the gradient's forward --repeats calls first, then 3 gradient calls (before the "
                         "twenty-first pass of issue 12) instead of interleaved rounds")
    ap.add_argument("--plain-jit", action="store_true",
                    help="jax.jit with XLA's default options instead of ibvs_jax.jit (the library's)")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="JSON output file")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()

    if args.worker is not None:
        print(_RESULT + json.dumps(_worker(json.loads(args.worker))), flush=True)
        return

    if args.devices is None:
        args.devices = _default_devices()
    if args.devices < 1:
        ap.error(f"--devices must be >= 1; got {args.devices}")
    dtypes = {"f32": ["f32"], "f64": ["f64"], "both": ["f32", "f64"]}[args.dtype or ("f32" if args.quick else "both")]
    gdtypes = {"f32": ["f32"], "f64": ["f64"], "both": ["f32", "f64"]}[args.grad_dtype]
    batches = args.batches or ([1, 16, 256] if args.quick else [1, 16, 256, 1024])
    gB = args.grad_seeds or (32 if args.quick else 256)
    reps = args.repeats or (2 if args.quick else 5)
    grad_reps = 3 if args.sequential else args.grad_rounds or (2 if args.quick else 5)
    if grad_reps < 1:
        ap.error(f"--grad-rounds must be >= 1; got {grad_reps}")
    dev_counts = sorted({1, args.devices})
    variants = args.grad_variants or (["single", "sharded"] if args.quick else list(GRAD_VARIANTS))

    from importlib.metadata import version

    machine = dict(
        cpu=_cpu_model(), cores=os.cpu_count(), affinity=len(os.sched_getaffinity(0)), python=platform.python_version(),
        jax=version("jax"), jaxlib=version("jaxlib"), loadavg_start=os.getloadavg(),
        date=time.strftime("%Y-%m-%d %H:%M:%S"),
    )
    t_start = time.perf_counter()
    fwd, grad = [], []
    if args.only in (None, "fwd"):
        for dt in dtypes:
            for nd in dev_counts:
                bs = [b for b in batches if nd == 1 or b % nd == 0]
                if bs:
                    r = _run(dict(kind="fwd", dtype=dt, devices=nd, batches=bs, repeats=reps,
                                 plain_jit=args.plain_jit), nd, args.timeout)
                    fwd.append(r)
    if args.only in (None, "grad"):
        for dt in gdtypes:
            for name in variants:
                sharded, ck = name.startswith("sharded"), not name.endswith("nockpt")
                nd = args.devices if sharded else 1
                if sharded and (args.devices == 1 or gB % args.devices):
                    print(f"[bench_sim] skipping {name}: needs --devices > 1 dividing {gB}", file=sys.stderr)
                    continue
                cfg = dict(kind="grad", dtype=dt, devices=nd, B=gB, sharded=sharded, checkpoint=ck,
                           repeats=reps, grad_repeats=grad_reps, plain_jit=args.plain_jit,
                           sequential=args.sequential)
                grad.append(_run(cfg, nd, args.timeout))
    machine["loadavg_end"] = os.getloadavg()
    ok = [r for r in fwd + grad if "error" not in r]
    if ok:
        machine.update(backend=ok[0]["backend"], device_kind=ok[0]["device_kind"], n_steps=ok[0]["n_steps"],
                       joint_steps_per_visual=ok[0]["joint_steps_per_visual"],
                       rss_setup_mb=min(r["rss_setup_mb"] for r in ok),
                       checkpoint_switch=next((r["checkpoint_switch"] for r in grad if "checkpoint_switch" in r
                                               and not r["cfg"]["checkpoint"]), None))

    lines = [
        f"**Machine:** {machine['cpu']}, {machine['cores']} cores (affinity {machine['affinity']}); "
        f"Python {machine['python']}, jax {machine['jax']} / jaxlib {machine['jaxlib']}; backend "
        f"{machine.get('backend', '?')} ({machine.get('device_kind', '?')}); host devices 1 and {args.devices}; "
        f"load average {machine['loadavg_start'][0]:.1f} at start, {machine['loadavg_end'][0]:.1f} at end; "
        f"{machine['date']}.",
        "",
        f"Default scenario: {machine.get('n_steps', '?')} visual steps × {machine.get('joint_steps_per_visual', '?')} "
        f"joint steps (2 laps); a worker's RSS after importing JAX and building it (setup): "
        f"{machine.get('rss_setup_mb', float('nan')):.0f} MB. Run time = min of {reps} calls after a warm-up; "
        f"programs jitted with {'`jax.jit` (XLA defaults)' if args.plain_jit else '`ij.jit` (the library options)'}; "
        "compile = `lower().compile()`; "
        "peak RSS = the configuration's own process (includes JAX start-up, building the scenario and "
        "compilation); XLA temp = the executable's scratch buffers (`memory_analysis()`, per device).",
        "",
    ]
    if fwd:
        lines += ["**Forward** (jit ∘ vmap of simulate + evaluate over seeds):", ""] + _fmt_fwd(fwd) + [""]
    if grad:
        how = (f"the loss alone over {reps} calls, then the gradient over {grad_reps}" if args.sequential else
               f"{grad_reps} rounds of one call of the loss alone and one of the gradient, interleaved; the minimum "
               f"of each, and the rounds' own ratios")
        lines += [f"**Gradient** (`value_and_grad` of the loss, B = {gB}, full horizon; fwd = the loss alone, same "
                  f"devices; timed: {how}):", ""] + _fmt_grad(grad) + [""]
    lines.append(f"Total wall time {time.perf_counter() - t_start:.0f} s.")
    print("\n".join(lines))

    run_args = vars(args) | dict(dtypes=dtypes, grad_dtypes=gdtypes, batches=batches, grad_variants=variants,
                                 grad_seeds=gB, repeats=reps, grad_repeats=grad_reps)
    out = dict(machine=machine, args=run_args,
               targets=dict(fwd_rate=TARGET_FWD_RATE, grad_ratio=TARGET_GRAD_RATIO, grad_rss_mb=TARGET_GRAD_RSS_MB,
                            compile_fwd_s=TARGET_COMPILE_FWD_S, compile_grad_s=TARGET_COMPILE_GRAD_S),
               forward=fwd, gradient=grad, markdown="\n".join(lines))
    from ibvs_jax._io import write_json  # atomic; the workers are separate processes

    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    write_json(args.out, out)
    print(f"\nwrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
