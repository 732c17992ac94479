"""The report of a reproduction: ``results.json`` (every number, per-study
timings, seeds and versions) and ``report.md`` (each figure with its numbers and a
verdict on each claim of the paper), from the studies' results, written atomically
(:mod:`ibvs_jax._io`)."""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
from pathlib import Path

import jax

from .. import _io
from . import MODULES, STUDIES
from .base import CATEGORIES, EVAL_SEED, LABELS, SELECT_SEED, TUNE_SEED, Settings
from .tables import table

#: The claims table's order: the paper's headline, its fair version, then the observer.
CLAIM_ORDER = ("pi_vs_smc", "tuning", "observer")


def claims(results: dict) -> list:
    """Verdicts on the paper's claims from the studies that ran (each study module's
    ``claims(numbers)``, in :data:`CLAIM_ORDER`, then any other study in :data:`STUDIES` order)."""
    out = []
    for name in CLAIM_ORDER + tuple(n for n in STUDIES if n not in CLAIM_ORDER):
        fn = getattr(MODULES[name], "claims", None)
        if fn is not None:
            out += fn(results.get(name))
    return out


def _versions() -> dict:
    import importlib.metadata as md

    from .. import __version__

    v = {"ibvs_jax": __version__, "python": platform.python_version(), "platform": platform.platform(),
         "cpu_count": os.cpu_count(), "devices": [str(d) for d in jax.devices()],
         "x64": bool(jax.config.jax_enable_x64)}
    for pkg in ("jax", "jaxlib", "numpy", "scipy", "optax", "matplotlib", "opencv-python-headless", "pillow"):
        try:
            v[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            v[pkg] = None
    try:
        v["git_commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).parent,
                                         capture_output=True, text=True, timeout=5).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        v["git_commit"] = None
    return v


def _strip(x):
    """Drop per-seed arrays (keys starting with '_') from nested results."""
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def document(settings: Settings, results: dict, figures: dict, *, runtime_s: float, timings: dict, configs,
             notes: list, studies: list, failed: dict) -> dict:
    """The ``results.json`` document: ``meta``, ``studies`` (per-seed arrays dropped),
    ``claims`` and ``figures``."""
    doc = {
        "meta": {"level": settings.level, "settings": dataclasses.asdict(settings), "runtime_s": runtime_s,
                 "timings": timings, "versions": _versions(), "configs": sorted(configs),
                 "seeds": {"eval": EVAL_SEED, "select": SELECT_SEED, "tune": TUNE_SEED}, "notes": notes,
                 "studies": studies, "failed": failed},
        "studies": _strip(results),
        "figures": figures,
    }
    doc["claims"] = claims(doc["studies"])
    return _io.to_jsonable(doc)


def write(out: Path, doc: dict) -> None:
    """``results.json`` and ``report.md`` into ``out``, each atomically."""
    _io.write_json(out / "results.json", doc)
    text = render_report(doc)
    with _io.atomic_path(out / "report.md", ".md") as tmp:
        Path(tmp).write_text(text)


def render_report(doc: dict) -> str:
    """report.md from the results document (pure: also used by tests): the claims table,
    each study's section (its module's ``section(numbers, figures)``, in :data:`STUDIES` order),
    seeds, versions and runtime."""
    R = doc["studies"]
    figs = doc["figures"]
    meta = doc["meta"]
    L = []
    L.append("# ibvs_jax: reproduction of *Dynamic performance improvement of direct image-based visual servoing in "
             "contour following* — and beyond\n")
    L.append(f"Level **{meta['level']}**, {meta['runtime_s']:.0f} s on {meta['versions']['cpu_count']} CPU cores "
             f"({len(meta['versions']['devices'])} XLA devices), float{'64' if meta['versions']['x64'] else '32'}. "
             f"Built-in default object (1040 px lap, 60 px/s, 2 laps, metrics on lap 2). "
             f"All numbers: mean ± 95 % CI (Student t) over seeds; comparisons are *paired* (same noise seeds for "
             f"every configuration).\n")
    if meta.get("failed"):
        L.append("> **Failed studies** (their sections are missing; `reproduce` exited with status 1): "
                 + "; ".join(f"`{k}`: {v}" for k, v in meta["failed"].items()) + "\n")
    if meta["level"] != "full":
        L.append(f"> **Note:** this is the `{meta['level']}` level (fewer seeds, shorter studies); run "
                 f"`ibvs-jax reproduce --out DIR` for the full numbers.\n")
    L.append("## Verdicts on the paper's claims\n")
    rows = []
    for c in doc["claims"]:
        nums = c.get("numbers", {})
        if c["id"] == "smc_better_at_corners":
            detail = "; ".join(f"corner at {p['arc_px']:.0f} px (radius {p['radius_px']:.0f} px): "
                               f"{p['a_minus_b']['rel_pct']:+.1f} % ± {p['a_minus_b']['rel_ci95_pct']:.1f} % "
                               f"(error peak {p['peak_a_minus_b']['rel_pct']:+.1f} % ± "
                               f"{p['peak_a_minus_b']['rel_ci95_pct']:.1f} %)"
                               for p in c.get("per_corner", []) if p["a_minus_b"]["rel_pct"] is not None)
            detail += (f"; all corners together {nums['contour_corner']['rel_pct']:+.1f} %, elsewhere "
                       f"{nums['contour_straight']['rel_pct']:+.1f} %")
        elif c["id"] == "observer_beats_fixed":
            detail = "; ".join(f"{LABELS[k]}: {nums[k]['rel_pct']:+.1f} % ± {nums[k]['rel_ci95_pct']:.1f} %"
                               for k in CATEGORIES if nums.get(k) and nums[k]["rel_pct"] is not None)
            detail += (f"; mean improvement: tracking {c['mean_improvement_pct']['tracking']:+.1f} %, contour "
                       f"{c['mean_improvement_pct']['contour']:+.1f} % (mainly in tracking: "
                       f"{'yes' if c['mainly_tracking'] else 'no'})")
        elif "detail" in c:
            detail = c["detail"]
        else:
            detail = "; ".join(f"{LABELS[k]}: {nums[k]['rel_pct']:+.1f} % ± {nums[k]['rel_ci95_pct']:.1f} %"
                               for k in CATEGORIES if nums.get(k) and nums[k]["rel_pct"] is not None)
        rows.append([c["claim"], c["condition"], f"**{c['verdict']}**", detail])
    L.append(table(rows, ["claim", "condition", "verdict here", "paired difference (negative = SMC / observer "
                                                                "better)"]))
    L.append("Verdict rules: per category, *better* when the paired 95 % CI of the difference lies below 0, *worse* "
             "above, *tie* otherwise; a claim **holds** when better in every category, **partly** when better in some "
             "and never worse, **mixed** when better in some and worse in others, **does not hold** when better in "
             "none.\n")

    for name in STUDIES:
        section = getattr(MODULES.get(name), "section", None)
        if name in R and section is not None:
            L += section(R[name], figs)
    L.append("## Seeds, versions, runtime\n")
    L.append(f"* Evaluation seeds: `ibvs_jax.seed_keys({EVAL_SEED}, n)` for every configuration (paired); selection "
             f"seeds `seed_keys({SELECT_SEED}, n)`; tuner `tune(seed={TUNE_SEED})` (its training / validation / test "
             f"streams).\n")
    L.append(f"* Settings: `{json.dumps(meta['settings'])}`\n")
    L.append(f"* Versions: `{json.dumps(meta['versions'])}`\n")
    L.append(f"* Static configurations compiled for the forward runs: {len(meta['configs'])} "
             f"(`{', '.join(sorted(meta['configs']))}`).\n")
    L.append("* Runtime per study (s): " + ", ".join(f"{k} {v:.0f}" for k, v in meta["timings"].items())
             + f"; total {meta['runtime_s']:.0f} s.\n")
    for n in meta.get("notes", []):
        L.append(f"* {n}\n")
    return "\n".join(L)
