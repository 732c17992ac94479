"""Shared helpers of the table scripts in ``experiments/`` (not a study of its own).

Each table script prints the markdown table(s) it produces and writes them,
with every number, to ``<out>/<name>.md`` and ``<out>/<name>.json``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path


def parser(doc: str, name: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=doc.strip().splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=f"results/{name}", help=f"output folder (default results/{name})")
    ap.add_argument("--devices", type=int, default=os.cpu_count() or 1,
                    help="XLA host devices to shard seeds over (default: one per CPU core)")
    return ap


def host_devices(n: int) -> None:
    """One XLA host device per core, before JAX initialises (as the CLI does)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", n)
    except Exception:  # older JAX: the flag does it
        pass


def ci95(x) -> dict:
    """Mean, Student-t 95 % half-width, std, n of the finite entries of ``x``."""
    import numpy as np
    from scipy import stats

    x = np.asarray(x, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    n = x.size
    sd = float(x.std(ddof=1)) if n > 1 else 0.0
    half = float(stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n)) if n > 1 else 0.0
    return {"mean": float(x.mean()) if n else math.nan, "ci95": half, "std": sd, "n": int(n)}


def fmt(st: dict, nd: int = 3, ci: bool = True) -> str:
    if ci and st["ci95"] > 0.5 * 10 ** -nd:
        return f"{st['mean']:.{nd}f} ± {st['ci95']:.{nd}f}"
    return f"{st['mean']:.{nd}f}"


def table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def meta(t0: float) -> dict:
    import jax

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parent, timeout=10).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                                    text=True, cwd=Path(__file__).resolve().parent, timeout=10).stdout.strip())
    except Exception:
        commit, dirty = "", False
    return {"date": datetime.date.today().isoformat(), "runtime_s": round(time.perf_counter() - t0, 1),
            "git_commit": commit + ("+dirty" if dirty else ""), "jax": jax.__version__,
            "python": platform.python_version(), "devices": len(jax.devices()), "argv": sys.argv,
            "x64": bool(jax.config.jax_enable_x64)}


def write(out: str, name: str, markdown: str, data: dict, t0: float) -> None:
    """Print ``markdown`` and write ``<out>/<name>.md`` and ``<out>/<name>.json``."""
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    m = meta(t0)
    footer = f"\n\n(`python experiments/{name}.py`; {m['date']}, {m['runtime_s']:.0f} s, commit {m['git_commit']})"
    print(markdown + footer)
    (d / f"{name}.md").write_text(markdown + footer + "\n")
    (d / f"{name}.json").write_text(json.dumps({**data, "meta": m}, indent=1, default=float) + "\n")
    print(f"\nwrote {d / (name + '.md')} and {d / (name + '.json')}", file=sys.stderr)
