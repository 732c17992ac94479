"""Designs for the schedules study's precision goal (docs/schedules.md, "Designs tried"): can a
loop that is slow where it matters be more precise at the paper's lap time?

Stages (each cached in DIR as JSON, written atomically; a rerun resumes after the last finished
stage), every score on the same held-out seeds (``seed_keys(1000, n)`` as in the study):

1. tuned constant gains at 60 px/s, as the study tunes them (4 starts × 120 steps, then 240 more;
   loss lap-2 max + RMS contour error, 8 fresh seeds per step, 16 validation seeds);
2. the same tuner for a 20 px/s lap (60 steps from 1): how precise a slow loop can be, and those
   gains on the 60 px/s lap;
3. the CNC heuristic at the 60 px/s lap time — a feed schedule slower where the curvature is larger
   (the quick level's weights × 1, 2, 3: at the largest curvature 0.41×, 0.17×, 0.07× the straights'
   speed) — with the gains of 1 and of 2, untrained;
4. the gain + feed schedule trained from 1 with twice the seeds per step and 2.5× the study's
   steps (300 × 16, lr 0.05);
5. the same schedule trained *noise-free* from 1 (σ = 0: every seed is the same rollout, so the
   gradient has no seed noise; 150 steps on 2 seeds), scored with the noise;
6. 5 fine-tuned with the noise (100 × 16, lr 0.02): does a clean start get past 4's basin?
7. the schedule trained from 1 on one *fixed* set of 24 noisy seeds (common random numbers: a
   deterministic objective, 150 steps, lr 0.05), scored on the held-out seeds;
8. the low-pass feature filter (``feature_filter="lowpass"``: a first-order low-pass on the
   controller's image error): its bandwidth chosen on a grid with the gains of 1, then the
   gains, the observer and the bandwidth tuned together (150 × 16, lr 0.05);
9. the same with the predictive feature filter (the default kind: the error's motion predicted
   from the encoders through the controller's models, corrected by the camera) — the
   constant-gain baseline *with* the filter;
10. from 9, the gain + feed schedule with the filter's bandwidth scheduled too (150 × 16, lr 0.05);
11. as 9 but trained under a per-seed calibration uncertainty (``UNCERTAINTY``: what a
    visual servo must tolerate), from the gains of 1 and ω_f = 1/s;
12. from 11, the gain + feed + filter schedule under the same uncertainty;
13. the baseline for 11–12: the constant gains of 1, no filter, tuned further (150 × 16) under the
    same uncertainty;
14. the calibrating feature filter (the encoders' position, corrected by an online estimate of the
    camera-vs-encoder calibration error) tuned under the uncertainty, from the gains of 1 and
    ω_f = 1/s;
15. from 14, the gain + feed + filter schedules under the uncertainty.
Stages 9–15 are also scored with a calibration error (``CALIB``; not retuned) beside 1.

    python experiments/schedules_designs.py --out results/schedules_designs [--seeds 64] [--only 1,8,9,...,15]

~45 min on 2 cores (stages 1–4 ~25, 5–6 ~8, 7 ~15). Prints one line per configuration: lap time, max / RMS contour error, tracking
RMS, the feed schedule's max |s̈|/A and |s⃛|/J.
"""

import argparse
import json
import os
import sys
import time

import numpy as np

