"""Figure helpers of the studies: matplotlib (Agg) and the report's style, bars
with 95 % CIs, bands over seeds, the contour with a zoom on the sharpest corner and
the contour error along the path."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .. import _io
from ..sim import Scenario
from .base import LABELS, Batch, Context, lap2
from .corners import CORNER_RADIUS_PX, path_info
from .stats import ci95, paired
from .tables import fmt


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def style():
    plt = pyplot()
    return plt.rc_context({
        "axes.spines.top": False, "axes.spines.right": False, "axes.grid": True, "grid.alpha": 0.3,
        "font.size": 9, "axes.titlesize": 9.5, "axes.labelsize": 9, "legend.fontsize": 8, "legend.frameon": False,
        "figure.dpi": 100,
    })


def colors():
    from ..plots import COLORS

    return COLORS


def save(fig, path: str) -> str:
    _io.savefig(fig, path, dpi=130)
    pyplot().close(fig)
    return path


def bar_figure(groups: list, keys: Sequence[str], path: str, title: str, ref: int | None = None,
               cmp: int | None = None, rel_to: int | None = None) -> str:
    """Bars of per-seed means with 95 % CIs; ``groups``: (label, Batch, color, hatch).
    With ``ref``/``cmp`` indices, each panel's subtitle gives the paired
    difference cmp − ref (relative, with its CI); with ``rel_to``, every other
    bar is labelled with its paired relative difference to that group."""
    plt = pyplot()
    with style():
        fig, axes = plt.subplots(1, len(keys), figsize=(2.6 * len(keys) + 0.6, 3.5), squeeze=False)
        for ax, key in zip(axes[0], keys):
            for i, (label, b, col, hatch) in enumerate(groups):
                st = ci95(b.m[key])
                if st["mean"] is None:
                    continue
                ax.bar(i, st["mean"], yerr=st["ci95"], color=col, hatch=hatch, edgecolor="0.25", lw=0.6,
                       capsize=3, error_kw=dict(lw=0.9), alpha=0.55 if hatch else 0.9, zorder=2)
                txt = f"{st['mean']:.3f}"
                if rel_to is not None and i != rel_to:
                    d = paired(b.m[key], groups[rel_to][1].m[key])
                    if d["rel_pct"] is not None:
                        txt += f"\n({d['rel_pct']:+.0f} %)"
                ax.text(i, st["mean"] + (st["ci95"] or 0), txt, ha="center", va="bottom", fontsize=7)
            ax.set_xticks(range(len(groups)), [g[0] for g in groups], rotation=25, ha="right", fontsize=7.5)
            sub = LABELS.get(key, key)
            if ref is not None and cmp is not None:
                d = paired(groups[cmp][1].m[key], groups[ref][1].m[key])
                if d["diff"] is not None:
                    a, b_ = groups[cmp][0].split(" (")[0], groups[ref][0].split(" (")[0]
                    sep = "\n" if len(a) + len(b_) > 24 else " "
                    sub += f"\n{a} vs {b_}:{sep}{d['rel_pct']:+.1f} ± {d['rel_ci95_pct']:.1f} %"
            ax.set_title(sub)
            ax.set_ylabel("px (lap 2)")
            ax.grid(axis="x", visible=False)
            ax.margins(y=0.15)
        fig.suptitle(title, fontsize=10.5)
        fig.tight_layout()
        return save(fig, path)


def time_band(ax, t, Y, color, label, seed0=True):
    mean = Y.mean(axis=0)
    lo, hi = np.percentile(Y, [5, 95], axis=0)
    ax.fill_between(t, lo, hi, color=color, alpha=0.18, lw=0, label="5–95 % of seeds")
    if seed0:
        ax.plot(t, Y[0], color=color, lw=0.5, alpha=0.55, label="seed 0")
    ax.plot(t, mean, color=color, lw=1.4, label=f"{label}: mean over seeds")


def shade_lap2(ax, b: Batch, N: int):
    m = lap2(b, N)
    if m.any():
        t = b.t
        ax.axvspan(t[m][0], t[m][-1], color="0.9", zorder=0, lw=0)


def contour_figure(ctx: Context, sc: Scenario, b: Batch, label: str, color: str, path: str,
                   zoom_px: float = 9.0) -> str:
    plt = pyplot()
    N = sc.path.n_segments
    lap = lap2(b, N)
    info = path_info(sc.path)
    des = np.concatenate([info.point, info.point[:1]])
    c = info.sharpest
    img = ctx.image(sc)
    st_c, st_t = ci95(b.m["contour_max"]), ci95(b.m["contour_mean"])
    n_extra = min(8, b.n) - 1
    with style():
        fig, (ax, axz) = plt.subplots(1, 2, figsize=(12, 4.9), gridspec_kw=dict(width_ratios=[1.5, 1]))
        ax.imshow(img, cmap="gray", vmin=-60, vmax=330, extent=(-0.5, img.shape[1] - 0.5, img.shape[0] - 0.5, -0.5))
        for a in (ax, axz):
            a.plot(des[:, 0], des[:, 1], color="k", lw=1.0, ls="--", label="desired contour", zorder=3)
        f0 = b.f[0][lap]
        ax.plot(f0[:, 0], f0[:, 1], color=color, lw=1.3, label=f"actual, {label} (seed 0, lap 2)", zorder=4)
        for i in range(1, n_extra + 1):
            fi = b.f[i][lap]
            axz.plot(fi[:, 0], fi[:, 1], color=color, lw=0.6, alpha=0.35, zorder=2,
                     label=f"seeds 1–{n_extra}" if i == 1 else None)
        axz.plot(f0[:, 0], f0[:, 1], ".-", color=color, lw=1.4, ms=3, label="seed 0 (dots: 20 ms samples)", zorder=4)
        ax.add_patch(plt.Rectangle((c[0] - zoom_px, c[1] - zoom_px), 2 * zoom_px, 2 * zoom_px, fill=False, ec="k",
                                   lw=1.0, zorder=5))
        ax.annotate("zoom", (c[0] + zoom_px, c[1] - zoom_px), xytext=(8, 8), textcoords="offset points", fontsize=8)
        lo, hi = info.point.min(axis=0) - 40, info.point.max(axis=0) + 40
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(hi[1], lo[1])
        ax.set_aspect("equal")
        ax.grid(False)
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
        ax.set_title(f"{label}, fixed depth: desired vs actual contour in the image (lap 2)\n"
                     f"contour error over {b.n} seeds: mean {fmt(st_t)} px, max {fmt(st_c)} px (95 % CI)")
        ax.legend(loc="lower right")
        axz.set_xlim(c[0] - zoom_px, c[0] + zoom_px)
        axz.set_ylim(c[1] + zoom_px, c[1] - zoom_px)
        axz.set_aspect("equal")
        axz.set_xlabel("u (px)")
        axz.set_title(f"zoom on the sharpest corner (radius of curvature {info.sharpest_radius:.0f} px)")
        axz.legend(loc="best", fontsize=7)
        fig.tight_layout()
        return save(fig, path)


def running_mean(y: np.ndarray, k: int) -> np.ndarray:
    """Centred running mean over ``k`` samples along the last axis (k odd; edges shrink)."""
    if k <= 1:
        return y
    w = np.ones(k) / k
    num = np.apply_along_axis(lambda r: np.convolve(r, w, mode="same"), -1, y)
    den = np.convolve(np.ones(y.shape[-1]), w, mode="same")
    return num / den


def along_path_figure(ctx: Context, sc: Scenario, items: list, path: str, title: str, smooth: int = 5) -> str:
    """Lap-2 contour error against arc length (mean over seeds), corners shaded,
    and the paired difference of the last item minus the first."""
    plt = pyplot()
    N = sc.path.n_segments
    info = path_info(sc.path)
    b0 = items[0][1]
    lap = np.flatnonzero(lap2(b0, N))
    idx = info.index(b0.xi[lap])
    order = np.argsort(info.arc[idx], kind="stable")  # the last samples of lap 2 may round onto arc 0
    lap, idx = lap[order], idx[order]
    arc, kap, near = info.arc[idx], info.kappa[idx], info.near[idx]
    with style():
        fig, (ax, axd) = plt.subplots(2, 1, figsize=(11, 5.6), sharex=True, gridspec_kw=dict(height_ratios=[1.5, 1]))
        edges = np.flatnonzero(np.diff(np.concatenate([[0], near.astype(int), [0]])))
        for a in (ax, axd):
            for j, (i0, i1) in enumerate(zip(edges[::2], edges[1::2])):
                a.axvspan(arc[i0], arc[min(i1, len(arc) - 1)], color="0.88", lw=0, zorder=0,
                          label=f"near a corner (radius < {CORNER_RADIUS_PX:.0f} px)" if j == 0 and a is ax else None)
        for label, b, col, ls in items:
            Y = running_mean(b.cont[:, lap], smooth)
            m = Y.mean(axis=0)
            half = 1.96 * Y.std(axis=0, ddof=1) / math.sqrt(Y.shape[0]) if Y.shape[0] > 1 else 0 * m
            ax.fill_between(arc, m - half, m + half, color=col, alpha=0.2, lw=0)
            ax.plot(arc, m, color=col, lw=1.2, ls=ls, label=f"{label} (mean over {b.n} seeds, 95 % CI band)")
        ax2 = ax.twinx()
        ax2.plot(arc, kap, color="0.45", lw=0.8, ls=":")
        ax2.set_ylabel("|curvature| (1/px, dotted)", color="0.4")
        ax2.grid(False)
        ax2.spines["right"].set_visible(True)
        ax.set_ylabel("contour error (px)")
        ax.set_title(title + f" (running mean over {smooth} samples = {smooth * 1.2:.0f} px of path)")
        ax.legend(loc="upper left", ncol=3)
        (la, ba, _, _), (lb, bb, _, _) = items[0], items[-1]
        D = running_mean(bb.cont[:, lap] - ba.cont[:, lap], smooth)
        m = D.mean(axis=0)
        half = 1.96 * D.std(axis=0, ddof=1) / math.sqrt(D.shape[0]) if D.shape[0] > 1 else 0 * m
        axd.fill_between(arc, m - half, m + half, color="0.4", alpha=0.25, lw=0, label="95 % CI (paired)")
        axd.plot(arc, m, color="k", lw=1.0, label=f"{lb} − {la}")
        axd.axhline(0, color="k", lw=0.6)
        axd.set_ylabel("difference (px)")
        axd.set_xlim(0, info.length)
        axd.set_xlabel("arc length along the desired contour from the start point (px), lap 2")
        axd.legend(loc="lower left", ncol=2)
        fig.tight_layout()
        return save(fig, path)
