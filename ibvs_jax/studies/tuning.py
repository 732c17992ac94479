"""Study ``tuning``: gradient-tuned vs hand gains on held-out seeds, for PI and
SMC-tanh tuned by the same tuner on the same loss and seeds (the fair version
of the paper's headline); a second tuning start per controller (the loss has two
basins), a loss with a tracking term, and the CMA-ES comparison
(:mod:`ibvs_jax.studies.cmaes`, full level).

:func:`tuned_gains` is memoised in the :class:`~ibvs_jax.studies.base.Context`:
the robustness study sweeps the same tuned gains.
"""

from __future__ import annotations

import os
import time
from typing import Sequence

import jax
import numpy as np

from .. import batch as _batch
from .. import tuning as _tune
from ..sim import Scenario
from . import cmaes as _cmaes_study
from .base import CATEGORIES, EVAL_SEED, LABELS, TUNE_SEED, Context, StudyResult, gains_jsonable, with_gains
from .corners import corner_breakdown, per_corner
from .figures import along_path_figure, bar_figure, colors, pyplot, save, style
from .stats import ci95, claim_verdict, paired, summarize, verdict
from .tables import fmt, fmt_diff, fmt_gains, img, per_corner_table, table

NAME = "tuning"


def tuned_gains(ctx: Context) -> dict:
    """Gradient-tune PI and SMC-tanh (fixed depth) with the same tuner, loss and seeds (memoised)."""
    if "_tuned" not in ctx._batches:
        s = ctx.s
        ctrls = ("smc_tanh", "pi") if s.tune_steps > 0 else ()
        ctx._batches["_tuned"] = {ctrl: _tune_from(ctx, ctrl, "hand") for ctrl in ctrls}
        ctx._batches["_tuned_restart"] = {ctrl: _tune_from(ctx, ctrl, "low")
                                          for ctrl in (ctrls if s.tune_restart_steps > 0 else ())}
    return ctx._batches["_tuned"]


