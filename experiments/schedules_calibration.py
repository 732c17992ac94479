"""Which calibration errors the calibrating feature filter absorbs (docs/schedules.md, "The
feature filter"): the schedules study's tuned constant gains (variant 2), calibrating filter (5)
and filter + schedules (6) at 60 px/s, each scored with one kind of per-seed random calibration
error at a time — focal length, camera rotation, camera position, link lengths — and with all of
the study's at once. The filter's estimate is an affine map of the image: a focal-length or
small-rotation error of the camera is (nearly) affine in the image, a link-length error is not
(the encoders' image point moves wrongly by an amount that depends on the arm's configuration
along the contour, which the estimate can only follow at its bandwidth ω_f).

Reads DIR/schedules.json of ``python experiments/schedules.py --out DIR`` (full level); held-out
seeds ``seed_keys(1000, n)`` as in the study, calibration draws from ``seed_keys(1007, n)``.
Prints one line per configuration and writes DIR/figures/schedules_calibration.png. ~4 min.

    python experiments/schedules_calibration.py --results results/schedules [--seeds 64]
"""

import argparse
import json
import os
import sys

import numpy as np

#: The error kinds (per-seed std of ``ibvs_jax.sim.make_uncertainty``'s fields), one at a time.
KINDS = {
    "focal length 2 %": dict(mu_scale=0.02),
    "focal length 5 %": dict(mu_scale=0.05),
    "camera rotation 0.01 rad": dict(cam_rot=0.01),
    "camera position 2 mm": dict(cam_pos=0.002),
    "link lengths 1 %": dict(l_scale=0.01),
    "link lengths 3 %": dict(l_scale=0.03),
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--results", default="results/schedules", metavar="DIR",
                   help="output folder of experiments/schedules.py at the full level (its schedules.json)")
    p.add_argument("--seeds", type=int, default=64, help="held-out seeds per configuration")
    args = p.parse_args(argv)
    path = os.path.join(args.results, "schedules.json")
    if not os.path.exists(path):
        p.error(f"{path} not found: run python experiments/schedules.py --out {args.results} first")
    if args.seeds < 2:
        p.error(f"--seeds must be >= 2; got {args.seeds}")
    tuned = json.load(open(path)).get("tuned", {}).get("60", {})  # the study tunes variants 5, 6 at 60 px/s
    if "calibrating_filter_gains" not in tuned:
        p.error(f"{path} has no calibrating-filter variants tuned at 60 px/s (run the study at its full level, "
                "whose lap-time grid includes the paper's 60 px/s)")
    import ibvs_jax as ij
    from ibvs_jax import schedules as S
    from ibvs_jax.studies import schedules as study
    from ibvs_jax.studies.base import with_gains

    base = ij.default_scenario()
    filt = S.with_feature_filter(base, study.FILTER_BW, "calibrating")
    sj = tuned["calibrating_filter_schedules"]
    sch = S.make_schedule(base.path, kind=sj["kind"], n_basis=sj["n_basis"], behind_px=sj["behind_px"],
                          smooth_px=sj["smooth_px"], weights=sj["weights"])
    variants = {
        "tuned constant (2)": with_gains(base, tuned["constant_gains"]),
        "calibrating filter (5)": with_gains(filt, tuned["calibrating_filter_gains"]),
        "filter + schedules (6)": S.enforce_limits(with_gains(S.apply(filt, sch),
                                                              tuned["calibrating_filter_schedules_constant_part"]))[0],
    }
    kinds = {"none": None, **KINDS, "all of the study's": study.CALIB_UNCERTAINTY}
    rows = {}
    for kind, unc in kinds.items():
        for v, sc in variants.items():
            # every row through the same program (windowed online metrics), "none" with zero spread
            x = np.asarray(study.evaluate_uncertain(sc, args.seeds, uncertainty=unc or {})["contour_max"], np.float64)
            ci = 1.96 * x.std(ddof=1) / np.sqrt(x.size)
            rows[(kind, v)] = (float(x.mean()), float(ci))
            print(f"{kind:26s} {v:24s} max contour error {x.mean():.3f} ± {ci:.3f} px", flush=True)
    _figure(rows, list(kinds), list(variants), os.path.join(args.results, "figures", "schedules_calibration.png"))
    return 0


def _figure(rows, kinds, variants, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(os.path.dirname(path), exist_ok=True)
    cols = ("#7570b3", "#66a61e", "#a6761d")
    x = np.arange(len(kinds))
    w = 0.8 / len(variants)
    fig, ax = plt.subplots(figsize=(11, 4.2))
    for j, v in enumerate(variants):
        m = [rows[(k, v)][0] for k in kinds]
        e = [rows[(k, v)][1] for k in kinds]
        ax.bar(x + (j - (len(variants) - 1) / 2) * w, m, w, yerr=e, capsize=2, color=cols[j % 3], label=v)
    ax.set_xticks(x, [k.replace(" ", "\n", 1) for k in kinds], fontsize=8)
    ax.set_ylabel("lap-2 max contour error (px)")
    ax.set_title("Calibration errors one kind at a time (random per held-out seed), 60 px/s, not retuned")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"wrote {path}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
