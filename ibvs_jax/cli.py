"""``ibvs-jax`` command line: simulate, montecarlo, tune, reproduce.

Errors never print a traceback (``IBVS_JAX_DEBUG=1`` re-raises them):

* bad arguments or input files (argparse errors, ``ValueError``/``TypeError``
  from the library's checks, unreadable ``--image``, unwritable ``--out``, an
  ``--out`` holding another run; processes that cannot meet within
  ``--init-timeout``, ``cluster.ClusterError``): one line ``ibvs-jax: error: ...``
  on stderr, exit status 2;
* ``--check`` and a non-finite signal or metric (``checks.NonFiniteError``):
  one line naming the signal and its time, exit status 3;
* Ctrl-C (SIGINT): one line, exit status 130; finished Monte Carlo chunks and
  the tuning checkpoint are on disk (``--resume`` continues);
* anything else: one line ``ibvs-jax: internal error: ...``, exit status 1.

By default every CPU core becomes an XLA host device so the seed axis is
split over all cores (``--devices`` overrides); this must happen before JAX
initialises its backend, hence the late imports.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

# Shared with the studies (ibvs_jax.reproduce), which must not import the command line.
from .runtime import enable_compile_cache as _enable_compile_cache
from .runtime import setup_devices as _setup_devices


def _one_line(msg: str) -> str:
    return " ".join(str(msg).split())


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints usage otherwise)
        sys.stderr.write(f"ibvs-jax: error: {_one_line(message)}\n")
        sys.exit(2)


class UsageError(Exception):
    """Bad input detected after parsing; reported in one line, exit 2."""


def _positive_float(name):
    def conv(s):
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number; got {s!r}") from None
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"{name} must be a finite number > 0; got {s!r}")
        return v

    return conv


def _nonneg_float(name):
    def conv(s):
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number; got {s!r}") from None
        if not (math.isfinite(v) and v >= 0):
            raise argparse.ArgumentTypeError(f"{name} must be a finite number >= 0; got {s!r}")
        return v

    return conv


def _int_at_least(name, lo, hi=None):
    def conv(s):
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer; got {s!r}") from None
        if v < lo or (hi is not None and v > hi):
            rng = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
            raise argparse.ArgumentTypeError(f"{name} must be an integer {rng}; got {s!r}")
        return v

    return conv


def _chunk_arg(s):
    if s == "auto":
        return s
    try:
        v = int(s)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"--chunk must be an integer >= 1 or 'auto'; got {s!r}")
    return v


def _address(s):
    # (= cluster.parse_address, restated: importing it here would start JAX before --devices is applied)
    host, _, port = s.rpartition(":")
    if not host.strip("[]") or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"--coordinator must be HOST:PORT with a port in [1, 65535]; got {s!r}")
    return s


def _cluster_options(p: argparse.ArgumentParser):
    g = p.add_argument_group("several processes or hosts (jax.distributed; nothing to give under SLURM srun or "
                             "Open MPI mpirun: detected)")
    g.add_argument("--coordinator", type=_address, default=None, metavar="HOST:PORT",
                   help="address of process 0 and a free port, the same for every process")
    g.add_argument("--num-processes", type=_int_at_least("--num-processes", 1), default=None, metavar="N",
                   help="number of processes (1: a single process, no detection)")
    g.add_argument("--process-id", type=_int_at_least("--process-id", 0), default=None, metavar="I",
                   help="this process's index, 0 .. N-1")
    g.add_argument("--init-timeout", type=_positive_float("--init-timeout"), default=300.0, metavar="S",
                   help="give up (exit 2) if the processes have not all met within S seconds (default 300)")


def _shared(p: argparse.ArgumentParser, seeds_default: int):
    p.add_argument("--controller", choices=["p", "pi", "smc_sign", "smc_tanh"], default="smc_tanh",
                   help="visual-loop controller (default: smc_tanh, paper eq. 27)")
    p.add_argument("--depth", choices=["fixed", "observer"], default="observer",
                   help="depth in the interaction matrix (default: observer, eq. 12-16)")
    p.add_argument("--feed-rate", type=_positive_float("--feed-rate"), default=None, metavar="PX_PER_S",
                   help="feed rate along the contour, px/s (default 60)")
    p.add_argument("--noise", type=_nonneg_float("--noise"), default=None, metavar="PX",
                   help="image noise std, px (default 0.5)")
    p.add_argument("--delay", type=_int_at_least("--delay", 0, 50), default=None, metavar="STEPS",
                   help="measurement delay in visual steps (default 1)")
    p.add_argument("--feature-filter", type=_positive_float("--feature-filter"), default=None, metavar="BW",
                   help="feature filter on the controller's image error, bandwidth 1/s (default: none, the paper)")
    p.add_argument("--filter-kind", choices=("predictive", "lowpass", "calibrating"), default="predictive",
                   help="predictive: the error's motion predicted from the encoders, corrected by the camera; "
                        "lowpass: a first-order low-pass; calibrating: the encoders' position with the camera-vs-"
                        "encoder calibration error estimated online (RLS, memory ~1/BW) (default predictive)")
    p.add_argument("--seeds", type=_int_at_least("--seeds", 1), default=seeds_default, metavar="N",
                   help=f"number of noise seeds (default {seeds_default})")
    p.add_argument("--seed", type=_int_at_least("--seed", 0), default=0, help="root PRNG seed (default 0)")
    p.add_argument("--image", default=None, metavar="PATH", help="image of the object (default: built-in)")
    p.add_argument("--out", default=None, metavar="DIR", help="write figures and JSON results here")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object on stdout")
    p.add_argument("--devices", type=_int_at_least("--devices", 1, 1024), default=None, metavar="N",
                   help="CPU host devices to shard seeds over (default: all cores)")
    p.add_argument("--x64", action="store_true", help="run in float64 (default float32)")


def _check_option(p: argparse.ArgumentParser):
    p.add_argument("--check", action="store_true",
                   help="checked mode: fail (exit 3) naming the first non-finite signal (and its time)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="ibvs-jax", description="Differentiable simulator of direct IBVS contour following.")
    sub = p.add_subparsers(dest="cmd", parser_class=_Parser)
    sub.required = True
    s = sub.add_parser("simulate", help="one closed-loop run (figures with --out)")
    _shared(s, 1)
    _check_option(s)
    m = sub.add_parser("montecarlo", help="metrics over many noise seeds")
    _shared(m, 256)
    _check_option(m)
    m.add_argument("--chunk", type=_chunk_arg, default="auto",
                   help="seeds per chunk (memory, checkpoints); auto: 256, or 128 per device in memory if more")
    m.add_argument("--resume", action="store_true",
                   help="continue the run in --out: compute only its missing chunks (after an interruption)")
    _cluster_options(m)
    t = sub.add_parser("tune", help="gradient-based gain tuning (optax)")
    _shared(t, 16)
    t.add_argument("--steps", type=_int_at_least("--steps", 1), default=100, help="optimiser steps")
    t.add_argument("--lr", type=_positive_float("--lr"), default=0.05, help="Adam learning rate (log-gains)")
    t.add_argument("--val-seeds", type=_int_at_least("--val-seeds", 1), default=32, help="held-out seeds")
    t.add_argument("--laps", type=_int_at_least("--laps", 1, 20), default=None, help="laps per training rollout")
    t.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    t.add_argument("--grad-mode", choices=("auto", "reverse", "forward"), default="auto",
                   help="gradient by reverse mode, forward mode (one jvp per scalar gain) or auto (default: forward "
                        "when scalar gains x seeds <= 16)")
    # (= tuning.LOSSES, restated: importing tuning here would start JAX before --devices is applied)
    t.add_argument("--loss", choices=("contour", "contour+tracking", "corners", "max+rms"), default="contour+tracking",
                   help="training loss: RMS contour + RMS tracking error (default), RMS contour error alone (rewards "
                        "lag along the path), the max contour error, or max + RMS contour error")
    t.add_argument("--schedule", choices=("gains", "feed", "both"), default=None,
                   help="also tune curvature schedules (ibvs_jax.schedules): of the visual gains, of the feed rate "
                        "(same mean speed), or both")
    t.add_argument("--max-contour-error", type=_positive_float("--max-contour-error"), default=None, metavar="PX",
                   help="minimise the lap time (the feed rate is tuned too) subject to the lap-2 max contour error "
                        "<= PX, in the mean over seeds (method of multipliers; see ij.tune(max_contour_error=...))")
    t.add_argument("--starts", type=_int_at_least("--starts", 1, 4096), default=1, metavar="P",
                   help="multi-start: P starting gain sets in one program, successive halving (default 1)")
    t.add_argument("--scale-gains", type=_positive_float("--scale-gains"), default=1.0, metavar="F",
                   help="start from the scenario's tuned gains times F (e.g. 0.1: a poor start; default 1)")
    t.add_argument("--robust", action="store_true",
                   help="train and score under a 5 %% focal-length calibration error per seed with CVaR risk "
                        "(tuning.ROBUST): gains that do not overfit the nominal camera model")
    r = sub.add_parser("reproduce", help="regenerate every experiment, figure and the report")
    r.add_argument("--out", default="results", metavar="DIR", help="output directory (default results/)")
    r.add_argument("--quick", action="store_true", help="fewer seeds and shorter studies (~2 min)")
    r.add_argument("--devices", type=_int_at_least("--devices", 1, 1024), default=None, metavar="N")
    r.add_argument("--json", action="store_true", help="print the report's numbers as JSON on stdout")
    from .studies import parse_names

    r.add_argument("--only", dest="studies", type=parse_names, default=None, metavar="STUDY,...",
                   help="run only these studies, e.g. tuning,rates (default: all)")
    return p


def _scenario(args, **extra):
    import ibvs_jax as ij
    from ibvs_jax import checks

    kw = dict(controller=args.controller, depth_mode=args.depth, **extra)
    if args.feed_rate is not None:
        kw["feed_rate"] = args.feed_rate
    if args.noise is not None or args.delay is not None:
        kw["noise"] = ij.make_noise(
            sigma_px=ij.DEFAULTS["sigma_px"] if args.noise is None else args.noise,
            delay_steps=ij.DEFAULTS["delay_steps"] if args.delay is None else args.delay,
        )
    if args.image is not None:
        kw["path"] = _image_path(args.image)
    if args.feature_filter is not None:
        kw.update(feature_filter_bw=args.feature_filter, feature_filter=args.filter_kind)
    elif args.filter_kind != "predictive":
        raise ValueError(f"--filter-kind {args.filter_kind} needs --feature-filter BW (the filter's bandwidth, 1/s)")
    sc = ij.default_scenario(**kw)
    checks.check_scenario(sc)
    return sc


def _image_path(image: str):
    """Contour of ``--image`` → PH spline, checked against the default camera's view and the arm's reach."""
    import numpy as np

    import ibvs_jax as ij
    from ibvs_jax import camera, contour, ph_spline

    try:
        pts = contour.from_image(image)
        cam = camera.default_camera(tilt_deg=ij.DEFAULTS["tilt_deg"], distance=ij.DEFAULTS["distance"])
        l1, l2 = (float(x) for x in np.asarray(ij.default_robot().l))
        contour.check_in_workspace(pts, cam, reach_min=abs(l1 - l2), reach_max=l1 + l2)
        return ph_spline.fit_closed(pts)
    except (ValueError, TypeError, RuntimeError) as exc:
        raise UsageError(f"--image {image!r}: {_one_line(exc)}") from exc


def _precheck(args) -> None:
    """Cheap checks of paths, option combinations and the package's XLA switches, before JAX starts."""
    from . import _compile

    _compile.cpu_compiler_options()  # a bad IBVS_JAX_XLA_OPT_LEVEL / _SMALL_LOOP_BYTES / _VECTOR_WIDTH: before any work
    image = getattr(args, "image", None)
    if image is not None:
        if not os.path.exists(image):
            raise UsageError(f"--image: no such file: {image!r}")
        if not os.path.isfile(image):
            raise UsageError(f"--image must be an image file; {image!r} is a directory")
        if not os.access(image, os.R_OK):
            raise UsageError(f"--image: cannot read {image!r} (permission denied)")
    out = getattr(args, "out", None)
    if out is not None:
        if os.path.exists(out) and not os.path.isdir(out):
            raise UsageError(f"--out must be a directory; {out!r} is an existing file")
        parent = os.path.dirname(os.path.abspath(out))
        probe = out if os.path.isdir(out) else parent
        if os.path.isdir(probe) and not os.access(probe, os.W_OK | os.X_OK):
            raise UsageError(f"--out: cannot write to {probe!r} (permission denied)")
    if getattr(args, "resume", False) and out is None:
        raise UsageError("--resume needs --out DIR (where the finished work is)")
    n = getattr(args, "num_processes", None)
    if n is not None and n > 1 or getattr(args, "coordinator", None) or getattr(args, "process_id", None) is not None:
        missing = [o for o, v in (("--coordinator", args.coordinator), ("--num-processes", n),
                                  ("--process-id", args.process_id)) if v is None]
        if missing and n != 1:
            raise UsageError(f"--coordinator, --num-processes and --process-id go together; missing: "
                             f"{', '.join(missing)}")
        if args.process_id is not None and not args.process_id < (n or 1):
            raise UsageError(f"--process-id must be an integer in [0, {(n or 1) - 1}] for --num-processes "
                             f"{n or 1}; got {args.process_id}")


