"""Study ``pi_vs_smc`` (paper Fig. 6, 7, 8): PI vs SMC-tanh with a fixed depth.

Desired vs actual contour with a zoom on the sharpest corner, mean and max
tracking / contour errors over many seeds with 95 % CIs, and where on the
contour (near which corner) the difference arises. The PI gains are the
small-signal linearisation of the hand SMC-tanh.
"""

from __future__ import annotations

from .base import CATEGORIES, LABELS, Context, StudyResult, gains_jsonable
from .corners import CORNER_AFTER_PX, CORNER_BEFORE_PX, CORNER_RADIUS_PX, corner_breakdown, per_corner
from .figures import along_path_figure, bar_figure, colors, contour_figure
from .stats import ci95, claim_verdict, paired, summarize, verdict
from .tables import fmt, fmt_diff, fmt_gains, img, metric_rows, per_corner_table, table

NAME = "pi_vs_smc"


def run(ctx: Context) -> StudyResult:
    C = colors()
    figs = {}
    sc = ctx.scenario("smc_tanh/fixed")
    smc, pi = ctx.base("smc_tanh"), ctx.base("pi")
    res = {"setup": "fixed depth (0.85 × nominal: a 15 % error), σ = 0.5 px, delay 1 frame; PI gains = small-signal "
                    "linearisation of the hand SMC-tanh (K_p = k + K_s K_b, K_i = k K_s K_b)",
           "gains": {"smc": gains_jsonable({"smc.k": sc.smc.k, "smc.Ks": sc.smc.Ks, "smc.Kb": sc.smc.Kb}),
                     "pi": gains_jsonable({"pi.Kp": sc.pi.Kp, "pi.Ki": sc.pi.Ki})},
           "pi": summarize(pi), "smc": summarize(smc),
           "smc_minus_pi": {k: paired(smc.m[k], pi.m[k]) for k in CATEGORIES + ("tracking_rms", "contour_rms")}}
    res["verdicts"] = {k: verdict(res["smc_minus_pi"][k]) for k in CATEGORIES}
    cb_s, cb_p = corner_breakdown(sc, smc), corner_breakdown(sc, pi)
    res["corners"] = {
        "definition": f"lap-2 samples within −{CORNER_BEFORE_PX:.0f}/+{CORNER_AFTER_PX:.0f} px of arc length of a "
                      f"portion with radius of curvature < {CORNER_RADIUS_PX:.0f} px",
        "fraction_near_corner": cb_s["fraction_near_corner"],
        "pi": {k: ci95(v) for k, v in cb_p.items() if k not in ("fraction_near_corner", "per_corner")},
        "smc": {k: ci95(v) for k, v in cb_s.items() if k not in ("fraction_near_corner", "per_corner")},
        "smc_minus_pi": {k: paired(cb_s[k], cb_p[k]) for k in ("contour_corner", "contour_straight",
                                                               "tracking_corner", "tracking_straight")},
        "per_corner_smc_minus_pi": per_corner(sc, smc, pi),
    }
    ctx.status("figures 6-8")
    p6 = contour_figure(ctx, sc, pi, "PI", C["pi"], ctx.fig_path("fig6_pi_contour.png"))
    figs["fig6"] = ctx.figure(p6, "Fig. 6 analogue: PI, fixed depth — desired vs actual contour (lap 2), zoom on the "
                                  "sharpest corner.")
    p7 = contour_figure(ctx, sc, smc, "SMC-tanh", C["smc_tanh"], ctx.fig_path("fig7_smc_contour.png"))
    figs["fig7"] = ctx.figure(p7, "Fig. 7 analogue: SMC-tanh, fixed depth — desired vs actual contour (lap 2), "
                                  "zoom on the sharpest corner.")
    p8 = bar_figure([("PI", pi, C["pi"], None), ("SMC-tanh", smc, C["smc_tanh"], None)], CATEGORIES,
                    ctx.fig_path("fig8_pi_vs_smc.png"),
                    f"Fig. 8 analogue: PI vs SMC-tanh, fixed depth, lap 2, {smc.n} seeds (bars: mean, whiskers: "
                    f"95 % CI; subtitles: paired difference)", ref=0, cmp=1)
    figs["fig8"] = ctx.figure(p8, f"Fig. 8 analogue: average tracking and contour errors (mean and max over lap 2) of "
                                  f"PI and SMC-tanh over {smc.n} seeds with 95 % CIs.")
    pa = along_path_figure(ctx, sc, [("PI", pi, C["pi"], "-"), ("SMC-tanh", smc, C["smc_tanh"], "-")],
                           ctx.fig_path("contour_error_along_path.png"),
                           "Where the contour error arises: PI vs SMC-tanh (fixed depth) along the contour")
    figs["along_path"] = ctx.figure(pa, "Contour error against position on the contour (lap 2, mean over seeds, "
                                        "corners shaded) and the paired difference SMC-tanh − PI.")
    return StudyResult(res, figs)


