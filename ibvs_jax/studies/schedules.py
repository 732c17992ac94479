"""Study ``schedules`` (issue 15, beyond the paper): curvature-scheduled gains and feed rate,
trained end to end through the closed loop (:mod:`ibvs_jax.schedules`).

For each lap time of the grid (the constant feed rates ``Settings.sched_feeds``; the
paper's is 60 px/s) four variants of SMC-tanh with the depth observer, all scored on the
same held-out seeds:

1. constant feed + hand gains;
2. constant feed + tuned constant gains (multi-start, loss ``"max+rms"``: lap-2 max +
   RMS contour error);
3. a tuned gain schedule (k, K_s, K_b as functions of the curvature; starts from 2);
4. a tuned gain + feed schedule (the feed rate as a function of the curvature at the same
   mean speed, i.e. the same lap time; starts from 3);
5. the calibrating feature filter (:func:`ibvs_jax.sim.calibrating_update`: the encoders'
   image position through the model, corrected by an online estimate of the camera-vs-encoder
   calibration residual) on the constant gains of 2, tuned with its bandwidth under a per-seed
   calibration uncertainty (:data:`CALIB_UNCERTAINTY`; it can lean on the encoders only as far
   as it learns the calibration);
6. from 5, the gain + feed + filter-bandwidth schedules, under the same uncertainty.

Every tuned feed schedule runs within the S-curve's limits (the tuner's result is shrunk onto
them, :func:`ibvs_jax.schedules.enforce_limits`; so is a schedule moved to another feed rate or
contour). 5 and 6 are tuned at the paper's 60 px/s only; at the other lap times they run with
those gains and weights, not retuned (a lower bound on what retuning would give). Variants 2, 5
and 6 are also scored with a random calibration error per held-out seed.

Then objective (b): from 6 at 60 px/s (4 without the filter stage), the minimum lap time subject to the lap-2 max
contour error of 2 at 60 px/s (``tune(max_contour_error=...)``); and the transfer check:
the schedules learned at 60 px/s on the built-in object, run without retuning on two
generated contours with sharper and rounder corners.

Size (~620 lines): one study — its six variants, objective (b), the transfer check, its four
figures and the claims and report section derived from its JSON alone (so a report can be
re-rendered from ``results.json``), as every study module is laid out.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np

from .. import _io
from .. import batch as _batch
from .. import contour as _contour
from .. import schedules as _sch
from .. import sim as _sim
from .. import tuning as _tune
from .base import EVAL_SEED, TUNE_SEED, Context, StudyResult, gains_jsonable, with_gains
from .corners import path_info
from .figures import colors, pyplot, save, style
from .stats import ci95, paired
from .tables import fmt, img, table

NAME = "schedules"

#: The schedules' second feature: the curvature the command has passed, over this many px (the
#: tuned loop lags, and its largest error is the transient after a corner; measured at 60 px/s,
#: 60 steps: −6 % max error with it, −2.8 % without).
BEHIND_PX = 60.0

#: The quick level's untrained feed-schedule weights (local curvature, lowest κ first).
QUICK_FEED_WEIGHTS = [0.3, 0.2, 0.0, -0.3, -0.6, -0.9]

VARIANTS = ("hand", "tuned constant", "gain schedule", "gain + feed schedule", "calibrating filter",
            "calibrating filter + schedules")
#: Per-seed calibration randomisation variants 5 and 6 are tuned under, and 2, 5, 6 also scored
#: with (std: focal length 2 %, camera rotation 0.01 rad per axis, link lengths 1 %).
CALIB_UNCERTAINTY = dict(mu_scale=0.02, cam_rot=0.01, l_scale=0.01)
#: The calibrating filter's starting bandwidth ω_f, 1/s (tuned with the gains).
FILTER_BW = 1.0
#: Tuning of variants 5 and 6 (steps, seeds per step, lr, validation seeds, validation every):
#: more seeds and a smaller step than 2–4, since every seed also draws a calibration.
FILTER_TUNE = dict(steps=150, n_seeds=16, lr=0.05, val_seeds=32, val_every=10)
#: Generated contours of the transfer check: rounded plates ("belt around pulleys", m,
#: relative to the built-in object's centre) with sharper and rounder corners than the built-in one.
TRANSFER_SHAPES = {
    "sharp corners (r = 4 mm)": ((0.085, -0.045, 0.004), (0.085, 0.05, 0.004), (-0.095, 0.05, 0.004),
                                 (-0.095, -0.045, 0.004)),
    "round corners (r = 25 mm)": ((0.075, -0.04, 0.025), (0.01, 0.065, 0.025), (-0.085, -0.04, 0.025)),
}


def transfer_image(name: str, camera) -> np.ndarray:
    """The camera image of a :data:`TRANSFER_SHAPES` plate (rendered like the built-in object)."""
    pts, _ = _contour.arc_outline(TRANSFER_SHAPES[name], 4096)
    pts = pts + np.asarray(_contour.DEFAULT_OBJECT_CENTRE)
    return _contour.render_polygon(_contour._project_np(camera, pts), int(camera.width), int(camera.height))


def _fit(ctx: Context, sc, *, starts: int = 1, steps: int | None = None, **kw):
    s = ctx.s
    return _tune.tune(sc, steps=steps or s.sched_steps, n_seeds=s.sched_seeds, starts=starts, loss="max+rms",
                      lr=s.sched_lr, val_seeds=s.tune_val, test_seeds=s.tune_val, val_every=5, seed=TUNE_SEED,
                      progress=False, **kw)


def _fit_uncertain(ctx: Context, sc, steps: int):
    kw = dict(FILTER_TUNE, steps=steps)
    return _tune.tune(sc, loss="max+rms", test_seeds=kw["val_seeds"], seed=TUNE_SEED, progress=False,
                      uncertainty=_sim.make_uncertainty(**CALIB_UNCERTAINTY), **kw)


def evaluate_uncertain(sc, n: int, seed: int = EVAL_SEED, uncertainty: dict | None = None) -> dict:
    """Lap-2 metrics (name → (n,) numpy) of ``n`` held-out noise seeds, each with its own random
    calibration error (``uncertainty``: keyword arguments of :func:`ibvs_jax.sim.make_uncertainty`,
    default :data:`CALIB_UNCERTAINTY`; drawn as the tuner draws it,
    :func:`ibvs_jax.sim.perturb_scenario`, draw keys from ``seed + 7``)."""
    unc = _sim.make_uncertainty(**(CALIB_UNCERTAINTY if uncertainty is None else uncertainty))
    keys, ukeys = _batch.seed_keys(seed, n), _batch.seed_keys(seed + 7, n)
    run = jax.jit(jax.vmap(lambda k, u: _batch.rollout_metrics(_sim.perturb_scenario(sc, unc, u), k, 10)))
    return {k: np.asarray(v) for k, v in run(keys, ukeys)._asdict().items()}


def _moved(src, dst):
    """``dst`` (another feed rate or contour) with the gains, filter and schedule of ``src``; a
    feed schedule shrunk onto the limits there (:func:`ibvs_jax.schedules.enforce_limits`); and
    the shrink factor λ."""
    names = [n for n in _tune.default_gains(src) if not n.startswith("schedule.")]
    if src.feature_filter_bw is not None:
        dst = _sch.with_feature_filter(dst, float(src.feature_filter_bw), src.feature_filter)
    out = with_gains(dst, _tune.gains_of(src, names))
    if src.schedule is not None:
        out = _sch.apply(out, src.schedule)
    return _sch.enforce_limits(out)


def _carry_gain_schedule(src, dst):
    """``dst`` (a schedule of another kind) with the gain weights of ``src``."""
    return dst.replace(**{g: getattr(src, g) for g in ("k", "Ks", "Kb", "Kp", "Ki")})


def _point(variant: str, V: float, sc, b) -> dict:
    st_max, st_rms = ci95(b.m["contour_max"]), ci95(b.m["contour_rms"])
    return {"variant": variant, "feed_rate": V, "lap_time_s": float(_sch.lap_time(sc)),
            "contour_max_px": st_max["mean"], "contour_rms_px": st_rms["mean"],
            "ci95": {"contour_max_px": st_max["ci95"], "contour_rms_px": st_rms["ci95"]},
            "tracking_rms_px": ci95(b.m["tracking_rms"])["mean"], "n_seeds": b.n, "n_steps": int(sc.n_steps),
            "n_nonfinite": st_max["n_nonfinite"]}


def _limits(sc) -> dict:
    if sc.schedule is None or not sc.schedule.on_feed:
        return {}
    ra, rj = (float(x.max()) for x in _sch.limit_ratios(sc))
    return {"max_accel_ratio": ra, "max_jerk_ratio": rj, "penalty": float(_sch.penalty(sc)), "tolerance": _sch.ACCEL_TOL}


def _schedule_json(sc) -> dict:
    s = sc.schedule
    if s is None:
        return {}
    out = {"n_basis": s.n_basis, "kappa_range_per_px": [float(np.exp(s.u_lo) - s.eps), float(np.exp(s.u_hi) - s.eps)],
           "eps_per_px": float(s.eps), "smooth_px": s.smooth_px, "behind_px": s.behind_px,
           "kind": "both" if s.on_gains and s.on_feed else ("gains" if s.on_gains else "feed")}
    if sc.feature_filter_bw is not None:
        out["feature_filter"] = sc.feature_filter
    names = _sch.scheduled_names(sc) if s.on_gains else ()
    out["weights"] = {g: np.log(np.asarray(getattr(s, g), np.float64)).round(4).tolist() for g in names}
    if s.on_feed:
        out["weights"]["feed"] = np.log(np.asarray(s.feed, np.float64)).round(4).tolist()
    return out


def run(ctx: Context) -> StudyResult:
    s = ctx.s
    figs: dict = {}
    n_eval = s.sched_eval
    base = _sim.default_scenario()
    res: dict = {"setup": (
        f"SMC-tanh with the depth observer, σ = 0.5 px, float32. Lap times from the constant feed rates "
        f"{', '.join(f'{v:g}' for v in s.sched_feeds)} px/s (the paper's: 60). Tuning: loss = lap-2 max + RMS contour "
        f"error, {s.sched_steps} Adam steps of {s.sched_seeds} fresh seeds (lr {s.sched_lr}), best of "
        f"{s.tune_val} validation seeds; constant gains from {s.sched_starts} starts. Schedules: {_sch.GRID}-point "
        f"arc grid, |κ| smoothed over {_sch.SMOOTH_PX:g} px, 6 cubic B-splines in log(ε + κ), ε = {_sch.EPS:g}/px, "
        f"κ ∈ [0, {_sch.KAPPA_RANGE[1]:g}]/px, on the local curvature and on the curvature behind the command "
        f"(exponential window of {BEHIND_PX:g} px). Scores: mean over {n_eval} held-out seeds (95 % CI)."),
        "pareto": []}
    runs: dict = {}
    V0 = _sim.DEFAULTS["feed_rate"] if _sim.DEFAULTS["feed_rate"] in s.sched_feeds else s.sched_feeds[0]
    filt: dict = {}  # variants 5, 6 as tuned at V0
    for V in [V0] + [v for v in s.sched_feeds if v != V0]:
        ctx.status(f"schedules: {V:g} px/s")
        sc1 = base if V == _sim.DEFAULTS["feed_rate"] else _sim.default_scenario(feed_rate=V)
        variants = {VARIANTS[0]: sc1}
        lam: dict = {}  # variant -> enforce_limits' λ of its feed schedule
        wall = {}
        info: dict = {}
        if s.sched_full:
            r2 = _fit(ctx, sc1, starts=s.sched_starts)
            r3 = _fit(ctx, _sch.apply(r2.scenario, kind="gains", behind_px=BEHIND_PX))
            sc3 = r3.scenario
            both0 = _sch.apply(sc3, _carry_gain_schedule(sc3.schedule, _sch.make_schedule(sc3.path, kind="both",
                                                                                        behind_px=BEHIND_PX)))
            # Fair budget: the constant gains get as many steps in all as the schedules (which start from them).
            r2b = _fit(ctx, r2.scenario, steps=2 * s.sched_steps)
            variants.update({VARIANTS[1]: r2b.scenario, VARIANTS[2]: sc3})
            wall.update(constant=r2.wall_s + r2b.wall_s, gain_schedule=r3.wall_s)
            r4 = _fit(ctx, both0)
            variants[VARIANTS[3]] = r4.scenario
            lam[VARIANTS[3]] = r4.settings.get("feed_limit_scale")
            wall["gain_feed_schedule"] = r4.wall_s
            info["gain_feed_schedule_limit_scale"] = r4.settings.get("feed_limit_scale")
            if s.sched_filter_steps and not filt:
                ctx.status(f"schedules: {V:g} px/s, calibrating filter")
                r5 = _fit_uncertain(ctx, _sch.with_feature_filter(r2b.scenario, FILTER_BW, "calibrating"),
                                    s.sched_filter_steps)
                r6 = _fit_uncertain(ctx, _sch.apply(r5.scenario, kind="both", behind_px=BEHIND_PX),
                                    s.sched_filter_steps)
                filt = {VARIANTS[4]: r5.scenario, VARIANTS[5]: r6.scenario}
                lam[VARIANTS[5]] = r6.settings.get("feed_limit_scale")
                wall.update(calibrating_filter=r5.wall_s, calibrating_filter_schedules=r6.wall_s)
                info.update(calibrating_filter_best_step=r5.best_step, calibrating_filter_schedules_best_step=r6.best_step,
                            calibrating_filter_schedules_limit_scale=r6.settings.get("feed_limit_scale"),
                            calibrating_filter_gains=gains_jsonable(r5.gains_after),
                            calibrating_filter_schedules_constant_part=gains_jsonable(
                                {k: v for k, v in r6.gains_after.items() if not k.startswith("schedule.")}))
                variants.update(filt)
            elif filt:  # not retuned at this lap time
                for k, v in filt.items():
                    variants[k], lam[k] = _moved(v, sc1)
                info["calibrating_filter_retuned"] = False
        else:
            # Quick (CI's budget): not trained — the CNC heuristic (feed slower where the curvature is
            # larger, at the same lap time) on the hand gains, and the calibrating filter on the hand
            # gains, through the same study code.
            r4 = None
            variants[VARIANTS[3]] = _sch.apply(sc1, kind="both", behind_px=BEHIND_PX,
                                               weights={"feed": QUICK_FEED_WEIGHTS + [0.0] * 6})
            variants[VARIANTS[4]] = _sch.with_feature_filter(sc1, FILTER_BW, "calibrating")
        row = {}
        for name, sc in variants.items():
            b = ctx.evaluate(sc, f"{name} {V:g} px/s", n=n_eval, seed=EVAL_SEED)
            pt = _point(name, V, sc, b)
            pt.update(_limits(sc))
            if lam.get(name) is not None and sc.schedule is not None and sc.schedule.on_feed:
                pt["feed_limit_scale"] = lam[name]
            res["pareto"].append(pt)
            row[name] = (sc, b)
        runs[V] = row
        res.setdefault("tuned", {})[f"{V:g}"] = {
            **({"constant_gains": gains_jsonable(_tune.gains_of(variants[VARIANTS[1]], _tune.default_gains(sc1))),
                "gain_schedule": _schedule_json(variants[VARIANTS[2]])} if s.sched_full else {}),
            "gain_feed_schedule": _schedule_json(variants[VARIANTS[3]]),
            **({"gain_feed_schedule_constant_part": gains_jsonable({k: v for k, v in r4.gains_after.items()
                                                                   if not k.startswith("schedule.")})} if r4 else {}),
            **({"calibrating_filter_schedules": _schedule_json(variants[VARIANTS[5]])} if VARIANTS[5] in variants
               else {}),
            **info, "wall_s": wall}
    res["pareto"].sort(key=lambda p: (p["feed_rate"], VARIANTS.index(p["variant"])))
    if not s.sched_full:
        res["note"] = (f"level {s.level!r}: the hand gains and, untrained, a feed schedule slower where the curvature "
                       f"is larger (weights {QUICK_FEED_WEIGHTS}) and the calibrating filter (ω_f = {FILTER_BW:g}/s) — "
                       f"training, the comparison with tuned constant gains, the minimum lap time and the transfer "
                       f"check run at the full level")
        ctx.status("schedules: figures")
        figs.update(_figures(ctx, res, runs, V0))
        ctx.out.mkdir(parents=True, exist_ok=True)
        _io.write_json(str(ctx.out / "schedules.json"), {**res, "figures": figs})
        return StudyResult(res, figs)
    row0 = runs[V0]
    (sc2_0, b2_0), b4_0 = row0["tuned constant"], row0["gain + feed schedule"][1]
    best = VARIANTS[5] if VARIANTS[5] in row0 else VARIANTS[3]  # the schedule: the best one built
    sc_best, b_best = row0[best]
    eps = float(np.mean(b2_0.m["contour_max"]))
    keys = ("contour_max", "contour_rms", "tracking_rms")
    res["at_paper_feed"] = {
        "feed_rate": V0, "schedule_variant": best,
        "schedule_minus_constant": {k: paired(b_best.m[k], b2_0.m[k]) for k in keys},
        "gain_feed_schedule_minus_constant": {k: paired(b4_0.m[k], b2_0.m[k]) for k in keys},
        "gain_schedule_minus_constant": {k: paired(row0["gain schedule"][1].m[k], b2_0.m[k])
                                         for k in ("contour_max", "contour_rms")},
    }
    if VARIANTS[5] in row0:
        b5 = row0[VARIANTS[4]][1]
        res["at_paper_feed"]["filter_minus_constant"] = {k: paired(b5.m[k], b2_0.m[k]) for k in keys}
        res["at_paper_feed"]["filter_schedules_minus_filter"] = {k: paired(b_best.m[k], b5.m[k]) for k in keys}
        # The filter leans on the encoders through a camera model: score it with that model wrong.
        ctx.status("schedules: random calibration error")
        ms = {v: evaluate_uncertain(row0[v][0], n_eval) for v in (VARIANTS[1], VARIANTS[4], VARIANTS[5])}
        res["random_calibration"] = {
            "uncertainty": CALIB_UNCERTAINTY,
            "points": [{"variant": v, **{f"{k}_px": ci95(m[k]) for k in ("contour_max", "contour_rms")}}
                       for v, m in ms.items()],
            "schedule_minus_constant": {k: paired(ms[VARIANTS[5]][k], ms[VARIANTS[1]][k])
                                        for k in ("contour_max", "contour_rms")},
            "filter_minus_constant": {k: paired(ms[VARIANTS[4]][k], ms[VARIANTS[1]][k])
                                      for k in ("contour_max", "contour_rms")}}
    # Objective (b): minimum lap time with the lap-2 max contour error <= that of tuned constant gains at V0,
    # from the fastest lap of the front already within ε (the tuner then only has to go faster; from
    # V0 its 60 small steps stopped at 1.37x with the error far below ε in one run, 1.60x in another).
    if s.sched_min_time_steps:
        ctx.status("schedules: minimum lap time")
        within = [(float(_sch.lap_time(runs[V][best][0])), V) for V in runs
                  if float(np.mean(runs[V][best][1].m["contour_max"])) <= eps]
        V_start = min(within)[1] if within else V0
        sc_start = runs[V_start][best][0]
        sc_b0 = _sch.apply(sc_start, sc_start.schedule, kind="both")
        unc = {"uncertainty": _sim.make_uncertainty(**CALIB_UNCERTAINTY)} if best == VARIANTS[5] else {}
        rb = _tune.tune(sc_b0, steps=s.sched_min_time_steps, n_seeds=s.sched_seeds, max_contour_error=eps,
                        lr=s.sched_min_time_lr, val_seeds=s.tune_val, test_seeds=s.tune_val, val_every=5, seed=TUNE_SEED,
                        progress=False, **unc)
        bb = ctx.evaluate(rb.scenario, "minimum lap time", n=n_eval, seed=EVAL_SEED)
        pt = _point("min lap time @ ε", float(rb.scenario.feed.v), rb.scenario, bb)
        pt.update(_limits(rb.scenario))
        res["min_lap_time"] = {**pt, "from_variant": best, "start_feed_rate": V_start, "epsilon_px": eps,
                               "speedup_vs_constant": float(_sch.lap_time(sc2_0)) / pt["lap_time_s"],
                               "feed_rate_px_s": float(rb.scenario.feed.v), "schedule": _schedule_json(rb.scenario),
                               "feed_limit_scale": rb.settings.get("feed_limit_scale"), "wall_s": rb.wall_s}
    t_const = float(_sch.lap_time(sc2_0))
    res["equal_error_speedup"] = {**_equal_error(res["pareto"], eps, t_const, best), "variant": best}
    res["equal_error_speedup_by_variant"] = {v: _equal_error(res["pareto"], eps, t_const, v)
                                             for v in VARIANTS[2:] if v in row0}
    # Transfer: the schedules of V0 on other contours, not retuned (a feed schedule is shrunk onto
    # the limits there, as a planner would: enforce_limits).
    if s.sched_transfer:
        tr = []
        shown = [v for v in (VARIANTS[0], VARIANTS[1], VARIANTS[3], VARIANTS[4], VARIANTS[5]) if v in row0]
        for shape in TRANSFER_SHAPES:
            ctx.status(f"schedules: transfer, {shape}")
            hand = _sim.make_scenario(image=transfer_image(shape, base.camera))
            entry = {"shape": shape, "lap_length_px": float(hand.path.length),
                     "max_curvature_per_px": float(np.max(path_info(hand.path).kappa))}
            bs = {}
            for name in shown:
                sc, lam_t = (hand, None) if name == VARIANTS[0] else _moved(row0[name][0], hand)
                b = ctx.evaluate(sc, f"transfer {shape} {name}", n=n_eval, seed=EVAL_SEED, series=False)
                bs[name] = b
                entry[name] = {**_point(name, V0, sc, b), **_limits(sc)}
                if lam_t is not None and sc.schedule is not None and sc.schedule.on_feed:
                    entry[name]["feed_limit_scale"] = lam_t
            entry["schedule_variant"] = best
            entry["schedule_minus_constant"] = {k: paired(bs[best].m[k], bs[VARIANTS[1]].m[k])
                                                for k in ("contour_max", "contour_rms")}
            entry["gain_feed_schedule_minus_constant"] = {k: paired(bs[VARIANTS[3]].m[k], bs[VARIANTS[1]].m[k])
                                                          for k in ("contour_max", "contour_rms")}
            tr.append(entry)
        res["transfer"] = tr
    ctx.status("schedules: figures")
    figs.update(_figures(ctx, res, runs, V0))
    ctx.out.mkdir(parents=True, exist_ok=True)
    _io.write_json(str(ctx.out / "schedules.json"), {**res, "figures": figs})
    return StudyResult(res, figs)


def _equal_error(pareto: list, eps: float, t_const: float, variant: str = VARIANTS[3]) -> dict:
    """Lap time of ``variant`` at the error ``eps`` (linear interpolation along its front, lap
    time against max error), and the speed-up over ``t_const``."""
    pts = sorted((p["lap_time_s"], p["contour_max_px"]) for p in pareto if p["variant"] == variant
                 and p["contour_max_px"] is not None)
    out = {"epsilon_px": eps, "constant_lap_time_s": t_const}
    if len(pts) < 2:
        return {**out, "lap_time_s": None, "speedup": None, "note": "one lap time only"}
    T = np.array([p[0] for p in pts])
    E = np.array([p[1] for p in pts])
    if E.min() > eps:
        return {**out, "lap_time_s": None, "speedup": None, "note": "the schedule is above ε at every lap time"}
    ok = np.flatnonzero(E <= eps)
    i = ok.min()  # the fastest grid point at or below ε
    if i == 0:
        return {**out, "lap_time_s": float(T[0]), "speedup": t_const / float(T[0]),
                "note": "at or below ε at the fastest lap time of the grid (a lower bound on the speed-up)"}
    t = float(np.interp(eps, [E[i], E[i - 1]], [T[i], T[i - 1]]))
    return {**out, "lap_time_s": t, "speedup": t_const / t, "note": "interpolated between grid points"}


# --------------------------------------------------------------------------- figures


def variant_colors() -> dict:
    C = colors()
    return {VARIANTS[0]: C.get("pi", "#d95f02"), VARIANTS[1]: "#7570b3", VARIANTS[2]: "#1b9e77", VARIANTS[3]: "#e7298a",
            VARIANTS[4]: "#66a61e", VARIANTS[5]: "#a6761d"}


def pareto_figure(res: dict, path: str, cols: dict | None = None) -> str:
    """Lap time against the lap-2 max contour error, every variant (left) and the tuned ones
    zoomed (right), from the study's numbers alone (``res``: its JSON)."""
    plt = pyplot()
    cols = cols or variant_colors()
    mt = res.get("min_lap_time")
    with style():
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.0))
        for ax, shown in zip(axes, (VARIANTS, VARIANTS[1:])):
            for v in shown:
                pts = sorted((p for p in res["pareto"] if p["variant"] == v), key=lambda p: p["lap_time_s"])
                if not pts:
                    continue
                ax.errorbar([p["lap_time_s"] for p in pts], [p["contour_max_px"] for p in pts],
                            yerr=[p["ci95"]["contour_max_px"] for p in pts], color=cols[v], marker="o", ms=4, lw=1.3,
                            capsize=2.5, label=v)
            if mt:
                ax.errorbar([mt["lap_time_s"]], [mt["contour_max_px"]], yerr=[mt["ci95"]["contour_max_px"]],
                            color="k", marker="*", ms=10, ls="none", capsize=2.5,
                            label=f"minimum lap time at ε = {mt['epsilon_px']:.3f} px ({mt['speedup_vs_constant']:.2f}×)")
                ax.axhline(mt["epsilon_px"], color="k", lw=0.6, ls=":")
            ax.set_xlabel("lap-2 time of the command (s)")
            ax.set_ylabel("lap-2 max contour error (px)")
            lo, hi = ax.get_xlim()  # one lap time (the quick level): at least a second across, not 4 ms
            if hi - lo < 1.0:
                ax.set_xlim((lo + hi) / 2 - 0.5, (lo + hi) / 2 + 0.5)
        axes[0].set_title(f"Lap time vs precision (mean of {res['pareto'][0]['n_seeds']} held-out seeds, 95 % CI)")
        axes[1].set_title("untrained (quick level), zoomed" if "note" in res else "the tuned variants (zoom)")
        axes[0].legend(loc="best")
        fig.tight_layout()
        return save(fig, path)


