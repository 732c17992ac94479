"""Study ``observer`` (paper Fig. 9, 10, 11): SMC-tanh with the fixed depth vs
the depth observer.

Errors against time, averages, Ẑ against Z; noise-free runs, and two controls
at equal effective feedback gain (a calibrated fixed depth; the observer with
k, K_s scaled like the 15 %-short fixed depth scales them).
"""

from __future__ import annotations

import numpy as np

from .. import sim as _sim
from .base import CATEGORIES, LABELS, Context, StudyResult, lap2, like, scale_visual_gains, with_noise
from .figures import bar_figure, colors, pyplot, save, shade_lap2, style, time_band
from .stats import ci95, claim_verdict, paired, summarize, verdict
from .tables import fmt, fmt_diff, img, metric_rows, table

NAME = "observer"


def run(ctx: Context) -> StudyResult:
    C = colors()
    plt = pyplot()
    figs = {}
    sc = ctx.scenario("smc_tanh/fixed")
    fixed, obs = ctx.base("smc_tanh"), ctx.base("smc_tanh", "observer")
    res = {"setup": "SMC-tanh (hand gains), σ = 0.5 px; fixed depth = 0.85 × nominal; observer (eq. 12-16, commanded "
                    "feature as input, eq. 16) started from the same value",
           "fixed": summarize(fixed), "observer": summarize(obs),
           "observer_minus_fixed": {k: paired(obs.m[k], fixed.m[k]) for k in CATEGORIES + ("tracking_rms",
                                                                                           "contour_rms")}}
    res["verdicts"] = {k: verdict(res["observer_minus_fixed"][k]) for k in CATEGORIES}
    # Noise-free: isolates the depth effect from noise amplification (a leaf change, same compiles).
    f0 = ctx.evaluate(with_noise(ctx.scenario("smc_tanh/fixed"), sigma_px=0.0), "fixed, σ = 0", n=ctx.s.chunk,
                      series=False)
    o0 = ctx.evaluate(with_noise(ctx.scenario("smc_tanh/observer"), sigma_px=0.0), "observer, σ = 0",
                      n=ctx.s.chunk, series=False)
    res["noise_free"] = {"fixed": summarize(f0), "observer": summarize(o0),
                         "observer_minus_fixed": {k: paired(o0.m[k], f0.m[k]) for k in CATEGORIES},
                         "note": "σ = 0 and no faults: every seed is the same deterministic run (CI 0)"}
    # Controls (leaf changes): the 15 %-short fixed depth also scales the whole command by ≈ 0.85
    # (a lower loop gain that amplifies noise less). (i) a calibrated fixed depth (the true depth at the
    # image centre); (ii) the observer with the feedback gains k, K_s scaled by 0.85 (≈ the same
    # effective feedback gain as the short fixed depth, exact feed-forward).
    nominal = float(sc.fixed_depth) / _sim.DEFAULTS["fixed_depth_factor"]
    fcal = ctx.evaluate(sc.replace(fixed_depth=like(sc.fixed_depth, nominal)), "fixed depth, calibrated",
                        series=False)
    og = ctx.evaluate(scale_visual_gains(ctx.scenario("smc_tanh/observer"), _sim.DEFAULTS["fixed_depth_factor"]),
                      "observer, feedback gains × 0.85", series=False)
    res["controls"] = {
        "fixed_calibrated": {"fixed_depth_m": nominal, **summarize(fcal),
                             "minus_fixed": {k: paired(fcal.m[k], fixed.m[k]) for k in CATEGORIES}},
        "observer_gain085": {"note": "observer, k and K_s × 0.85", **summarize(og),
                             "minus_fixed": {k: paired(og.m[k], fixed.m[k]) for k in CATEGORIES},
                             "minus_observer": {k: paired(og.m[k], obs.m[k]) for k in CATEGORIES}},
    }
    N = sc.path.n_segments
    lap_o = lap2(obs, N)
    res["depth"] = {
        "fixed_depth_m": float(sc.fixed_depth),
        "true_depth_lap2_m": {"min": float(obs.z_true[:, lap_o].min()), "max": float(obs.z_true[:, lap_o].max())},
        "observer_rel_err_lap2": ci95(obs.m["depth_err_mean"]),
        "fixed_rel_err_lap2": ci95(fixed.m["depth_err_mean"]),
        "observer_rel_err_end_lap2": ci95(obs.m["depth_err_final"]),
    }
    ctx.status("figures 9-11")
    for key, field, fname, what in (("fig9", "track", "fig9_tracking_error_time.png", "tracking error"),
                                    ("fig10", "cont", "fig10_contour_error_time.png", "contour error")):
        with style():
            fig, axes = plt.subplots(2, 1, figsize=(11, 5.4), sharex=True, sharey=True)
            for ax, (lab, b, col) in zip(axes, (("(a) fixed depth", fixed, C["fixed"]),
                                                ("(b) depth observer", obs, C["observer"]))):
                shade_lap2(ax, b, N)
                time_band(ax, b.t, getattr(b, field), col, lab)
                mk = "tracking" if field == "track" else "contour"
                ax.set_title(f"{lab}: lap-2 {what} mean {fmt(ci95(b.m[mk + '_mean']))} px, "
                             f"max {fmt(ci95(b.m[mk + '_max']))} px ({b.n} seeds, 95 % CI)", loc="left")
                ax.set_ylabel(f"{what} (px)")
                ax.legend(loc="upper right", ncol=3)
            top = np.percentile(np.concatenate([getattr(fixed, field)[:, 25:], getattr(obs, field)[:, 25:]]), 99.9)
            axes[0].set_ylim(0, top * 1.15)
            axes[1].set_xlabel("time (s); shaded: lap 2, where the metrics are taken")
            fig.suptitle(f"Fig. {key[3:]} analogue: {what} against time, SMC-tanh, fixed depth vs depth observer")
            fig.tight_layout()
            p = save(fig, ctx.fig_path(fname))
        figs[key] = ctx.figure(p, f"Fig. {key[3:]} analogue: {what} against time for (a) the fixed depth and (b) "
                                  f"the depth observer (SMC-tanh).")
    p11 = bar_figure([("fixed depth (0.85 Z)", fixed, C["fixed"], None),
                      ("depth observer", obs, C["observer"], None),
                      ("control: fixed depth, calibrated", fcal, C["fixed"], "//"),
                      ("control: observer, gains × 0.85", og, C["observer"], "//")],
                     CATEGORIES, ctx.fig_path("fig11_observer_vs_fixed.png"),
                     f"Fig. 11 analogue: SMC-tanh with fixed depth vs depth observer, lap 2, {obs.n} seeds "
                     f"(subtitles: paired difference; hatched: controls)", ref=0, cmp=1)
    figs["fig11"] = ctx.figure(p11, "Fig. 11 analogue: average tracking and contour errors with a fixed depth and with "
                                    "the depth observer, 95 % CIs; hatched: a calibrated fixed depth, and the observer "
                                    "with the feedback gains scaled like the short fixed depth scales them.")
    with style():
        fig, (ax, axe) = plt.subplots(2, 1, figsize=(11, 5.0), sharex=True, gridspec_kw=dict(height_ratios=[1.6, 1]))
        t = obs.t
        shade_lap2(ax, obs, N)
        ax.plot(t, obs.z_true[0], color="k", lw=1.4, label="true tip depth Z (seed 0)")
        lo, hi = np.percentile(obs.z_hat, [5, 95], axis=0)
        ax.fill_between(t, lo, hi, color=C["observer"], alpha=0.2, lw=0, label="observer Ẑ, 5–95 % of seeds")
        ax.plot(t, obs.z_hat[0], color=C["observer"], lw=1.1, label="observer Ẑ (seed 0)")
        ax.axhline(float(sc.fixed_depth), color=C["fixed"], lw=1.2, ls="--", label="fixed depth (0.85 × nominal)")
        ax.set_ylabel("depth (m)")
        ax.legend(loc="center right", ncol=2, bbox_to_anchor=(1.0, 0.35))
        ax.set_title(f"depth used in the interaction matrix vs true depth (camera tilted 15°); lap-2 relative error: "
                     f"observer {100 * res['depth']['observer_rel_err_lap2']['mean']:.2f} %, "
                     f"fixed {100 * res['depth']['fixed_rel_err_lap2']['mean']:.1f} %", loc="left")
        rel = (obs.z_hat - obs.z_true) / obs.z_true * 100
        time_band(axe, t, rel, C["observer"], "observer", seed0=True)
        axe.plot(t, (float(sc.fixed_depth) - fixed.z_true[0]) / fixed.z_true[0] * 100, color=C["fixed"], lw=1.0,
                 ls="--", label="fixed depth")
        axe.axhline(0, color="k", lw=0.6)
        axe.set_ylabel("(Ẑ − Z)/Z (%)")
        axe.set_xlabel("time (s); shaded: lap 2")
        axe.set_ylim(-17, 5)
        axe.legend(loc="center right", ncol=4, bbox_to_anchor=(1.0, 0.45))
        fig.tight_layout()
        p = save(fig, ctx.fig_path("depth_estimate.png"))
    figs["depth"] = ctx.figure(p, "Depth estimate of the observer against the true tip depth (and the fixed value).")
    return StudyResult(res, figs)


