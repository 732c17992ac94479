"""Study ``robustness`` (beyond the paper): image noise, measurement delay,
focal-length error and outliers, for PI and SMC-tanh with the hand gains and
with the gains of the tuning study (tuned at the defaults); on the focal-length
sweep also with the gains of ``tune(robust=True)`` (tuned under calibration
uncertainty, CVaR), checked point by point against the hand gains."""

from __future__ import annotations

import numpy as np

from .. import sim as _sim
from .base import LABELS, UNSTABLE_FACTOR, Context, StudyResult, gains_jsonable, with_mu_scale, with_noise
from .figures import colors, pyplot, save, style
from .stats import ci95, paired, verdict
from .tables import fmt, img, table
from .tuning import robust_tuned_gains, tuned_gains, tuned_scenario

NAME = "robustness"
LABELS_CTRL = {"pi": "PI", "smc_tanh": "SMC-tanh"}


def run(ctx: Context) -> StudyResult:
    C = colors()
    plt = pyplot()
    s = ctx.s
    figs = {}
    tuned = tuned_gains(ctx)
    variants = {"PI (hand)": ("pi", None)}
    if "pi" in tuned:
        variants["PI (tuned)"] = ("pi", tuned["pi"].gains_after)
    variants["SMC-tanh (hand)"] = ("smc_tanh", None)
    if "smc_tanh" in tuned:
        variants["SMC-tanh (tuned)"] = ("smc_tanh", tuned["smc_tanh"].gains_after)
    robust = {f"{LABELS_CTRL[c]} (tuned, robust)": (c, r.gains_after) for c, r in robust_tuned_gains(ctx).items()}

    def scen(ctrl, gains, config):
        return tuned_scenario(ctx, ctrl, gains, config) if gains else ctx.scenario(config)

    sweeps = {"noise": ("image noise σ (px)", list(s.noise_px)), "delay": ("measurement delay (visual steps of 20 ms)",
                                                                           list(s.delays)),
              "focal": ("model focal length / true (μ̂/μ)", list(s.mu_scales)),
              "outliers": ("outlier probability per frame (20 px)", list(s.outlier_probs))}
    res = {"setup": f"fixed depth, {s.n_sweep} seeds per point (same seeds everywhere); defaults σ = 0.5 px, delay 1, "
                    f"μ̂/μ = 1, no outliers; tuned gains from the tuning study (tuned at the defaults)",
           "variants": {k: {"controller": c, "gains": gains_jsonable(g) if g else "hand"} for k, (c, g) in
                        dict(variants, **robust).items()}}
    data = {}
    for sw, (_, values) in sweeps.items():
        data[sw] = {}
        for vname, (ctrl, gains) in (dict(variants, **robust) if sw == "focal" else variants).items():
            rows = []
            for v in values:
                if sw == "delay":
                    if ctrl not in s.delay_controllers and v != _sim.DEFAULTS["delay_steps"]:
                        continue
                    config = f"{ctrl}/fixed" if v == _sim.DEFAULTS["delay_steps"] else f"{ctrl}/fixed/delay={v}"
                    sc = scen(ctrl, gains, config)
                else:
                    config = f"{ctrl}/fixed"
                    sc = scen(ctrl, gains, config)
                    sc = {"noise": lambda: with_noise(sc, sigma_px=v), "focal": lambda: with_mu_scale(sc, v),
                          "outliers": lambda: with_noise(sc, outlier_prob=v)}[sw]()
                b = ctx.evaluate(sc, f"{sw} {v} {vname}", n=s.n_sweep, series=False, config=config)
                rows.append({"value": v, "contour_rms": ci95(b.m["contour_rms"]), "tracking_rms":
                             ci95(b.m["tracking_rms"]), "contour_max": ci95(b.m["contour_max"]),
                             "tracking_max": ci95(b.m["tracking_max"]), "n_nonfinite": int((~b.finite).sum()),
                             "_contour_rms": b.m["contour_rms"], "_tracking_max": b.m["tracking_max"]})
            data[sw][vname] = rows
    # A point is "unstable" when its mean is over UNSTABLE_FACTOR × the best variant's at the same value
    # (e.g. the hand PI at 3 frames of delay); the figure draws it as an arrow at the top.
    for sw, d in data.items():
        for metric in ("contour_rms", "tracking_max"):
            best = {}
            for rows in d.values():
                for r in rows:
                    if r[metric]["mean"] is not None:
                        best[r["value"]] = min(best.get(r["value"], np.inf), r[metric]["mean"])
            for rows in d.values():
                for r in rows:
                    m = r[metric]["mean"]
                    r.setdefault("unstable", False)
                    if m is None or r["n_nonfinite"] or m > UNSTABLE_FACTOR * best[r["value"]]:
                        r["unstable"] = True
    res["unstable_rule"] = (f"mean over {UNSTABLE_FACTOR:g}× the best variant's at the same value, or a "
                            f"non-finite run")
    # Paired SMC − PI at each sweep point (hand and tuned pairs).
    pairs = {"hand": ("SMC-tanh (hand)", "PI (hand)"), "tuned": ("SMC-tanh (tuned)", "PI (tuned)")}
    res["smc_minus_pi"] = {}
    for sw in sweeps:
        res["smc_minus_pi"][sw] = {}
        for pname, (a, b) in pairs.items():
            if a not in data[sw] or b not in data[sw]:
                continue
            rb = {r["value"]: r for r in data[sw][b]}
            res["smc_minus_pi"][sw][pname] = [
                {"value": r["value"], "contour_rms": paired(r["_contour_rms"], rb[r["value"]]["_contour_rms"]),
                 "tracking_max": paired(r["_tracking_max"], rb[r["value"]]["_tracking_max"]),
                 "unstable": [n for n, x in ((a, r), (b, rb[r["value"]])) if x["unstable"]]}
                for r in data[sw][a] if r["value"] in rb]
    # tune(robust=True) vs the hand gains at every focal-length point (the check)
    res["robust_vs_hand"] = {}
    for vname, (ctrl, _) in robust.items():
        hand = {r["value"]: r for r in data["focal"][f"{LABELS_CTRL[ctrl]} (hand)"]}
        pts = [{"value": r["value"], "contour_rms": paired(r["_contour_rms"], hand[r["value"]]["_contour_rms"])}
               for r in data["focal"][vname]]
        res["robust_vs_hand"][ctrl] = {"points": pts, "no_worse_everywhere": bool(all(
            p["contour_rms"]["diff"] <= 0 for p in pts))}
    res["sweeps"] = {sw: {vn: [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
                          for vn, rows in d.items()} for sw, d in data.items()}
    ctx.status("robustness figure")
    look = {"PI (hand)": (C["pi"], "--", "o", "none"), "SMC-tanh (hand)": (C["smc_tanh"], "--", "s", "none"),
            "PI (tuned)": (C["pi"], "-", "o", None), "SMC-tanh (tuned)": (C["smc_tanh"], "-", "s", None),
            "PI (tuned, robust)": (C["pi"], ":", "^", None), "SMC-tanh (tuned, robust)": (C["smc_tanh"], ":", "D", None)}
    with style():
        fig, axes = plt.subplots(2, 4, figsize=(15, 6.4), squeeze=False)
        for j, (sw, (xlabel, _)) in enumerate(sweeps.items()):
            for i, metric in enumerate(("contour_rms", "tracking_max")):
                ax = axes[i, j]
                top = max([r[metric]["mean"] for rows in data[sw].values() for r in rows
                           if r[metric]["mean"] is not None and not r["unstable"]] or [1.0])
                for vname, rows in data[sw].items():
                    col, ls, mk, mfc = look[vname]
                    ok = [r for r in rows if r[metric]["mean"] is not None and not r["unstable"]]
                    if ok:
                        ax.errorbar([r["value"] for r in ok], [r[metric]["mean"] for r in ok],
                                    yerr=[r[metric]["ci95"] or 0 for r in ok], color=col, ls=ls, marker=mk,
                                    mfc=mfc or col, ms=4.5, lw=1.3, capsize=2.5, label=vname)
                    for r in rows:
                        if r["unstable"]:
                            val = r[metric]["mean"]
                            ax.annotate(f"{vname}: unstable\n({val:.0f} px)" if val is not None else
                                        f"{vname}: non-finite", xy=(r["value"], top * 1.12),
                                        xytext=(r["value"], top * 0.9), ha="right", fontsize=7, color=col,
                                        arrowprops=dict(arrowstyle="->", color=col, lw=1))
                ax.set_xlabel(xlabel)
                ax.set_ylabel(f"{LABELS[metric]} (px)")
                if metric == "tracking_max" and sw == "outliers":
                    import matplotlib.ticker as mticker

                    ax.set_yscale("log")
                    # A 1-2-5 ladder: matplotlib's default minor labels overlap near each decade.
                    ax.yaxis.set_major_locator(mticker.FixedLocator([0.5, 1, 2, 5, 10, 20, 50, 100, 200]))
                    ax.yaxis.set_major_formatter(mticker.FormatStrFormatter("%g"))
                    ax.yaxis.set_minor_formatter(mticker.NullFormatter())
                    ax.set_ylim(top=top * 1.4)
                else:
                    ax.set_ylim(top=top * 1.15)
        axes[0, 0].legend(loc="upper left")
        if robust:
            axes[0, 2].legend(loc="upper center", fontsize=7)
        fig.suptitle(f"Robustness, fixed depth, {s.n_sweep} seeds per point (mean ± 95 % CI); top: lap-2 RMS contour "
                     f"error, bottom: lap-2 max tracking error", fontsize=10.5)
        fig.tight_layout()
        p = save(fig, ctx.fig_path("robustness.png"))
    figs["robustness"] = ctx.figure(p, "Robustness sweeps over image noise, measurement delay, focal-length error and "
                                       "outliers for hand and tuned PI and SMC-tanh.")
    return StudyResult(res, figs)


def section(rb: dict, figs: dict) -> list:
    """This study's part of report.md."""
    L = []
    L.append("## Beyond the paper: robustness (noise, delay, focal length, outliers)\n")
    L.append(f"Setup: {rb['setup']}.\n")
    L.append(img(figs, "robustness"))
    for sw, d in rb["sweeps"].items():
        vals = sorted({r["value"] for rows in d.values() for r in rows})
        rows = [[vn] + [next((fmt(r["contour_rms"]) + (" (unstable)" if r.get("unstable") else "")
                              for r in rows_ if r["value"] == v), "—") for v in vals]
                for vn, rows_ in d.items()]
        L.append(f"**{sw}** — lap-2 RMS contour error (px):\n")
        L.append(table(rows, ["", *[f"{v:g}" for v in vals]]))
        if any("—" in row for row in rows):
            L.append("(— : not run at this level; `reproduce --quick` sweeps the delay for SMC-tanh only, the full "
                     "run for PI too.)\n")
        for pname, lst in rb["smc_minus_pi"].get(sw, {}).items():
            L.append(f"SMC − PI ({pname}), contour RMS: " + "; ".join(
                f"{r['value']:g}: {r['contour_rms']['rel_pct']:+.1f} % ({verdict(r['contour_rms'])}"
                + (f"; unstable: {', '.join(r['unstable'])}" if r.get("unstable") else "") + ")"
                for r in lst if r["contour_rms"]["rel_pct"] is not None) + "\n")
        L.append("\n")
    for ctrl, rv in rb.get("robust_vs_hand", {}).items():
        L.append(f"**{LABELS_CTRL[ctrl]} tuned with `robust=True` − hand gains** (contour RMS, paired) at μ̂/μ = " + "; ".join(
            f"{p['value']:g}: {p['contour_rms']['rel_pct']:+.1f} %" for p in rv["points"]
            if p["contour_rms"]["rel_pct"] is not None)
                 + f" — {'no worse than the hand gains at every point' if rv['no_worse_everywhere'] else 'worse than the hand gains somewhere'}.\n")
    return L