def _figures(ctx: Context, res: dict, runs: dict, V0: float) -> dict:
    plt = pyplot()
    cols = variant_colors()
    what = "Learned" if not res.get("note") else "Untrained (quick level)"  # the quick level trains nothing
    figs = {}
    figs["pareto"] = ctx.figure(pareto_figure(res, ctx.fig_path("schedules_pareto.png"), cols),
                                "Pareto front: lap time against the lap-2 max contour error.")
    sc4, b4 = runs[V0][VARIANTS[3]]
    sch = sc4.schedule
    learned = [(lab, runs[V0][v][0].schedule, cols[v]) for v, lab in ((VARIANTS[2], "gain schedule"),
                                                                       (VARIANTS[3], "gain + feed"),
                                                                       (VARIANTS[5], "with the filter"))
               if v in runs[V0]]
    feeds = [(v, runs[V0][v][0]) for v in (VARIANTS[3], VARIANTS[5]) if v in runs[V0]]
    with style():
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
        k = np.geomspace(1e-4, 0.2, 300)
        B = np.asarray(_sch.basis(sch, jnp.asarray(k, sch.kappa.dtype)), np.float64)
        for g, ls in zip(_sch.GAIN_NAMES[sc4.controller], ("-", "--", ":")):
            for lab, s_, c in learned:
                w = np.log(np.asarray(getattr(s_, g), np.float64))[:s_.n_basis]  # local-curvature part
                ax1.semilogx(k, np.exp(B @ w), color=c, ls=ls, lw=1.3, label=f"{g} ({lab})")
        ax1.axhline(1.0, color="k", lw=0.6)
        ax1.set_xlabel("smoothed |curvature| κ̄ (1/px)")
        ax1.set_ylabel("gain / tuned constant gain")
        ax1.set_title(f"{what} gain schedules g(κ)/g₀")
        ax1.legend(ncol=2, fontsize=7)
        L = float(sc4.path.length)
        sg = np.arange(sch.kappa.shape[0]) * (L / sch.kappa.shape[0])
        kap = np.asarray(sch.kappa, np.float64)
        for v, sc_ in feeds:
            r, _ = _sch.feed_shape(sc_)
            rv = np.asarray(r(jnp.asarray(sg, sch.kappa.dtype)), np.float64)
            ax2.plot(sg, float(sc_.feed.v) * rv, color=cols[v], lw=1.3, label=f"V(s): {v}")
        ax2.axhline(float(sc4.feed.v), color=cols[VARIANTS[1]], lw=1.0, ls="--", label="constant feed (same lap time)")
        ax2.set_xlabel("arc length along the contour (px)")
        ax2.set_ylabel("feed rate (px/s)")
        ax2b = ax2.twinx()
        ax2b.plot(sg, kap, color="0.45", lw=0.8, ls=":")
        ax2b.set_ylabel("smoothed |κ| (1/px, dotted)", color="0.4")
        ax2b.grid(False)
        ax2b.spines["right"].set_visible(True)
        ax2.set_title(f"{what} feed rate along the contour ({V0:g} px/s lap time)")
        ax2.legend(loc="lower left", fontsize=7)
        fig.tight_layout()
        figs["learned"] = ctx.figure(save(fig, ctx.fig_path("schedules_learned.png")),
                                     "The learned schedules against curvature and along the contour.")
    info = path_info(sc4.path)
    N = sc4.path.n_segments
    with style():
        fig, ax = plt.subplots(figsize=(11, 4.4))
        for v in [v for v in VARIANTS if v in runs[V0]]:
            sc, b = runs[V0][v]
            lap = np.flatnonzero((b.xi >= N) & (b.xi < 2 * N))
            arc = info.arc[info.index(b.xi[lap])]
            o = np.argsort(arc, kind="stable")
            ax.plot(arc[o], b.cont[:, lap].mean(axis=0)[o], color=cols[v], lw=1.1, label=f"{v} (mean of {b.n} seeds)")
        ax.set_xlabel("arc length along the contour (px), lap 2")
        ax.set_ylabel("contour error (px)")
        axk = ax.twinx()
        axk.plot(info.arc, info.kappa, color="0.45", lw=0.8, ls=":")
        axk.set_ylabel("|curvature| (1/px, dotted)", color="0.4")
        axk.grid(False)
        axk.spines["right"].set_visible(True)
        ax.set_xlim(0, info.length)
        ax.set_title(f"Lap-2 contour error along the path at the {V0:g} px/s lap time")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=3, frameon=False)
        fig.tight_layout()
        figs["along"] = ctx.figure(save(fig, ctx.fig_path("schedules_along_path.png")),
                                   "Contour error along the path beside the curvature.")
    if res.get("transfer"):
        with style():
            tr = res["transfer"]
            fig, ax = plt.subplots(figsize=(8.4, 4.4))
            names = ["built-in object"] + [t["shape"] for t in tr]
            groups = [v for v in (VARIANTS[0], VARIANTS[1], VARIANTS[3], VARIANTS[4], VARIANTS[5]) if v in tr[0]]
            base_pts = {p["variant"]: p for p in res["pareto"] if p["feed_rate"] == V0}
            w = 0.8 / len(groups)
            for j, v in enumerate(groups):
                ys = [base_pts[v]["contour_max_px"]] + [t[v]["contour_max_px"] for t in tr]
                es = [base_pts[v]["ci95"]["contour_max_px"]] + [t[v]["ci95"]["contour_max_px"] for t in tr]
                ax.bar(np.arange(len(names)) + (j - (len(groups) - 1) / 2) * w, ys, w, yerr=es, color=cols[v],
                       capsize=2, label=v)
            ax.set_xticks(range(len(names)), names)
            ax.set_ylabel("lap-2 max contour error (px)")
            ax.set_title(f"Transfer: schedules learned on the built-in object, not retuned ({V0:g} px/s)")
            ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, frameon=False)
            fig.tight_layout()
            figs["transfer"] = ctx.figure(save(fig, ctx.fig_path("schedules_transfer.png")),
                                          "Transfer of the learned schedules to other contours.")
    return figs


