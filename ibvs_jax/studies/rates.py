"""Study ``rates`` (beyond the paper; its open question): the dual-rate loop
(50 Hz visual / 1 kHz joint) vs single-rate loops, both at 50 Hz (joint PI
re-designed, visual gain re-selected on separate seeds) and both at 1 kHz (a
1 kHz camera, with a noise-equivalent control)."""

from __future__ import annotations

import math

import numpy as np

from .. import sim as _sim
from .base import (CATEGORIES, SELECT_SEED, UNSTABLE_FACTOR, Context, StudyResult, joint_gains_for, scale_visual_gains,
                   with_noise)
from .figures import bar_figure, pyplot, save, style
from .stats import ci95, paired, summarize
from .tables import fmt, fmt_diff, img, metric_rows, table

NAME = "rates"


def run(ctx: Context) -> StudyResult:
    plt = pyplot()
    s = ctx.s
    figs = {}
    dual = ctx.base("smc_tanh")
    res = {"setup": "SMC-tanh (hand gains), fixed depth, σ = 0.5 px per frame. Dual rate (the paper's): camera and "
                    "visual loop 50 Hz, joint velocity PI 1 kHz (designed for a 30 Hz crossover). Single rate 50 Hz: "
                    "the joint PI also runs every 20 ms (torque held 20 ms, dynamics still integrated at 1 ms); its "
                    "gains are redesigned by the same rule for a lower crossover and the visual-loop bandwidth is "
                    "scaled, both chosen on separate selection seeds (a fair, re-tuned single-rate loop). Single "
                    "rate 1 kHz: a 1 kHz camera and visual loop (per-frame noise unchanged, so 20× more frames to "
                    "average), with 1 frame (1 ms) or 20 frames (20 ms, the dual-rate latency) of latency.",
           "dual": summarize(dual)}
    # 50 Hz single rate: grid over the joint crossover × visual gain scale (leaf changes: one compile).
    out = {"dual rate (50 Hz / 1 kHz)": dual}
    grid = []
    if s.sr50_crossover_hz and s.sr50_gain_scale:
        base = ctx.scenario("smc_tanh/fixed/rate=50")
        naive = ctx.evaluate(base, "50 Hz, dual-rate joint gains", n=s.chunk, seed=SELECT_SEED, series=False,
                             config="smc_tanh/fixed/rate=50")
        res["single50_naive"] = {"note": "joint PI gains of the 1 kHz design run at 50 Hz", **summarize(naive)}
        for fc in s.sr50_crossover_hz:
            for a in s.sr50_gain_scale:
                sc = scale_visual_gains(joint_gains_for(base, fc), a)
                b = ctx.evaluate(sc, f"50 Hz grid {fc} Hz × {a}", n=s.chunk, seed=SELECT_SEED, series=False)
                st = ci95(b.m["contour_rms"])
                grid.append({"crossover_hz": fc, "gain_scale": a, "contour_rms": st, "n_nonfinite": st["n_nonfinite"]})
        res["single50_grid"] = grid
        ok = [g for g in grid if g["contour_rms"]["mean"] is not None and g["n_nonfinite"] == 0]
        if ok:
            best = min(ok, key=lambda g: g["contour_rms"]["mean"])
            sc = scale_visual_gains(joint_gains_for(base, best["crossover_hz"]), best["gain_scale"])
            b50 = ctx.evaluate(sc, "single-rate 50 Hz (re-tuned)")
            res["single50"] = {"crossover_hz": best["crossover_hz"], "gain_scale": best["gain_scale"],
                               **summarize(b50),
                               "minus_dual": {k: paired(b50.m[k], dual.m[k]) for k in CATEGORIES + ("contour_rms",
                                                                                                    "tracking_rms")}}
            out["single 50 Hz (re-tuned)"] = b50
    else:
        res["note"] = f"single-rate loops not run at level {s.level!r}"
    def add(key, label, b):
        res[key] = {"label": label, **summarize(b),
                    "minus_dual": {k: paired(b.m[k], dual.m[k]) for k in CATEGORIES + ("contour_rms", "tracking_rms")}}
        out[label] = b

    if "single50" in res:
        res["single50"]["label"] = "single 50 Hz (re-tuned)"
    sigma = _sim.DEFAULTS["sigma_px"]
    for lat in s.sr1k_latency_steps:
        name = f"smc_tanh/fixed/rate=1k/lat={lat}"
        b = ctx.evaluate(ctx.scenario(name), f"single-rate 1 kHz, latency {lat} ms", config=name)
        add(f"single1k_lat{lat}", f"single 1 kHz, {lat} ms latency", b)
    if s.sr1k_latency_steps:
        # Control: the same noise power per second as the 50 Hz camera (σ·√20 per 1 kHz frame), so the
        # 1 kHz camera's advantage is not just averaging 20× more frames.
        lat = max(s.sr1k_latency_steps)
        sig = sigma * math.sqrt(0.02 / 0.001)
        b = ctx.evaluate(with_noise(ctx.scenario(f"smc_tanh/fixed/rate=1k/lat={lat}"), sigma_px=sig),
                         "single-rate 1 kHz, noise-equivalent")
        add(f"single1k_lat{lat}_noise_equiv", f"single 1 kHz, {lat} ms, σ = {sig:.2f} px", b)
        res[f"single1k_lat{lat}_noise_equiv"]["note"] = (
            f"σ = {sig:.2f} px per 1 kHz frame: the same noise power per second as σ = {sigma:g} px at 50 Hz")
    ctx.status("rates figure")
    cols = ["#1b9e77", "#7570b3", "#e7298a", "#66a61e", "#e6ab02"]
    groups = [(k, b, cols[i % len(cols)], None) for i, (k, b) in enumerate(out.items())]
    p = bar_figure(groups, CATEGORIES, ctx.fig_path("rates_dual_vs_single.png"),
                   f"Dual-rate vs single-rate loops (SMC-tanh, fixed depth, {dual.n} seeds; in brackets: paired "
                   f"difference to the dual-rate loop)", rel_to=0)
    figs["rates"] = ctx.figure(p, "Dual-rate (50 Hz visual / 1 kHz joint) vs single-rate loops.")
    if len(grid) > 1:
        with style():
            fig, ax = plt.subplots(figsize=(5.2, 3.4))
            fcs, als = list(s.sr50_crossover_hz), list(s.sr50_gain_scale)
            Z = np.full((len(als), len(fcs)), np.nan)
            for g in grid:
                if g["n_nonfinite"] == 0 and g["contour_rms"]["mean"] is not None:
                    Z[als.index(g["gain_scale"]), fcs.index(g["crossover_hz"])] = g["contour_rms"]["mean"]
            from matplotlib.colors import LogNorm

            zmin = np.nanmin(Z) if np.isfinite(Z).any() else 1.0
            im = ax.imshow(Z, cmap="viridis_r", aspect="auto", origin="lower", norm=LogNorm())
            for i in range(len(als)):
                for j in range(len(fcs)):
                    z = Z[i, j]
                    bad = not np.isfinite(z) or z > UNSTABLE_FACTOR * zmin
                    ax.text(j, i, (f"unstable\n({z:.0f})" if np.isfinite(z) else "non-finite") if bad else f"{z:.2f}",
                            ha="center", va="center", fontsize=7.5,
                            color="w" if np.isfinite(z) and z > np.sqrt(zmin * np.nanmax(Z)) else "k")
            ax.set_xticks(range(len(fcs)), [f"{f:g}" for f in fcs])
            ax.set_yticks(range(len(als)), [f"{a:g}" for a in als])
            ax.set_xlabel("joint PI crossover at 50 Hz (Hz)")
            ax.set_ylabel("visual gain scale α")
            ax.grid(False)
            fig.colorbar(im, ax=ax, label="lap-2 RMS contour error (px, log)")
            ax.set_title(f"Single-rate 50 Hz: selection grid ({s.chunk} selection seeds)")
            fig.tight_layout()
            pg = save(fig, ctx.fig_path("rates_single50_grid.png"))
        figs["rates_grid"] = ctx.figure(pg, "Selection of the single-rate 50 Hz joint and visual gains (selection "
                                            "seeds).")
    return StudyResult(res, figs)


