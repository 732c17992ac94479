"""Closed-loop simulator: gradients, accuracy, the paper's claims, transforms (issue 4).

Horizons are short where the check allows it (``feed_rate=240`` px/s and one lap
is ~4.5 s); the paper-claim and convergence tests use the default scenario.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ibvs_jax as ij
from conftest import count_compiles
from ibvs_jax import batch, metrics, sim


# One key set for every default-horizon Monte Carlo in this file: equal shapes
# let the tests share compiled executables (a compile costs ~5-10 s).
N_CLAIM = 64
KEYS = ij.seed_keys(11, N_CLAIM)


def _short(**kw):
    """~1.5 s of closed loop on lap 1 (metrics on lap 1 when laps=1)."""
    base = dict(feed_rate=240.0, laps=1, quantize_encoders=False, n_steps=80)
    base.update(kw)
    return ij.make_scenario(**base)


def _loss_short(sc, keys):
    m = jax.vmap(batch.rollout_metrics, in_axes=(None, 0))(sc, keys)
    # Lap 1 is cut short by n_steps: the mask keeps every simulated step with ξ < N.
    return jnp.mean(m.contour_rms) + jnp.mean(m.tracking_rms)


GRAD_CASES = {
    "smc_tanh": ["smc.k", "smc.Ks", "smc.Kb", "observer.k1", "observer.k2", "observer.k3"],
    "pi": ["pi.Kp", "pi.Ki"],
}


# (PI's case is long, ~17 s: CI checks the SMC-tanh case; pytest -m long runs both)
@pytest.mark.parametrize("controller", ["smc_tanh", pytest.param("pi", marks=pytest.mark.long)])
def test_grad_matches_central_differences(controller):
    from ibvs_jax.tuning import get_path, set_path

    sc = _short(controller=controller, depth_mode="observer")
    keys = ij.seed_keys(3, 2)
    names = GRAD_CASES[controller]

    def loss_of(gains):  # differentiate w.r.t. the named gains only: a much smaller program
        s = sc
        for name, v in gains.items():
            s = set_path(s, name, v)
        return _loss_short(s, keys)

    gains0 = {n: get_path(sc, n) for n in names}
    g = jax.jit(jax.grad(loss_of))(gains0)
    # All ± perturbations in one vmapped evaluation (one compile).
    cases, perturbed = [], []
    for name in names:
        val = np.asarray(gains0[name])
        for i in range(val.size):
            h = 1e-4 * max(abs(val.flat[i]), 1e-8)
            for sgn in (1.0, -1.0):
                v = val.copy()
                v.flat[i] += sgn * h
                perturbed.append({**gains0, name: jnp.asarray(v)})
            cases.append((name, i, h))
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *perturbed)
    vals = np.asarray(jax.jit(jax.vmap(loss_of))(stacked))
    for j, (name, i, h) in enumerate(cases):
        fd = (vals[2 * j] - vals[2 * j + 1]) / (2 * h)
        grad = np.atleast_1d(np.asarray(g[name]))[i]
        assert np.isfinite(grad)
        assert abs(grad - fd) <= 1e-5 * abs(fd) + 1e-9, (name, i, grad, fd)


@pytest.mark.long  # ~22 s, full horizon; deselected in CI for its 7-minute budget: pytest -m long
def test_grad_finite_on_full_horizon():
    sc = ij.default_scenario()
    keys = ij.seed_keys(0, 2)
    L, g = jax.value_and_grad(ij.loss)(sc, keys)
    assert np.isfinite(float(L))
    for path, leaf in jax.tree_util.tree_leaves_with_path(g):
        assert np.all(np.isfinite(np.asarray(leaf))), jax.tree_util.keystr(path)
    for name in ["k", "Ks", "Kb"]:
        assert np.any(np.asarray(getattr(g.smc, name)) != 0.0), name
    assert float(g.observer.k3) != 0.0


@pytest.fixture(scope="module")
def noise_free_exact():
    sc = ij.default_scenario(sigma_px=0.0, depth_mode="true")
    roll = ij.simulate(sc, jax.random.key(0))
    return sc, roll, ij.evaluate(sc, roll)


def test_noise_free_exact_depth_contour_error_well_below_one_pixel(noise_free_exact):
    _, _, m = noise_free_exact
    # Measured 0.018 px mean, 0.28 px max (float64, default gains).
    assert float(m.contour_mean) < 0.05
    assert float(m.contour_max) < 0.5
    assert float(m.tracking_mean) < 0.1
    assert bool(m.all_finite)


def test_lap2_covers_one_lap(noise_free_exact):
    sc, roll, m = noise_free_exact
    N = sc.path.n_segments
    mask = np.asarray(metrics.lap_mask(sc, roll))
    xi = np.asarray(roll.xi)[mask]
    assert xi.min() >= N and xi.max() < 2 * N
    arc = float(sc.path.arc_length(jnp.asarray(xi.max())) - sc.path.arc_length(jnp.asarray(xi.min())))
    assert arc == pytest.approx(float(sc.path.length), rel=0.01)


def test_observer_converges_inside_the_loop():
    sc = ij.default_scenario(sigma_px=0.0)
    roll = ij.simulate(sc, jax.random.key(1))
    t = np.asarray(roll.t)
    err = np.abs(np.asarray(roll.z_hat) - np.asarray(roll.z_true)) / np.asarray(roll.z_true)
    assert err[0] == pytest.approx(0.15, abs=0.03)  # starts at the 15 %-wrong fixed depth
    moving = (t > 8.0) & (t < float(sim.profile(sc).duration) - 0.5)
    assert err[moving].max() < 0.01


@pytest.mark.long  # ~12 s; CI: the golden reproduce run pins every number of a seeded run; pytest -m long
def test_same_key_identical_and_vmap_equals_loop():
    keys = ij.seed_keys(5, 3)
    sim_j = jax.jit(sim._simulate)
    sc_q = _short(quantize_encoders=True)
    r1, r2 = sim_j(sc_q, keys[0]), sim_j(sc_q, keys[0])
    for a, b in zip(r1, r2):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.allclose(np.asarray(r1.f_meas), np.asarray(sim_j(sc_q, keys[1]).f_meas))
    # vmap vs a Python loop: without encoder quantisation (a 1-ulp difference in
    # vmapped arithmetic can flip one encoder count, which is then amplified).
    sc = _short()
    batched = jax.jit(jax.vmap(sim._simulate, in_axes=(None, 0)))(sc, keys)
    for i in range(3):
        ri = sim_j(sc, keys[i])
        for name, a, b in zip(ri._fields, ri, batched):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[i], rtol=1e-9, atol=1e-9, err_msg=name)


@pytest.mark.long  # ~14 s; deselected in CI for its 7-minute budget: pytest -m long tests/test_sim.py
def test_float32_matches_float64_within_one_percent():
    sc = ij.default_scenario()
    keys = KEYS
    m64 = ij.monte_carlo(sc, keys=keys)
    sc32 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, sc)
    assert sc32.fixed_depth.dtype == jnp.float32
    m32 = ij.monte_carlo(sc32, keys=keys)
    assert m32.contour_rms.dtype == jnp.float32
    for name in ["tracking_mean", "tracking_rms", "contour_mean", "contour_rms", "tracking_max"]:
        a, b = np.asarray(getattr(m64, name)), np.asarray(getattr(m32, name), np.float64)
        assert b.mean() == pytest.approx(a.mean(), rel=0.01), name
        # the noise is drawn in float32 in both, so seeds are comparable one by one
        np.testing.assert_allclose(b, a, rtol=0.03, err_msg=name)


def test_no_retrace_on_second_call():
    sc = _short()
    key = jax.random.key(0)
    jax.block_until_ready(ij.simulate(sc, key))
    sc2 = sc.replace(smc=ij.make_smc_gains(k=3.0), fixed_depth=sc.fixed_depth * 1.1)
    with count_compiles() as log:
        jax.block_until_ready(ij.simulate(sc2, jax.random.key(1)))
    assert log.of("jit(_simulate)") == 0, log
    # The counter has teeth: a static change (horizon) does compile.
    with count_compiles() as log:
        jax.block_until_ready(ij.simulate(_short(n_steps=81), key))
    assert log.of("jit(_simulate)") == 1, log


@pytest.mark.long  # ~18 s; deselected in CI for its 7-minute budget: pytest -m long tests/test_sim.py
def test_default_integrator_within_one_percent_of_rk4_at_tenth_step():
    base = ij.default_scenario()
    ref = dataclasses.replace(base, integrator="rk4", joint_substeps=10)
    keys = KEYS
    m = ij.monte_carlo(base, keys=keys)
    mr = ij.monte_carlo(ref, keys=keys)
    for name in ["tracking_mean", "tracking_rms", "contour_mean", "contour_rms"]:
        a, b = float(np.mean(getattr(m, name))), float(np.mean(getattr(mr, name)))
        assert a == pytest.approx(b, rel=0.01), (name, a, b)


# --------------------------------------------------------------------------- the paper's claims (64 seeds)

@pytest.fixture(scope="module")
def claim_runs():
    keys = KEYS
    out = {}
    for name, kw in {
        "pi_fixed": dict(controller="pi", depth_mode="fixed"),
        "smc_fixed": dict(controller="smc_tanh", depth_mode="fixed"),
        "smc_observer": dict(controller="smc_tanh", depth_mode="observer"),
    }.items():
        out[name] = ij.monte_carlo(ij.default_scenario(**kw), keys=keys)
    return out


def _mean(m, name):
    return float(np.mean(getattr(m, name)))


def test_default_pi_is_the_linearised_smc():
    sc = ij.default_scenario()
    pi = ij.controllers.matched_pi_gains(sc.smc)
    np.testing.assert_allclose(np.asarray(sc.pi.Kp), np.asarray(pi.Kp), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(sc.pi.Ki), np.asarray(pi.Ki), rtol=1e-12)
    # …and for small errors the two control laws agree to first order.
    e = jnp.array([1e-4, -2e-4])
    e_int = jnp.array([3e-5, 1e-5])
    kw = dict(smc=sc.smc, pi=sc.pi, p_gain=sc.p_gain)
    v_smc = ij.controllers.visual_control("smc_tanh", e, e_int, jnp.zeros(2), **kw)
    v_pi = ij.controllers.visual_control("pi", e, e_int, jnp.zeros(2), **kw)
    np.testing.assert_allclose(np.asarray(v_smc), np.asarray(v_pi), rtol=1e-6)


@pytest.mark.long  # ~22 s (64-seed runs); CI checks the same claim in the reproduce quick run (smc_beats_pi)
def test_paper_claim_smc_beats_pi_with_wrong_fixed_depth(claim_runs):
    """Paper Fig. 8: with a 15 %-wrong fixed depth SMC-tanh beats PI in every
    category (mean and max of tracking and contour error, averaged over seeds).
    The PI is SMC-tanh's own linearisation, so the gap is the saturating term."""
    pi, smc = claim_runs["pi_fixed"], claim_runs["smc_fixed"]
    for name in ["tracking_mean", "tracking_max", "contour_mean", "contour_max"]:
        assert _mean(smc, name) < _mean(pi, name), (name, _mean(smc, name), _mean(pi, name))
    # The mean errors differ by more than their 95 % confidence interval (paired seeds).
    for name in ["tracking_mean", "contour_mean"]:
        d = np.asarray(getattr(pi, name)) - np.asarray(getattr(smc, name))
        assert d.mean() > 1.96 * d.std(ddof=1) / np.sqrt(d.size), name