def _summary(m) -> dict:
    import numpy as np

    out = {}
    for k, v in m._asdict().items():
        a = np.asarray(v, dtype=np.float64)
        if a.ndim == 0:
            out[k] = float(a)
        else:
            n = a.shape[0]
            out[k] = {
                "mean": float(a.mean()),
                "std": float(a.std(ddof=1)) if n > 1 else 0.0,
                "ci95": float(1.96 * a.std(ddof=1) / math.sqrt(n)) if n > 1 else 0.0,
                "min": float(a.min()),
                "max": float(a.max()),
            }
    return out


def _print_table(summary: dict, file=sys.stderr) -> None:
    keys = ["tracking_mean", "tracking_rms", "tracking_max", "contour_mean", "contour_rms", "contour_max",
            "depth_err_mean", "tau_peak", "chatter"]
    for k in keys:
        v = summary.get(k)
        if isinstance(v, dict):
            print(f"  {k:15s} {v['mean']:10.4f} ± {v['ci95']:.4f} (95% CI)  [{v['min']:.4f}, {v['max']:.4f}]", file=file)
        elif v is not None:
            print(f"  {k:15s} {v:10.4f}", file=file)


def _warn_nonfinite(m) -> None:
    import numpy as np

    bad = ~np.asarray(m.all_finite)
    if bad.any():
        n = int(bad.sum())
        print(f"ibvs-jax: warning: {n} rollout(s) had non-finite values; rerun with --check to locate them",
              file=sys.stderr)


