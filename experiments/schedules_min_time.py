"""Objective (b) of the schedules study on its own: the minimum lap time of the learned gain +
feed schedule subject to mean lap-2 max contour error ≤ ε (ε: the tuned constant gains' at
60 px/s), by ``ij.tune(max_contour_error=ε)`` with the study's settings (docs/schedules.md).

Reads DIR/schedules.json of ``python experiments/schedules.py --out DIR`` (the learned schedule,
its constant gains and ε), tunes from there (the gains, the schedule weights and ``feed.v``),
and scores the result on 128 held-out seeds (``seed_keys(1000, n)`` as in the study). Prints the
lap time, the speed-up over the constant 60 px/s lap, the held-out max contour error and the
multiplier's path; writes DIR/min_time.json. ~10 min on 2 cores.

    python experiments/schedules_min_time.py --results results/schedules [--steps 60] [--seeds 128] [--lr 0.02]
                                             [--gains feed.v]
"""

import argparse
import json
import os
import sys

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--results", default="results/schedules", metavar="DIR",
                   help="output folder of experiments/schedules.py (its schedules.json)")
    p.add_argument("--steps", type=int, default=60, help="tuning steps (the study's full level: 60)")
    p.add_argument("--seeds", type=int, default=128, help="held-out seeds of the score")
    p.add_argument("--gains", default=None, metavar="NAME,...",
                   help="what to tune (default: the tuner's default — gains, schedule weights and feed.v)")
    p.add_argument("--lr", type=float, default=None,
                   help="Adam learning rate (default: the study's sched_min_time_lr, 0.02)")
    args = p.parse_args(argv)
    path = os.path.join(args.results, "schedules.json")
    if not os.path.exists(path):
        p.error(f"{path} not found: run python experiments/schedules.py --out {args.results} first")
    if args.seeds < 2 or args.steps < 1:
        p.error("--seeds must be >= 2 and --steps >= 1")
    import ibvs_jax as ij
    from ibvs_jax import schedules as S
    from ibvs_jax import tuning as T
    from ibvs_jax.studies.base import EVAL_SEED, LEVELS, TUNE_SEED, with_gains
    from ibvs_jax.studies.schedules import BEHIND_PX

    doc = json.load(open(path))
    learned = doc["tuned"]["60"]
    eps = float(doc["min_lap_time"]["epsilon_px"])
    t_const = next(q["lap_time_s"] for q in doc["pareto"] if q["variant"] == "tuned constant" and q["feed_rate"] == 60)
    w = learned["gain_feed_schedule"]["weights"]
    sc = S.apply(ij.default_scenario(), kind="both", behind_px=BEHIND_PX, weights=w)
    sc = with_gains(sc, learned["gain_feed_schedule_constant_part"])
    s = LEVELS["full"]
    gains = None if args.gains is None else tuple(args.gains.split(","))
    lr = args.lr or s.sched_min_time_lr
    res = T.tune(sc, steps=args.steps, n_seeds=s.sched_seeds, max_contour_error=eps, lr=lr, gains=gains,
                 val_seeds=s.tune_val, test_seeds=s.tune_val, val_every=5, seed=TUNE_SEED, grad_mode="reverse")

    def score(scn):
        m = ij.monte_carlo(scn, n_seeds=args.seeds, seed=EVAL_SEED)
        x = np.asarray(m.contour_max, np.float64)
        return float(x.mean()), float(1.96 * x.std(ddof=1) / np.sqrt(x.size))

    m0, c0 = score(sc)
    m1, c1 = score(res.scenario)
    lap0, lap1 = float(S.lap_time(sc)), float(S.lap_time(res.scenario))
    out = dict(epsilon_px=eps, steps=args.steps, gains=args.gains or "default", lr=lr, best_step=res.best_step,
               lap_time_start_s=lap0, lap_time_s=lap1,
               speedup_vs_constant=t_const / lap1, feed_rate_px_s=float(res.scenario.feed.v),
               contour_max_start_px=[m0, c0], contour_max_px=[m1, c1],
               multiplier=res.history.get("multiplier", []), val_loss=res.history["val_loss"],
               max_accel_jerk_ratio=[float(x.max()) for x in S.limit_ratios(res.scenario)])
    print(f"ε = {eps:.3f} px; start: lap {lap0:.2f} s, max {m0:.3f} ± {c0:.3f} px")
    print(f"after {args.steps} steps (best step {res.best_step}): lap {lap1:.2f} s "
          f"(feed.v {out['feed_rate_px_s']:.1f} px/s), {out['speedup_vs_constant']:.3f}× the constant 60 px/s lap "
          f"({t_const:.2f} s); held-out max {m1:.3f} ± {c1:.3f} px; max |s̈|/A, |s⃛|/J "
          f"{out['max_accel_jerk_ratio'][0]:.2f} / {out['max_accel_jerk_ratio'][1]:.2f}")
    print("multiplier:", " ".join(f"{x:.2f}" for x in out["multiplier"][::5]))
    with open(os.path.join(args.results, "min_time.json"), "w") as f:
        json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
