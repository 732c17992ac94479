"""Depth observer (paper eq. 12–16) against an analytic ground truth.

The truth: the tip runs around an ellipse in the plane z = 0 (centre
(0.35, 0) m, semi-axes 0.11 × 0.09 m, 0.36 rad/s ≈ 0.036 m/s ≈ 60 px/s in
the image) under the default camera (tilted 15°, 1 m away). p(t), ṗ(t) are
closed forms; y(t), Z(t) come from the pinhole model, V_c(t) = −R_cw ṗ(t).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ibvs_jax import camera as cm
from ibvs_jax import observer as ob

DT = 0.02  # visual period, s
CAM = cm.default_camera()
CENTRE = np.array([0.35, 0.0])
RX, RY, OMEGA = 0.11, 0.09, 0.36  # m, m, rad/s


def tip(t):
    th = OMEGA * t
    return jnp.stack([CENTRE[0] + RX * jnp.cos(th), CENTRE[1] + RY * jnp.sin(th)], axis=-1)


def tip_dot(t):
    th = OMEGA * t
    return jnp.stack([-RX * OMEGA * jnp.sin(th), RY * OMEGA * jnp.cos(th)], axis=-1)


def truth(cam, t):
    """(y (…,2) centred px, Z (…) m, V_c (…,3) m/s) at times t."""
    p = tip(t)
    f_bar = cm.project(cam, p) - jnp.stack([cam.u0, cam.v0])
    return f_bar, cm.depth(cam, p), cm.camera_velocity(cam, tip_dot(t))


def true_state(cam, t):
    y, z, _ = truth(cam, t)
    return jnp.concatenate([y, (1.0 / z)[..., None]], axis=-1)


@functools.partial(jax.jit, static_argnames=("n", "substeps", "method"))
def run(g, x0, n, substeps=1, method="euler", dt=DT):
    """Observer at 50 Hz on the noise-free truth; returns (t [n+1], x̂ [n+1,3], Z [n+1])."""
    ts = jnp.arange(n + 1) * dt
    y, z, v = truth(CAM, ts)

    def body(x, inp):
        x = ob.observer_step(g, x, inp[0], inp[1], CAM.mu, dt, substeps, method)
        return x, x

    _, xs = jax.lax.scan(body, x0, (y[:-1], v[:-1]))
    return ts, jnp.concatenate([x0[None], xs]), z


def start(z_scale):
    y0, z0, _ = truth(CAM, jnp.asarray(0.0))
    return ob.observer_init(y0, z_scale * z0)


def convergence_time(ts, z_hat, z, tol=0.01):
    """First time after which |Ẑ/Z − 1| stays ≤ tol (inf if it never does)."""
    rel = np.abs(np.asarray(z_hat) / np.asarray(z) - 1.0)
    bad = np.nonzero(rel > tol)[0]
    if bad.size == 0:
        return 0.0
    return np.inf if bad[-1] == rel.size - 1 else float(ts[bad[-1] + 1])


# --------------------------------------------------------------------------- the model


def test_scenario_matches_spec_scales():
    # Guards the test's own setup: ~60 px/s, ~1040 px per lap, depth varies with the tilt.
    ts = jnp.linspace(0.0, 2 * np.pi / OMEGA, 2001)
    y, z, v = truth(CAM, ts)
    lap_px = float(jnp.sum(jnp.linalg.norm(jnp.diff(y, axis=0), axis=-1)))
    assert 950 < lap_px < 1100
    assert 0.03 < float(jnp.max(z) - jnp.min(z)) < 0.06
    assert float(jnp.max(jnp.abs(v[:, 2]))) > 5e-3  # Vz ≠ 0: the y·Vz terms are exercised


@pytest.mark.parametrize("tilt", [0.0, 15.0, -30.0])
def test_true_state_is_exact_solution_with_zero_error(tilt):
    # Along the truth, e = 0 and the observer vector field must equal d/dt of the
    # true state (eq. 12) exactly: checks signs of α (eq. 14) against the projection.
    cam = cm.default_camera(tilt_deg=tilt)
    g = ob.make_observer_gains(k1=7.0, k2=13.0, k3=0.02)
    t = jnp.linspace(0.0, 17.0, 9)
    x, x_dot = jax.jvp(lambda s: true_state(cam, s), (t,), (jnp.ones_like(t),))
    y, _, v = truth(cam, t)
    rhs = ob.observer_rhs(g, x, y, v, cam.mu)
    scale = np.max(np.abs(np.asarray(x_dot)), axis=0)
    np.testing.assert_allclose(rhs, x_dot, rtol=1e-12, atol=1e-12 * scale.max())
    assert np.all(scale[:2] > 0) and (tilt == 0.0) == (scale[2] == 0.0)


def test_rhs_error_terms():
    # β of eq. 15: with V_c = 0 only the output-injection terms remain on x̂1,2.
    g = ob.make_observer_gains(k1=3.0, k2=5.0, k3=1e-2)
    x = jnp.array([10.0, -20.0, 0.8])
    y = jnp.array([12.0, -19.0])
    np.testing.assert_allclose(ob.observer_rhs(g, x, y, jnp.zeros(3), CAM.mu), [6.0, 5.0, 0.0])
    # x̂̇3 = x̂3² Vz + k3 (a · e), a = (−μVx + y1Vz, −μVy + y2Vz), hand-computed.
    v = jnp.array([0.01, -0.02, 0.005])
    mu = 1000.0
    a = np.array([-mu * 0.01 + 12.0 * 0.005, -mu * -0.02 + -19.0 * 0.005])
    e = np.array([2.0, 1.0])
    expect = [a[0] * 0.8 + 3.0 * 2.0, a[1] * 0.8 + 5.0 * 1.0, 0.64 * 0.005 + 1e-2 * a @ e]
    np.testing.assert_allclose(ob.observer_rhs(g, x, y, v, mu), expect, rtol=1e-14)
    np.testing.assert_allclose(ob.excitation(y, v, mu), a @ a, rtol=1e-14)


@pytest.mark.parametrize("method", ["euler", "rk4"])
def test_step_matches_hand_integration(method):
    g = ob.make_observer_gains(k1=4.0, k2=6.0, k3=3e-3)
    x = jnp.array([50.0, -30.0, 1.2])
    y, v = jnp.array([52.0, -29.0]), jnp.array([0.02, 0.01, 0.003])
    f = lambda s: np.asarray(ob.observer_rhs(g, jnp.asarray(s), y, v, CAM.mu))
    h = DT / 3
    s = np.asarray(x)
    for _ in range(3):
        if method == "euler":
            s = s + h * f(s)
        else:
            k1 = f(s)
            k2 = f(s + h / 2 * k1)
            k3 = f(s + h / 2 * k2)
            k4 = f(s + h * k3)
            s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(ob.observer_step(g, x, y, v, CAM.mu, DT, 3, method), s, rtol=1e-13)


def test_zero_error_invariance_discrete():
    # Started on the truth and fed the true feature, the 50 Hz Euler observer stays
    # on the truth to integration accuracy: O(dt) (halving dt halves the error).
    g = ob.make_observer_gains()
    errs = []
    for dt in (DT, DT / 2):
        n = int(round(10.0 / dt))
        ts, xs, z = run(g, true_state(CAM, jnp.asarray(0.0)), n, dt=dt)
        x_true = true_state(CAM, ts)
        rel = np.max(np.abs(ob.depth_estimate(xs) / z - 1.0))
        feat = np.max(np.abs(xs[:, :2] - x_true[:, :2]))
        errs.append((rel, feat))
    (rel1, feat1), (rel2, feat2) = errs
    assert rel1 < 2e-3 and feat1 < 0.05  # 0.08 % and 0.024 px measured
    assert 1.7 < rel1 / rel2 < 2.3 and 1.7 < feat1 / feat2 < 2.3


def test_held_measurement_rk4_is_biased():
    # Documents why Euler is the default: RK4 with y held over the step lags the
    # moving feature (0.7 px vs 0.024 px) and kicks Ẑ by ~1 % (measured 1.15 %
    # vs 0.10 % for Euler) even when started on the truth.
    g = ob.make_observer_gains()
    x0 = true_state(CAM, jnp.asarray(0.0))
    _, xe, z = run(g, x0, 1000)
    _, xr, _ = run(g, x0, 1000, method="rk4")
    rel_e = np.max(np.abs(ob.depth_estimate(xe) / z - 1.0))
    rel_r = np.max(np.abs(ob.depth_estimate(xr) / z - 1.0))
    assert rel_r > 5 * rel_e
    x_true = true_state(CAM, jnp.arange(1001) * DT)
    assert np.max(np.abs(xr[:, :2] - x_true[:, :2])) > 10 * np.max(np.abs(xe[:, :2] - x_true[:, :2]))


# --------------------------------------------------------------------------- convergence


@pytest.mark.parametrize("z_scale, t_max", [(0.7, 5.0), (0.85, 5.0), (1.3, 5.0)])
def test_converges_within_1_percent_default_gains(z_scale, t_max):
    g = ob.make_observer_gains()
    ts, xs, z = run(g, start(z_scale), 1500)  # 30 s
    z_hat = ob.depth_estimate(xs)
    tc = convergence_time(ts, z_hat, z)
    print(f"z0 = {z_scale} Z: within 1 % after {tc:.2f} s")
    assert tc < t_max  # measured 3.44 / 2.82 / 2.92 s with k3 = 3e-3 (issue asks ≤ 5 s)
    # and it stays there, well inside 1 %, for the rest of the run (1.7 laps)
    assert np.max(np.abs(z_hat[ts >= 5.0] / z[ts >= 5.0] - 1.0)) < 2e-3
    np.testing.assert_allclose(xs[-1, :2], truth(CAM, ts[-1])[0], atol=0.05)


def test_convergence_is_slower_for_small_k3():
    # Linearised rate ≈ k3‖a‖²/k1 when overdamped: 10× smaller k3 → much slower.
    ts, xs_fast, z = run(ob.make_observer_gains(k3=5e-3), start(0.7), 1500)
    _, xs_slow, _ = run(ob.make_observer_gains(k3=5e-4), start(0.7), 1500)
    t_fast = convergence_time(ts, ob.depth_estimate(xs_fast), z)
    t_slow = convergence_time(ts, ob.depth_estimate(xs_slow), z)
    assert t_slow > 5 * t_fast


K1_SWEEP = np.array([1.0, 10.0, 50.0])
K3_SWEEP = np.array([2e-4, 2e-3, 1e-2])


def test_gain_sweep_bounded_and_no_nan():
    # The documented safe range: k1 ∈ [1, 50], k3 ∈ [2e-4, 1e-2] (and k3‖a‖² < k1/dt).
    k1, k3 = (a.ravel() for a in np.meshgrid(K1_SWEEP, K3_SWEEP))
    gains = ob.ObserverGains(k1=jnp.asarray(k1), k2=jnp.asarray(k1), k3=jnp.asarray(k3))
    for z_scale in (0.7, 1.3):
        _, xs, z = jax.vmap(lambda g: run(g, start(z_scale), 1500))(gains)
        rel = np.abs(np.asarray(ob.depth_estimate(xs)) / np.asarray(z) - 1.0)
        assert np.all(np.isfinite(xs))
        # bounded: the lightly damped corner (k1 = 1, k3 = 1e-2, ζ ≈ 0.08) overshoots to 58 %
        assert np.max(rel) < 0.65
        assert np.all(rel[:, -1] < rel[:, 0])  # and better at the end than at the start
        # the fast corner converges, the slow corner (k1 = 50, k3 = 2e-4) has not yet
        assert np.all(rel[(k3 >= 2e-3) & (k1 <= 10), -1] < 0.01)


def test_beyond_euler_stability_clamps_without_nan():
    # k3‖a‖² > k1/dt (here k1 = 1, k3 = 0.05: ≈ 180 > 50) makes explicit Euler
    # unstable; the inverse-depth clamp keeps everything finite.
    _, xs, _ = run(ob.make_observer_gains(k1=1.0, k2=1.0, k3=0.05), start(0.7), 1500)
    assert np.all(np.isfinite(xs))
    x3 = np.asarray(xs[:, 2])
    assert x3.min() >= ob.INV_DEPTH_MIN and x3.max() <= ob.INV_DEPTH_MAX
    assert np.abs(np.asarray(ob.depth_estimate(xs[-200:])) - 1.0).max() > 0.5  # it did go unstable


def test_tip_at_rest_no_drift():
    # V_c = 0: depth is unobservable; x̂3 must not move, x̂1,2 converge to y, even with noisy y.
    g = ob.make_observer_gains(k1=50.0, k2=50.0, k3=1e-2)
    y_true = jnp.array([40.0, -25.0])
    noise = 0.5 * jax.random.normal(jax.random.key(3), (1500, 2))
    x0 = ob.observer_init(y_true + 5.0, 0.7)

    def body(x, n):
        x = ob.observer_step(g, x, y_true + n, jnp.zeros(3), CAM.mu, DT)
        return x, x

    _, xs = jax.lax.scan(body, x0, noise)
    assert np.all(np.isfinite(xs))
    np.testing.assert_allclose(ob.depth_estimate(xs), 0.7, rtol=1e-12)
    assert np.max(np.abs(xs[-100:, :2] - y_true)) < 2.0


def test_nearly_at_rest_bounded():
    # Encoder-differencing jitter (zero-mean, 1e-4 m/s) and 0.5 px noise for 30 s:
    # weakly excited, the estimate wanders but stays bounded and finite.
    g = ob.make_observer_gains()
    k1, k2 = jax.random.split(jax.random.key(7))
    vel = 1e-4 * jax.random.normal(k1, (1500, 3))
    noise = 0.5 * jax.random.normal(k2, (1500, 2))
    y_true = jnp.array([40.0, -25.0])

    def body(x, inp):
        x = ob.observer_step(g, x, y_true + inp[1], inp[0], CAM.mu, DT)
        return x, x

    _, xs = jax.lax.scan(body, ob.observer_init(y_true, 0.85), (vel, noise))
    z_hat = np.asarray(ob.depth_estimate(xs))
    assert np.all(np.isfinite(xs))
    assert 0.5 < z_hat.min() and z_hat.max() < 1.5


# --------------------------------------------------------------------------- JAX behaviour


def test_gradient_wrt_gains_matches_finite_differences():
    def final_depth_error(log_k1, log_k3):
        g = ob.ObserverGains(k1=jnp.exp(log_k1), k2=jnp.asarray(10.0), k3=jnp.exp(log_k3))
        _, xs, z = run(g, start(0.7), 100)  # 2 s: not yet converged, gradient is informative
        return ob.depth_estimate(xs[-1]) / z[-1] - 1.0

    p = (jnp.log(10.0), jnp.log(5e-3))
    grad = jax.grad(final_depth_error, argnums=(0, 1))(*p)
    h = 1e-5
    for i in range(2):
        dp = [jnp.asarray(0.0), jnp.asarray(0.0)]
        dp[i] = jnp.asarray(h)
        fd = (final_depth_error(p[0] + dp[0], p[1] + dp[1]) - final_depth_error(p[0] - dp[0], p[1] - dp[1])) / (2 * h)
        assert abs(float(fd)) > 1e-4
        np.testing.assert_allclose(grad[i], fd, rtol=1e-6)


def test_jit_vmap_and_dtypes():
    g = ob.make_observer_gains()
    y, _, v = truth(CAM, jnp.linspace(0.0, 5.0, 4))
    x = ob.observer_init(y + 1.0, jnp.array([0.7, 0.8, 0.9, 1.1]))
    step = lambda x, y, v: ob.observer_step(g, x, y, v, CAM.mu, DT, 2)
    batched = jax.jit(jax.vmap(step))(x, y, v)
    looped = jnp.stack([step(x[i], y[i], v[i]) for i in range(4)])
    np.testing.assert_allclose(batched, looped, rtol=1e-14)
    np.testing.assert_allclose(ob.observer_step(g, x, y, v, CAM.mu, DT, 2), looped, rtol=1e-14)  # broadcasting
    # float32 in → float32 out (gains and μ follow the state's dtype)
    x32 = ob.observer_step(g, x.astype(jnp.float32), y.astype(jnp.float32), v.astype(jnp.float32), CAM.mu, DT)
    assert x32.dtype == jnp.float32
    np.testing.assert_allclose(x32, ob.observer_step(g, x, y, v, CAM.mu, DT), rtol=1e-5)
    assert ob.observer_init(y.astype(jnp.float32), jnp.float32(0.9)).dtype == jnp.float32


def test_float32_convergence():
    g = ob.make_observer_gains()
    ts = jnp.arange(501) * DT
    y, z, v = (a.astype(jnp.float32) for a in truth(CAM, ts))
    body = lambda x, inp: (ob.observer_step(g, x, inp[0], inp[1], CAM.mu, DT), None)
    x, _ = jax.lax.scan(body, start(0.7).astype(jnp.float32), (y[:-1], v[:-1]))  # carry dtype must not change
    assert x.dtype == jnp.float32
    assert abs(float(ob.depth_estimate(x) / z[-1]) - 1.0) < 2e-3


def test_inverse_depth_floor_and_safe_gradients():
    # A step that would drive x̂3 negative is clamped to the floor, with finite gradients.
    g = ob.make_observer_gains(k3=1.0)
    x = jnp.array([0.0, 0.0, 0.01])
    y, v = jnp.array([30.0, 0.0]), jnp.array([0.05, 0.0, 0.0])  # a1 = −μVx < 0, e1 > 0 → x̂̇3 ≪ 0
    x_new = ob.observer_step(g, x, y, v, CAM.mu, DT)
    assert float(x_new[2]) == ob.INV_DEPTH_MIN
    assert float(ob.depth_estimate(x_new)) == pytest.approx(1.0 / ob.INV_DEPTH_MIN)
    gr = jax.grad(lambda k3: ob.depth_estimate(ob.observer_step(g.replace(k3=k3), x, y, v, CAM.mu, DT)))(1.0)
    assert np.isfinite(gr) and gr == 0.0
    # depth_estimate itself: gradient finite at and below zero inverse depth
    for x3 in (0.0, -1.0, 1e-6):
        d = jax.grad(lambda s: ob.depth_estimate(jnp.array([0.0, 0.0, s])))(x3)
        assert np.isfinite(d)
    assert float(jax.grad(lambda s: ob.depth_estimate(jnp.array([0.0, 0.0, s])))(2.0)) == pytest.approx(-0.25)


# --------------------------------------------------------------------------- validation


def test_defaults():
    g = ob.make_observer_gains()
    assert (float(g.k1), float(g.k2), float(g.k3)) == (ob.DEFAULT_K1, ob.DEFAULT_K2, ob.DEFAULT_K3)
    x0 = ob.observer_init(jnp.array([1.0, 2.0]), 0.5)
    np.testing.assert_allclose(x0, [1.0, 2.0, 2.0])


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(k1=0.0), "observer.k1"),
        (dict(k1=-1.0), "observer.k1"),
        (dict(k2=-10.0), "observer.k2"),
        (dict(k3=0.0), "observer.k3"),
        (dict(k3=float("nan")), "observer.k3"),
        (dict(k1=float("inf")), "observer.k1"),
        (dict(k2=[1.0, 2.0]), "observer.k2"),
    ],
)
def test_bad_gains_raise(kwargs, field):
    with pytest.raises(ValueError, match=field):
        ob.make_observer_gains(**kwargs)


def test_bad_step_options_raise():
    g = ob.make_observer_gains()
    x, y, v = jnp.array([0.0, 0.0, 1.0]), jnp.zeros(2), jnp.zeros(3)
    with pytest.raises(ValueError, match="method"):
        ob.observer_step(g, x, y, v, CAM.mu, DT, method="heun")
    with pytest.raises(ValueError, match="substeps"):
        ob.observer_step(g, x, y, v, CAM.mu, DT, substeps=0)