def claims(ob: dict) -> list:
    """The paper's claims on the depth observer (Fig. 11) from this study's numbers."""
    out = []
    if ob:
        v = ob["verdicts"]
        d = ob["observer_minus_fixed"]
        rel = {k: d[k]["rel_pct"] for k in CATEGORIES if d[k]["rel_pct"] is not None}
        track_gain = -np.mean([rel.get("tracking_mean", np.nan), rel.get("tracking_max", np.nan)])
        cont_gain = -np.mean([rel.get("contour_mean", np.nan), rel.get("contour_max", np.nan)])
        overall = claim_verdict(v)
        mainly_tracking = bool(np.isfinite(track_gain) and np.isfinite(cont_gain) and track_gain > cont_gain)
        out.append({"id": "observer_beats_fixed", "claim": "the depth observer slightly outperforms the fixed depth, "
                                                           "especially in the tracking error (Fig. 11)",
                    "condition": "SMC-tanh hand gains, σ = 0.5 px", "verdict": overall, "per_category": v,
                    "mainly_tracking": mainly_tracking,
                    "mean_improvement_pct": {"tracking": float(track_gain), "contour": float(cont_gain)},
                    "noise_free_per_category": {k: verdict(ob["noise_free"]["observer_minus_fixed"][k])
                                                for k in CATEGORIES},
                    "numbers": {k: d[k] for k in CATEGORIES}})
        cg = ob.get("controls", {}).get("observer_gain085")
        if cg:
            dg = cg["minus_fixed"]
            vg = {k: verdict(dg[k]) for k in CATEGORIES}
            out.append({"id": "observer_beats_fixed_equal_gain",
                        "claim": "(the same, at equal effective feedback gain: observer with k, K_s × 0.85)",
                        "condition": "SMC-tanh, σ = 0.5 px", "verdict": claim_verdict(vg), "per_category": vg,
                        "numbers": {k: dg[k] for k in CATEGORIES}})
        d0 = ob["noise_free"]["observer_minus_fixed"]
        v0 = {k: verdict(d0[k]) for k in CATEGORIES}
        out.append({"id": "observer_beats_fixed_noise_free", "claim": "(the same, without image noise)",
                    "condition": "SMC-tanh hand gains, σ = 0", "verdict": claim_verdict(v0), "per_category": v0,
                    "numbers": {k: d0[k] for k in CATEGORIES}})
    return out


