"""Faults inside the loop: how much each one costs (docs/errors.md §2).

The scenario and seeds of tests/test_faults.py: ``default_scenario(feed_rate=240,
depth_mode="fixed")`` (2 laps in ~10 s simulated, lap-2 metrics), seeds
``seed_keys(0, 4)``, float64; one compile, every variant is a leaf change.
Prints the lap-2 RMS contour error of each noise fault relative to the clean
run of the same seed (and the bound tests/test_faults.py asserts), then the
out-of-view start, torque saturation and near-singular runs (seed 0).

    python experiments/fault_table.py [--out results/fault_table]

About 30 s on 2 cores.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _tables as T

NAME = "fault_table"
FEED = 240.0
CASES = {  # name: (make_noise kwargs, bound asserted in tests/test_faults.py)
    "10 % dropped frames": (dict(drop_prob=0.1), 1.25),
    "1 % outliers, σ = 20 px": (dict(outlier_prob=0.01, outlier_px=20.0), 1.60),
    "both": (dict(drop_prob=0.1, outlier_prob=0.01, outlier_px=20.0), 1.70),
}


def main(argv=None) -> dict:
    ap = T.parser(__doc__, NAME)
    args = ap.parse_args(argv)
    T.host_devices(1)
    t0 = time.perf_counter()

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import ibvs_jax as ij
    from ibvs_jax import camera as cm

    keys = ij.seed_keys(0, 4)
    base = ij.default_scenario(feed_rate=FEED, depth_mode="fixed")

    def run(sc, key):
        roll = ij.simulate(sc, key)
        m = ij.evaluate(sc, roll)
        assert bool(m.all_finite)
        return roll, m

    clean = [run(base, k)[1] for k in keys]
    rows, data = [], {"clean_contour_rms": [float(m.contour_rms) for m in clean]}
    for name, (kw, bound) in CASES.items():
        sc = base.replace(noise=ij.make_noise(**kw))
        ms = [run(sc, k)[1] for k in keys]
        r_c = [float(m.contour_rms) / float(m0.contour_rms) for m, m0 in zip(ms, clean)]
        r_t = [float(m.tracking_rms) / float(m0.tracking_rms) for m, m0 in zip(ms, clean)]
        dmax = [float(m.contour_max) - float(m0.contour_max) for m, m0 in zip(ms, clean)]
        data[name] = {"contour_rms_ratio": r_c, "tracking_rms_ratio": r_t, "contour_max_growth_px": dmax,
                      "bound": bound}
        rows.append([name, f"{min(r_c):.2f} – {max(r_c):.2f}", f"{min(r_t):.2f} – {max(r_t):.2f}",
                     f"{max(dmax):+.1f}", f"≤ {bound:.2f}"])

    # Out of view at the start: 300 px below the first contour point.
    sc = ij.default_scenario(feed_rate=FEED, depth_mode="fixed", init_offset_px=(0.0, 300.0))
    _, m = run(sc, keys[0])
    fov = {"n_out_of_view": int(m.n_out_of_view), "contour_rms": float(m.contour_rms)}
    # Torque saturation.
    sat = {}
    for tmax in ((2.0, 1.0), (0.2, 0.1)):
        sc = ij.default_scenario(feed_rate=FEED, depth_mode="fixed", robot=ij.make_robot(tau_max=tmax))
        _, m = run(sc, keys[0])
        steps = sc.n_steps * sc.joint_steps_per_visual
        sat[str(tmax)] = {"n_saturated": int(m.n_saturated), "fraction": int(m.n_saturated) / steps,
                          "contour_rms": float(m.contour_rms), "tracking_rms": float(m.tracking_rms)}
    # Near the elbow singularity: links 10 µm longer than the farthest contour point.
    coef = np.asarray(base.path.coef)
    tt = np.arange(64) / 64
    px = np.einsum("sj,njd->nsd", tt[:, None] ** np.arange(6), coef).reshape(-1, 2)
    w = np.asarray(cm.back_project(base.camera, jnp.asarray(px)))
    r_max = float(np.hypot(w[:, 0], w[:, 1]).max())
    rob = ij.make_robot(l=(0.30, r_max - 0.30 + 1e-5))
    sc = ij.default_scenario(feed_rate=FEED, depth_mode="fixed", robot=rob)
    sing = {}
    for i, k in enumerate(keys):
        roll, m = run(sc, k)
        sing[i] = {"min_abs_sin_q2": float(np.abs(np.sin(np.asarray(roll.q)[:, 1])).min()),
                   "n_near_singular": int(m.n_near_singular), "contour_rms": float(m.contour_rms)}
    smin = min(v["min_abs_sin_q2"] for v in sing.values())
    data.update(out_of_view_start=fov, saturation=sat, singular=sing)

    c = data["clean_contour_rms"]
    md = "\n\n".join([
        f"`default_scenario(feed_rate=240, depth_mode=\"fixed\")`, seeds `seed_keys(0, 4)`, float64; ratios to the "
        f"clean run of the same seed (clean lap-2 RMS contour error {min(c):.2f} – {max(c):.2f} px):",
        T.table(("fault", "RMS contour ÷ clean", "RMS tracking ÷ clean", "max contour growth (px)",
                 "bound asserted (tests/test_faults.py)"), rows),
        f"Start 300 px below the image (`init_offset_px=(0, 300)`, seed 0): {fov['n_out_of_view']} out-of-view "
        f"steps, then lap-2 RMS contour error {fov['contour_rms']:.2f} px.",
        "Torque limits (seed 0): " + "; ".join(
            f"`tau_max = {k}` N·m: {v['n_saturated']:,} saturated joint steps ({100 * v['fraction']:.0f} %), "
            f"RMS contour {v['contour_rms']:.2f} px, RMS tracking {v['tracking_rms']:.1f} px" for k, v in sat.items())
        + " (the contour error measures the distance to the path, so a stalled tip near it scores low; the "
          "tracking error does not).",
        f"Links 10 µm longer than the farthest contour point ({r_max:.4f} m): min |sin q2| = {smin:.1e} "
        f"({np.degrees(np.arcsin(smin)):.3f}° from full stretch), "
        f"{min(v['n_near_singular'] for v in sing.values())}–{max(v['n_near_singular'] for v in sing.values())} "
        f"near-singular steps, RMS contour {min(v['contour_rms'] for v in sing.values()):.2f} – "
        f"{max(v['contour_rms'] for v in sing.values()):.2f} px (4 seeds).",
    ])
    T.write(args.out, NAME, md, data, t0)
    return data


if __name__ == "__main__":
    main(sys.argv[1:])
