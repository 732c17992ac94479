"""Tests of ibvs_jax.robot: oracle roboticstoolbox-python, closed forms, invariants,
an exact linear reference for the joint loop, finite differences."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ibvs_jax import robot as R

from conftest import require

DT = 1e-3
RNG = np.random.default_rng(20240611)
HOME_X = np.array([0.35, 0.0])  # default camera target, m


def _home(p):
    return jnp.asarray(R.inverse_kinematics(p, HOME_X, "up"))


def _random_robot(rng):
    l = rng.uniform(0.1, 0.6, 2)
    m = rng.uniform(0.5, 5.0, 2)
    return R.make_robot(
        l=l, m=m, lc=l * rng.uniform(0.2, 1.0, 2), I=m * l**2 / 12 * rng.uniform(0.2, 2.0, 2),
        Jm=rng.uniform(1e-5, 1e-4, 2), G=rng.uniform(1.0, 100.0, 2),
        B=rng.uniform(0.0, 1e-3, 2), Tc=rng.uniform(0.0, 0.05, 2), coulomb_eps=1e-3,
    )


def _rtb_robot(p):
    rtb = require("roboticstoolbox")  # skips locally if missing, fails under CI=true
    a = {k: np.asarray(getattr(p, k), dtype=np.float64) for k in ("l", "m", "lc", "I", "Jm", "G", "B", "Tc")}
    links = [
        rtb.RevoluteDH(a=a["l"][i], m=a["m"][i], r=[a["lc"][i] - a["l"][i], 0, 0], I=[0, 0, a["I"][i], 0, 0, 0],
                       Jm=a["Jm"][i], G=a["G"][i], B=a["B"][i], Tc=[a["Tc"][i], -a["Tc"][i]])
        for i in range(2)
    ]
    return rtb.DHRobot(links, gravity=[0, 0, 0])


def _close(a, b, rtol=1e-9, what=""):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    scale = max(np.max(np.abs(b)), 1e-300)
    err = np.max(np.abs(a - b)) / scale
    assert err <= rtol, f"{what}: max relative error {err:.3e} > {rtol:.1e}\n{a}\n{b}"


def _step_metrics(y, amp):
    """(rise 10–90 % s, overshoot %) of a sampled step response, states at (k+1) dt."""
    t = np.arange(len(y) + 1) * DT
    yn = np.concatenate([[0.0], np.asarray(y) / amp])

    def cross(level):
        i = int(np.argmax(yn >= level))
        return t[i - 1] + (level - yn[i - 1]) / (yn[i] - yn[i - 1]) * DT

    return cross(0.9) - cross(0.1), 100 * max(0.0, yn.max() - 1)


# One jitted rollout shared by the tests (compiled once per shape/static config).
_ROLL = jax.jit(R.joint_rollout, static_argnames=("dt", "method", "quantize_encoders", "substeps"))
N = 300  # steps in most joint-loop tests (one compilation)


def _rollout(p, q0, cmd, method="euler", quant=False, substeps=1):
    s0 = R.init_joint_state(p, jnp.asarray(q0), quant)
    return _ROLL(p, s0, jnp.asarray(cmd, s0.q.dtype), dt=DT, method=method, quantize_encoders=quant,
                 substeps=substeps)


# --------------------------------------------------------------------------- #
# Oracle: roboticstoolbox-python
# --------------------------------------------------------------------------- #


def test_against_roboticstoolbox():
    """M, C q̇, C, friction, FK, Jacobian, forward dynamics vs rtb at 24 random robots/states."""
    rng = np.random.default_rng(1)
    for _ in range(24):
        p = _random_robot(rng)
        rob = _rtb_robot(p)
        q = rng.uniform(-np.pi, np.pi, 2)
        # |q̇| ≫ ε (= 1e-3 rad/s): tanh(q̇/ε) = ±1 to < 1e-40
        qd = rng.choice([-1, 1], 2) * rng.uniform(0.2, 3.0, 2)
        tau = rng.uniform(-5, 5, 2)
        _close(R.mass_matrix(p, jnp.asarray(q)), rob.inertia(q), what="inertia")
        _close(R.coriolis(p, jnp.asarray(q), jnp.asarray(qd)), rob.coriolis(q, qd) @ qd, what="coriolis")
        _close(R.coriolis_matrix(p, jnp.asarray(q), jnp.asarray(qd)), rob.coriolis(q, qd), what="C matrix")
        _close(R.friction(p, jnp.asarray(qd)), -rob.friction(qd), what="friction")
        _close(R.forward_kinematics(p, jnp.asarray(q)), rob.fkine(q).t[:2], what="fkine")
        _close(R.jacobian(p, jnp.asarray(q)), rob.jacob0(q)[:2], what="jacob0")
        _close(R.forward_dynamics(p, jnp.asarray(q), jnp.asarray(qd), jnp.asarray(tau)),
               rob.accel(q, qd, tau), rtol=1e-8, what="accel")


def test_rtb_friction_sign_convention():
    """rtb.friction is the torque *added* to the motor torque: negative for q̇ > 0,
    = −(G² B q̇ + |G| Tc⁺); ours is the opposing torque, the negative of it."""
    p = R.default_robot()
    rob = _rtb_robot(p)
    qd = np.array([0.5, -0.3])
    f_rtb = rob.friction(qd)
    assert f_rtb[0] < 0 < f_rtb[1]
    G, B, Tc = (np.asarray(getattr(p, k)) for k in ("G", "B", "Tc"))
    _close(f_rtb, -(G**2 * B * qd + G * Tc * np.sign(qd)), rtol=1e-12)
    _close(R.friction(p, jnp.asarray(qd)), -f_rtb, rtol=1e-12)
    # smooth through zero: odd, finite slope |G| Tc / ε + G² B at 0
    slope = jax.jacfwd(lambda v: R.friction(p, v))(jnp.zeros(2))
    _close(jnp.diag(slope), G * Tc / float(p.coulomb_eps) + G**2 * B, rtol=1e-12)


def test_jacobian_is_derivative_of_fk_and_det():
    p = _random_robot(np.random.default_rng(3))
    q = jnp.asarray(RNG.uniform(-3, 3, (5, 2)))
    J = R.jacobian(p, q)
    Jad = jax.vmap(jax.jacfwd(lambda x: R.forward_kinematics(p, x)))(q)
    _close(J, Jad, rtol=1e-13)
    _close(R.jacobian_det(p, q), np.linalg.det(np.asarray(J)), rtol=1e-12)
    _close(R.manipulability(p, q), np.sqrt(np.linalg.det(np.asarray(J) @ np.swapaxes(np.asarray(J), -1, -2))),
           rtol=1e-10)


# --------------------------------------------------------------------------- #
# Dynamics invariants
# --------------------------------------------------------------------------- #


def test_mass_matrix_spd_and_passivity():
    """M symmetric positive definite; Ṁ − 2C skew-symmetric (Ṁ by jax.jvp)."""
    rng = np.random.default_rng(4)
    for _ in range(20):
        p = _random_robot(rng)
        q = jnp.asarray(rng.uniform(-np.pi, np.pi, 2))
        qd = jnp.asarray(rng.uniform(-3, 3, 2))
        M = np.asarray(R.mass_matrix(p, q))
        np.testing.assert_allclose(M, M.T, rtol=0, atol=0)
        assert np.all(np.linalg.eigvalsh(M) > 0)
        _, Mdot = jax.jvp(lambda x: R.mass_matrix(p, x), (q,), (qd,))
        N = np.asarray(Mdot) - 2 * np.asarray(R.coriolis_matrix(p, q, qd))
        np.testing.assert_allclose(N + N.T, 0, atol=1e-14 * max(1.0, np.abs(N).max()))
        assert np.abs(N).max() > 0  # the test is not vacuous
        _close(R.kinetic_energy(p, q, qd), 0.5 * qd @ M @ qd, rtol=1e-13)


def test_power_balance():
    """d(½ q̇ᵀMq̇)/dt = q̇ᵀ(τ − τ_f) along forward_dynamics (horizontal plane)."""
    rng = np.random.default_rng(5)
    p = _random_robot(rng)
    q, qd, tau = (jnp.asarray(rng.uniform(-2, 2, 2)) for _ in range(3))
    qdd = R.forward_dynamics(p, q, qd, tau)
    _, dE = jax.jvp(lambda a, b: R.kinetic_energy(p, a, b), (q, qd), (qd, qdd))
    _close(dE, qd @ (tau - R.friction(p, qd)), rtol=1e-12)


def _energy_run(p, q0, qd0, dt, n, method):
    def body(c, _):
        q, qd = R.dynamics_step(p, c[0], c[1], jnp.zeros(2), dt, method)
        return (q, qd), R.kinetic_energy(p, q, qd)

    _, E = jax.jit(lambda: jax.lax.scan(body, (q0, qd0), None, length=n))()
    return np.asarray(E)


def test_energy_conservation():
    """Zero torque, zero friction: RK4 at 0.1 ms drifts < 1e-8 over 1 s.

    Semi-implicit Euler in velocity form is not symplectic here (M depends on q:
    the Hamiltonian is not separable), so its energy error is not bounded but a
    slow first-order drift: < 1e-3 over 20 s at 1 ms even at 2–3 rad/s (≈ 30× the
    task's joint speeds), and halving dt halves it."""
    p = R.make_robot(B=0.0, Tc=0.0)
    q0, qd0 = jnp.array([0.3, 1.2]), jnp.array([2.0, -3.0])  # fast, strongly coupled
    E0 = float(R.kinetic_energy(p, q0, qd0))
    E = _energy_run(p, q0, qd0, 1e-4, 10000, "rk4")
    drift = np.max(np.abs(E - E0)) / E0
    print(f"\nRK4 dt=0.1 ms, 1 s: max relative energy drift {drift:.2e}")
    assert drift < 1e-8
    assert np.ptp(_energy_run(p, q0, qd0, 1e-3, 2000, "euler")) > 0  # not a trivial case
    dev = {}
    for dt in (1e-3, 5e-4):
        E = _energy_run(p, q0, qd0, dt, int(round(20.0 / dt)), "euler")
        dev[dt] = np.max(np.abs(E - E0)) / E0
    print(f"semi-implicit Euler, 20 s: max |ΔE|/E {dev[1e-3]:.2e} at 1 ms, {dev[5e-4]:.2e} at 0.5 ms")
    assert dev[1e-3] < 1e-3
    assert 0.4 < dev[5e-4] / dev[1e-3] < 0.6


def test_integrator_orders_against_scipy():
    """Global error over 0.2 s vs scipy DOP853 (rtol 1e-13): RK4 is 4th order,
    semi-implicit Euler 1st order (error ratio for dt → dt/2)."""
    from scipy.integrate import solve_ivp

    p = R.default_robot()
    q0, qd0, tau = np.array([0.3, 1.2]), np.array([2.0, -3.0]), jnp.array([3.0, -1.0])
    f = jax.jit(lambda y: jnp.concatenate([y[2:], R.forward_dynamics(p, y[:2], y[2:], tau)]))
    sol = solve_ivp(lambda t, y: np.asarray(f(jnp.asarray(y))), (0, 0.2), np.concatenate([q0, qd0]),
                    method="DOP853", rtol=1e-13, atol=1e-13)
    ref = sol.y[:, -1]

    def err(method, dt):
        def body(c, _):
            return R.dynamics_step(p, c[0], c[1], tau, dt, method), None

        (q, qd), _ = jax.lax.scan(body, (jnp.asarray(q0), jnp.asarray(qd0)), None, length=int(round(0.2 / dt)))
        return np.abs(np.concatenate([q, qd]) - ref).max()

    e = {m: [err(m, dt) for dt in (4e-3, 2e-3)] for m in ("rk4", "euler")}
    print(f"\nerror at dt 4/2 ms: rk4 {e['rk4']}, euler {e['euler']}")
    assert 12 < e["rk4"][0] / e["rk4"][1] < 20 and e["rk4"][1] < 1e-7
    assert 1.6 < e["euler"][0] / e["euler"][1] < 2.4


# --------------------------------------------------------------------------- #
# Inverse kinematics
# --------------------------------------------------------------------------- #


def test_ik_round_trip_both_elbows():
    p = R.default_robot()
    l1, l2 = np.asarray(p.l)
    r = RNG.uniform(abs(l1 - l2) + 1e-6, l1 + l2 - 1e-6, 200)
    a = RNG.uniform(-np.pi, np.pi, 200)
    x = np.stack([r * np.cos(a), r * np.sin(a)], -1)
    for elbow, sgn in (("up", -1), ("down", 1)):
        q = np.asarray(R.inverse_kinematics(p, x, elbow))
        np.testing.assert_allclose(np.asarray(R.forward_kinematics(p, jnp.asarray(q))), x, atol=1e-12)
        assert np.all(sgn * q[:, 1] >= 0)
    # "up" on the +x axis: elbow above (y > 0)
    q = R.inverse_kinematics(p, HOME_X, "up")
    assert float(l1 * jnp.sin(q[0])) > 0
    # FK(IK) under jit and its gradient is the identity
    f = jax.jit(lambda x: R.forward_kinematics(p, R.inverse_kinematics(p, x, "down")))
    _close(jax.jacfwd(f)(jnp.asarray(HOME_X)), np.eye(2), rtol=1e-10)


def test_ik_unreachable():
    p = R.default_robot()
    for x in ([0.56, 0.0], [0.0, 0.04], [[0.3, 0.1], [1.0, 1.0]]):
        with pytest.raises(ValueError, match="unreachable"):
            R.inverse_kinematics(p, np.asarray(x))
    with pytest.raises(ValueError, match="elbow"):
        R.inverse_kinematics(p, HOME_X, "left")
    # traced: clamped to the stretched arm pointing at the target, finite gradient
    x = jnp.array([0.6, 0.8])
    q = jax.jit(lambda x: R.inverse_kinematics(p, x))(x)
    tip = R.forward_kinematics(p, q)
    _close(tip, 0.55 * x / jnp.linalg.norm(x), rtol=1e-12)
    g = jax.grad(lambda x: jnp.sum(R.inverse_kinematics(p, x)))(x)
    assert np.all(np.isfinite(g))


# --------------------------------------------------------------------------- #
# Encoders
# --------------------------------------------------------------------------- #


def test_quantize():
    p = R.default_robot()
    res = np.asarray(R.joint_resolution(p))
    _close(res, 2 * np.pi / (10000 * 50) * np.ones(2), rtol=1e-15)
    q = jnp.asarray(RNG.uniform(-3, 3, (100, 2)))
    qm = np.asarray(R.quantize(p, q))
    counts = qm / res
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    assert np.all(np.abs(qm - np.asarray(q)) <= res / 2 * (1 + 1e-9))
    assert np.any(qm != np.asarray(q))
    g = jax.grad(lambda x: jnp.sum(R.quantize(p, x)))(q)
    np.testing.assert_array_equal(np.asarray(g), 1.0)
    _, t = jax.jvp(lambda x: R.quantize(p, x), (q,), (jnp.ones_like(q) * 3.0,))
    np.testing.assert_array_equal(np.asarray(t), 3.0)


# --------------------------------------------------------------------------- #
# Joint loop
# --------------------------------------------------------------------------- #


def _decoupled_robot(**kw):
    """Arm whose joint 1 is an exact 1-DOF inertia at q2 = π: link 2 folded back
    with I2 = m2 lc2 (l1 − lc2) makes M12 = 0 and h = m2 l1 lc2 sin π = 0."""
    p0 = R.default_robot()
    m2, l1, lc2 = float(p0.m[1]), float(p0.l[0]), float(p0.lc[1])
    I = (float(p0.I[0]), m2 * lc2 * (l1 - lc2))
    return R.make_robot(I=I, Tc=0.0, **kw)


def _reference_joint1(p, r, n):
    """Hand-written scalar recurrence of the documented loop for J q̈ = τ − b q̇."""
    I1, m1, lc1, m2, l1, lc2, I2 = (float(v) for v in (p.I[0], p.m[0], p.lc[0], p.m[1], p.l[0], p.lc[1], p.I[1]))
    J = I1 + m1 * lc1**2 + I2 + m2 * (l1 - lc2) ** 2 + float(p.G[0]) ** 2 * float(p.Jm[0])  # parallel axis
    b = float(p.G[0]) ** 2 * float(p.B[0])
    kp, ki, tmax, tt = float(p.Kp[0]), float(p.Ki[0]), float(p.tau_max[0]), float(p.Tt[0])
    alpha = DT / (float(p.vel_filter_tau) + DT)
    q = qprev = 0.0
    qd = est = eint = 0.0
    out = np.zeros((n, 2))
    for k in range(n):
        est += alpha * ((q - qprev) / DT - est)
        e = r[k] - est
        ebar = eint + DT * e
        traw = kp * e + ki * ebar
        tau = min(max(traw, -tmax), tmax)
        eint = ebar + min(DT / tt, 1.0) * (tau - traw) / ki
        qd += DT * (tau - b * qd) / J
        qprev, q = q, q + DT * qd
        out[k] = qd, tau
    return out


@pytest.mark.parametrize("tf, amp", [(0.0, 0.1), (0.001, 0.1), (0.002, 8.0)])
def test_joint_loop_matches_linear_reference(tf, amp):
    """The 2-DOF loop reduces exactly to the textbook 1-DOF PI loop (incl. saturation
    and back-calculation when amp = 8 rad/s saturates)."""
    p = _decoupled_robot(vel_filter_tau=tf)
    n = N
    r = np.full(n, amp)
    r[200:] = 0.0
    cmd = np.stack([r, np.zeros(n)], -1)
    _, st, out = _rollout(p, jnp.array([0.0, np.pi]), cmd)
    ref = _reference_joint1(p, r, n)
    _close(np.asarray(st.qd)[:, 0], ref[:, 0], rtol=1e-10, what="q̇1")
    _close(np.asarray(out.tau)[:, 0], ref[:, 1], rtol=1e-10, what="τ1")
    assert np.max(np.abs(np.asarray(st.qd)[:, 1])) < 1e-12  # joint 2 truly decoupled
    if amp > 1:
        assert np.isclose(np.abs(np.asarray(out.tau)[:, 0]).max(), float(p.tau_max[0]))


SWEEP_T = 0.8  # s per frequency, fitted on the second half
SWEEP_HZ = np.geomspace(5.0, 300.0, 12)


@jax.jit
def _sweep_run(p, s0, freqs, onehot, bias, amp):
    t_cmd = jnp.arange(int(round(SWEEP_T / DT))) * DT

    def one(f):
        u = bias + amp * jnp.sin(2 * jnp.pi * f * t_cmd)
        return R.joint_rollout(p, s0, u[:, None] * onehot, DT, "euler", False)[1].qd

    return jax.vmap(one)(freqs)


def _sweep_gain(p, q0, joint, freqs=SWEEP_HZ, bias=0.0, amp=0.01):
    """Complex closed-loop response q̇_cmd → q̇ (quantisation off) from simulated sinusoids."""
    s0 = R.init_joint_state(p, jnp.asarray(q0), False)
    y = np.asarray(_sweep_run(p, s0, jnp.asarray(freqs), jnp.eye(2)[joint], bias, amp))[:, :, joint]
    t = (np.arange(y.shape[1]) + 1) * DT  # state after step k is at (k+1) dt
    keep = t > SWEEP_T / 2
    H = []
    for f, yy in zip(freqs, y):
        w = 2 * np.pi * f
        A = np.stack([np.sin(w * t[keep]), np.cos(w * t[keep]), np.ones(keep.sum())], -1)
        a, b, _ = np.linalg.lstsq(A, yy[keep], rcond=None)[0]
        H.append(complex(a, b) / amp)  # y ≈ amp · Im(H e^{iwt})
    return np.asarray(H)


def _bandwidth(freqs, gains):
    i = int(np.argmax(gains < 1 / math.sqrt(2)))
    assert i > 0
    lf = np.log(freqs[i - 1 : i + 1])
    return float(np.exp(np.interp(1 / math.sqrt(2), gains[[i, i - 1]], lf[::-1])))


def test_sweep_matches_discrete_transfer_function():
    """Simulated frequency response of the decoupled joint = the z-domain closed loop
    T = C P / (1 + C P F) with P = (dt/J)/(z − 1 + dt b/J), C = Kp + Ki dt z/(z − 1),
    F = α z/(z − 1 + α)."""
    p = _decoupled_robot()
    freqs = SWEEP_HZ
    H = _sweep_gain(p, jnp.array([0.0, np.pi]), 0)
    J = float(R.mass_matrix(p, jnp.array([0.0, np.pi]))[0, 0])
    b = float(p.G[0] ** 2 * p.B[0])
    kp, ki = float(p.Kp[0]), float(p.Ki[0])
    alpha = DT / (float(p.vel_filter_tau) + DT)
    z = np.exp(1j * 2 * np.pi * freqs * DT)
    P = (DT / J) / (z - (1 - DT * b / J))
    C = kp + ki * DT * z / (z - 1)
    F = alpha * z / (z - (1 - alpha))
    T = C * P / (1 + C * P * F)
    np.testing.assert_allclose(np.abs(H), np.abs(T), rtol=2e-3)
    np.testing.assert_allclose(np.angle(H), np.angle(T), atol=2e-3)


@pytest.mark.parametrize("quant", [False, True])
def test_default_step_response(quant):
    """Default gains: 0.1 rad/s step on each joint; rise, overshoot, bandwidth (reported).

    Design targets (30 Hz crossover, integral zero 4× lower, 1 ms filter):
    rise < 20 ms, overshoot < 8 %, −3 dB bandwidth 35–90 Hz on both joints. The
    bandwidth (small sinusoid on a 0.1 rad/s bias) is measured without quantisation
    in both cases (with it, experiments/joint_step_response.py finds the same ±1 Hz)."""
    p = R.default_robot()
    q0 = _home(p)
    n = N
    for joint in (0, 1):
        cmd = np.zeros((n, 2))
        cmd[:, joint] = 0.1
        _, st, out = _rollout(p, q0, cmd, quant=quant)
        y = np.asarray(st.qd)[:, joint]
        rise, os_ = _step_metrics(y, 0.1)
        bw = _bandwidth(SWEEP_HZ, np.abs(_sweep_gain(p, q0, joint, bias=0.1)))
        ss = np.mean(y[-50:]) / 0.1
        print(f"\njoint {joint + 1} quant={quant}: rise {1e3 * rise:.1f} ms, overshoot {os_:.2f} %, "
              f"BW {bw:.1f} Hz, mean over last 50 ms {ss:.4f}, peak τ {np.abs(np.asarray(out.tau)).max():.2f} N·m")
        assert rise < 0.020 and os_ < 8.0 and 35.0 < bw < 90.0
        assert abs(ss - 1) < 0.01  # integral action: no steady-state error despite friction


def test_saturation_and_anti_windup():
    """A 10 rad/s step saturates τ at ±tau_max; back-calculation keeps the overshoot
    small, a plain (Tt → ∞) integrator overshoots a lot."""
    q0 = _home(R.default_robot())
    n = N
    cmd = np.zeros((n, 2))
    cmd[:, 0] = 10.0
    cmd[:, 1] = -10.0
    over = {}
    for name, Tt in (("aw", None), ("none", 1e12)):
        p = R.default_robot() if Tt is None else R.make_robot(Tt=Tt)
        _, st, out = _rollout(p, q0, cmd)
        tau, tmax = np.asarray(out.tau), np.asarray(p.tau_max)
        assert np.all(np.abs(tau) <= tmax * (1 + 1e-12))
        assert np.all(np.max(np.abs(tau), 0) >= tmax * (1 - 1e-12))  # saturation was active
        assert np.abs(np.asarray(out.tau_raw)).max() > 2 * tmax.max()
        over[name] = np.max(np.asarray(st.qd) * np.sign(cmd[0]) / 10.0, 0) - 1.0
    print(f"\novershoot after saturation: anti-windup {100 * over['aw']} %, none {100 * over['none']} %")
    assert np.all(over["aw"] < 0.02)
    assert np.all(over["none"] > 0.10) and np.all(over["none"] > 5 * np.maximum(over["aw"], 0.0))


def _grad_loss(p, s0, cmd):
    """Tracking + effort loss through 200 joint_steps (quantisation off)."""
    _, st, out = R.joint_rollout(p, s0, cmd, DT, "euler", False)
    qref = s0.q + jnp.cumsum(cmd, 0) * DT
    return jnp.sum((st.q - qref) ** 2) * 1e6 + jnp.mean(out.tau**2) + jnp.sum(st.qd[-1] ** 2)


_LOSS = jax.jit(_grad_loss)
_GRAD = jax.jit(jax.grad(_grad_loss, argnums=(0, 2)))


def _fd(fun, h):
    return (fun(h) - fun(-h)) / (2 * h)


def test_gradients_match_finite_differences():
    """jax.grad through 200 joint_steps (float64, quantisation off) vs central differences
    w.r.t. Kp, Ki, a direction in every RobotParams leaf, and the command sequence."""
    p0 = R.default_robot()
    s0 = R.init_joint_state(p0, _home(p0), False)
    t = np.arange(200) * DT
    cmd0 = jnp.asarray(np.stack([0.1 * np.sin(2 * np.pi * 3 * t), 0.08 * np.cos(2 * np.pi * 5 * t)], -1))
    loss = lambda p, cmd: float(_LOSS(p, s0, cmd))  # noqa: E731
    gp, gc = _GRAD(p0, s0, cmd0)
    for name in ("Kp", "Ki"):
        for j in (0, 1):
            base = np.asarray(getattr(p0, name))
            e = np.eye(2)[j]
            num = _fd(lambda h: loss(p0.replace(**{name: jnp.asarray(base + h * e)}), cmd0), 1e-6 * base[j])
            an = float(np.asarray(getattr(gp, name))[j])
            assert abs(an - num) <= 1e-6 * abs(num) + 1e-12, (name, j, an, num)
            assert abs(an) > 0
    # a random direction in all continuous leaves (relative perturbation)
    leaves, tdef = jax.tree_util.tree_flatten(p0)
    rng = np.random.default_rng(7)
    dirs = [jnp.asarray(rng.standard_normal(np.shape(x))) * jnp.abs(x) for x in leaves]
    pd = lambda h: jax.tree_util.tree_unflatten(tdef, [x + h * d for x, d in zip(leaves, dirs)])  # noqa: E731
    an = sum(float(jnp.sum(g * d)) for g, d in zip(jax.tree_util.tree_leaves(gp), dirs))
    num = _fd(lambda h: loss(pd(h), cmd0), 1e-6)
    assert abs(an - num) <= 1e-6 * abs(num), (an, num)
    d = jnp.asarray(rng.standard_normal(cmd0.shape)) * 0.01
    an = float(jnp.sum(gc * d))
    num = _fd(lambda h: loss(p0, cmd0 + h * d), 1e-4)
    assert abs(an - num) <= 1e-6 * abs(num), (an, num)


def test_gradient_through_saturation_matches_fd():
    """A saturating command (5 rad/s): the clip kink has measure zero; grads are
    finite and match FD w.r.t. Kp, Tt and tau_max (which only act while saturated)."""
    p0 = R.default_robot()
    s0 = R.init_joint_state(p0, _home(p0), False)
    cmd = jnp.zeros((200, 2)).at[:, 0].set(5.0)
    g, _ = _GRAD(p0, s0, cmd)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(g))
    for name in ("Kp", "Tt", "tau_max"):
        base = np.asarray(getattr(p0, name))
        e = np.array([1.0, 0.0])
        num = _fd(lambda h: float(_LOSS(p0.replace(**{name: jnp.asarray(base + h * e)}), s0, cmd)), 1e-7 * base[0])
        an = float(np.asarray(getattr(g, name))[0])
        assert abs(an - num) <= 1e-5 * abs(num) + 1e-9, (name, an, num)
        assert abs(an) > 0


