"""README "Results" table: lap-2 errors of seven configurations over 64 seeds.

PI and SMC-tanh with the fixed (15 %-short) depth, SMC-tanh with the depth
observer, the two fixed-depth controllers with 2 % outliers of 20 px, and the
SMC-tanh with either depth noise-free. Default scenario otherwise (σ = 0.5 px,
1 frame delay, 60 px/s, float32); every configuration on the same seeds
``ij.seed_keys(SEED, N)`` (paired). Mean ± Student-t 95 % CI over seeds; the
noise-free rows are deterministic (one value). Also prints the paired
differences the README quotes and the observer's convergence time inside the
closed loop (noise-free, seed 0).

    python experiments/results_table.py [--seeds 64] [--seed 0] [--out results/results_table]

Cost: 3 compiled configurations (noise and outliers are leaf changes) plus
one ``simulate``; about 1 min on 2 cores.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _tables as T

NAME = "results_table"
COLS = ("tracking_mean", "tracking_max", "contour_mean", "contour_max", "contour_rms")
HEAD = ("configuration", "tracking mean (px)", "tracking max (px)", "contour mean (px)", "contour max (px)",
        "contour RMS (px)", "depth error (%)")


def main(argv=None) -> dict:
    ap = T.parser(__doc__, NAME)
    ap.add_argument("--seeds", type=int, default=64, help="noise seeds per configuration (default 64)")
    ap.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
    args = ap.parse_args(argv)
    T.host_devices(args.devices)
    t0 = time.perf_counter()

    import jax
    import numpy as np

    import ibvs_jax as ij

    keys = ij.seed_keys(args.seed, args.seeds)
    gauss = ij.make_noise(sigma_px=0.5)
    outl = ij.make_noise(sigma_px=0.5, outlier_prob=0.02, outlier_px=20.0)
    clean = ij.make_noise(sigma_px=0.0)
    configs = [
        ("PI, fixed depth", "pi", "fixed", gauss),
        ("SMC-tanh, fixed depth", "smc_tanh", "fixed", gauss),
        ("SMC-tanh, observer", "smc_tanh", "observer", gauss),
        ("PI, fixed, 2 % outliers (20 px)", "pi", "fixed", outl),
        ("SMC-tanh, fixed, 2 % outliers", "smc_tanh", "fixed", outl),
        ("SMC-tanh, fixed, noise-free", "smc_tanh", "fixed", clean),
        ("SMC-tanh, observer, noise-free", "smc_tanh", "observer", clean),
    ]
    per_seed, stats, rows = {}, {}, []
    for label, ctrl, depth, noise in configs:
        sc = ij.make_scenario(controller=ctrl, depth_mode=depth, noise=noise)
        m = ij.monte_carlo(sc, keys=keys)
        per_seed[label] = {k: np.asarray(getattr(m, k), np.float64) for k in COLS + ("depth_err_mean", "tracking_rms")}
        assert bool(np.all(np.asarray(m.all_finite))), label
        st = {k: T.ci95(v) for k, v in per_seed[label].items()}
        st["n_contour_far"] = int(np.sum(np.asarray(m.n_contour_far)))
        stats[label] = st
        nf = "noise-free" in label
        nd = {"tracking_max": 2, "contour_max": 2} if "outliers" in label else {}
        cells = [T.fmt(st[k], 3 if nf else nd.get(k, 3), ci=not nf) for k in COLS]
        rows.append([label] + cells + [f"{100 * st['depth_err_mean']['mean']:.2f}"])
        print(f"  {label}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)

    def rel(a, b, k):  # paired mean difference a − b, % of mean(b)
        d = per_seed[a][k] - per_seed[b][k]
        return 100 * float(d.mean()) / float(per_seed[b][k].mean())

    pairs = [("SMC − PI, Gaussian noise", "SMC-tanh, fixed depth", "PI, fixed depth"),
             ("SMC − PI, 2 % outliers", "SMC-tanh, fixed, 2 % outliers", "PI, fixed, 2 % outliers (20 px)"),
             ("observer − fixed, σ = 0.5 px", "SMC-tanh, observer", "SMC-tanh, fixed depth"),
             ("observer − fixed, noise-free", "SMC-tanh, observer, noise-free", "SMC-tanh, fixed, noise-free")]
    diffs = {name: {k: rel(a, b, k) for k in COLS} for name, a, b in pairs}
    drows = [[name] + [f"{diffs[name][k]:+.1f} %" for k in COLS] for name, _, _ in pairs]

    # The observer's convergence inside the closed loop (noise-free, so one seed is every seed).
    sc = ij.make_scenario(controller="smc_tanh", depth_mode="observer", noise=clean)
    roll = ij.simulate(sc, jax.random.key(0))
    t = np.asarray(roll.t, np.float64)
    rel_z = np.abs(np.asarray(roll.z_hat, np.float64) / np.asarray(roll.z_true, np.float64) - 1.0)
    bad = np.nonzero(rel_z > 0.01)[0]
    t_conv = 0.0 if bad.size == 0 else float(t[min(bad[-1] + 1, t.size - 1)])

    md = (f"Lap-2 errors of the true projected tip, {args.seeds} seeds (`seed_keys({args.seed}, {args.seeds})`), "
          f"mean ± 95 % CI, float32:\n\n" + T.table(HEAD, rows)
          + "\n\nPaired differences (mean over the same seeds, % of the second configuration):\n\n"
          + T.table(("comparison",) + HEAD[1:6], drows)
          + f"\n\nObserver inside the closed loop (noise-free, SMC-tanh): |Ẑ/Z − 1| stays ≤ 1 % after "
            f"{t_conv:.2f} s (start 0.85 Z).")
    T.write(args.out, NAME, md, {"n_seeds": args.seeds, "seed": args.seed, "stats": stats,
                                 "paired_rel_pct": diffs, "observer_within_1pct_s": t_conv}, t0)
    return stats


if __name__ == "__main__":
    main(sys.argv[1:])