def cmd_simulate(args) -> int:
    import jax
    import ibvs_jax as ij
    from ibvs_jax import _io, plots

    from ibvs_jax import checks

    sc = _scenario(args)
    t0 = time.perf_counter()
    key = ij.seed_keys(args.seed, max(args.seeds, 1))
    if args.check:
        roll = ij.simulate_checked(sc, key[0])
        m = ij.evaluate_checked(sc, roll)
    else:
        roll = ij.simulate(sc, key[0])
        m = ij.evaluate(sc, roll)
    jax.block_until_ready(m)
    _warn_nonfinite(m)
    elapsed = time.perf_counter() - t0
    result = {"command": "simulate", "controller": sc.controller, "depth": sc.depth_mode, "seed": args.seed,
              "metrics": _summary(m), "wall_s": elapsed}
    if args.seeds > 1:
        mb = ij.monte_carlo(sc, keys=key, progress=not args.json)
        if args.check:
            checks.check_metrics(mb)
        result["seeds"] = args.seeds
        result["metrics_over_seeds"] = _summary(mb)
    if args.out:
        result["figures"] = plots.rollout_figures(sc, roll, args.out)
        _io.write_json(os.path.join(args.out, "simulate.json"), result)
    if args.json:
        print(json.dumps(_io.to_jsonable(result)))
    else:
        print(f"simulate: {sc.controller}, depth {sc.depth_mode}, seed {args.seed}, {elapsed:.1f} s (incl. compile)",
              file=sys.stderr)
        _print_table(result["metrics"])
        if args.out:
            print(f"figures and simulate.json in {args.out}/", file=sys.stderr)
    return 0


