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

import numpy as np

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
    """Multi-start-tune PI and SMC-tanh (fixed depth) with the same tuner, loss and seeds (memoised)."""
    if "_tuned" not in ctx._batches:
        ctrls = ("smc_tanh", "pi") if ctx.s.tune_steps > 0 else ()
        ctx._batches["_tuned"] = {ctrl: _tune_from(ctx, ctrl) for ctrl in ctrls}
    return ctx._batches["_tuned"]


def robust_tuned_gains(ctx: Context) -> dict:
    """``tune(robust=True)`` of the controllers in ``Settings.tune_robust`` (memoised; the
    robustness study sweeps them beside the nominally tuned gains)."""
    if "_tuned_robust" not in ctx._batches:
        ctrls = ctx.s.tune_robust if ctx.s.tune_steps > 0 else ()
        ctx._batches["_tuned_robust"] = {ctrl: _tune_from(ctx, ctrl, robust=True) for ctrl in ctrls}
    return ctx._batches["_tuned_robust"]


def _tune_from(ctx: Context, ctrl: str, loss: str | None = None, robust: bool = False):
    """Multi-start ``tune()`` of ``ctrl``/fixed from the hand gains (``tune_starts`` starts,
    ``tune_steps`` steps at ``tune_lr``, the tuner's default loss unless ``loss``);
    the same seeds for every call."""
    s = ctx.s
    base = ctx.scenario(f"{ctrl}/fixed")  # tune() places the gains like its seeds (one compile per program)
    kw = {} if loss is None else {"loss": loss}
    what = (f" on {loss}" if loss else "") + (" (robust)" if robust else "")
    ctx.status(f"tuning {ctrl}{what} ({s.tune_starts} starts, {s.tune_steps} steps × {s.tune_seeds} seeds)")
    return _tune.tune(base, steps=s.tune_steps, n_seeds=s.tune_seeds, val_seeds=s.tune_val,
                      lr=s.tune_lr, test_seeds=s.tune_val, val_every=max(1, s.tune_steps // 6), seed=TUNE_SEED,
                      progress=ctx.progress, starts=s.tune_starts, robust=robust, **kw)


def _structure(ctrl: str, g: dict) -> str:
    """What a gain set is, as a control law: the SMC's switching term on or off, PI's
    integral action on or off (thresholds: K_s K_b < 5 % of k; K_i < 1 % of K_p²)."""
    if ctrl == "smc_tanh":
        k, Ks, Kb = (np.asarray(g[n], np.float64) for n in ("smc.k", "smc.Ks", "smc.Kb"))
        return "switching off (P + feed-forward)" if np.max(Ks * Kb) < 0.05 * float(np.min(k)) else "sliding mode"
    Kp, Ki = (np.asarray(g[n], np.float64) for n in ("pi.Kp", "pi.Ki"))
    return "integral off (P + feed-forward)" if np.max(Ki) < 0.01 * float(np.min(Kp)) ** 2 else "PI"


def basins(ctrl: str, starts: list, radius: float = 0.5) -> dict:
    """Which basin each start of a multi-start run ended in.

    Starts whose best gains lie within ``radius`` RMS log-gain units of each other
    (single linkage; 0.5 ≈ a factor 1.65 per gain) share a basin. A start dropped
    by successive halving is counted where it was when dropped. Returns
    ``{"starts": [...], "basins": [...]}``, basins numbered by their best validation loss."""
    logs = [np.concatenate([np.log(np.ravel(np.asarray(v, np.float64))) for v in st["gains_best"].values()])
            for st in starts]
    n = len(logs)
    parent = list(range(n))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            if np.sqrt(np.mean((logs[i] - logs[j]) ** 2)) < radius:
                parent[find(i)] = find(j)
    groups = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    best = lambda idx: min(float(starts[i]["best_val"]) for i in idx)  # noqa: E731
    order = sorted(groups.values(), key=best)
    out_b, label = [], {}
    for b, idx in enumerate(order):
        top = min(idx, key=lambda i: float(starts[i]["best_val"]))
        out_b.append({"basin": b, "starts": idx, "best_val": best(idx), "gains": gains_jsonable(starts[top]["gains_best"]),
                      "structure": _structure(ctrl, starts[top]["gains_best"])})
        for i in idx:
            label[i] = b
    rows = [{"start": i, "gains_start": gains_jsonable(st["gains_start"]), "gains_end": gains_jsonable(st["gains_best"]),
             "best_val": float(st["best_val"]), "dropped_at": st["eliminated_at"], "basin": label[i],
             "structure": _structure(ctrl, st["gains_best"])} for i, st in enumerate(starts)]
    return {"starts": rows, "basins": out_b}


def _contour_only(ctx: Context) -> dict | None:
    """Both controllers multi-start-tuned on the contour error alone (``loss="contour"``),
    evaluated on the evaluation seeds: the lag along the path that this loss does not see."""
    s = ctx.s
    if not s.tune_contour_only or s.tune_steps <= 0:
        return None
    out = {"setup": "loss = lap-2 RMS contour error alone, otherwise as above", "runs": {}}
    batches = {}
    for ctrl in ("pi", "smc_tanh"):
        r = _tune_from(ctx, ctrl, loss="contour")
        b = ctx.batch(f"tuned (contour loss) {ctrl}/fixed",
                      lambda r=r, ctrl=ctrl: (tuned_scenario(ctx, ctrl, r.gains_after), f"{ctrl}/fixed"))
        batches[ctrl] = b
        out["runs"][ctrl] = {"gains_tuned": gains_jsonable(r.gains_after), "best_step": r.best_step,
                             "val_best": _best_val(r), "wall_s": r.wall_s, "tuned": summarize(b),
                             "basins": basins(ctrl, r.starts) if r.starts else None}
    out["smc_minus_pi"] = {k: paired(batches["smc_tanh"].m[k], batches["pi"].m[k])
                           for k in CATEGORIES + ("contour_rms", "tracking_rms")}
    out["verdicts"] = {k: verdict(out["smc_minus_pi"][k]) for k in CATEGORIES}
    return out


def _best_val(r) -> float:
    v = np.asarray(r.history["val_loss"], dtype=np.float64)
    return float(np.nanmin(v)) if v.size and np.isfinite(v).any() else float("inf")


def _pi_linearised(ctx: Context, tuned: dict, tb: dict) -> dict:
    """The PI that is the linearisation of the tuned SMC (K_p = k + K_s K_b, K_i = k K_s K_b),
    as for the hand gains: if the switching term vanished, SMC − PI compares parametrisations."""
    g = tuned["smc_tanh"].gains_after
    k, Ks, Kb = (np.asarray(g[n], np.float64) for n in ("smc.k", "smc.Ks", "smc.Kb"))
    lin = {"pi.Kp": k + Ks * Kb, "pi.Ki": k * Ks * Kb}
    bl = ctx.batch("PI = linearised tuned SMC", lambda: (with_gains(ctx.scenario("pi/fixed"), lin), "pi/fixed"))
    return {"gains": gains_jsonable(lin), **summarize(bl),
            "switching_vanished": bool(np.max(Ks * Kb) < 0.05 * float(np.min(k))),
            "smc_minus_pi_lin": {kk: paired(tb["smc_tanh"].m[kk], bl.m[kk]) for kk in CATEGORIES + ("contour_rms",)}}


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
        res = _cmaes_study.run(str(out), quick=True, progress=ctx.progress)
        for f in res.get("figures", []):
            if f.endswith("tune_vs_cmaes.png"):
                figs["cmaes"] = ctx.figure(f, "Multi-start gradient tuner vs CMA-ES on the same loss (default "
                                              "scenario): best held-out loss so far against compute time "
                                              "(experiments/tune_vs_cmaes.py, quick form).")
        keep = {"settings": res["settings"], "wall_s": res["wall_s"],
                "summary": {d: r.get("summary") for d, r in res["runs"].items()}}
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
    s = ctx.s
    res = {"setup": f"tune(starts={s.tune_starts}): the hand gains and {s.tune_starts - 1} Sobol starts in "
                    f"[{_tune.START_BOUNDS[0]:g}, {_tune.START_BOUNDS[1]:g}] × hand, Adam on log-gains per start (lr {s.tune_lr:g}, clip 1), {s.tune_steps} steps "
                    f"× {s.tune_seeds} fresh training seeds per start and step, successive halving, validation on "
                    f"{s.tune_val} seeds every {max(1, s.tune_steps // 6)} steps (best kept), loss = mean lap-2 RMS "
                    f"contour + RMS tracking error (the tuner's default), fixed depth, σ = 0.5 px, both controllers "
                    f"started from their hand gains (PI = linearised SMC) and given the same seeds (tune seed "
                    f"{TUNE_SEED}); evaluated on {s.n_main} held-out seeds (root {EVAL_SEED})"}
    tb = {}
    for ctrl, r in tuned.items():
        b = ctx.batch(f"tuned {ctrl}/fixed", lambda r=r, ctrl=ctrl: (tuned_scenario(ctx, ctrl, r.gains_after),
                                                                     f"{ctrl}/fixed"))
        tb[ctrl] = b
        res[ctrl] = {"gains_hand": gains_jsonable(r.gains_before), "gains_tuned": gains_jsonable(r.gains_after),
                     "best_step": r.best_step, "steps_done": r.steps_done, "wall_s": r.wall_s,
                     "tuner_test_before": ci95(r.before.contour_rms), "tuner_test_after": ci95(r.after.contour_rms),
                     "hand": summarize(hand[ctrl]), "tuned": summarize(b),
                     "basins": basins(ctrl, r.starts) if r.starts else None,
                     "tuned_minus_hand": {k: paired(b.m[k], hand[ctrl].m[k]) for k in CATEGORIES + ("contour_rms",
                                                                                                    "tracking_rms")}}
    res["fair"] = {"smc_minus_pi_tuned": {k: paired(tb["smc_tanh"].m[k], tb["pi"].m[k])
                                          for k in CATEGORIES + ("contour_rms", "tracking_rms")}}
    res["fair"]["verdicts"] = {k: verdict(res["fair"]["smc_minus_pi_tuned"][k]) for k in CATEGORIES}
    sc = ctx.scenario("smc_tanh/fixed")
    cs, cp = corner_breakdown(sc, tb["smc_tanh"]), corner_breakdown(sc, tb["pi"])
    res["fair"]["corners_smc_minus_pi"] = {k: paired(cs[k], cp[k]) for k in ("contour_corner", "contour_straight")}
    res["fair"]["per_corner_smc_minus_pi"] = per_corner(sc, tb["smc_tanh"], tb["pi"])
    res["fair"]["pi_linearised"] = _pi_linearised(ctx, tuned, tb)
    co = _contour_only(ctx)
    if co:
        res["contour_only"] = co
    ctx.status("tuning figures")
    with style():
        fig, ax = plt.subplots(figsize=(8, 3.8))
        for ctrl, r in tuned.items():
            col = C[ctrl]
            h = r.history
            ax.plot(np.asarray(h["step"]) + 1, h["loss"], color=col, lw=0.8, alpha=0.5,
                    label=f"{'PI' if ctrl == 'pi' else 'SMC-tanh'}: training loss (fresh seeds)")
            ax.plot(h["val_step"], h["val_loss"], "o-", color=col, ms=4, lw=1.6,
                    label=f"{'PI' if ctrl == 'pi' else 'SMC-tanh'}: validation loss, best live start (best at step "
                          f"{r.best_step})")
            if r.starts:  # every start's validation loss while it was alive
                sv, alive = np.asarray(h["start_val"], float), np.asarray(h["alive"], bool)
                was = np.vstack([np.ones((1, sv.shape[1]), bool), alive[:-1]])
                for j in range(sv.shape[1]):
                    ax.plot(h["val_step"], np.where(was[:, j], sv[:, j], np.nan), color=col, lw=0.7, alpha=0.35,
                            ls="--", label=(f"{'PI' if ctrl == 'pi' else 'SMC-tanh'}: each start until halving "
                                            f"drops it") if j == 0 else None)
        import matplotlib.ticker as mticker

        ax.set_yscale("log")
        ax.yaxis.set_major_locator(mticker.FixedLocator([0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000,
                                                         5000]))
        ax.yaxis.set_major_formatter(mticker.FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(mticker.NullFormatter())
        ax.set_xlabel("optimiser step")
        ax.set_ylabel("lap-2 RMS contour + tracking error (px)")
        ax.set_title(f"Multi-start gradient tuning of PI and SMC-tanh ({ctx.s.tune_starts} starts each): same tuner, "
                     f"loss and seeds (fixed depth, σ = 0.5 px)", fontsize=9)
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
             "SMC outperforms PI in all categories — when both are tuned by the same multi-start gradient tuner "
             "on the same loss and seeds", "tuned gains, held-out seeds"),
            ("contour_only", "smc_minus_pi", "smc_beats_pi_fair_contour_loss",
             "(the same, both tuned on the contour error alone, which does not see lag along the path)",
             "tuned gains (contour-only loss), held-out seeds")):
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
        L.append("#### Which basin each start ended in\n")
        L.append("Starts whose best gains lie within 0.5 RMS log-gain units of each other share a basin (a start "
                 "dropped by successive halving counts where it was when dropped); basin 0 is the best.\n")
        for ctrl, lab in (("pi", "PI"), ("smc_tanh", "SMC-tanh")):
            bs = tu[ctrl].get("basins")
            if not bs:
                continue
            rows = [[st["start"], fmt_gains(st["gains_start"]), fmt_gains(st["gains_end"]), f"{st['best_val']:.4f}",
                     st["dropped_at"] if st["dropped_at"] is not None else "—", st["basin"], st["structure"]]
                    for st in bs["starts"]]
            L.append(f"{lab}: {len(bs['basins'])} basin(s) from {len(bs['starts'])} starts.\n")
            L.append(table(rows, ["start", "start gains", "best gains", "best val loss", "dropped at step", "basin",
                                  "control law"]))
        pl = fair["pi_linearised"]
        L.append(f"The PI that is the linearisation of the tuned SMC ({fmt_gains(pl['gains'])}): contour RMS "
                 f"{fmt(pl['contour_rms'])}, tracking max {fmt(pl['tracking_max'])}; SMC − this PI, contour RMS: "
                 f"{fmt_diff(pl['smc_minus_pi_lin']['contour_rms'])}."
                 + (" The tuned SMC's switching term has (nearly) vanished (max K_s K_b < 5 % of k): its "
                    "linearised PI is the same controller, so the SMC − PI verdict above measures which "
                    "parametrisation the tuner takes to the better basin, not sliding mode vs PI."
                    if pl.get("switching_vanished") else "") + "\n")
        co = tu.get("contour_only")
        if co:
            L.append("#### Tuned on the contour error alone\n")
            L.append(f"Setup: {co['setup']}.\n")
            rows = []
            for ctrl, t in co["runs"].items():
                rows.append(["PI" if ctrl == "pi" else "SMC-tanh", fmt_gains(t["gains_tuned"]), f"{t['val_best']:.4f}",
                             fmt(t["tuned"]["contour_rms"]), fmt(t["tuned"]["tracking_rms"]),
                             fmt(t["tuned"]["tracking_max"])])
            L.append(table(rows, ["", "tuned gains", "best val loss", "contour RMS", "tracking RMS", "tracking max"]))
            L.append("SMC-tanh − PI, both tuned on the contour error alone:\n")
            L.append(table([[LABELS[k], fmt_diff(co["smc_minus_pi"][k]), co["verdicts"].get(k, "")]
                            for k in CATEGORIES + ("contour_rms", "tracking_rms")], ["", "SMC − PI", "SMC is"]))
    cm = tu.get("cmaes", {})
    L.append("### Multi-start gradient tuner vs CMA-ES\n")
    L.append(f"Status: **{cm.get('status', 'n/a')}**" + (f" — {cm['note']}" if cm.get("note") else "") + ".\n")
    if cm.get("status") == "ok":
        L.append(img(figs, "cmaes"))
        md = cm.get("markdown", "")
        md = "\n".join(("###" + ln) if ln.startswith("# ") else ln for ln in md.splitlines())
        L.append(md + f"\n\n(Full output in `{cm['out']}/`; {cm['wall_s']:.0f} s.)\n")
    return L
