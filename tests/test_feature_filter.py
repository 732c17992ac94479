"""The feature filter on the controller's image error (sim.filtered_error, issue 15).

References: the continuous first-order step response 1 − exp(−ω t) (closed form), the
white-noise variance ratio α/(2 − α) (closed form, checked by brute force), a numpy
recursion of the filter over a rollout's raw error and the SMC law (eq. 27) evaluated on it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ibvs_jax as ij
from ibvs_jax import schedules as S
from ibvs_jax import sim, tuning
from conftest import under_switch


def test_step_response_is_the_continuous_first_order_lag():
    bw, Tv = 7.5, 0.02
    a = sim.filter_alpha(jnp.asarray(bw), Tv)
    e_hat, out = jnp.zeros(2), []
    for _ in range(40):
        e_hat = sim.filtered_error(e_hat, jnp.array([1.0, -2.0]), a)
        out.append(np.asarray(e_hat))
    t = Tv * np.arange(1, 41)
    ref = 1.0 - np.exp(-bw * t)
    np.testing.assert_allclose(np.array(out), np.stack([ref, -2.0 * ref], -1), rtol=1e-12, atol=1e-14)


def test_white_noise_variance_ratio():
    a = float(sim.filter_alpha(jnp.asarray(10.0), 0.02))
    x = np.random.default_rng(0).standard_normal(200_000)
    y = np.asarray(jax.lax.scan(lambda h, e: (sim.filtered_error(h, e, a),) * 2, jnp.zeros(()), jnp.asarray(x))[1])
    ratio = np.var(y[1000:]) / np.var(x[1000:])
    assert abs(ratio - a / (2.0 - a)) < 0.02 * a / (2.0 - a)


def _model_image(sc, q):
    """The encoder reading through the model arm's planar FK and the model camera's pinhole (numpy)."""
    l1, l2 = np.asarray(sim.model_robot(sc).l)
    p = np.stack([l1 * np.cos(q[:, 0]) + l2 * np.cos(q[:, 0] + q[:, 1]),
                  l1 * np.sin(q[:, 0]) + l2 * np.sin(q[:, 0] + q[:, 1]), np.zeros(len(q))], -1)
    cam = sim.model_camera(sc)
    pc = (p - np.asarray(cam.t_wc)) @ np.asarray(cam.R_wc)  # world → camera: R_wcᵀ (p − t)
    mu = float(cam.mu)
    return np.stack([mu * pc[:, 0] / pc[:, 2] + float(cam.u0), mu * pc[:, 1] / pc[:, 2] + float(cam.v0)], -1)


@pytest.mark.parametrize("kind, delay", [("lowpass", 1), ("predictive", 1), ("predictive", 2)])
def test_the_loop_feeds_the_smc_law_the_filtered_error(kind, delay):
    """v_c of a float64 rollout equals eq. 27 on a numpy recursion of the filter over the
    rollout's raw error e (the integral keeps the raw error); the predictive filter's
    increment: the encoder reading through the *model* arm and camera (a calibration error
    on both, numpy), over the delayed measurement's interval."""
    sc = ij.make_scenario(feed_rate=150.0, laps=1, n_steps=80, quantize_encoders=False, feature_filter_bw=9.0,
                          feature_filter=kind, noise=ij.make_noise(sigma_px=0.5, delay_steps=delay),
                          calib=sim.make_calibration(mu_scale=1.03, cam_rot=(0.01, 0.0, -0.02), l_scale=(1.01, 0.99)))
    roll = jax.jit(sim._simulate)(sc, jax.random.key(2))
    e = np.asarray(roll.e)
    a = 1.0 - np.exp(-9.0 * sc.Tv)
    e_hat = np.empty_like(e)
    p = _model_image(sc, np.asarray(roll.q))  # q at each step's start (no quantisation: the encoder reading)
    p_past = lambda i: p[max(i, 0)]  # noqa: E731  (the arm is at rest before the start)
    f_ref = np.asarray(roll.f_ref)
    h = np.asarray(roll.f[0] - roll.f_ref[0])  # the filter starts at the noise-free first error
    for i in range(e.shape[0]):
        if kind == "predictive":
            dref = f_ref[i] - f_ref[i - 1] if i > 0 else 0.0
            h = h + (p_past(i - delay) - p_past(i - delay - 1)) - dref
        h = h + a * (e[i] - h)
        e_hat[i] = h
    e_int = np.cumsum(e, axis=0) * sc.Tv
    k, Ks, Kb = float(sc.smc.k), np.asarray(sc.smc.Ks), np.asarray(sc.smc.Kb)
    v_ref = np.asarray(roll.f_star_dot) - k * e_hat - Ks * np.tanh(Kb * (e_hat + k * e_int))
    np.testing.assert_allclose(np.asarray(roll.v_c), v_ref, rtol=1e-9, atol=1e-9)
    # and it is not the unfiltered law
    v_raw = np.asarray(roll.f_star_dot) - k * e - Ks * np.tanh(Kb * (e + k * e_int))
    assert np.max(np.abs(v_raw - v_ref)) > 1e-2