def cmd_montecarlo(args) -> int:
    from ibvs_jax import cluster

    # Before anything touches JAX's backend (the scenario below computes).
    cluster.initialize(args.coordinator, args.num_processes, args.process_id, timeout_s=args.init_timeout)
    import jax
    import ibvs_jax as ij
    from ibvs_jax import _io

    from ibvs_jax import checks

    main_proc = cluster.is_main()  # the others compute their share and print nothing
    sc = _scenario(args)
    t0 = time.perf_counter()
    if args.out:  # streamed: per_seed.csv and montecarlo.json, resumable, memory bounded whatever --seeds
        summ = ij.monte_carlo(sc, n_seeds=args.seeds, seed=args.seed, chunk_size=args.chunk,
                              progress=main_proc and not args.json, out=args.out, resume=args.resume)
        bad = summ["nonfinite"]["first_seed"]
        if args.check and bad is not None:
            raise checks.NonFiniteError(f"seed {bad} has a non-finite metric or state (see {args.out}/per_seed.csv); "
                                        "locate it with ibvs_jax.checks.simulate_checked(sc, key)", seed=bad)
        if bad is not None and main_proc:
            print(f"ibvs-jax: warning: rollout(s) had non-finite values (first: seed {bad}); rerun with --check",
                  file=sys.stderr)
        metrics, elapsed = summ["metrics"], summ["wall_s"]
    else:
        mb = ij.monte_carlo(sc, n_seeds=args.seeds, seed=args.seed, chunk_size=args.chunk,
                            progress=main_proc and not args.json)
        jax.block_until_ready(mb)
        elapsed = time.perf_counter() - t0
        if args.check:
            checks.check_metrics(mb)
        if main_proc:
            _warn_nonfinite(mb)
        metrics = _summary(mb)
    devices = len(jax.devices())
    result = {"command": "montecarlo", "controller": sc.controller, "depth": sc.depth_mode, "seeds": args.seeds,
              "seed": args.seed, "devices": devices, "processes": jax.process_count(), "metrics": metrics,
              "wall_s": elapsed}
    if not main_proc:
        return 0
    if args.json:
        print(json.dumps(_io.to_jsonable(result)))
    else:
        procs = f" in {jax.process_count()} processes" if jax.process_count() > 1 else ""
        print(f"montecarlo: {args.seeds} seeds on {devices} devices{procs}, {elapsed:.1f} s", file=sys.stderr)
        _print_table(metrics)
        if args.out:
            print(f"per-seed metrics in {args.out}/per_seed.csv, summary in {args.out}/montecarlo.json",
                  file=sys.stderr)
    return 0