# --------------------------------------------------------------------------- report


def claims(r: dict) -> list:
    """The issue's goals as verdict rows (``detail`` carries the numbers), for the gain + feed
    schedule of the paper's loop (4) and, where built, for the calibrating filter with its
    schedules (6) — both against the paper's loop with tuned constant gains (2); and the
    schedules' own share on top of the filter (6 vs 5)."""
    rows = []
    if not r or "pareto" not in r:
        return rows
    ap = r.get("at_paper_feed", {})
    V0 = ap.get("feed_rate")
    six = ap.get("schedule_variant") == VARIANTS[5]
    who = {VARIANTS[3]: "the gain + feed schedule (4, the paper's loop)",
           VARIANTS[5]: "the calibrating filter with gain + feed schedules (6)"}
    prec = [(VARIANTS[3], ap.get("gain_feed_schedule_minus_constant", ap.get("schedule_minus_constant", {})))]
    if six:
        prec.append((VARIANTS[5], ap["schedule_minus_constant"]))
    for v, d in prec:
        d = d.get("contour_max", {})
        if d.get("rel_pct") is not None:
            rows.append({"id": "schedule_precision", "claim": f"{who[v]} has ≥ 30 % lower lap-2 max contour error "
                         "than tuned constant gains at the same lap time",
                         "condition": f"{V0:g} px/s lap time, held-out seeds", "numbers": {},
                         "verdict": "holds" if d["rel_pct"] <= -30.0 else "does not hold",
                         "detail": f"− tuned constant: {d['rel_pct']:+.1f} % ± {d['rel_ci95_pct']:.1f} %"})
    d = ap.get("filter_schedules_minus_filter", {}).get("contour_max", {})
    if d.get("rel_pct") is not None:
        rows.append({"id": "schedule_share", "claim": "on top of the calibrating filter, the schedules lower the "
                     "lap-2 max contour error (6 vs 5, constant gains with the same filter)",
                     "condition": f"{V0:g} px/s lap time, held-out seeds", "numbers": {},
                     "verdict": "holds" if d["diff"] + d["ci95"] < 0.0 else "does not hold",
                     "detail": f"6 − 5: {d['rel_pct']:+.1f} % ± {d['rel_ci95_pct']:.1f} %"})
    # Speed: the fastest lap *measured* on held-out seeds at or below ε (the minimum-lap-time
    # tuning's, or a grid point of the front); an interpolated front only when none is measured.
    mt = r.get("min_lap_time")
    by = r.get("equal_error_speedup_by_variant", {VARIANTS[3]: r.get("equal_error_speedup", {})})
    for v in [x for x in (VARIANTS[3], VARIANTS[5]) if x in by]:
        eq, meas, interp = by[v], [], []
        if (mt and mt.get("from_variant", VARIANTS[3]) == v and mt["contour_max_px"] is not None
                and mt["contour_max_px"] <= mt["epsilon_px"]):
            meas.append((mt["speedup_vs_constant"], f"minimum-lap-time tuning from {mt.get('start_feed_rate', V0):g} px/s"))
        if eq.get("speedup") is not None:
            (meas if str(eq.get("note", "")).startswith("at or below") else interp).append(
                (eq["speedup"], f"along the front: {eq['note']}"))
        cands = meas or interp
        if cands:
            sp, how = max(cands)
            rows.append({"id": "schedule_speed", "claim": f"at equal lap-2 max contour error {who[v]} finishes the "
                         "lap ≥ 1.5× faster", "condition": f"ε = max error of tuned constant gains at {V0:g} px/s",
                         "numbers": {}, "verdict": "holds" if sp >= 1.5 else "does not hold",
                         "detail": f"{sp:.2f}× ({how})"})
    for t in r.get("transfer", []):
        pairs = [(VARIANTS[3], t.get("gain_feed_schedule_minus_constant", t.get("schedule_minus_constant")))]
        if t.get("schedule_variant") == VARIANTS[5]:
            pairs.append((VARIANTS[5], t["schedule_minus_constant"]))
        for v, dd in pairs:
            d = (dd or {}).get("contour_max", {})
            if d.get("diff") is not None:
                rows.append({"id": "schedule_transfer", "claim": f"{who[v]} transfers to {t['shape']} without "
                             "retuning: no worse than tuned constant gains", "condition": "lap-2 max contour error",
                             "numbers": {}, "verdict": "holds" if d["diff"] - d["ci95"] <= 0.0 else "does not hold",
                             "detail": f"− tuned constant: {d['rel_pct']:+.1f} % ± {d['rel_ci95_pct']:.1f} %"})
    return rows


