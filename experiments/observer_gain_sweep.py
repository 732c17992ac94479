"""Depth-observer gain sweep, noise sensitivity and discretisation checks (docs/camera_observer.md).

Open-loop test scenario (as in tests/test_observer.py): the tip runs around an
ellipse 0.11 × 0.09 m centred on (0.35, 0) m at 0.36 rad/s (≈ 0.036 m/s ≈
60 px/s, lap ≈ 1040 px) under the default camera (1 m, tilted 15°); the
truth y(t), Z(t), V_c(t) is in closed form. The observer runs at 50 Hz
(explicit Euler unless stated), float64.

Tables printed:

1. gain sweep, Ẑ₀ = 0.7 Z and 0.85 Z, noise-free y = true feature, 60 s:
   time after which |Ẑ/Z − 1| stays ≤ 1 % / peak relative error;
2. noise sensitivity with y = measured feature (σ = 0.5 px white noise),
   k1 = 10, 32 seeds, steady state t ∈ [15, 30] s;
3. the default gains: convergence from 0.7 / 0.85 / 1.3 Z, drift when started
   on the truth (Euler at 50 and 100 Hz, RK4 with the held sample);
4. inside the closed loop (``ij.simulate``, SMC-tanh, observer input y = f*,
   noise-free): the lap-2 depth error for k3 = 2e-3 / 3e-3 / 5e-3.

    python experiments/observer_gain_sweep.py [--out results/observer_gain_sweep]

About 1 min on 2 cores (one compile of the closed loop).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _tables as T

NAME = "observer_gain_sweep"
DT = 0.02
RX, RY, OMEGA, CENTRE = 0.11, 0.09, 0.36, (0.35, 0.0)
K1S = (1.0, 5.0, 10.0, 20.0, 50.0)
K3S = (1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 3e-3, 5e-3, 1e-2, 2e-2, 5e-2, 1e-1, 2e-1, 5e-1)
K3_NOISE = (1e-3, 2e-3, 3e-3, 5e-3, 1e-2, 2e-2, 5e-2)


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
    from ibvs_jax import observer as ob

    cam = cm.default_camera()
    c0 = jnp.stack([cam.u0, cam.v0])

    def truth(t):
        th = OMEGA * t
        p = jnp.stack([CENTRE[0] + RX * jnp.cos(th), CENTRE[1] + RY * jnp.sin(th)], -1)
        pd = jnp.stack([-RX * OMEGA * jnp.sin(th), RY * OMEGA * jnp.cos(th)], -1)
        return cm.project(cam, p) - c0, cm.depth(cam, p), cm.camera_velocity(cam, pd)

    def true_state(t):
        y, z, _ = truth(t)
        return jnp.concatenate([y, (1.0 / z)[..., None]], -1)

    def run(g, x0, n, dt=DT, method="euler", noise=None):
        """x̂ at t = 0 … n·dt; ``noise`` (n, 2) px is added to y."""
        ts = jnp.arange(n + 1) * dt
        y, z, v = truth(ts)
        yin = y[:-1] if noise is None else y[:-1] + noise

        def body(x, inp):
            x = ob.observer_step(g, x, inp[0], inp[1], cam.mu, dt, 1, method)
            return x, x

        _, xs = jax.lax.scan(body, x0, (yin, v[:-1]))
        return ts, jnp.concatenate([x0[None], xs]), z, y

    def start(scale):
        y0, z0, _ = truth(jnp.asarray(0.0))
        return ob.observer_init(y0, scale * z0)

    def t_within(ts, rel, tol):
        bad = np.nonzero(rel > tol)[0]
        if bad.size == 0:
            return 0.0
        return np.inf if bad[-1] == rel.size - 1 else float(ts[bad[-1] + 1])

    # ---------------------------------------------------------------- excitation
    ts = jnp.arange(int(round(2 * np.pi / OMEGA / DT)) + 1) * DT
    y, _, v = truth(ts)
    a2 = np.asarray(ob.excitation(y, v, cam.mu))
    lap_px = float(np.sum(np.linalg.norm(np.diff(np.asarray(y), axis=0), axis=1)))

    # ---------------------------------------------------------------- 1. gain sweep (vmapped)
    n60 = int(round(60.0 / DT))
    k1g, k3g = (a.ravel() for a in np.meshgrid(K1S, K3S))  # rows: k3, cols: k1
    gains = ob.ObserverGains(k1=jnp.asarray(k1g), k2=jnp.asarray(k1g), k3=jnp.asarray(k3g))
    sweep = {}
    tables = []
    for zs in (0.7, 0.85):
        tsw, xs, z, _ = jax.jit(jax.vmap(lambda g, zs=zs: run(g, start(zs), n60)))(gains)
        tsw = np.asarray(tsw[0])
        x3 = np.asarray(xs[..., 2])
        rel = np.abs(np.asarray(ob.depth_estimate(xs)) / np.asarray(z) - 1.0)
        cells = {}
        for i, (k1, k3) in enumerate(zip(k1g, k3g)):
            clamped = bool(np.any(x3[i] <= ob.INV_DEPTH_MIN * (1 + 1e-9)) or np.any(x3[i] >= ob.INV_DEPTH_MAX * (1 - 1e-9)))
            tc = t_within(tsw, rel[i], 0.01)
            last = float(rel[i, tsw >= 40.0].max())
            cells[(float(k3), float(k1))] = {"t_1pct_s": tc, "peak": float(rel[i].max()), "last20_max": last,
                                             "unstable": clamped, "finite": bool(np.isfinite(rel[i]).all())}
        rows = []
        for k3 in K3S:
            row = [f"**{k3:g}**" if k3 == ob.DEFAULT_K3 else f"{k3:g}"]
            for k1 in K1S:
                c = cells[(k3, k1)]
                if c["unstable"]:
                    txt = "unstable"
                elif np.isfinite(c["t_1pct_s"]):
                    txt = f"{c['t_1pct_s']:.1f} / {c['peak']:.2f}"
                else:
                    txt = f"— / {c['peak']:.2f} ({100 * c['last20_max']:.0f} %)"
                if k3 == ob.DEFAULT_K3 and k1 == ob.DEFAULT_K1:
                    txt = f"**{txt}**"
                row.append(txt)
            rows.append(row)
        sweep[str(zs)] = {f"k3={k3:g},k1={k1:g}": c for (k3, k1), c in cells.items()}
        tables.append(f"Ẑ₀ = {zs} Z:\n\n" + T.table(("k3 \\ k1",) + tuple(f"{k:g}" for k in K1S), rows))

    # ---------------------------------------------------------------- 2. noise sensitivity
    n30 = int(round(30.0 / DT))
    n_seeds = 32
    noise = 0.5 * jax.random.normal(jax.random.key(0), (n_seeds, n30, 2), dtype=jnp.float64)
    nrows, noise_res = [], {}
    for k3 in K3_NOISE:
        g = ob.make_observer_gains(k1=10.0, k2=10.0, k3=k3)
        tsn, xs, z, _ = jax.jit(jax.vmap(lambda nz, g=g: run(g, true_state(jnp.asarray(0.0)), n30, noise=nz)))(noise)
        tsn = np.asarray(tsn[0])
        e = np.asarray(ob.depth_estimate(xs)) / np.asarray(z) - 1.0
        e = e[:, tsn >= 15.0]
        noise_res[f"{k3:g}"] = {"mean_pct": 100 * float(e.mean()), "std_pct": 100 * float(e.std()),
                                "max_abs_pct": 100 * float(np.abs(e).max())}
        r = noise_res[f"{k3:g}"]
        nrows.append([f"**{k3:g}**" if k3 == ob.DEFAULT_K3 else f"{k3:g}", f"{r['mean_pct']:+.2f}",
                      f"{r['std_pct']:.2f}", f"{r['max_abs_pct']:.1f}"])

    # ---------------------------------------------------------------- 3. default gains, discretisation
    g0 = ob.make_observer_gains()
    conv = {}
    for zs in (0.7, 0.85, 1.3):
        tsd, xs, z, _ = run(g0, start(zs), int(round(30.0 / DT)))
        rel = np.abs(np.asarray(ob.depth_estimate(xs)) / np.asarray(z) - 1.0)
        tsd = np.asarray(tsd)
        conv[str(zs)] = {"t_1pct_s": t_within(tsd, rel, 0.01), "max_after_5s_pct": 100 * float(rel[tsd >= 5.0].max())}
    g2 = ob.make_observer_gains(k3=2e-3)
    tsd, xs, z, _ = run(g2, start(0.7), int(round(30.0 / DT)))
    rel = np.abs(np.asarray(ob.depth_estimate(xs)) / np.asarray(z) - 1.0)
    k3_2e3 = {"t_5pct_s": t_within(np.asarray(tsd), rel, 0.05), "t_1pct_s": t_within(np.asarray(tsd), rel, 0.01)}

    drift = {}
    for label, dt, method, g in (("euler 50 Hz", DT, "euler", g0), ("euler 100 Hz", DT / 2, "euler", g0),
                                 ("rk4 50 Hz", DT, "rk4", g0)):
        n = int(round(20.0 / dt))
        tsd, xs, z, y = run(g, true_state(jnp.asarray(0.0)), n, dt=dt, method=method)
        drift[label] = {"feature_px": float(np.abs(np.asarray(xs[:, :2] - y)).max()),
                        "depth_pct": 100 * float(np.abs(np.asarray(ob.depth_estimate(xs)) / np.asarray(z) - 1).max())}
    bias = {}
    for k3 in (5e-3, 1e-1):
        g = ob.make_observer_gains(k3=k3)
        tsd, xs, z, _ = run(g, true_state(jnp.asarray(0.0)), n60, method="rk4")
        e = np.asarray(ob.depth_estimate(xs)) / np.asarray(z) - 1.0
        bias[f"{k3:g}"] = 100 * float(np.abs(e[np.asarray(tsd) >= 40.0]).mean())

    # ---------------------------------------------------------------- 4. inside the closed loop
    sc = ij.make_scenario(controller="smc_tanh", depth_mode="observer", noise=ij.make_noise(sigma_px=0.0))
    loop = {}
    for k3 in (2e-3, 3e-3, 5e-3):
        s = sc.replace(observer=ij.make_observer_gains(k3=k3))
        roll = ij.simulate(s, jax.random.key(0))
        m = ij.evaluate(s, roll)
        t = np.asarray(roll.t)
        rel = np.abs(np.asarray(roll.z_hat) / np.asarray(roll.z_true) - 1.0)
        loop[f"{k3:g}"] = {"max_after_8s_pct": 100 * float(rel[t >= 8.0].max()),
                           "lap2_mean_pct": 100 * float(m.depth_err_mean), "lap2_max_pct": 100 * float(m.depth_err_max),
                           "t_1pct_s": t_within(t, rel, 0.01)}
    lrows = [[f"**{k}**" if float(k) == ob.DEFAULT_K3 else k, f"{v['t_1pct_s']:.2f}", f"{v['max_after_8s_pct']:.2f}",
              f"{v['lap2_mean_pct']:.2f}", f"{v['lap2_max_pct']:.2f}"] for k, v in loop.items()]

    md = "\n\n".join([
        f"Test scenario: ellipse, ‖a‖² {a2.min():.0f}…{a2.max():.0f} px² m²/s² (‖a‖ ≈ {np.sqrt(a2.mean()):.0f} px·m/s), "
        f"lap {lap_px:.0f} px; Euler stability bound k3 < k1 / (‖a‖²_max dt) = {1 / (a2.max() * DT):.3g} × k1.",
        "Gain sweep (noise-free y = true feature, Euler at 50 Hz, 60 s). Entry: time after which |Ẑ/Z − 1| stays "
        "≤ 1 % (s) / peak relative error; \"—\" = not within 1 % in 60 s (in brackets: the largest error over the "
        "last 20 s); \"unstable\" = Euler-unstable, x̂3 hit its clamp (finite).",
        *tables,
        "Noise sensitivity, y = measured feature (σ = 0.5 px white, k1 = k2 = 10, 32 seeds, started on the truth, "
        "t ∈ [15, 30] s):",
        T.table(("k3", "mean Ẑ/Z − 1 (%)", "std (%)", "max \\|Ẑ/Z − 1\\| (%)"), nrows),
        "Default gains (k1 = k2 = 10, k3 = 3e-3), noise-free:",
        T.table(("Ẑ₀", "within 1 % after (s)", "max error after 5 s (%)"),
                [[f"{k} Z", f"{v['t_1pct_s']:.2f}", f"{v['max_after_5s_pct']:.2f}"] for k, v in conv.items()]),
        f"k3 = 2e-3 from 0.7 Z: within 5 % after {k3_2e3['t_5pct_s']:.1f} s, within 1 % after "
        f"{k3_2e3['t_1pct_s']:.1f} s.",
        "Started on the truth, 20 s (largest feature error / depth error):",
        T.table(("discretisation", "feature (px)", "depth (%)"),
                [[k, f"{v['feature_px']:.3f}", f"{v['depth_pct']:.2f}"] for k, v in drift.items()]),
        "RK4 with the held sample, steady depth bias (mean |Ẑ/Z − 1| over t ∈ [40, 60] s): "
        + ", ".join(f"{v:.2f} % at k3 = {k}" for k, v in bias.items()) + ".",
        "Inside the closed loop (`ij.simulate`, SMC-tanh, y = f*, noise-free, default scenario):",
        T.table(("k3", "within 1 % after (s)", "max error after 8 s (%)", "lap-2 mean (%)", "lap-2 max (%)"), lrows),
    ])
    data = {"excitation": {"min": float(a2.min()), "max": float(a2.max())}, "sweep": sweep, "noise": noise_res,
            "default_convergence": conv, "k3_2e-3": k3_2e3, "on_truth": drift, "rk4_bias_pct": bias,
            "closed_loop": loop}
    T.write(args.out, NAME, md, data, t0)
    return data


if __name__ == "__main__":
    main(sys.argv[1:])