@pytest.mark.parametrize("bw", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_bandwidth_names_the_field(bw):
    with pytest.raises(ValueError, match="feature_filter_bw"):
        ij.make_scenario(feature_filter_bw=bw)
    with pytest.raises(ValueError, match="feature_filter_bw"):
        S.with_feature_filter(ij.default_scenario(), bw)


def test_tuner_names_the_filter_only_when_it_is_on():
    sc = ij.default_scenario()
    assert "feature_filter_bw" not in tuning.default_gains(sc)
    with pytest.raises(ValueError, match="feature_filter_bw"):
        ij.tune(sc, gains=("smc.k", "feature_filter_bw"), steps=1)
    scf = S.with_feature_filter(S.apply(sc, kind="gains"), 20.0)
    names = tuning.default_gains(scf)
    assert "feature_filter_bw" in names and "schedule.filter" in names


def test_the_calibrating_filter_is_its_kalman_recursion_and_learns_the_calibration():
    """float64: v_c equals eq. 27 on a numpy run of the calibration estimate (random-walk Kalman
    filter of the camera-vs-encoder residual, sim.calibrating_update) over the rollout's signals;
    and that estimate removes most of the calibration error from the encoders' image position."""
    calib = sim.make_calibration(mu_scale=1.03, cam_rot=(0.01, 0.0, -0.02), l_scale=(1.01, 0.99))
    bw, delay = 2.0, 2
    sc = ij.make_scenario(feed_rate=150.0, laps=1, n_steps=300, quantize_encoders=False, feature_filter_bw=bw,
                          feature_filter="calibrating", noise=ij.make_noise(sigma_px=0.5, delay_steps=delay),
                          calib=calib)
    roll = jax.jit(sim._simulate)(sc, jax.random.key(2))
    f_enc = _model_image(sc, np.asarray(roll.q))
    f_meas, f_star, f_true = np.asarray(roll.f_meas), np.asarray(roll.f_star), np.asarray(roll.f)
    c0 = np.asarray(roll.f_ref[0])
    reg = lambda f: np.concatenate([(f - c0) / sim.CAL_REGRESSOR_PX, [1.0]])  # noqa: E731
    q = (1.0 - np.exp(-bw * sc.Tv)) ** 2
    theta, P = np.zeros((2, 3)), sim.CAL_P0 * np.eye(3)
    e_ctrl, f_hat = np.empty_like(f_meas), np.empty_like(f_meas)
    for i in range(f_meas.shape[0]):
        x = reg(f_enc[max(i - delay, 0)])  # the frame's instant (the arm rests before the start)
        Pm = P + q * np.eye(3)
        g = Pm @ x / (1.0 + x @ Pm @ x)
        theta = theta + np.outer(f_meas[i] - f_enc[max(i - delay, 0)] - theta @ x, g)
        P = Pm - np.outer(g, Pm @ x)
        f_hat[i] = f_enc[i] + theta @ reg(f_enc[i])
        e_ctrl[i] = f_hat[i] - f_star[i]
    e_int = np.cumsum(np.asarray(roll.e), axis=0) * sc.Tv
    k, Ks, Kb = float(sc.smc.k), np.asarray(sc.smc.Ks), np.asarray(sc.smc.Kb)
    v_ref = np.asarray(roll.f_star_dot) - k * e_ctrl - Ks * np.tanh(Kb * (e_ctrl + k * e_int))
    np.testing.assert_allclose(np.asarray(roll.v_c), v_ref, rtol=1e-8, atol=1e-8)
    err_enc = np.linalg.norm(f_enc - f_true, axis=-1)[-100:].mean()
    err_hat = np.linalg.norm(f_hat - f_true, axis=-1)[-100:].mean()
    assert err_enc > 1.0 and err_hat < 0.1 * err_enc, (err_enc, err_hat)  # measured: 5.9 → 0.20 px


def test_gradient_wrt_the_calibrating_bandwidth_matches_central_differences():
    sc = ij.make_scenario(feed_rate=150.0, laps=1, n_steps=60, quantize_encoders=False, feature_filter_bw=3.0,
                          feature_filter="calibrating", calib=sim.make_calibration(mu_scale=1.03))
    key = jax.random.key(1)

    def f(log_bw):
        roll = sim._simulate(tuning.set_path(sc, "feature_filter_bw", jnp.exp(log_bw)), key)
        return jnp.mean(jnp.sum((roll.f - roll.f_star) ** 2, -1))

    vg = jax.jit(jax.value_and_grad(f))
    x0 = jnp.log(3.0)
    g = float(vg(x0)[1])
    h = 1e-5
    fd = (float(vg(x0 + h)[0]) - float(vg(x0 - h)[0])) / (2 * h)
    assert abs(g) > 1e-6
    np.testing.assert_allclose(g, fd, rtol=1e-5)


def test_a_scheduled_bandwidth_reaches_the_filter():
    """``schedule.filter`` weights: the lean and readable steps agree (float64, 1e-10), and v_c is
    eq. 27 on a numpy low-pass whose α_k comes from the schedule's multipliers at the command."""
    base = ij.make_scenario(feed_rate=150.0, laps=1, n_steps=80, quantize_encoders=False, feature_filter_bw=9.0,
                            feature_filter="lowpass")
    sc = S.apply(base, kind="gains", weights={"filter": np.linspace(-1.0, 1.0, 6)}, n_steps=80)
    key = jax.random.key(2)
    roll, ref = jax.jit(under_switch(sim, "LEAN_STEP", sim._simulate))(sc, key)  # both steps, one program
    np.testing.assert_allclose(np.asarray(roll.v_c), np.asarray(ref.v_c), rtol=1e-10, atol=1e-12)
    t = np.arange(sc.n_steps) * sc.Tv
    mult = np.asarray(S.gain_multipliers(sc, sim.profile(sc).distance(jnp.asarray(t)))["filter"])
    assert mult.max() / mult.min() > 1.5  # the schedule does vary along this stretch
    a = 1.0 - np.exp(-9.0 * mult * sc.Tv)
    e = np.asarray(roll.e)
    h, e_hat = np.asarray(roll.f[0] - roll.f_ref[0]), np.empty_like(e)
    for i in range(e.shape[0]):
        h = h + a[i] * (e[i] - h)
        e_hat[i] = h
    e_int = np.cumsum(e, axis=0) * sc.Tv
    k, Ks, Kb = float(sc.smc.k), np.asarray(sc.smc.Ks), np.asarray(sc.smc.Kb)
    v_ref = np.asarray(roll.f_star_dot) - k * e_hat - Ks * np.tanh(Kb * (e_hat + k * e_int))
    np.testing.assert_allclose(np.asarray(roll.v_c), v_ref, rtol=1e-9, atol=1e-9)


def test_a_kind_without_a_bandwidth_and_an_unknown_kind_are_refused():
    with pytest.raises(ValueError, match="feature_filter_bw"):
        ij.make_scenario(feature_filter="lowpass")
    with pytest.raises(ValueError, match="feature_filter"):
        S.with_feature_filter(ij.default_scenario(), 5.0, "Predictive")
    from ibvs_jax import checks
    with pytest.raises(ValueError, match="scenario.feature_filter"):
        checks.check_scenario(ij.default_scenario().replace(feature_filter="kalman"))
    sc = S.with_feature_filter(S.with_feature_filter(ij.default_scenario(), 5.0, "lowpass"), None)
    assert sc.feature_filter_bw is None and sc.feature_filter == sim.FEATURE_FILTERS[0]
