"""Statistics of the studies: per-configuration means with Student-t 95 % CIs,
paired comparisons over the same seeds, and the verdict rules of the report."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .base import Batch


def ci95(x) -> dict:
    """Mean and Student-t 95 % confidence half-width of the finite entries of ``x``."""
    from scipy import stats

    x = np.asarray(x, dtype=np.float64).ravel()
    ok = np.isfinite(x)
    n = int(ok.sum())
    if n == 0:
        return {"mean": None, "ci95": None, "std": None, "n": 0, "n_nonfinite": int(x.size)}
    xs = x[ok]
    sd = float(xs.std(ddof=1)) if n > 1 else 0.0
    half = float(stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n)) if n > 1 else float("nan")
    return {"mean": float(xs.mean()), "ci95": half, "std": sd, "n": n, "n_nonfinite": int(x.size - n),
            "min": float(xs.min()), "max": float(xs.max())}


def paired(a, b) -> dict:
    """Paired comparison of per-seed values ``a`` vs ``b`` (same seeds).

    Returns the mean difference ``a − b`` with its Student-t 95 % CI, the same
    relative to mean(b) (%), the two-sided paired t-test p-value and the
    fraction of seeds where ``a < b``. Seeds where either is non-finite are dropped.
    """
    from scipy import stats

    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    ok = np.isfinite(a) & np.isfinite(b)
    n = int(ok.sum())
    if n < 2:
        return {"diff": None, "ci95": None, "rel_pct": None, "rel_ci95_pct": None, "p": None, "frac_a_lower": None,
                "n": n}
    d = a[ok] - b[ok]
    sd = float(d.std(ddof=1))
    half = float(stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n))
    ref = float(b[ok].mean())
    p = float(stats.ttest_rel(a[ok], b[ok]).pvalue) if sd > 0 else (0.0 if d.mean() != 0 else 1.0)
    return {"diff": float(d.mean()), "ci95": half, "rel_pct": 100 * float(d.mean()) / ref if ref else None,
            "rel_ci95_pct": 100 * half / ref if ref else None, "p": p, "frac_a_lower": float(np.mean(d < 0)),
            "n": n}


def verdict(diff: dict) -> str:
    """'better' / 'worse' / 'tie' for a paired ``a − b`` (lower is better for ``a``)."""
    if diff.get("diff") is None:
        return "n/a"
    lo, hi = diff["diff"] - diff["ci95"], diff["diff"] + diff["ci95"]
    if hi < 0:
        return "better"
    if lo > 0:
        return "worse"
    return "tie"


def claim_verdict(per_metric: dict, emphasis: Sequence[str] = ()) -> str:
    """Overall verdict on "A beats B in every category" from per-metric
    :func:`verdict` strings of ``A − B``: ``holds`` (better everywhere),
    ``partly`` (better in some, never significantly worse), ``mixed`` (better in
    some, worse in others), ``does not hold`` (better nowhere)."""
    vs = list(per_metric.values())
    if vs and all(v == "better" for v in vs):
        return "holds"
    if any(v == "better" for v in vs):
        return "mixed" if any(v == "worse" for v in vs) else "partly"
    return "does not hold"


def summarize(b: Batch, keys: Sequence[str] = ("tracking_mean", "tracking_rms", "tracking_max", "contour_mean",
                                               "contour_rms", "contour_max", "depth_err_mean", "chatter",
                                               "tau_peak")) -> dict:
    out = {k: ci95(b.m[k]) for k in keys}
    out["n_seeds"] = b.n
    out["n_nonfinite"] = int((~b.finite).sum())
    return out
