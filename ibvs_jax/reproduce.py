"""Reproduce the paper's experiments and go past them (``ibvs-jax reproduce``).

:func:`run` runs the selected studies of :mod:`ibvs_jax.studies` (one module
each; ``--only tuning,rates``) on the built-in default object, and
:mod:`ibvs_jax.studies.report` writes their figures, ``results.json`` and
``report.md``, atomically. A study that fails is recorded (``meta.failed``),
the others still run, and :class:`StudyError` is raised at the end (CLI exit 1).

Seeds. Every configuration is evaluated on the *same* evaluation seeds
(``seed_keys(EVAL_SEED, n)``): differences between controllers are paired
(common random numbers), so the paired 95 % CIs are much tighter than the
per-configuration ones. The tuner uses ``tune(seed=TUNE_SEED)`` (its own
training / validation / test streams, disjoint from the evaluation seeds);
the single-rate gain grid is selected on ``seed_keys(SELECT_SEED, …)``.

Levels: ``full`` (default, ~5 min on 2 cores), ``quick`` (``--quick``,
fewer seeds and shorter studies, ~2 min; the CI test's level) and ``smoke``
(tiny batches, no gradient tuning; numbers meaningless, plumbing only, ~1 min).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Sequence

from . import runtime as _runtime
from .studies import MODULES, STUDIES, parse_names
from .studies import report as _report
from .studies.base import (CATEGORIES, EVAL_SEED, LABELS, LEVELS, SELECT_SEED, TUNE_SEED, Batch,  # noqa: F401
                           Context, Settings, StudyResult)
from .studies.corners import (CORNER_AFTER_PX, CORNER_BEFORE_PX, CORNER_RADIUS_PX, PEAK_HALF_PX,  # noqa: F401
                              PathInfo, corner_mask, path_info)
from .studies.report import claims, render_report  # noqa: F401
from .studies.stats import ci95, claim_verdict, paired, summarize, verdict  # noqa: F401

#: Study name → ``run(ctx)`` (a :class:`StudyResult`, or a plain dict of numbers).
_STUDY_FNS = {name: m.run for name, m in MODULES.items()}


def run(out_dir, quick: bool = False, progress: bool = True, *, level: str | None = None,
        studies: Sequence[str] | None = None) -> dict:
    """Run the studies, write ``figures/*.png``, ``results.json`` and ``report.md`` into ``out_dir``.

    Args:
      out_dir: output directory (created).
      quick: the ``quick`` level (fewer seeds, shorter studies).
      progress: tqdm progress bar over the studies (to stderr).
      level: ``"full"``, ``"quick"`` or ``"smoke"`` (overrides ``quick``).
      studies: subset of :data:`STUDIES` (default: all), run in that order.
    Returns:
      The results document (also written to ``results.json``): ``meta``,
      ``studies``, ``claims``, ``figures``.
    Raises:
      ValueError: bad level, study name or ``out_dir`` (before anything runs).
      StudyError: a study failed (after the others ran and the files were written).
    """
    level = level or ("quick" if quick else "full")
    if level not in LEVELS:
        raise ValueError(f"level must be one of {sorted(LEVELS)}; got {level!r}.")
    names = list(STUDIES if studies is None else studies)
    unknown = [s for s in names if s not in _STUDY_FNS]
    if unknown:
        raise ValueError(f"unknown study name(s) {unknown}; valid: {', '.join(STUDIES)}.")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir must be a directory; {os.fspath(out)!r} is a file.")
    out.mkdir(parents=True, exist_ok=True)
    ctx = Context(out, LEVELS[level], progress)
    results, figures, timings, failed = {}, {}, {}, {}
    t_start = time.perf_counter()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = ctx._bar = tqdm(total=len(names), desc=f"reproduce ({level})", unit="study", file=sys.stderr)
    try:
        for name in names:
            if bar is not None:
                bar.set_description(f"reproduce ({level}): {name}")
            t0 = time.perf_counter()
            try:
                res = _STUDY_FNS[name](ctx)
                if not isinstance(res, StudyResult):
                    res = StudyResult(res)
                results[name] = res.numbers
                figures.update(res.figures)
            except Exception as exc:  # noqa: BLE001  (recorded, the other studies still run; re-raised below)
                if os.environ.get("IBVS_JAX_DEBUG"):
                    raise
                failed[name] = f"{type(exc).__name__}: {' '.join(str(exc).split())[:400]}"
            timings[name] = time.perf_counter() - t0
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    doc = _report.document(ctx.s, results, figures, runtime_s=time.perf_counter() - t_start, timings=timings,
                           configs=ctx.configs, notes=ctx.notes, studies=names, failed=failed)
    _report.write(out, doc)
    if failed:
        raise StudyError(failed, out)
    return doc


class StudyError(RuntimeError):
    """One or more studies failed; the others' results, ``results.json`` and
    ``report.md`` are on disk (``meta.failed`` names the failures)."""

    def __init__(self, failed: dict, out):
        self.failed = dict(failed)
        first, msg = next(iter(self.failed.items()))
        more = f" (and {len(self.failed) - 1} more: {', '.join(list(self.failed)[1:])})" if len(self.failed) > 1 else ""
        super().__init__(f"study {first!r} failed: {msg}{more}; the other studies' results are in "
                         f"{os.fspath(Path(out) / 'results.json')}")


def _summary_line(doc: dict) -> str:
    parts = [f"{c['id']}: {c['verdict']}" for c in doc["claims"]]
    return "; ".join(parts)


def cli(args) -> int:
    """``ibvs-jax reproduce`` (devices already set up by :func:`ibvs_jax.cli.main`)."""
    level = getattr(args, "level", None) or ("quick" if args.quick else "full")
    _runtime.enable_compile_cache()
    try:
        doc = run(args.out, level=level, progress=not args.json, studies=getattr(args, "studies", None))
    except StudyError as exc:
        sys.stderr.write(f"ibvs-jax reproduce: error: {' '.join(str(exc).split())}\n")
        return 1
    if args.json:
        print(json.dumps({"claims": doc["claims"], "meta": doc["meta"], "report": str(Path(args.out) / "report.md")}))
    else:
        print(f"reproduce ({level}): {doc['meta']['runtime_s']:.0f} s; report: {Path(args.out) / 'report.md'}",
              file=sys.stderr)
        print(f"  {_summary_line(doc)}", file=sys.stderr)
    return 0


def main(argv=None, study: str | None = None, name: str | None = None) -> int:
    """Stand-alone entry point: ``python -m ibvs_jax.reproduce`` (all studies, or
    ``--only a,b``; ``--level smoke`` checks the plumbing in ~1 min) and
    ``experiments/<name>.py`` (one ``study``). Bad arguments: one line, exit 2."""
    name = name or study
    p = argparse.ArgumentParser(prog="python -m ibvs_jax.reproduce" if study is None else f"experiments/{name}.py",
                                description=(__doc__.split("\n")[0] if study is None
                                             else f"Run the {study!r} study of ibvs-jax reproduce."))
    p.add_argument("--out", default="results" if study is None else os.path.join("results", name), metavar="DIR",
                   help="output directory (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="fewer seeds, shorter studies")
    p.add_argument("--level", choices=sorted(LEVELS), default=None, help="full / quick / smoke (overrides --quick)")
    p.add_argument("--devices", type=int, default=None, help="CPU host devices (default: all cores)")
    p.add_argument("--json", action="store_true", help="print the claims and metadata as JSON")
    if study is None:
        p.add_argument("--only", dest="studies", type=parse_names, default=None, metavar="STUDY,...",
                       help=f"run only these studies ({', '.join(STUDIES)})")
        p.add_argument("--studies", nargs="+", choices=STUDIES, default=None, help="the same, space-separated")
    args = p.parse_args(argv)
    if study is not None:
        args.studies = [study]
    if args.devices is not None and args.devices < 1:
        p.error(f"--devices must be >= 1; got {args.devices}")
    _runtime.setup_devices(args.devices)
    try:
        return cli(args)
    except (ValueError, TypeError, OSError) as exc:
        if os.environ.get("IBVS_JAX_DEBUG"):
            raise
        sys.stderr.write(f"{p.prog}: error: {' '.join(str(exc).split())}\n")
        return 2


if __name__ == "__main__":
    sys.exit(main())