def section(ob: dict, figs: dict) -> list:
    """This study's part of report.md."""
    L = []
    L.append("## Fixed depth vs depth observer, SMC-tanh (Fig. 9, 10, 11)\n")
    L.append(f"Setup: {ob['setup']}.\n")
    L.append(img(figs, "fig9") + "\n" + img(figs, "fig10") + "\n" + img(figs, "fig11"))
    L.append(table(metric_rows({"fixed depth": ob["fixed"], "observer": ob["observer"]}),
                   ["lap 2 (px)", "fixed depth", "observer"]))
    L.append(table([[LABELS[k], fmt_diff(ob["observer_minus_fixed"][k]), ob["verdicts"][k],
                     fmt_diff(ob["noise_free"]["observer_minus_fixed"][k])] for k in CATEGORIES],
                   ["", "observer − fixed (σ = 0.5 px)", "observer is", "observer − fixed, noise-free"]))
    co = ob.get("controls")
    if co:
        L.append("Controls (same seeds): a fixed depth that is short by 15 % also scales the command by ≈ 0.85, "
                 "i.e. lowers the loop gain, which amplifies the image noise less.\n")
        L.append(table([[LABELS[k], fmt(ob["fixed"][k]), fmt(ob["observer"][k]),
                         fmt(co["fixed_calibrated"][k]), fmt(co["observer_gain085"][k]),
                         fmt_diff(co["observer_gain085"]["minus_fixed"][k])] for k in CATEGORIES],
                       ["lap 2 (px)", "fixed 0.85 Z", "observer", "fixed, calibrated",
                        "observer, k & K_s × 0.85", "observer ×0.85 − fixed 0.85 Z"]))
    L.append(f"Noise-free runs: {ob['noise_free']['note']}.\n")
    d = ob["depth"]
    L.append(f"Depth: true tip depth on lap 2 {d['true_depth_lap2_m']['min']:.3f}–{d['true_depth_lap2_m']['max']:.3f}"
             f" m; fixed value {d['fixed_depth_m']:.3f} m (relative error {100 * d['fixed_rel_err_lap2']['mean']:.1f}"
             f" % on lap 2); observer relative error on lap 2 {100 * d['observer_rel_err_lap2']['mean']:.2f} ± "
             f"{100 * d['observer_rel_err_lap2']['ci95']:.2f} %, at the end of lap 2 "
             f"{100 * d['observer_rel_err_end_lap2']['mean']:.2f} %.\n")
    L.append(img(figs, "depth"))
    return L