def claims(st: dict) -> list:
    """The paper's claims on PI vs SMC (Fig. 6/7/8) from this study's numbers."""
    out = []
    if st:
        v = st["verdicts"]
        out.append({"id": "smc_beats_pi", "claim": "SMC outperforms the PI visual-loop controller in all categories "
                                                   "(Fig. 8: tracking and contour error, mean and max), fixed depth",
                    "condition": "hand gains, PI = linearised SMC", "verdict": claim_verdict(v), "per_category": v,
                    "numbers": {k: st["smc_minus_pi"][k] for k in CATEGORIES}})
        cd = st["corners"]["smc_minus_pi"]
        rc, rs = cd["contour_corner"].get("rel_pct"), cd["contour_straight"].get("rel_pct")
        pc = st["corners"].get("per_corner_smc_minus_pi", [])
        per = {}
        for c in pc:
            per[f"corner {c['corner']} (r = {c['radius_px']:.0f} px)"] = verdict(c["a_minus_b"])
            per[f"corner {c['corner']} error peak"] = verdict(c["peak_a_minus_b"])
        out.append({"id": "smc_better_at_corners", "claim": "SMC yields a significantly smaller contour error around "
                                                            "the portion of the contour with large curvature "
                                                            "(Fig. 6/7)",
                    "condition": "hand gains; every corner (radius < 40 px) separately",
                    "verdict": claim_verdict(per) if per else {"better": "holds", "tie": "does not hold",
                                                               "worse": "does not hold", "n/a": "n/a"}[
                        verdict(cd["contour_corner"])],
                    "per_category": per, "per_corner": pc,
                    "advantage_larger_at_corners": bool(rc is not None and rs is not None and rc < rs),
                    "numbers": cd})
    return out


def section(st: dict, figs: dict) -> list:
    """This study's part of report.md."""
    L = []
    L.append("## PI vs SMC-tanh, fixed depth (Fig. 6, 7, 8)\n")
    L.append(f"Setup: {st['setup']}. Gains: SMC {fmt_gains(st['gains']['smc'])}; PI "
             f"{fmt_gains(st['gains']['pi'])}. "
             f"{st['smc']['n_seeds']} seeds (the paper: 10 runs).\n")
    L.append(img(figs, "fig6") + "\n" + img(figs, "fig7"))
    L.append(img(figs, "fig8"))
    L.append(table(metric_rows({"PI": st["pi"], "SMC-tanh": st["smc"]}) ,
                   ["lap 2 (px)", "PI", "SMC-tanh"]))
    L.append("Paired difference SMC − PI:\n")
    L.append(table([[LABELS[k], fmt_diff(st["smc_minus_pi"][k]), st["verdicts"].get(k, "")]
                    for k in CATEGORIES], ["", "SMC − PI", "SMC is"]))
    co = st["corners"]
    L.append(f"Where: {co['definition']} ({100 * co['fraction_near_corner']:.0f} % of lap 2).\n")
    L.append(table([[k.replace("_", " "), fmt(co["pi"][k]), fmt(co["smc"][k]), fmt_diff(co["smc_minus_pi"][k])]
                    for k in ("contour_corner", "contour_straight", "tracking_corner", "tracking_straight")],
                   ["mean error (px)", "PI", "SMC-tanh", "SMC − PI"]))
    if co.get("per_corner_smc_minus_pi"):
        L.append("Per corner (lap-2 mean contour error near each corner region):\n")
        L.append(per_corner_table(co["per_corner_smc_minus_pi"], "PI", "SMC-tanh"))
    L.append(img(figs, "along_path"))
    return L