def section(r: dict, figs: dict) -> list:
    L = ["## Beyond the paper: curvature-scheduled gains and feed rate, trained end to end\n", f"{r['setup']}\n"]
    if r.get("note"):
        L.append(f"> **Note:** {r['note']}.\n")
    L.append(img(figs, "pareto") + "\n" + img(figs, "learned") + "\n" + img(figs, "along") + "\n")
    rows = []
    for p in r["pareto"]:
        rows.append([f"{p['feed_rate']:g}", p["variant"], f"{p['lap_time_s']:.2f}",
                     fmt({"mean": p["contour_max_px"], "ci95": p["ci95"]["contour_max_px"]}),
                     fmt({"mean": p["contour_rms_px"], "ci95": p["ci95"]["contour_rms_px"]}),
                     f"{p['tracking_rms_px']:.3f}",
                     f"{p['max_accel_ratio']:.2f} / {p['max_jerk_ratio']:.2f}" if "max_accel_ratio" in p else "—"])
    L.append(table(rows, ["feed (px/s)", "variant", "lap 2 (s)", "contour max (px)", "contour RMS (px)",
                          "tracking RMS (px)", "max |s̈|/A, |s⃛|/J"]))
    mt = r.get("min_lap_time")
    if mt:
        L.append(f"Minimum lap time at ε = {mt['epsilon_px']:.3f} px (the tuned constant gains' max at "
                 f"{r['at_paper_feed']['feed_rate']:g} px/s; {mt.get('from_variant', VARIANTS[3])}, tuned from its "
                 f"{mt.get('start_feed_rate', r['at_paper_feed']['feed_rate']):g} px/s lap): {mt['lap_time_s']:.2f} s "
                 f"(feed {mt['feed_rate_px_s']:.1f} "
                 f"px/s), {mt['speedup_vs_constant']:.2f}× faster, max contour error "
                 f"{fmt({'mean': mt['contour_max_px'], 'ci95': mt['ci95']['contour_max_px']})} px.\n")
    for v, eq in r.get("equal_error_speedup_by_variant", {"gain + feed schedule": r.get("equal_error_speedup", {})}).items():
        if eq.get("speedup") is not None:
            L.append(f"Along the front: {v} reaches ε at a {eq['lap_time_s']:.2f} s lap, "
                     f"{eq['speedup']:.2f}× faster ({eq['note']}).\n")
    at = r.get("at_paper_feed", {})
    for key, what in (("filter_minus_constant", "calibrating filter − tuned constant"),
                      ("filter_schedules_minus_filter", "its schedules − the filter alone"),
                      ("gain_feed_schedule_minus_constant", "gain + feed schedule (no filter) − tuned constant")):
        d = at.get(key, {}).get("contour_max", {})
        if d.get("rel_pct") is not None:
            L.append(f"- {what}: {d['rel_pct']:+.1f} % ± {d['rel_ci95_pct']:.1f} % lap-2 max contour error.\n")
    rc = r.get("random_calibration")
    if rc:
        u = rc["uncertainty"]
        L.append(f"\nWith a random calibration error per held-out seed (std: focal length {100 * u['mu_scale']:g} %, "
                 f"camera rotation {u['cam_rot']:g} rad, links {100 * u['l_scale']:g} %), not retuned:\n")
        L.append(table([[p["variant"], fmt(p["contour_max_px"]), fmt(p["contour_rms_px"])] for p in rc["points"]],
                       ["variant", "contour max (px)", "contour RMS (px)"]))
    if r.get("transfer"):
        L.append(img(figs, "transfer") + "\n")
        shown = [v for v in VARIANTS if v in r["transfer"][0]]
        rows = [[t["shape"], f"{t['max_curvature_per_px']:.3f}"] + [fmt({"mean": t[v]["contour_max_px"],
                                                                         "ci95": t[v]["ci95"]["contour_max_px"]})
                                                                    for v in shown]
                for t in r["transfer"]]
        L.append(table(rows, ["contour", "max |κ| (1/px)", *shown]))
    L.append("\n")
    return L