def test_integrators_lap_like_motion():
    """Task-sized motion (0.1 rad/s sinusoids, 4 s): semi-implicit Euler at 1 ms vs RK4
    at 0.1 ms (10 substeps): lap-2-style tracking metrics within 1 % (reported)."""
    p = R.default_robot()
    q0 = _home(p)
    n = 4000
    t = np.arange(n) * DT
    cmd = np.stack([0.1 * np.sin(2 * np.pi * t / 3.0), 0.1 * np.cos(2 * np.pi * t / 2.0)], -1)
    qref = np.asarray(q0) + np.cumsum(cmd, 0) * DT
    tip_ref = np.asarray(R.forward_kinematics(p, jnp.asarray(qref)))
    stats = {}
    for quant in (False, True):
        for method, sub in (("euler", 1), ("rk4", 10)):
            _, st, out = _rollout(p, q0, cmd, method, quant, sub)
            e = np.linalg.norm(np.asarray(R.forward_kinematics(p, st.q)) - tip_ref, axis=-1)[n // 2:]
            stats[(quant, method)] = (np.sqrt(np.mean(e**2)), e.max(), np.mean(np.abs(np.diff(np.asarray(out.tau), axis=0))))
        (a_rms, a_max, a_dt), (b_rms, b_max, b_dt) = stats[(quant, "euler")], stats[(quant, "rk4")]
        print(f"\nquant={quant}: tip error RMS euler 1 ms {1e6 * a_rms:.2f} µm vs rk4 0.1 ms {1e6 * b_rms:.2f} µm "
              f"({100 * (a_rms / b_rms - 1):+.3f} %), max {1e6 * a_max:.2f} vs {1e6 * b_max:.2f} µm "
              f"({100 * (a_max / b_max - 1):+.3f} %); mean|Δτ| {a_dt:.4f} vs {b_dt:.4f} N·m")
        assert abs(a_rms / b_rms - 1) < 0.01 and abs(a_max / b_max - 1) < 0.01


def test_velocity_estimate_and_filter():
    """Quantised differencing telescopes (mean over a window = displacement/time);
    the filter reduces the chatter of τ."""
    q0 = _home(R.default_robot())
    n = N
    cmd = np.tile([0.1, -0.07], (n, 1))
    chatter = {}
    for tf in (0.0, 0.001):
        p = R.make_robot(vel_filter_tau=tf)
        _, st, out = _rollout(p, q0, cmd, quant=True)
        qm = np.asarray(out.q_meas)
        k0, k1 = 100, N - 1
        # unfiltered estimate = count difference / dt exactly
        if tf == 0.0:
            v = np.asarray(out.qd_est)
            _close(np.sum(v[k0 + 1 : k1 + 1], 0) * DT, qm[k1] - qm[k0], rtol=1e-9)
            res = np.asarray(R.joint_resolution(p))
            np.testing.assert_allclose(v * DT / res, np.round(v * DT / res), atol=1e-6)
        chatter[tf] = np.mean(np.abs(np.diff(np.asarray(out.tau)[100:], axis=0)))
    assert chatter[0.001] < 0.6 * chatter[0.0]


def test_substeps_converge_to_rk4():
    """Euler with substeps approaches the RK4 solution (first order)."""
    p = R.default_robot()
    q0 = _home(p)
    cmd = np.tile([0.3, -0.2], (N, 1))
    ref = np.asarray(_rollout(p, q0, cmd, "rk4", substeps=10)[0].q)
    errs = [np.abs(np.asarray(_rollout(p, q0, cmd, "euler", substeps=s)[0].q) - ref).max() for s in (1, 4)]
    assert errs[1] < errs[0] / 2.5


# --------------------------------------------------------------------------- #
# Transforms and dtypes
# --------------------------------------------------------------------------- #


def test_vmap_jit_and_batched_params():
    p = R.default_robot()
    qs = jnp.asarray(RNG.uniform(-1, 1, (4, 2)))
    qd_cmd = jnp.asarray(RNG.uniform(-0.2, 0.2, (4, 2)))
    step = lambda p, s, u: R.joint_step(p, s, u, DT)  # noqa: E731
    step_j = jax.jit(step)
    s_b = jax.vmap(lambda q: R.init_joint_state(p, q))(qs)
    sb, ob = jax.jit(jax.vmap(step, (None, 0, 0)))(p, s_b, qd_cmd)
    for i in range(4):
        si, oi = step_j(p, R.init_joint_state(p, qs[i]), qd_cmd[i])
        for a, b in zip(jax.tree_util.tree_leaves((sb, ob)), jax.tree_util.tree_leaves((si, oi))):
            np.testing.assert_allclose(np.asarray(a)[i], np.asarray(b), rtol=1e-12, atol=1e-12)
    # a batch of gain sets (what tuning vmaps over)
    kps = jnp.stack([p.Kp, 2 * p.Kp])
    pb = jax.vmap(lambda k: p.replace(Kp=k))(kps)
    s0 = R.init_joint_state(p, qs[0])
    _, ob = jax.jit(jax.vmap(step, (0, None, None)))(pb, s0, qd_cmd[0])
    for i in range(2):
        np.testing.assert_allclose(np.asarray(ob.tau)[i], np.asarray(step_j(p.replace(Kp=kps[i]), s0, qd_cmd[0])[1].tau),
                                   rtol=1e-13)
    assert not np.allclose(np.asarray(ob.tau)[0], np.asarray(ob.tau)[1])
    # batched direct calls are valid under strict rank promotion
    with jax.numpy_rank_promotion("raise"):  # checked at trace time: eval_shape suffices
        jax.eval_shape(lambda: (R.friction(p, qs), R.quantize(p, qs), R.joint_pi(p, qd_cmd, qs, qs, DT),
                                R.mass_matrix(p, qs), R.forward_dynamics(p, qs, qs, qs), R.jacobian(p, qs),
                                R.joint_step(p, s_b, qd_cmd, DT, method="rk4", substeps=2)))


def test_float32_matches_float64():
    p64 = R.default_robot()
    p32 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), p64)
    q0 = np.asarray(_home(p64))
    n = N
    t = np.arange(n) * DT
    cmd = np.stack([0.1 * np.sin(2 * np.pi * t), 0.1 * np.cos(2 * np.pi * t)], -1)
    for quant in (False, True):
        outs = {}
        for dt_, p in ((jnp.float32, p32), (jnp.float64, p64)):
            fin, st, out = _rollout(p, jnp.asarray(q0, dt_), jnp.asarray(cmd, dt_), quant=quant)
            assert all(x.dtype == dt_ for x in jax.tree_util.tree_leaves((fin, st, out)))
            outs[dt_] = (np.asarray(st.q, np.float64), np.asarray(st.qd, np.float64), np.asarray(out.tau, np.float64))
        q32, qd32, tau32 = outs[jnp.float32]
        q64, qd64, tau64 = outs[jnp.float64]
        tol = 2e-6 if not quant else 5e-5  # quantised: a count may flip at a rounding boundary
        assert np.abs(q32 - q64).max() < tol, np.abs(q32 - q64).max()
        if not quant:
            assert np.abs(qd32 - qd64).max() < 1e-3 * 0.1
            assert np.abs(tau32 - tau64).max() < 2e-2
    # component functions preserve float32
    q = jnp.asarray(q0, jnp.float32)
    for f in (R.forward_kinematics(p32, q), R.jacobian(p32, q), R.mass_matrix(p32, q),
              R.forward_dynamics(p32, q, q, q), R.inverse_kinematics(p32, jnp.asarray(HOME_X, jnp.float32)),
              R.quantize(p32, q)):
        assert f.dtype == jnp.float32