CNC_WEIGHTS = (0.3, 0.2, 0.0, -0.3, -0.6, -0.9)  # = studies.schedules.QUICK_FEED_WEIGHTS
#: The calibration error the predictive filter's stages are also scored with (focal length +2 %,
#: camera rotated by ~0.8°, links ±1 %): what its encoder prediction gets wrong.
CALIB = dict(mu_scale=1.02, cam_rot=(0.01, -0.01, 0.005), l_scale=(1.01, 0.99))
#: Per-seed calibration randomisation of stages 11–15 (std: focal length 2 %, camera rotation
#: 0.01 rad per axis, link lengths 1 %; the schedules study's ``CALIB_UNCERTAINTY``): ``CALIB``
#: is about one standard deviation of it.
UNCERTAINTY = dict(mu_scale=0.02, cam_rot=0.01, l_scale=0.01)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="results/schedules_designs", metavar="DIR", help="stage results (JSON)")
    p.add_argument("--seeds", type=int, default=64, help="held-out seeds per score")
    p.add_argument("--only", default=None, metavar="LIST",
                   help="comma-separated stages to run and score (default: all; 1 always runs)")
    p.add_argument("--replot", action="store_true",
                   help="only redraw filter_designs.png from the scores JSON in --out (no simulation)")
    args = p.parse_args(argv)
    if args.replot:
        import glob
        files = sorted(glob.glob(os.path.join(args.out, "scores*.json")), key=os.path.getmtime)
        if not files:
            p.error(f"--replot: no scores*.json in {args.out!r}")
        _filter_figure(json.load(open(files[-1]))["rows"], os.path.join(args.out, "filter_designs.png"))
        return 0
    try:
        only = None if args.only is None else {int(x) for x in args.only.split(",")} | {1}
    except ValueError:
        p.error(f"--only must be comma-separated stage numbers; got {args.only!r}")
    if only is not None and not only <= set(range(1, 16)):
        p.error(f"--only: stages are 1-15; got {args.only!r}")
    if args.seeds < 2:
        p.error(f"--seeds must be >= 2; got {args.seeds}")
    import ibvs_jax as ij
    from ibvs_jax import _io
    from ibvs_jax import schedules as S
    from ibvs_jax.studies.base import EVAL_SEED, with_gains
    from ibvs_jax.studies.schedules import BEHIND_PX

    os.makedirs(args.out, exist_ok=True)
    rows = []

    def emit(label, sc, m):
        x = np.asarray(m.contour_max, np.float64)
        row = {"config": label, "lap_time_s": float(S.lap_time(sc)), "contour_max_px": float(x.mean()),
               "ci95_px": float(1.96 * x.std(ddof=1) / np.sqrt(x.size)),
               "contour_rms_px": float(np.mean(m.contour_rms)), "tracking_rms_px": float(np.mean(m.tracking_rms))}
        if sc.schedule is not None and sc.schedule.on_feed:
            row["accel_ratio"], row["jerk_ratio"] = (float(r.max()) for r in S.limit_ratios(sc))
        lim = f" |s̈|/A {row['accel_ratio']:.2f} |s⃛|/J {row['jerk_ratio']:.2f}" if "accel_ratio" in row else ""
        print(f"{label:58s} lap {row['lap_time_s']:6.2f} s  max {row['contour_max_px']:.3f} ± {row['ci95_px']:.3f} px  "
              f"RMS {row['contour_rms_px']:.3f}  tracking {row['tracking_rms_px']:.3f}{lim}", flush=True)
        rows.append(row)

    def score(label, sc):
        emit(label, sc, ij.monte_carlo(sc, n_seeds=args.seeds, seed=EVAL_SEED))

    def stage(name, fn, needs=()):
        # A finished stage is read back whatever --only says (later stages start from it); an
        # unfinished one runs only when --only names it and the stages it starts from exist.
        path = os.path.join(args.out, f"{name}.json")
        if os.path.exists(path):
            return json.load(open(path))
        if only is not None and int(name.split("_")[0]) not in only:
            return None
        if any(x is None for x in needs):
            print(f"[{name}] skipped: it starts from a stage that has not run (add it to --only)", flush=True)
            return None
        t = time.perf_counter()
        print(f"[{name}] ...", flush=True)
        out = fn()
        print(f"[{name}] {time.perf_counter() - t:.0f} s", flush=True)
        _io.write_json(path, out)
        return out

    def full(g):  # every digit: a gain tuned towards 0 must stay > 0
        return {k: np.asarray(v, np.float64).tolist() for k, v in g.items()}

    def tune(sc, steps, **kw):
        return ij.tune(sc, steps=steps, loss="max+rms", seed=0, progress=False,
                       **{"n_seeds": 8, "lr": 0.1, "val_seeds": 16, "test_seeds": 16, "val_every": 5, **kw})

    base = ij.default_scenario()
    slow = ij.default_scenario(feed_rate=20.0)

    def s1():
        r = tune(base, 120, starts=4)
        return full(tune(r.scenario, 240).gains_after)

    g1 = stage("1_constant_60", s1)
    g2 = stage("2_constant_20", lambda: full(tune(with_gains(slow, g1), 60).gains_after))

    def s4():
        sc = S.apply(with_gains(base, g1), kind="both", behind_px=BEHIND_PX)
        r = tune(sc, 300, n_seeds=16, lr=0.05, val_seeds=32, val_every=10)
        return {"gains": full(r.gains_after), "best_step": r.best_step}

    d4 = stage("4_schedules_300x16", s4)
    sched = S.apply(base, kind="both", behind_px=BEHIND_PX)
    quiet = ij.make_noise(sigma_px=0.0)

    def s5():
        sc = S.apply(with_gains(base, g1), kind="both", behind_px=BEHIND_PX).replace(noise=quiet)
        r = tune(sc, 150, n_seeds=2, lr=0.05, val_seeds=2, test_seeds=2, val_every=5)
        return {"gains": full(r.gains_after), "best_step": r.best_step}

    d5 = stage("5_schedules_noise_free", s5)

    def s6():
        r = tune(with_gains(sched, d5["gains"]), 100, n_seeds=16, lr=0.02, val_seeds=32, val_every=10)
        return {"gains": full(r.gains_after), "best_step": r.best_step}

    d6 = stage("6_noise_free_then_noisy", s6, needs=(d5,))

    def s7():
        sc = S.apply(with_gains(base, g1), kind="both", behind_px=BEHIND_PX)
        r = tune(sc, 150, n_seeds=24, lr=0.05, val_seeds=32, val_every=10, fresh_seeds=False)
        return {"gains": full(r.gains_after), "best_step": r.best_step}

    d7 = stage("7_schedules_fixed_seeds", s7)

    def filter_stage(kind, grid):
        pick = {}
        for bw in grid:  # on training seeds (not the held-out ones)
            m = ij.monte_carlo(S.with_feature_filter(with_gains(base, g1), bw, kind), n_seeds=16, seed=0)
            pick[bw] = float(np.mean(m.contour_max) + np.mean(m.contour_rms))
        bw0 = min(pick, key=pick.get)
        print(f"[{kind}] filter bandwidth on the gains of 1 (max + RMS, 16 seeds): {pick}; from {bw0:g} 1/s", flush=True)
        r = tune(S.with_feature_filter(with_gains(base, g1), bw0, kind), 150, n_seeds=16, lr=0.05, val_seeds=32,
                 val_every=10)
        return {"gains": full(r.gains_after), "best_step": r.best_step, "grid": pick}

    d8 = stage("8_feature_filter_lowpass", lambda: filter_stage("lowpass", (5.0, 10.0, 20.0, 40.0, 80.0)))
    d9 = stage("9_feature_filter_predictive", lambda: filter_stage("predictive", (0.5, 1.0, 2.0, 5.0, 10.0)))

    def s10():
        sc = S.apply(with_gains(S.with_feature_filter(base, 1.0), d9["gains"]), kind="both", behind_px=BEHIND_PX)
        r = tune(sc, 150, n_seeds=16, lr=0.05, val_seeds=32, val_every=10)
        return {"gains": full(r.gains_after), "best_step": r.best_step}

    d10 = stage("10_filter_schedules", s10, needs=(d9,))
    unc = ij.sim.make_uncertainty(**UNCERTAINTY)

    def s11():
        sc = S.with_feature_filter(with_gains(base, g1), 1.0)
        r = tune(sc, 150, n_seeds=16, lr=0.05, val_seeds=32, val_every=10, uncertainty=unc)
        return {"gains": full(r.gains_after), "best_step": r.best_step}

    d11 = stage("11_predictive_uncertain", s11)

    def s12():
        sc = S.apply(with_gains(S.with_feature_filter(base, 1.0), d11["gains"]), kind="both", behind_px=BEHIND_PX)
        r = tune(sc, 150, n_seeds=16, lr=0.05, val_seeds=32, val_every=10, uncertainty=unc)
        return {"gains": full(r.gains_after), "best_step": r.best_step}

    d12 = stage("12_filter_schedules_uncertain", s12, needs=(d11,))

    def s13():
        r = tune(with_gains(base, g1), 150, n_seeds=16, lr=0.05, val_seeds=32, val_every=10, uncertainty=unc)
        return {"gains": full(r.gains_after), "best_step": r.best_step}

    d13 = stage("13_constant_uncertain", s13)

    def s14():
        sc = S.with_feature_filter(with_gains(base, g1), 1.0, "calibrating")
        r = tune(sc, 150, n_seeds=16, lr=0.05, val_seeds=32, val_every=10, uncertainty=unc)
        return {"gains": full(r.gains_after), "best_step": r.best_step}

    d14 = stage("14_calibrating_uncertain", s14)

    def s15():
        sc = S.apply(with_gains(S.with_feature_filter(base, 1.0, "calibrating"), d14["gains"]), kind="both",
                     behind_px=BEHIND_PX)
        r = tune(sc, 150, n_seeds=16, lr=0.05, val_seeds=32, val_every=10, uncertainty=unc)
        return {"gains": full(r.gains_after), "best_step": r.best_step}

    d15 = stage("15_calibrating_schedules_uncertain", s15, needs=(d14,))

    def on(i):
        return only is None or i in only

    score("1 tuned constant gains, 60 px/s", with_gains(base, g1))
    filt = S.with_feature_filter(base, 1.0)
    sc9 = with_gains(filt, d9["gains"]) if d9 is not None else None
    sc10 = with_gains(S.apply(filt, kind="both", behind_px=BEHIND_PX), d10["gains"]) if d10 is not None else None
    if d8 is not None:
        score(f"8 tuned constant gains + low-pass filter (best step {d8['best_step']})",
              with_gains(S.with_feature_filter(base, 1.0, "lowpass"), d8["gains"]))
    if sc9 is not None:
        score(f"9 tuned constant gains + predictive filter (best step {d9['best_step']})", sc9)
    if sc10 is not None:
        score(f"10 gain + feed + filter schedule (best step {d10['best_step']})", sc10)
    sc11 = with_gains(filt, d11["gains"]) if d11 is not None else None
    sc12 = with_gains(S.apply(filt, kind="both", behind_px=BEHIND_PX), d12["gains"]) if d12 is not None else None
    if sc11 is not None:
        score(f"11 predictive filter, trained under calibration uncertainty (best step {d11['best_step']})", sc11)
    if sc12 is not None:
        score(f"12 filter schedules, trained under calibration uncertainty (best step {d12['best_step']})", sc12)
    sc13 = with_gains(base, d13["gains"]) if d13 is not None else None
    if sc13 is not None:
        score(f"13 constant gains, no filter, tuned under the uncertainty (best step {d13['best_step']})", sc13)
    cfilt = S.with_feature_filter(base, 1.0, "calibrating")
    sc14 = with_gains(cfilt, d14["gains"]) if d14 is not None else None
    sc15 = (with_gains(S.apply(cfilt, kind="both", behind_px=BEHIND_PX), d15["gains"])
            if d15 is not None else None)
    if sc14 is not None:
        score(f"14 calibrating filter, tuned under the uncertainty (best step {d14['best_step']})", sc14)
    if sc15 is not None:
        score(f"15 calibrating filter + schedules, under the uncertainty (best step {d15['best_step']})", sc15)
    def score_uncertain(label, sc):
        # Held-out noise seeds, each with its own calibration draw of UNCERTAINTY (as the tuner
        # draws them): the mean over calibrations, not one error.
        from types import SimpleNamespace
        from ibvs_jax.studies.schedules import CALIB_UNCERTAINTY, evaluate_uncertain
        assert CALIB_UNCERTAINTY == UNCERTAINTY
        emit(label + " [random calibration]", sc, SimpleNamespace(**evaluate_uncertain(sc, args.seeds, EVAL_SEED)))

    for i, x in ((1, with_gains(base, g1)), (9, sc9), (10, sc10), (11, sc11), (12, sc12), (13, sc13), (14, sc14),
                 (15, sc15)):
        if x is not None:
            score_uncertain(f"{i}", x)
    cal = ij.make_calibration(**CALIB)
    score("1 with the calibration error", with_gains(base, g1).replace(calib=cal))
    for i, x in ((9, sc9), (10, sc10), (11, sc11), (12, sc12), (13, sc13), (14, sc14), (15, sc15)):
        if x is not None:
            score(f"{i} with the calibration error", x.replace(calib=cal))
    if sc14 is not None:
        _front_and_transfer(args, rows, score, base, g1, d14, d15)
    _filter_figure(rows, os.path.join(args.out, "filter_designs.png"))
    if not on(2):
        _io.write_json(os.path.join(args.out, "scores_" + "_".join(map(str, sorted(only))) + ".json"),
                       {"n_seeds": args.seeds, "rows": rows})
        return 0
    score("2 tuned for 20 px/s, on the 20 px/s lap", with_gains(slow, g2))
    score("2 tuned for 20 px/s, on the 60 px/s lap", with_gains(base, g2))
    for amp in (1.0, 2.0, 3.0):
        w = [amp * c for c in CNC_WEIGHTS] + [0.0] * len(CNC_WEIGHTS)
        for lab, g in (("1", g1), ("2", g2)):
            sc = S.apply(with_gains(base, g), kind="both", behind_px=BEHIND_PX, weights={"feed": w})
            score(f"3 CNC feed × {amp:g}, gains of {lab}", sc)
    sc4 = with_gains(S.apply(base, kind="both", behind_px=BEHIND_PX), d4["gains"])
    score(f"4 gain + feed schedule, 300 × 16 (best step {d4['best_step']})", sc4)
    score(f"5 noise-free trained (best step {d5['best_step']}), noise-free", with_gains(sched, d5["gains"]).replace(noise=quiet))
    score("1 tuned constant gains, noise-free", with_gains(base, g1).replace(noise=quiet))
    score(f"5 noise-free trained (best step {d5['best_step']}), with noise", with_gains(sched, d5["gains"]))
    score(f"6 then 100 × 16 with noise (best step {d6['best_step']})", with_gains(sched, d6["gains"]))
    score(f"7 150 steps on 24 fixed seeds (best step {d7['best_step']})", with_gains(sched, d7["gains"]))
    _io.write_json(os.path.join(args.out, "scores.json"), {"n_seeds": args.seeds, "rows": rows})
    return 0