@pytest.mark.long  # shares the 64-seed runs above; CI: the reproduce quick run (observer_beats_fixed)
def test_paper_claim_observer_vs_fixed_depth(claim_runs):
    """Paper Fig. 11: the observer 'slightly outperforms' the fixed depth,
    'especially in tracking error'. With σ = 0.5 px image noise this does NOT
    hold here with the same gains: the correct depth raises the loop gain by
    1/0.85 (the 15 %-short fixed depth quietly detunes the loop), which
    amplifies image noise more than the depth error costs. The test pins the
    finding; noise-free the observer wins everywhere (next test)."""
    fixed, obs = claim_runs["smc_fixed"], claim_runs["smc_observer"]
    assert _mean(obs, "depth_err_mean") < 0.1 * _mean(fixed, "depth_err_mean")
    assert _mean(obs, "tracking_mean") > _mean(fixed, "tracking_mean")


@pytest.mark.long  # ~14 s; CI: the reproduce quick run (observer_beats_fixed_noise_free)
def test_observer_beats_fixed_depth_noise_free():
    keys = KEYS  # noise-free: the seeds do not matter, the shapes reuse compiled code
    fixed = ij.monte_carlo(ij.default_scenario(depth_mode="fixed", sigma_px=0.0), keys=keys)
    obs = ij.monte_carlo(ij.default_scenario(depth_mode="observer", sigma_px=0.0), keys=keys)
    for name in ["tracking_mean", "tracking_rms", "tracking_max", "contour_mean", "contour_rms"]:
        assert _mean(obs, name) < 0.7 * _mean(fixed, name), name