def section(ra: dict, figs: dict) -> list:
    """This study's part of report.md."""
    L = []
    L.append("## Beyond the paper: dual-rate vs single-rate loops\n")
    L.append(f"{ra['setup']}\n")
    L.append(img(figs, "rates") + "\n" + img(figs, "rates_grid"))
    groups = {"dual-rate": ra["dual"]}
    variants = [k for k, v in ra.items() if isinstance(v, dict) and "label" in v and "minus_dual" in v]
    for k in variants:
        lab = ra[k]["label"]
        if k == "single50":
            lab += f": joint {ra[k]['crossover_hz']:g} Hz, α = {ra[k]['gain_scale']:g}"
        groups[lab] = ra[k]
    L.append(table(metric_rows(groups), ["lap 2 (px)"] + list(groups)))
    nv = ra.get("single50_naive")
    if nv:
        L.append(f"Single rate at 50 Hz with the 1 kHz joint gains unchanged: {nv['n_nonfinite']} of "
                 f"{nv['n_seeds']} runs non-finite; contour RMS {fmt(nv['contour_rms'])} px.\n")
    if ra.get("note"):
        L.append(f"{ra['note']}.\n")
    for k in variants:
        L.append(f"* {ra[k]['label']} − dual-rate: contour RMS {fmt_diff(ra[k]['minus_dual']['contour_rms'])}; "
                 f"tracking max {fmt_diff(ra[k]['minus_dual']['tracking_max'])}"
                 + (f" ({ra[k]['note']})" if ra[k].get("note") else "") + "\n")
    L.append("\n")
    return L
