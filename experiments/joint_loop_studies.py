"""Joint velocity loop: the choices behind the defaults (docs/robot.md).

Complements ``experiments/joint_step_response.py`` (step response and
bandwidth of the defaults, whose helpers it reuses). All runs: the default
arm (``ibvs_jax.robot.default_robot()``) at rest at the workspace centre
(0.35, 0) m, 1 kHz joint loop, float64. Prints:

1. velocity-filter time constant τ_f ∈ {0, 0.5, 1, 2} ms, encoder
   quantisation on: design phase margin (joint 1), simulated −3 dB bandwidth,
   step overshoot and ±2 % settling of joint 1, torque chatter mean |Δτ| at a
   steady 0.1 rad/s, and a 6 s "lap" (q̇_cmd = (0.1 sin 2πt/3, 0.1 cos πt)
   rad/s, second half): RMS tip error against ∫q̇_cmd and mean |Δτ| per joint;
2. saturation and anti-windup: a +10 / −10 rad/s step on joints 1 / 2 (both
   saturate), overshoot for Tt = 5 ms (default), 20 ms, and off (Tt = 1e9 s);
3. the integrator: semi-implicit Euler at 1 ms vs RK4 at 0.1 ms
   (10 substeps) on a 4 s lap (second half), with and without quantisation;
   the energy drift of free, frictionless motion;
4. Coulomb smoothing ε: the explicit-update stiffness Tj·λmax(M⁻¹ |G|Tc/ε)
   over the elbow range, and the lap's torque chatter Euler ÷ RK4 (both at
   1 ms, no quantisation) for ε = 0.01 and 1e-3 rad/s;
5. the swing of the integral at a Coulomb reversal, 2|G|Tc/Ki.

    python experiments/joint_loop_studies.py [--out results/joint_loop_studies]

About 1 min on 2 cores.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _tables as T

NAME = "joint_loop_studies"


def main(argv=None) -> dict:
    ap = T.parser(__doc__, NAME)
    args = ap.parse_args(argv)
    T.host_devices(1)
    t0 = time.perf_counter()

    import jax
    import jax.numpy as jnp
    import joint_step_response as J  # sets jax_enable_x64
    import numpy as np

    from ibvs_jax import robot as R

    DT = J.DT
    p0 = R.default_robot()
    q0 = J.home(p0)

    def lap_cmd(T_s, dt=DT):
        t = np.arange(int(round(T_s / dt))) * dt
        return np.stack([0.1 * np.sin(2 * np.pi * t / 3.0), 0.1 * np.cos(np.pi * t)], -1)

    def lap_run(p, T_s, method="euler", quant=True, substeps=1):
        cmd = lap_cmd(T_s)
        s0 = R.init_joint_state(p, q0, quant)
        _, st, out = jax.jit(lambda p: R.joint_rollout(p, s0, jnp.asarray(cmd), DT, method, quant, substeps))(p)
        q_ref = np.asarray(q0) + DT * np.cumsum(cmd, 0)  # state after step k is at (k+1)·dt
        tip = np.asarray(R.forward_kinematics(p, st.q))
        tip_ref = np.asarray(R.forward_kinematics(p, jnp.asarray(q_ref)))
        err = np.linalg.norm(tip - tip_ref, axis=-1)
        half = np.arange(len(cmd)) >= len(cmd) // 2
        tau = np.asarray(out.tau)
        dtau = np.abs(np.diff(tau, axis=0))[half[1:]].mean(0)
        return {"tip_rms_um": 1e6 * float(np.sqrt(np.mean(err[half] ** 2))), "tip_max_um": 1e6 * float(err[half].max()),
                "mean_abs_dtau_Nm": dtau.tolist()}

    def steady_chatter(p, joint=0, T_s=0.5):
        n = int(round(T_s / DT))
        cmd = np.zeros((n, 2))
        cmd[:, joint] = J.STEP
        s0 = R.init_joint_state(p, q0, True)
        _, _, out = jax.jit(lambda p: R.joint_rollout(p, s0, jnp.asarray(cmd), DT, "euler", True))(p)
        tau = np.asarray(out.tau)[:, joint]
        return float(np.abs(np.diff(tau))[n // 2:].mean())

    # ------------------------------------------------------------ 1. velocity filter
    filt, frows = {}, []
    for tf in (0.0, 0.5e-3, 1e-3, 2e-3):
        p = R.make_robot(vel_filter_tau=tf)
        _, pm, _ = J.decoupled_model(p, 0, float(q0[1]))
        t, qd, _, _ = J.step_run(p, 0, True)
        sm = J.step_metrics(t, qd[:, 0], J.STEP)
        f, g, _ = J.sweep(p, 0, True)
        lap = lap_run(p, 6.0)
        r = {"phase_margin_deg": pm, "bw_hz": J.bandwidth_hz(f, g), "overshoot_pct": sm["overshoot_pct"],
             "settle2_ms": sm["settle2_ms"], "steady_dtau_j1_Nm": steady_chatter(p), **{f"lap_{k}": v for k, v in
                                                                                      lap.items()}}
        filt[f"{1e3 * tf:g} ms"] = r
        lab = "0 (off)" if tf == 0 else f"{1e3 * tf:g} ms"
        cells = [lab, f"{r['phase_margin_deg']:.0f}°", f"{r['bw_hz']:.0f} Hz", f"{r['overshoot_pct']:.1f} %",
                 f"{r['settle2_ms']:.0f} ms", f"{r['steady_dtau_j1_Nm']:.3f} N·m", f"{r['lap_tip_rms_um']:.0f} µm",
                 f"({r['lap_mean_abs_dtau_Nm'][0]:.3f}, {r['lap_mean_abs_dtau_Nm'][1]:.3f}) N·m"]
        if tf == float(p0.vel_filter_tau):
            cells = [f"**{c}**" for c in cells]
        frows.append(cells)
    print(f"  filter: {time.perf_counter() - t0:.0f} s", file=sys.stderr)

    # ------------------------------------------------------------ 2. saturation and anti-windup
    sat, srows = {}, []
    amp = np.array([10.0, -10.0])
    n = int(round(0.5 / DT))
    cmd = jnp.asarray(np.tile(amp, (n, 1)))
    for lab, Tt in (("5 ms (default)", 0.005), ("20 ms", 0.02), ("off (Tt = 1e9 s)", 1e9)):
        p = R.make_robot(Tt=Tt)
        s0 = R.init_joint_state(p, q0, True)
        _, st, out = jax.jit(lambda p, s0=s0: R.joint_rollout(p, s0, cmd, DT, "euler", True))(p)
        qd, tau = np.asarray(st.qd), np.asarray(out.tau)
        over = [100 * max(0.0, float((qd[:, j] / amp[j]).max()) - 1.0) for j in (0, 1)]
        tmax = np.asarray(p.tau_max)
        r = {"overshoot_pct": over, "tau_within_limit": bool(np.all(np.abs(tau) <= tmax * (1 + 1e-12))),
             "saturated_steps": int(np.sum(np.any(np.abs(tau) >= tmax * (1 - 1e-9), -1)))}
        sat[lab] = r
        srows.append([lab, f"{over[0]:.2f} % / {over[1]:.2f} %", "yes" if r["tau_within_limit"] else "**no**",
                      str(r["saturated_steps"])])
    print(f"  anti-windup: {time.perf_counter() - t0:.0f} s", file=sys.stderr)

    # ------------------------------------------------------------ 3. integrator
    integ, irows = {}, []
    for quant in (False, True):
        e = lap_run(p0, 4.0, "euler", quant)
        k = lap_run(p0, 4.0, "rk4", quant, substeps=10)
        integ["quantised" if quant else "ideal"] = {"euler_1ms": e, "rk4_0.1ms": k}
        irows.append(["on" if quant else "off", f"{e['tip_rms_um']:.2f}", f"{k['tip_rms_um']:.2f}",
                      f"{100 * (e['tip_rms_um'] / k['tip_rms_um'] - 1):+.3f} %",
                      f"{100 * (e['tip_max_um'] / k['tip_max_um'] - 1):+.3f} %"])
    pf = R.make_robot(B=0.0, Tc=0.0)
    qd0 = jnp.array([2.0, -3.0])

    def energy_drift(dt, T_s, method):
        nn = int(round(T_s / dt))

        def body(c, _):
            q, qd = R.dynamics_step(pf, c[0], c[1], jnp.zeros(2), dt, method)
            return (q, qd), R.kinetic_energy(pf, q, qd)

        _, E = jax.jit(lambda: jax.lax.scan(body, (q0, qd0), None, length=nn))()
        E0 = float(R.kinetic_energy(pf, q0, qd0))
        return float(np.abs(np.asarray(E) / E0 - 1).max())

    energy = {"euler 1 ms, 20 s": energy_drift(1e-3, 20.0, "euler"),
              "euler 0.5 ms, 20 s": energy_drift(0.5e-3, 20.0, "euler"),
              "rk4 0.1 ms, 1 s": energy_drift(1e-4, 1.0, "rk4")}
    print(f"  integrator: {time.perf_counter() - t0:.0f} s", file=sys.stderr)

    # ------------------------------------------------------------ 4. Coulomb smoothing
    q2s = np.linspace(-np.pi, np.pi, 721)
    coul, crows = {}, []
    for eps in (0.01, 1e-3):
        p = R.make_robot(coulomb_eps=eps)
        Ms = np.asarray(jax.vmap(lambda q2, p=p: R.mass_matrix(p, jnp.array([0.0, q2])))(jnp.asarray(q2s)))
        D = np.diag(np.asarray(p.G) * np.asarray(p.Tc) / eps)
        lam = max(float(np.max(np.real(np.linalg.eigvals(np.linalg.solve(M, D))))) for M in Ms)
        e = lap_run(p, 6.0, "euler", False)
        k = lap_run(p, 6.0, "rk4", False)
        ratio = [a / b for a, b in zip(e["mean_abs_dtau_Nm"], k["mean_abs_dtau_Nm"])]
        coul[f"{eps:g}"] = {"Tj_lambda_max": DT * lam, "chatter_euler_over_rk4": ratio,
                            "damper_slope_Nms": (np.asarray(p.G) * np.asarray(p.Tc) / eps).tolist()}
        crows.append([f"{eps:g} rad/s", f"{DT * lam:.2f}", f"{ratio[0]:.2f}× / {ratio[1]:.2f}×"])
    swing = (2 * np.asarray(p0.G) * np.asarray(p0.Tc) / np.asarray(p0.Ki)).tolist()
    print(f"  coulomb: {time.perf_counter() - t0:.0f} s", file=sys.stderr)

    md = "\n\n".join([
        "Velocity filter (quantisation on; phase margin: decoupled design model of joint 1; BW, overshoot, "
        "settling: simulated, joint 1; chatter: mean |Δτ1| at a steady 0.1 rad/s; lap: 6 s, second half):",
        T.table(("τ_f", "phase margin", "BW j1", "overshoot j1", "settle ±2 % j1", "mean \\|Δτ\\| j1",
                 "lap tip RMS", "lap mean \\|Δτ\\| (j1, j2)"), frows),
        "Saturation and anti-windup (+10 / −10 rad/s step on joints 1 / 2, 0.5 s, quantised):",
        T.table(("Tt", "overshoot j1 / j2", "\\|τ\\| ≤ τ_max", "saturated steps"), srows),
        "Integrator (4 s lap, second half; tip error against ∫q̇_cmd):",
        T.table(("quantisation", "Euler 1 ms tip RMS (µm)", "RK4 0.1 ms tip RMS (µm)", "RMS Euler vs RK4",
                 "max Euler vs RK4"), irows),
        "Energy drift, zero torque and friction, q̇0 = (2, −3) rad/s (max |E/E0 − 1|): "
        + ", ".join(f"{k}: {v:.1e}" for k, v in energy.items()) + ".",
        "Coulomb smoothing (stiffness: Tj × largest eigenvalue of M⁻¹ diag(|G|Tc/ε) over all elbow angles, "
        "explicit limit 2; chatter: lap mean |Δτ| Euler ÷ RK4, both 1 ms, no quantisation, j1 / j2):",
        T.table(("ε", "Tj·λmax", "chatter Euler ÷ RK4"), crows),
        f"Integral swing at a Coulomb reversal, 2|G|Tc/Ki: {1e3 * swing[0]:.2f} / {1e3 * swing[1]:.2f} mrad "
        f"(joint 1 / 2).",
    ])
    data = {"filter": filt, "anti_windup": sat, "integrator": integ, "energy_drift": energy, "coulomb": coul,
            "integral_swing_rad": swing}
    T.write(args.out, NAME, md, data, t0)
    return data


if __name__ == "__main__":
    main(sys.argv[1:])