# --------------------------------------------------------------------------- #
# Bad inputs
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(m=[2.0, -1.0]), r"^robot\.m must be > 0 kg; got \[2\.0, -1\.0\]\.$"),
        (dict(l=[0.3, 0.0]), r"robot\.l must be > 0 m"),
        (dict(G=-50.0), r"robot\.G must be > 0"),
        (dict(Jm=[0.0, 1e-5]), r"robot\.Jm must be > 0 kg·m²"),
        (dict(I=[-1.0, 0.01]), r"robot\.I must be > 0"),
        (dict(B=[-1e-4, 0.0]), r"robot\.B must be >= 0 N·m·s/rad"),
        (dict(Tc=[0.01, -0.01]), r"robot\.Tc must be >= 0 N·m"),
        (dict(tau_max=0.0), r"robot\.tau_max must be > 0"),
        (dict(Kp=[1.0, 0.0]), r"robot\.Kp must be > 0"),
        (dict(Ki=[-1.0, 1.0]), r"robot\.Ki must be >= 0"),
        (dict(Tt=0.0), r"robot\.Tt must be > 0"),
        (dict(coulomb_eps=0.0), r"robot\.coulomb_eps must be > 0"),
        (dict(vel_filter_tau=-1e-3), r"robot\.vel_filter_tau must be >= 0"),
        (dict(m=[2.0, float("nan")]), r"robot\.m must be finite"),
        (dict(l=[0.3, 0.2, 0.1]), r"robot\.l must have shape \(2,\)"),
        (dict(lc=[0.31, 0.1]), r"robot\.lc must be in \(0, l\]"),
        (dict(lc=[0.0, 0.1]), r"robot\.lc must be > 0"),
        (dict(encoder_ppr=0), r"robot\.encoder_ppr must be >= 1"),
        (dict(crossover_hz=-1.0), r"robot\.crossover_hz must be > 0"),
        (dict(mass=[1.0, 1.0]), r"unknown field"),
    ],
)
def test_bad_inputs(kw, match):
    with pytest.raises(ValueError, match=match):
        R.make_robot(**kw)