def _tune_from(ctx: Context, ctrl: str, start: str, loss_w_tracking: float = 0.0):
    """``tune()`` of ``ctrl``/fixed from the hand gains (``start="hand"``: ``tune_steps``
    at ``tune_lr``) or from hand ÷ ``tune_restart_div`` (``"low"``: ``tune_restart_steps``
    at ``tune_restart_lr``); same seeds for every call."""
    s = ctx.s
    base = ctx.scenario(f"{ctrl}/fixed")
    names = _tune.default_gains(base)
    sc = base.replace(loss_w_tracking=float(loss_w_tracking)) if loss_w_tracking else base
    if start == "low":
        sc = with_gains(sc, {n: np.asarray(_tune.get_path(base, n)) / s.tune_restart_div for n in names})
    steps, lr = (s.tune_steps, s.tune_lr) if start == "hand" else (s.tune_restart_steps, s.tune_restart_lr)
    loss = " on contour + tracking" if loss_w_tracking else ""
    ctx.status(f"tuning {ctrl}{loss} ({start} start, {steps} steps × {s.tune_seeds} seeds)")
    return _tune.tune(_replicate_gains(sc, names), steps=steps, n_seeds=s.tune_seeds, val_seeds=s.tune_val, lr=lr,
                      test_seeds=s.tune_val, val_every=max(1, steps // 6), seed=TUNE_SEED, progress=ctx.progress)


def _tracking_weighted(ctx: Context) -> dict | None:
    """Both controllers tuned on contour RMS + w × tracking RMS from the hand gains, and
    the SMC also from the low start; evaluated on the evaluation seeds."""
    s = ctx.s
    if s.tune_tracking_w <= 0 or s.tune_steps <= 0:
        return None
    out = {"setup": f"loss = contour RMS + {s.tune_tracking_w:g} × tracking RMS (lap 2), otherwise as above; "
                    f"hand start {s.tune_steps} steps (lr {s.tune_lr:g}), low start (hand ÷ {s.tune_restart_div:g}) "
                    f"{s.tune_restart_steps} steps (lr {s.tune_restart_lr:g})", "runs": {}}
    batches = {}
    runs = [("pi", "hand"), ("smc_tanh", "hand")] + ([("smc_tanh", "low")] if s.tune_restart_steps > 0 else [])
    for ctrl, start in runs:
        r = _tune_from(ctx, ctrl, start, loss_w_tracking=s.tune_tracking_w)
        b = ctx.batch(f"tuned (contour+tracking, {start} start) {ctrl}/fixed",
                      lambda r=r, ctrl=ctrl: (tuned_scenario(ctx, ctrl, r.gains_after), f"{ctrl}/fixed"))
        batches[(ctrl, start)] = b
        w = s.tune_tracking_w
        out["runs"][f"{ctrl}/{start}"] = {"gains_tuned": gains_jsonable(r.gains_after), "best_step": r.best_step,
                                          "val_best": _best_val(r), "wall_s": r.wall_s, "tuned": summarize(b),
                                          "loss": ci95(np.asarray(b.m["contour_rms"]) + w * np.asarray(b.m["tracking_rms"]))}
    smc = batches[("smc_tanh", "hand")]
    if ("smc_tanh", "low") in batches and out["runs"]["smc_tanh/low"]["val_best"] < out["runs"]["smc_tanh/hand"]["val_best"]:
        smc = batches[("smc_tanh", "low")]
        out["smc_kept"] = "low"
    else:
        out["smc_kept"] = "hand"
    out["smc_minus_pi"] = {k: paired(smc.m[k], batches[("pi", "hand")].m[k]) for k in CATEGORIES + ("contour_rms",
                                                                                                    "tracking_rms")}
    out["verdicts"] = {k: verdict(out["smc_minus_pi"][k]) for k in CATEGORIES}
    return out


def _best_val(r) -> float:
    v = np.asarray(r.history["val_loss"], dtype=np.float64)
    return float(np.nanmin(v)) if v.size and np.isfinite(v).any() else float("inf")


def _multistart(ctx: Context, tuned: dict, tb: dict) -> dict | None:
    """The fair comparison again with the better of two tuning starts per controller
    (hand gains, hand ÷ div; chosen on the tuner's validation seeds, evaluated on the
    held-out evaluation seeds), and the PI that is the linearisation of the tuned SMC."""
    restart = ctx._batches.get("_tuned_restart") or {}
    if not restart:
        return None
    s = ctx.s
    out = {"setup": f"second start: hand gains ÷ {s.tune_restart_div:g}, {s.tune_restart_steps} steps, lr "
                    f"{s.tune_restart_lr:g}, same seeds; the start with the lower best validation loss is kept "
                    f"(selection on validation seeds, numbers on the {ctx.s.n_main} evaluation seeds)"}
    best = {}
    for ctrl, r in restart.items():
        b = ctx.batch(f"tuned (low start) {ctrl}/fixed",
                      lambda r=r, ctrl=ctrl: (tuned_scenario(ctx, ctrl, r.gains_after), f"{ctrl}/fixed"))
        vh, vl = _best_val(tuned[ctrl]), _best_val(r)
        sel = "low" if vl < vh else "hand"
        best[ctrl] = b if sel == "low" else tb[ctrl]
        out[ctrl] = {"gains_start": gains_jsonable(r.gains_before), "gains_tuned": gains_jsonable(r.gains_after),
                     "best_step": r.best_step, "wall_s": r.wall_s, "val_best_hand_start": vh,
                     "val_best_low_start": vl, "selected": sel, "tuned": summarize(b),
                     "low_minus_hand_start": {k: paired(b.m[k], tb[ctrl].m[k]) for k in CATEGORIES + ("contour_rms",)}}
    out["smc_minus_pi"] = {k: paired(best["smc_tanh"].m[k], best["pi"].m[k]) for k in CATEGORIES + ("contour_rms",
                                                                                                    "tracking_rms")}
    out["verdicts"] = {k: verdict(out["smc_minus_pi"][k]) for k in CATEGORIES}
    # PI = linearisation of the selected tuned SMC (K_p = k + K_s K_b, K_i = k K_s K_b), as for the hand gains.
    g = restart["smc_tanh"].gains_after if out["smc_tanh"]["selected"] == "low" else tuned["smc_tanh"].gains_after
    k, Ks, Kb = (np.asarray(g[n], np.float64) for n in ("smc.k", "smc.Ks", "smc.Kb"))
    lin = {"pi.Kp": k + Ks * Kb, "pi.Ki": k * Ks * Kb}
    bl = ctx.batch("PI = linearised tuned SMC", lambda: (with_gains(ctx.scenario("pi/fixed"), lin), "pi/fixed"))
    out["pi_linearised"] = {"gains": gains_jsonable(lin), **summarize(bl),
                            "switching_vanished": bool(np.max(Ks * Kb) < 0.05 * float(np.min(k))),
                            "smc_minus_pi_lin": {kk: paired(best["smc_tanh"].m[kk], bl.m[kk])
                                                 for kk in CATEGORIES + ("contour_rms",)}}
    return out


def _replicate_gains(sc: Scenario, names: Sequence[str]) -> Scenario:
    """Gains committed to the seed mesh, replicated. tune() derives its parameters
    from them; after the first optimiser update they carry this sharding anyway,
    so starting with it avoids a second compilation of the tuner's gradient and
    evaluation functions (measured: 2 × ~20 s saved per tuning ctx)."""
    rep = jax.sharding.NamedSharding(_batch.seed_mesh(), jax.sharding.PartitionSpec())
    for n in names:
        sc = _tune.set_path(sc, n, jax.device_put(_tune.get_path(sc, n), rep))
    return sc


def tuned_scenario(ctx: Context, ctrl: str, gains: dict, config: str | None = None) -> Scenario:
    """``config`` (default ``ctrl/fixed``) with the tuned gains as plain (uncommitted)
    arrays, so the forward configuration compiled for the hand gains is reused."""
    return with_gains(ctx.scenario(config or f"{ctrl}/fixed"), {k: np.asarray(v) for k, v in gains.items()})


def _cmaes(ctx: Context, figs: dict) -> dict:
    """The CMA-ES comparison of :mod:`ibvs_jax.studies.cmaes` (``experiments/tune_vs_cmaes.py``), in
    its quick form on the fixed-depth SMC-tanh of the tuning study; a note when it is not run
    or the optional ``cma`` package is missing."""
    if not ctx.s.cmaes:
        return {"status": "skipped", "note": f"not run at level {ctx.s.level!r} (full level only; or run "
                                             f"`python experiments/tune_vs_cmaes.py`)"}
    try:
        import cma  # noqa: F401  (the optional 'experiments' extra)
    except ImportError:
        return {"status": "unavailable", "note": "the `cma` package is not installed (pip install -e '.[experiments]')"}
    try:
        ctx.status("CMA-ES comparison")
        out = ctx.out / "cmaes"
        t0 = time.perf_counter()
        res = _cmaes_study.run(str(out), quick=True, progress=ctx.progress, argv=("--depth", "fixed"))
        for f in res.get("figures", []):
            if f.endswith("tune_vs_cmaes.png"):
                figs["cmaes"] = ctx.figure(f, "Gradient tuner vs CMA-ES on the same loss (fixed-depth SMC-tanh): "
                                              "held-out loss against training rollouts and compute time "
                                              "(experiments/tune_vs_cmaes.py, quick form).")
        keep = {k: res[k] for k in ("gradient", "timing", "comparison", "dim", "gains", "wall_s") if k in res}
        return {"status": "ok", "wall_s": time.perf_counter() - t0, "markdown": res.get("markdown", ""),
                "result": keep, "out": os.path.relpath(out, ctx.out)}
    except Exception as exc:
        # Not swallowed: a failed comparison fails the tuning study (and reproduce's exit status).
        raise RuntimeError(f"CMA-ES comparison (experiments/tune_vs_cmaes.py): {type(exc).__name__}: "
                           f"{' '.join(str(exc).split())[:300]}") from exc


def run(ctx: Context) -> StudyResult:
    C = colors()
    plt = pyplot()
    figs = {}
    tuned = tuned_gains(ctx)
    hand = {"smc_tanh": ctx.base("smc_tanh"), "pi": ctx.base("pi")}
    if not tuned:
        return StudyResult({"status": "skipped", "note": f"gradient tuning is not run at level {ctx.s.level!r}",
                            "cmaes": _cmaes(ctx, figs)}, figs)
    res = {"setup": f"tune(): Adam on log-gains, lr {ctx.s.tune_lr:g}, clip 1, {ctx.s.tune_steps} steps × {ctx.s.tune_seeds} fresh "
                    f"training seeds per step, validation on {ctx.s.tune_val} seeds every "
                    f"{max(1, ctx.s.tune_steps // 6)} steps (best kept), loss = mean lap-2 RMS contour error, fixed "
                    f"depth, σ = 0.5 px, both controllers started from the hand gains (PI = linearised SMC) and given "
                    f"the same seeds (tune seed {TUNE_SEED}); evaluated on {ctx.s.n_main} held-out seeds "
                    f"(root {EVAL_SEED})"}
    tb = {}
    for ctrl, r in tuned.items():
        b = ctx.batch(f"tuned {ctrl}/fixed", lambda r=r, ctrl=ctrl: (tuned_scenario(ctx, ctrl, r.gains_after),
                                                                     f"{ctrl}/fixed"))
        tb[ctrl] = b
        res[ctrl] = {"gains_hand": gains_jsonable(r.gains_before), "gains_tuned": gains_jsonable(r.gains_after),
                     "best_step": r.best_step, "steps_done": r.steps_done, "wall_s": r.wall_s,
                     "tuner_test_before": ci95(r.before.contour_rms), "tuner_test_after": ci95(r.after.contour_rms),
                     "hand": summarize(hand[ctrl]), "tuned": summarize(b),
                     "tuned_minus_hand": {k: paired(b.m[k], hand[ctrl].m[k]) for k in CATEGORIES + ("contour_rms",
                                                                                                    "tracking_rms")}}
    res["fair"] = {"smc_minus_pi_tuned": {k: paired(tb["smc_tanh"].m[k], tb["pi"].m[k])
                                          for k in CATEGORIES + ("contour_rms", "tracking_rms")}}
    res["fair"]["verdicts"] = {k: verdict(res["fair"]["smc_minus_pi_tuned"][k]) for k in CATEGORIES}
    sc = ctx.scenario("smc_tanh/fixed")
    cs, cp = corner_breakdown(sc, tb["smc_tanh"]), corner_breakdown(sc, tb["pi"])
    res["fair"]["corners_smc_minus_pi"] = {k: paired(cs[k], cp[k]) for k in ("contour_corner", "contour_straight")}
    res["fair"]["per_corner_smc_minus_pi"] = per_corner(sc, tb["smc_tanh"], tb["pi"])
    ms = _multistart(ctx, tuned, tb)
    if ms:
        res["multistart"] = ms
    tw = _tracking_weighted(ctx)
    if tw:
        res["tracking_weighted"] = tw
    ctx.status("tuning figures")
    with style():
        fig, ax = plt.subplots(figsize=(8, 3.8))
        for ctrl, r in tuned.items():
            col = C[ctrl]
            h = r.history
            ax.plot(np.asarray(h["step"]) + 1, h["loss"], color=col, lw=0.8, alpha=0.5,
                    label=f"{'PI' if ctrl == 'pi' else 'SMC-tanh'}: training loss (fresh seeds)")
            ax.plot(h["val_step"], h["val_loss"], "o-", color=col, ms=4, lw=1.6,
                    label=f"{'PI' if ctrl == 'pi' else 'SMC-tanh'}: validation loss (best at step {r.best_step})")
        for ctrl, r in (ctx._batches.get("_tuned_restart") or {}).items():
            h = r.history
            ax.plot(h["val_step"], h["val_loss"], "s--", color=C[ctrl], ms=3.5, lw=1.3,
                    label=f"{'PI' if ctrl == 'pi' else 'SMC-tanh'}: validation, start hand ÷ {ctx.s.tune_restart_div:g}")
        if ctx._batches.get("_tuned_restart"):
            import matplotlib.ticker as mticker

            ax.set_yscale("log")
            ax.yaxis.set_major_locator(mticker.FixedLocator([0.1, 0.15, 0.2, 0.3, 0.5, 1, 2, 3, 5, 10]))
            ax.yaxis.set_major_formatter(mticker.FormatStrFormatter("%g"))
            ax.yaxis.set_minor_formatter(mticker.NullFormatter())
        ax.set_xlabel("optimiser step")
        ax.set_ylabel("mean lap-2 RMS contour error (px)")
        ax.set_title("Gradient tuning of PI and SMC-tanh: same tuner, loss and seeds (fixed depth, σ = 0.5 px)")
        ax.legend()
        fig.tight_layout()
        p = save(fig, ctx.fig_path("tuning_loss.png"))
    figs["tuning_loss"] = ctx.figure(p, "Loss curves of the gradient tuner for PI and SMC-tanh (same loss and seeds).")
    groups = [("PI (hand)", hand["pi"], C["pi"], "//"), ("SMC-tanh (hand)", hand["smc_tanh"], C["smc_tanh"], "//"),
              ("PI (tuned)", tb["pi"], C["pi"], None), ("SMC-tanh (tuned)", tb["smc_tanh"], C["smc_tanh"], None)]
    p = bar_figure(groups, CATEGORIES + ("contour_rms",), ctx.fig_path("tuned_vs_hand.png"),
                   f"Hand vs gradient-tuned gains on {tb['pi'].n} held-out seeds (fixed depth); subtitles: tuned SMC "
                   f"vs tuned PI, paired", ref=2, cmp=3)
    figs["tuned_vs_hand"] = ctx.figure(p, "Hand and gradient-tuned gains of PI and SMC-tanh on held-out seeds: the "
                                          "fair version of the paper's comparison is the pair of solid bars.")
    pa = along_path_figure(ctx, sc, [("PI (tuned)", tb["pi"], C["pi"], "-"),
                                     ("SMC-tanh (tuned)", tb["smc_tanh"], C["smc_tanh"], "-")],
                           ctx.fig_path("contour_error_along_path_tuned.png"),
                           "Where the contour error arises after fair tuning: tuned PI vs tuned SMC-tanh")
    figs["along_path_tuned"] = ctx.figure(pa, "Contour error along the contour for the tuned PI and tuned SMC-tanh, "
                                              "and their paired difference.")
    res["cmaes"] = _cmaes(ctx, figs)
    return StudyResult(res, figs)


def claims(tu: dict) -> list:
    """The fair versions of the PI vs SMC claim (both controllers tuned alike) from this study's numbers."""
    out = []
    tu = tu or {}
    for key, diff, cid, claim, cond in (
            ("fair", "smc_minus_pi_tuned", "smc_beats_pi_fair",
             "SMC outperforms PI in all categories — when both are tuned by the same gradient tuner on the same "
             "loss and seeds", "tuned gains, held-out seeds"),
            ("multistart", "smc_minus_pi", "smc_beats_pi_fair_multistart",
             "(the same, each controller tuned from two starts, the better kept on validation seeds)",
             "tuned gains, best of 2 starts, held-out seeds"),
            ("tracking_weighted", "smc_minus_pi", "smc_beats_pi_fair_tracking_loss",
             "(the same, both tuned on contour + tracking error)",
             "tuned gains (loss with a tracking term), held-out seeds")):
        if key in tu:
            v = tu[key]["verdicts"]
            out.append({"id": cid, "claim": claim, "condition": cond, "verdict": claim_verdict(v), "per_category": v,
                        "numbers": {k: tu[key][diff][k] for k in CATEGORIES}})
    return out


def section(tu: dict, figs: dict) -> list:
    """This study's part of report.md."""
    L = []
    L.append("## Tuned vs hand gains; the fair PI vs SMC comparison\n")
    if tu.get("status") == "skipped":
        L.append(f"{tu['note']}.\n")
    else:
        L.append(f"Setup: {tu['setup']}.\n")
        L.append(img(figs, "tuning_loss") + "\n" + img(figs, "tuned_vs_hand"))
        rows = []
        for ctrl, lab in (("pi", "PI"), ("smc_tanh", "SMC-tanh")):
            t = tu[ctrl]
            rows.append([lab, fmt_gains(t["gains_hand"]), fmt_gains(t["gains_tuned"]), t["best_step"],
                         fmt(t["hand"]["contour_rms"]), fmt(t["tuned"]["contour_rms"]),
                         fmt_diff(t["tuned_minus_hand"]["contour_rms"])])
        L.append(table(rows, ["", "hand gains", "tuned gains", "best step", "contour RMS, hand",
                              "contour RMS, tuned", "tuned − hand (held-out, paired)"]))
        fair = tu["fair"]
        L.append("Tuned SMC-tanh − tuned PI (held-out seeds):\n")
        L.append(table([[LABELS[k], fmt_diff(fair["smc_minus_pi_tuned"][k]), fair["verdicts"].get(k, "")]
                        for k in CATEGORIES + ("contour_rms", "tracking_rms")], ["", "SMC − PI (tuned)",
                                                                                 "SMC is"]))
        L.append(f"Near corners: {fmt_diff(fair['corners_smc_minus_pi']['contour_corner'])}; elsewhere: "
                 f"{fmt_diff(fair['corners_smc_minus_pi']['contour_straight'])}.\n")
        if fair.get("per_corner_smc_minus_pi"):
            L.append(per_corner_table(fair["per_corner_smc_minus_pi"], "PI (tuned)", "SMC-tanh (tuned)"))
        L.append(img(figs, "along_path_tuned"))
        ms = tu.get("multistart")
        if ms:
            L.append("#### A second tuning start (is the hand-start optimum the best one?)\n")
            L.append(f"Setup: {ms['setup']}.\n")
            rows = []
            for ctrl, lab in (("pi", "PI"), ("smc_tanh", "SMC-tanh")):
                t = ms[ctrl]
                rows.append([lab, fmt_gains(t["gains_start"]), fmt_gains(t["gains_tuned"]),
                             f"{t['val_best_hand_start']:.4f} / {t['val_best_low_start']:.4f}", t["selected"],
                             fmt(t["tuned"]["contour_rms"]), fmt(t["tuned"]["tracking_max"]),
                             fmt_diff(t["low_minus_hand_start"]["contour_rms"])])
            L.append(table(rows, ["", "low start", "tuned from it", "best val loss: hand / low start",
                                  "kept", "contour RMS (low start)", "tracking max (low start)",
                                  "low − hand start, contour RMS"]))
            L.append("Best of the two starts, SMC-tanh − PI (held-out seeds):\n")
            L.append(table([[LABELS[k], fmt_diff(ms["smc_minus_pi"][k]), ms["verdicts"].get(k, "")]
                            for k in CATEGORIES + ("contour_rms", "tracking_rms")], ["", "SMC − PI", "SMC is"]))
            pl = ms["pi_linearised"]
            L.append(f"The PI that is the linearisation of the kept SMC ({fmt_gains(pl['gains'])}): contour RMS "
                     f"{fmt(pl['contour_rms'])}, tracking max {fmt(pl['tracking_max'])}; SMC − this PI, contour "
                     f"RMS: {fmt_diff(pl['smc_minus_pi_lin']['contour_rms'])}."
                     + (" The kept SMC's switching term has (nearly) vanished (max K_s K_b < 5 % of k): its "
                        "linearised PI is the same controller, so the SMC − PI verdict above measures which "
                        "parametrisation the gradient tuner takes to the better basin, not sliding mode vs PI."
                        if pl.get("switching_vanished") else "") + "\n")
        tw = tu.get("tracking_weighted")
        if tw:
            L.append("#### Tuned on contour + tracking error\n")
            L.append(f"Setup: {tw['setup']}.\n")
            rows = []
            for key, t in tw["runs"].items():
                ctrl, start = key.split("/")
                rows.append([f"{'PI' if ctrl == 'pi' else 'SMC-tanh'}, {start} start", fmt_gains(t["gains_tuned"]),
                             f"{t['val_best']:.4f}", fmt(t["loss"]), fmt(t["tuned"]["contour_rms"]),
                             fmt(t["tuned"]["tracking_rms"]), fmt(t["tuned"]["tracking_max"])])
            L.append(table(rows, ["", "tuned gains", "best val loss", "loss (held-out)", "contour RMS",
                                  "tracking RMS", "tracking max"]))
            L.append(f"SMC-tanh ({tw['smc_kept']} start, chosen on validation) − PI, both tuned on this loss:\n")
            L.append(table([[LABELS[k], fmt_diff(tw["smc_minus_pi"][k]), tw["verdicts"].get(k, "")]
                            for k in CATEGORIES + ("contour_rms", "tracking_rms")], ["", "SMC − PI", "SMC is"]))
    cm = tu.get("cmaes", {})
    L.append("### Gradient tuner vs CMA-ES\n")
    L.append(f"Status: **{cm.get('status', 'n/a')}**" + (f" — {cm['note']}" if cm.get("note") else "") + ".\n")
    if cm.get("status") == "ok":
        L.append(img(figs, "cmaes"))
        md = cm.get("markdown", "")
        md = "\n".join(("###" + ln) if ln.startswith("# ") else ln for ln in md.splitlines())
        L.append(md + f"\n\n(Full output in `{cm['out']}/`; {cm['wall_s']:.0f} s.)\n")
    return L