FRONT_FEEDS = (60.0, 75.0, 90.0, 105.0, 120.0)


def _front_and_transfer(args, rows, score, base, g1, d14, d15):
    """The calibrating filter's designs (14, 15) along the lap-time front (constant feed rates
    ``FRONT_FEEDS``, not retuned) and on the schedules study's two transfer plates, beside the
    tuned constant gains of 1; the lap time at which 14 and 15 reach 1's max error at 60 px/s."""
    import ibvs_jax as ij
    from ibvs_jax import schedules as S
    from ibvs_jax.studies.base import with_gains
    from ibvs_jax.studies.schedules import BEHIND_PX, TRANSFER_SHAPES, transfer_image

    def variants(sc):
        filt = S.with_feature_filter(sc, 1.0, "calibrating")
        out = {"1": with_gains(sc, g1), "14": with_gains(filt, d14["gains"])}
        if d15 is not None:
            out["15"] = with_gains(S.apply(filt, kind="both", behind_px=BEHIND_PX), d15["gains"])
        return out

    eps = next(r["contour_max_px"] for r in rows if r["config"].startswith("1 tuned constant gains"))
    front = {}
    for V in FRONT_FEEDS:
        for i, sc in variants(ij.default_scenario(feed_rate=V)).items():
            score(f"front {i} at {V:g} px/s", sc)
            front.setdefault(i, []).append((rows[-1]["lap_time_s"], rows[-1]["contour_max_px"]))
    lap60 = front["1"][0][0]
    for i, pts in front.items():
        lap, err = np.array(pts).T  # lap time falls, the error grows with the feed rate
        ok = err <= eps
        if not ok.any():
            print(f"front {i}: no feed rate reaches {eps:.3f} px", flush=True)
            continue
        j = int(np.flatnonzero(ok)[-1])
        t = lap[j] if j + 1 == len(lap) or err[j + 1] <= err[j] else lap[j] + (eps - err[j]) / (
            err[j + 1] - err[j]) * (lap[j + 1] - lap[j])
        print(f"front {i}: max error {eps:.3f} px at a {t:.2f} s lap: {lap60 / t:.2f}x the 60 px/s lap"
              + (" (at least: the fastest feed rate tried)" if j + 1 == len(lap) else ""), flush=True)
        rows.append({"config": f"front {i} equal-error speedup", "eps_px": eps, "lap_time_s": float(t),
                     "speedup": float(lap60 / t)})
    for shape in TRANSFER_SHAPES:
        plate = ij.make_scenario(image=transfer_image(shape, base.camera))
        for i, sc in variants(plate).items():
            score(f"transfer {shape}: {i}", sc)