def cmd_tune(args) -> int:
    from ibvs_jax import tuning as _tune

    return _tune.cli(args, _scenario, _summary)


def cmd_reproduce(args) -> int:
    from ibvs_jax import reproduce as _rep

    return _rep.cli(args)


def _message(exc: BaseException) -> str:
    msg = _one_line(exc)
    if isinstance(exc, OSError) and exc.filename is not None and str(exc.filename) not in msg:
        msg = f"{msg}: {exc.filename!r}"
    return msg or type(exc).__name__


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    debug = bool(os.environ.get("IBVS_JAX_DEBUG"))
    try:
        _precheck(args)
        if getattr(args, "x64", False):
            import jax

            jax.config.update("jax_enable_x64", True)
        _setup_devices(args.devices)
        _enable_compile_cache()
        return {"simulate": cmd_simulate, "montecarlo": cmd_montecarlo, "tune": cmd_tune,
                "reproduce": cmd_reproduce}[args.cmd](args)
    except KeyboardInterrupt:
        sys.stderr.write("ibvs-jax: interrupted; finished work is saved (rerun with --resume)\n")
        return 130
    except Exception as exc:  # noqa: BLE001  (one line, never a traceback)
        if debug:
            raise
        checks_mod = sys.modules.get("ibvs_jax.checks")
        if checks_mod is not None and isinstance(exc, checks_mod.NonFiniteError):
            sys.stderr.write(f"ibvs-jax: error: {_message(exc)}\n")
            return 3
        if isinstance(exc, (UsageError, ValueError, TypeError, OSError)):
            sys.stderr.write(f"ibvs-jax: error: {_message(exc)}\n")
            return 2
        sys.stderr.write(f"ibvs-jax: internal error: {type(exc).__name__}: {_message(exc)} "
                         "(set IBVS_JAX_DEBUG=1 for the traceback)\n")
        return 1


if __name__ == "__main__":
    sys.exit(main())
