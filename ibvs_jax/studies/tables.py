"""Text of the report: numbers, gains and paired differences formatted, markdown
tables and figure blocks (shared by the studies' report sections)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .base import CATEGORIES, LABELS
from .corners import CORNER_AFTER_PX, CORNER_BEFORE_PX, CORNER_RADIUS_PX, PEAK_HALF_PX
from .stats import verdict


def fmt(st: dict, nd: int = 3) -> str:
    if not st or st.get("mean") is None:
        return "n/a"
    ci = st.get("ci95")
    return f"{st['mean']:.{nd}f} ± {ci:.{nd}f}" if ci is not None and np.isfinite(ci) else f"{st['mean']:.{nd}f}"


def fmt_gains(g: dict) -> str:
    """``{"smc.k": 8.0, "smc.Ks": [30, 30]}`` → ``k = 8, Ks = (30, 30)``."""
    def num(v):
        return f"{v:.4g}"

    parts = []
    for k, v in g.items():
        v = np.asarray(v, dtype=np.float64)
        txt = num(float(v)) if v.ndim == 0 else "(" + ", ".join(num(x) for x in v.ravel()) + ")"
        parts.append(f"{k.split('.')[-1]} = {txt}")
    return ", ".join(parts)


def fmt_diff(d: dict, nd: int = 3) -> str:
    if not d or d.get("diff") is None:
        return "n/a"
    return (f"{d['diff']:+.{nd}f} ± {d['ci95']:.{nd}f} px ({d['rel_pct']:+.1f} % ± {d['rel_ci95_pct']:.1f} %), "
            f"p = {d['p']:.2g}, lower on {100 * d['frac_a_lower']:.0f} % of seeds")


def img(figs, key):
    f = figs.get(key)
    return f"![{f['caption']}]({f['path']})\n\n*{f['caption']}*\n" if f else ""


def per_corner_table(rows: list, b_label: str, a_label: str) -> str:
    out = []
    for r in rows:
        for part, (ka, kb, kd) in (("whole corner", ("a", "b", "a_minus_b")),
                                   (f"error peak (at {r['peak_arc_px']:.0f} px)",
                                    ("peak_a", "peak_b", "peak_a_minus_b"))):
            out.append([f"{r['corner']}", f"{r['arc_px']:.0f}", f"{r['radius_px']:.0f}", part, fmt(r[kb]),
                        fmt(r[ka]), fmt_diff(r[kd]), verdict(r[kd])])
    return (table(out, ["corner", "sharpest at arc (px)", "min radius (px)", "window", b_label, a_label,
                        f"{a_label} − {b_label}", f"{a_label} is"])
            + f"\nWindows: whole corner = {CORNER_BEFORE_PX:.0f} px before to {CORNER_AFTER_PX:.0f} px after the "
              f"portion with radius < {CORNER_RADIUS_PX:.0f} px; error peak = ±{PEAK_HALF_PX:.0f} px around the "
              f"largest seed-mean contour error in the corner (both configurations averaged: the same window for "
              f"both).\n")


def table(rows: list, header: Sequence[str]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def metric_rows(groups: dict, keys=CATEGORIES + ("tracking_rms", "contour_rms")):
    """One table row per metric, one column per group (``label → summarize()``)."""
    return [[LABELS[k]] + [fmt(g[k]) for g in groups.values()] for k in keys]