def _filter_figure(rows, path):
    """Bars: lap-2 max contour error of designs 1, 9–15, perfectly calibrated vs a random
    calibration error per seed (the rows ``score`` and ``score_uncertain`` printed)."""
    exact = {r["config"].split()[0]: r for r in rows
             if not r["config"].endswith("[random calibration]") and "with the calibration error" not in r["config"]}
    rand = {r["config"].split()[0]: r for r in rows if r["config"].endswith("[random calibration]")}
    ids = [i for i in ("1", "13", "9", "10", "11", "12", "14", "15") if i in exact and i in rand]
    if len(ids) < 2:
        return
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = {"1": "constant gains\n(paper loop)", "13": "constant gains\ntuned under\ncalib. uncertainty",
             "9": "+ predictive filter\n(exact calib.)", "10": "+ gain, feed, filter\nschedules (exact)",
             "11": "+ predictive filter\n(tuned under\nuncertainty)", "12": "+ schedules\n(tuned under\nuncertainty)",
             "14": "+ calibrating filter\n(tuned under\nuncertainty)", "15": "+ gain, feed, filter\nschedules (tuned\nunder uncertainty)"}
    x = np.arange(len(ids))
    fig, ax = plt.subplots(figsize=(11, 4.8))
    for off, d, lab, col in ((-0.2, exact, "perfectly calibrated (the default scenario)", "tab:blue"),
                             (0.2, rand, "random calibration error per seed (2 % μ, 0.01 rad, 1 % links)", "tab:red")):
        v = [d[i]["contour_max_px"] for i in ids]
        ax.bar(x + off, v, 0.4, yerr=[d[i]["ci95_px"] for i in ids], color=col, label=lab, capsize=3)
        for xi, vi, ci in zip(x + off, v, [d[i]["ci95_px"] for i in ids]):
            ax.text(xi, 1.45 if vi > 1.5 else vi + ci + 0.02, f"{vi:.2f}", ha="center", fontsize=8,
                    color="w" if vi > 1.5 else "k")
    ax.set_ylim(0, 1.6)
    ax.axhline(0.7 * exact["1"]["contour_max_px"], color="k", ls=":", lw=1,
               label="the issue's goal: 30 % below the paper loop's tuned constant gains")
    ax.set_xticks(x, [names[i] for i in ids], fontsize=8)
    ax.set_ylabel("lap-2 max contour error (px)")
    ax.set_title("Feature filters at the paper's 60 px/s lap: the predictive one needs a perfect calibration, "
                 "the calibrating one learns it (bars above 1.6 px are cut)", fontsize=9)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
