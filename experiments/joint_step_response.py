"""Joint velocity-loop step response and bandwidth of the default arm (SPEC §2.7).

Simulates a 0.1 rad/s velocity step on each joint (the other joint commanded
to rest) with the default gains, at 1 kHz with semi-implicit Euler, encoder
quantisation off and on; measures rise time (10–90 %), overshoot, settling
time (±2 % and ±5 % of the step) and the closed-loop −3 dB bandwidth from a
simulated frequency sweep (small sinusoid on a 0.1 rad/s bias, so Coulomb
friction does not reverse). Also prints the decoupled-joint discrete-time
model's crossover, phase margin and bandwidth (the design view).

Writes ``<out>/joint_step_response.png`` and prints the numbers; ``--json``
prints them as one JSON object instead.

    python experiments/joint_step_response.py [--out results/] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ibvs_jax import robot as R  # noqa: E402

DT = 1e-3          # joint loop period, s
STEP = 0.1         # rad/s, the task's joint-speed scale
T_STEP = 0.25      # s
SWEEP_HZ = np.geomspace(2.0, 300.0, 36)
T_SWEEP = 0.8      # s per frequency; fit on the second half
WORKSPACE_CENTRE = (0.35, 0.0)  # m, the default camera target (camera.DEFAULT_TARGET)


def home(p):
    return jnp.asarray(R.inverse_kinematics(p, np.array(WORKSPACE_CENTRE), "up"))


def step_run(p, joint, quant, amp=STEP, T=T_STEP):
    n = int(round(T / DT))
    cmd = np.zeros((n, 2))
    cmd[:, joint] = amp
    s0 = R.init_joint_state(p, home(p), quant)
    _, st, out = jax.jit(lambda p: R.joint_rollout(p, s0, jnp.asarray(cmd), DT, "euler", quant))(p)
    t = np.arange(1, n + 1) * DT  # state after step k is at time (k+1)·dt
    return t, np.asarray(st.qd), np.asarray(out.qd_est), np.asarray(out.tau)


def _crossing(t, y, level):
    i = int(np.argmax(y >= level))
    if i == 0:
        return t[0]
    return t[i - 1] + (level - y[i - 1]) / (y[i] - y[i - 1]) * (t[i] - t[i - 1])


def step_metrics(t, y, amp):
    """Rise 10–90 % (ms), overshoot (%), settling ±2 % / ±5 % (ms), steady jitter (% rms)."""
    yn = np.asarray(y) / amp
    t = np.concatenate([[0.0], t])
    yn = np.concatenate([[0.0], yn])
    rise = _crossing(t, yn, 0.9) - _crossing(t, yn, 0.1)
    out = {"rise_ms": 1e3 * rise, "overshoot_pct": 100 * max(0.0, yn.max() - 1.0)}
    for band in (0.02, 0.05):
        bad = np.nonzero(np.abs(yn - 1.0) > band)[0]
        out[f"settle{int(band * 100)}_ms"] = 1e3 * (t[bad[-1] + 1] if len(bad) and bad[-1] + 1 < len(t) else math.nan)
    tail = yn[t > t[-1] - 0.1]
    out["jitter_pct_rms"] = 100 * float(np.std(tail))
    return out


def sweep(p, joint, quant, freqs=SWEEP_HZ, bias=STEP, amp=0.01, T=T_SWEEP):
    """Closed-loop frequency response q̇_cmd → q̇ (true) from simulated sinusoids."""
    n = int(round(T / DT))
    t_cmd = np.arange(n) * DT
    s0 = R.init_joint_state(p, home(p), quant)

    def one(f):
        u = bias + amp * jnp.sin(2 * jnp.pi * f * t_cmd)
        cmd = jnp.zeros((n, 2)).at[:, joint].set(u)
        _, st, _ = R.joint_rollout(p, s0, cmd, DT, "euler", quant)
        return st.qd[:, joint]

    y = np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(freqs)))
    t = t_cmd + DT
    keep = t > T / 2
    gains, phases = [], []
    for f, yy in zip(freqs, y):
        w = 2 * np.pi * f
        # q̇ after step k is the state at t = (k+1) dt: compare with the command
        # sinusoid at the same instant (so the phase includes the sample delay)
        A = np.stack([np.sin(w * t[keep]), np.cos(w * t[keep]), np.ones(keep.sum())], -1)
        a, b, _ = np.linalg.lstsq(A, yy[keep], rcond=None)[0]
        gains.append(math.hypot(a, b) / amp)
        phases.append(math.degrees(math.atan2(b, a)))
    return np.asarray(freqs), np.asarray(gains), np.unwrap(np.radians(phases)) * 180 / np.pi


def bandwidth_hz(freqs, gains, level=1 / math.sqrt(2)):
    below = np.nonzero(gains < level)[0]
    if len(below) == 0:
        return math.nan
    i = below[0]
    if i == 0:
        return freqs[0]
    lf = np.log(freqs[i - 1 : i + 1])
    return float(np.exp(np.interp(level, gains[[i, i - 1]], lf[::-1])))


def decoupled_model(p, joint, q2):
    """Design view: joint i as J q̈ = τ − G²B q̇ at the 1 kHz loop (z-domain).

    Returns (crossover Hz, phase margin deg, closed-loop −3 dB bandwidth Hz).
    """
    M = np.asarray(R.mass_matrix(p, jnp.array([0.0, q2])))
    J = M[joint, joint]
    b = float(p.G[joint] ** 2 * p.B[joint])
    kp, ki = float(p.Kp[joint]), float(p.Ki[joint])
    alpha = DT / (float(p.vel_filter_tau) + DT)
    f = np.geomspace(0.5, 499.0, 20000)
    z = np.exp(1j * 2 * np.pi * f * DT)
    P = (DT / J) / (z - (1 - DT * b / J))           # τ_k → q̇_{k+1}, semi-implicit Euler
    C = kp + ki * DT * z / (z - 1)                   # backward-Euler integral
    F = alpha * z / (z - (1 - alpha))                # velocity low-pass
    L = C * P * F
    T = C * P / (1 + L)
    ic = int(np.argmax(np.abs(L) < 1))
    pm = 180 + np.degrees(np.angle(L[ic]))
    bw = f[int(np.argmax(np.abs(T) < 1 / math.sqrt(2)))]
    return float(f[ic]), float(pm), float(bw)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/", help="output folder (default results/)")
    ap.add_argument("--json", action="store_true", help="print the numbers as one JSON object")
    ap.add_argument("--no-plot", action="store_true", help="skip the figure")
    args = ap.parse_args(argv)

    p = R.default_robot()
    q2 = float(home(p)[1])
    res = {"params": {"Kp": np.asarray(p.Kp).tolist(), "Ki": np.asarray(p.Ki).tolist(),
                      "Tt": np.asarray(p.Tt).tolist(), "vel_filter_tau": float(p.vel_filter_tau),
                      "tau_max": np.asarray(p.tau_max).tolist(), "q_home": np.asarray(home(p)).tolist()},
           "step": {}, "bandwidth_hz": {}, "design": {}}
    runs, bode = {}, {}
    for joint in (0, 1):
        res["design"][f"joint{joint + 1}"] = dict(zip(("crossover_hz", "phase_margin_deg", "bandwidth_hz"),
                                                       decoupled_model(p, joint, q2)))
        for quant in (False, True):
            key = f"joint{joint + 1}_{'quant' if quant else 'ideal'}"
            t, qd, qd_est, tau = step_run(p, joint, quant)
            runs[key] = (t, qd, qd_est, tau)
            m = step_metrics(t, qd[:, joint], STEP)
            m["peak_tau_Nm"] = float(np.abs(tau[:, joint]).max())
            m["mean_abs_dtau_Nm"] = float(np.mean(np.abs(np.diff(tau[:, joint]))))
            res["step"][key] = m
            f, g, ph = sweep(p, joint, quant)
            bode[key] = (f, g, ph)
            res["bandwidth_hz"][key] = bandwidth_hz(f, g)

    if args.json:
        print(json.dumps(res, indent=None, default=float))
    else:
        print(f"default gains: Kp = {res['params']['Kp']} N·m·s/rad, Ki = {res['params']['Ki']} N·m/rad, "
              f"Tt = {res['params']['Tt']} s, velocity filter {1e3 * res['params']['vel_filter_tau']:.1f} ms")
        print(f"home q = {res['params']['q_home']} rad (tip at {WORKSPACE_CENTRE} m), step {STEP} rad/s, 1 kHz, euler")
        hdr = f"{'run':<16}{'rise ms':>9}{'overshoot %':>13}{'settle2% ms':>13}{'settle5% ms':>13}{'jitter %':>10}{'BW Hz':>8}{'peak τ N·m':>12}{'mean|Δτ| N·m':>14}"
        print(hdr)
        for key, m in res["step"].items():
            print(f"{key:<16}{m['rise_ms']:>9.1f}{m['overshoot_pct']:>13.2f}{m['settle2_ms']:>13.1f}"
                  f"{m['settle5_ms']:>13.1f}{m['jitter_pct_rms']:>10.2f}{res['bandwidth_hz'][key]:>8.1f}"
                  f"{m['peak_tau_Nm']:>12.2f}{m['mean_abs_dtau_Nm']:>14.4f}")
        for j, d in res["design"].items():
            print(f"design model {j}: crossover {d['crossover_hz']:.1f} Hz, phase margin {d['phase_margin_deg']:.1f}°, "
                  f"closed-loop BW {d['bandwidth_hz']:.1f} Hz")

    if not args.no_plot:
        path = plot(runs, bode, res, args.out)
        if not args.json:
            print(f"figure: {path}")
    return res


def plot(runs, bode, res, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out, exist_ok=True)
    fig, ax = plt.subplots(3, 2, figsize=(12, 10), constrained_layout=True)
    for joint in (0, 1):
        a_v, a_t = ax[0, joint], ax[1, joint]
        other = 1 - joint
        for mode in ("ideal", "quant"):
            key = f"joint{joint + 1}_{mode}"
            t, qd, qd_est, tau = runs[key]
            ms = 1e3 * t
            if mode == "ideal":
                a_v.plot(ms, qd[:, joint], color="C0", lw=3.0, alpha=0.6, label="ideal encoder: true q̇")
                a_t.plot(ms, tau[:, joint], color="C0", lw=3.0, alpha=0.6, label=f"ideal: τ{joint + 1} (stepped joint)")
                a_t.plot(ms, tau[:, other], color="C2", lw=3.0, alpha=0.6, label=f"ideal: τ{other + 1} (held joint)")
            else:
                a_v.step(ms, qd_est[:, joint], where="pre", color="0.55", lw=0.8,
                         label="quantised: filtered estimate q̇_est")
                a_v.plot(ms, qd[:, joint], color="C3", lw=1.2, label="quantised encoder: true q̇")
                a_t.step(ms, tau[:, joint], where="pre", color="C3", lw=0.9, label=f"quantised: τ{joint + 1}")
                a_t.step(ms, tau[:, other], where="pre", color="C1", lw=0.9, label=f"quantised: τ{other + 1}")
        m = res["step"][f"joint{joint + 1}_ideal"]
        mq = res["step"][f"joint{joint + 1}_quant"]
        a_v.axhline(STEP, color="k", lw=0.6)
        a_v.axhspan(STEP * 0.98, STEP * 1.02, color="k", alpha=0.07, lw=0, label="±2 % band")
        a_v.set_title(f"joint {joint + 1}: {STEP} rad/s velocity step, joint {other + 1} commanded to 0", fontsize=10)
        a_v.text(0.98, 0.45,
                 f"ideal: rise {m['rise_ms']:.1f} ms, overshoot {m['overshoot_pct']:.1f} %,\n"
                 f"   settle ±2 % {m['settle2_ms']:.0f} ms, ±5 % {m['settle5_ms']:.0f} ms\n"
                 f"quantised: rise {mq['rise_ms']:.1f} ms, overshoot {mq['overshoot_pct']:.1f} %,\n"
                 f"   settle ±2 % {mq['settle2_ms']:.0f} ms, ±5 % {mq['settle5_ms']:.0f} ms, "
                 f"jitter {mq['jitter_pct_rms']:.2f} % rms",
                 transform=a_v.transAxes, ha="right", va="center", fontsize=8,
                 bbox=dict(boxstyle="round", fc="white", ec="0.7"))
        a_v.set_ylabel(f"q̇{joint + 1} (rad/s)")
        a_v.set_xlim(0, 1e3 * T_STEP)
        a_v.set_ylim(-0.005, STEP * 1.15)
        a_v.legend(fontsize=8, loc="lower right")
        a_v.grid(alpha=0.3)
        a_t.set_ylabel("link-side torque (N·m)")
        a_t.set_xlabel("time (ms)")
        a_t.set_xlim(0, 1e3 * T_STEP)
        a_t.legend(fontsize=8, ncol=2, loc="upper right")
        a_t.grid(alpha=0.3)
    a_g, a_p = ax[2, 0], ax[2, 1]
    for key, (f, g, ph) in bode.items():
        j, mode = key.split("_")
        ls = "-" if mode == "ideal" else "--"
        c = "C0" if j == "joint1" else "C2"
        a_g.semilogx(f, 20 * np.log10(g), ls, color=c, marker=".", ms=3,
                     label=f"{j} {mode}: BW {res['bandwidth_hz'][key]:.1f} Hz")
        a_p.semilogx(f, ph, ls, color=c, marker=".", ms=3, label=f"{j} {mode}")
    a_g.axhline(-3, color="k", lw=0.6)
    a_g.set_ylabel("|q̇ / q̇_cmd| (dB)")
    a_g.set_xlabel("frequency (Hz)")
    a_g.set_title("closed-loop q̇_cmd → q̇ magnitude (simulated sweep, 0.01 rad/s on a 0.1 rad/s bias)", fontsize=9)
    a_g.legend(fontsize=8)
    a_g.grid(alpha=0.3, which="both")
    a_p.set_title("closed-loop phase (includes the 1-sample ZOH/loop delay)", fontsize=9)
    a_p.set_ylabel("phase (deg)")
    a_p.set_xlabel("frequency (Hz)")
    a_p.legend(fontsize=8)
    a_p.grid(alpha=0.3, which="both")
    path = os.path.join(out, "joint_step_response.png")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


if __name__ == "__main__":
    main(sys.argv[1:])
