"""What limits the curvature schedules (docs/schedules.md, "What limits it"): the tuned constant
gains of the schedules study at 60 px/s, evaluated noise-free and on slower laps (30, 15 px/s), and
retuned for the 15 px/s lap (the same tuner and loss) — how precise a loop that is slow everywhere
can be. Reads DIR/schedules.json of ``python experiments/schedules.py --out DIR``; prints one line
per configuration (128 held-out seeds, ``seed_keys(1000, n)`` as in the study). ~3 min.

    python experiments/schedules_limits.py --results results/schedules [--seeds 128]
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
    p.add_argument("--seeds", type=int, default=128, help="held-out seeds per configuration")
    p.add_argument("--steps", type=int, default=40, help="tuning steps at 15 px/s")
    args = p.parse_args(argv)
    path = os.path.join(args.results, "schedules.json")
    if not os.path.exists(path):
        p.error(f"{path} not found: run python experiments/schedules.py --out {args.results} first")
    if args.seeds < 2 or args.steps < 1:
        p.error("--seeds must be >= 2 and --steps >= 1")
    import ibvs_jax as ij
    from ibvs_jax.studies.base import EVAL_SEED, with_gains, with_noise

    gains = json.load(open(path))["tuned"]["60"]["constant_gains"]

    def score(label, sc):
        m = ij.monte_carlo(sc, n_seeds=args.seeds, seed=EVAL_SEED)
        x = np.asarray(m.contour_max, np.float64)
        print(f"{label:42s} max contour error {x.mean():.3f} ± {1.96 * x.std(ddof=1) / np.sqrt(x.size):.3f} px, "
              f"RMS {float(np.mean(m.contour_rms)):.3f} px", flush=True)

    score("tuned constant gains, 60 px/s", with_gains(ij.default_scenario(), gains))
    score("the same, noise-free", with_noise(with_gains(ij.default_scenario(), gains), sigma_px=0.0))
    for v in (30.0, 15.0):
        score(f"the same gains, {v:g} px/s", with_gains(ij.default_scenario(feed_rate=v), gains))
    slow = with_gains(ij.default_scenario(feed_rate=15.0), gains)
    r = ij.tune(slow, steps=args.steps, n_seeds=8, loss="max+rms", lr=0.1, val_seeds=16, test_seeds=16,
                progress=False)
    score(f"retuned for 15 px/s ({args.steps} steps)", r.scenario)
    return 0


if __name__ == "__main__":
    sys.exit(main())