def test_bad_inputs_misc():
    p = R.default_robot()
    with pytest.raises(TypeError, match="encoder_ppr"):
        R.make_robot(encoder_ppr=1.5)
    with pytest.raises(TypeError, match="robot.m must be numeric"):
        R.make_robot(m="heavy")
    with pytest.raises(ValueError, match="method"):
        R.dynamics_step(p, jnp.zeros(2), jnp.zeros(2), jnp.zeros(2), DT, "rk45")
    s = R.init_joint_state(p, jnp.zeros(2))
    with pytest.raises(ValueError, match="substeps"):
        R.joint_step(p, s, jnp.zeros(2), DT, substeps=0)
    with pytest.raises(ValueError, match="method"):
        R.joint_step(p, s, jnp.zeros(2), DT, method="heun")


def test_defaults_documented():
    """default_robot is SPEC §3 plus the documented choices (docs/robot.md)."""
    p = R.default_robot()
    _close(p.l, [0.30, 0.25], rtol=0)
    _close(p.m, [2.0, 1.2], rtol=0)
    _close(p.lc, [0.15, 0.125], rtol=1e-15)
    _close(p.I, [2.0 * 0.09 / 12, 1.2 * 0.0625 / 12], rtol=1e-15)
    _close(p.Jm, [2.77e-5, 1.77e-5], rtol=0)
    _close(p.G, [50, 50], rtol=0)
    _close(p.tau_max, [63.5, 32.0], rtol=1e-15)
    assert p.encoder_ppr == 10000
    # design rule: Kp = J ω_c, Ki = Kp ω_c / 4, J = M_ii at q2 = π/2, ω_c = 2π·30 Hz
    J = np.diag(np.asarray(R.mass_matrix(p, jnp.array([0.0, np.pi / 2]))))
    wc = 2 * np.pi * 30
    _close(p.Kp, J * wc, rtol=1e-12)
    _close(p.Ki, J * wc**2 / 4, rtol=1e-12)
