"""The fused loop pieces equal their readable references (issue 12).

``robot.joint_hold`` (the 1 kHz hold period on per-joint scalars) against
``robot.joint_hold_reference`` (``joint_step`` in a scan), and the closed loop
built on either: same metrics to round-off in float64.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ibvs_jax as ij
from ibvs_jax import batch, robot, sim
from conftest import under_switch


def _random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    return robot.JointState(
        q=jnp.asarray(rng.uniform([-1.0, 0.3], [1.0, 2.5], (n, 2))),
        qd=jnp.asarray(rng.normal(0, 0.5, (n, 2))),
        q_meas_prev=jnp.asarray(rng.uniform([-1.0, 0.3], [1.0, 2.5], (n, 2))),
        qd_est=jnp.asarray(rng.normal(0, 0.5, (n, 2))),
        e_int=jnp.asarray(rng.normal(0, 0.01, (n, 2))),
    ), jnp.asarray(rng.normal(0, 5.0, (n, 2))), jnp.asarray(rng.normal(0, 2.0, (n, 2)))


@pytest.mark.parametrize("quantize", [False, True])
def test_joint_hold_equals_the_reference(quantize):
    p = robot.default_robot()
    js, tau_prev, qd_cmd = _random_states(64)
    # Large commands saturate some joints: the anti-windup branch is exercised too.
    qd_cmd = qd_cmd.at[:8].multiply(40.0)
    f = jax.jit(jax.vmap(lambda s, t, c: robot.joint_hold(p, s, t, c, 1e-3, 20, quantize_encoders=quantize)))
    g = jax.jit(jax.vmap(lambda s, t, c: robot.joint_hold_reference(p, s, t, c, 1e-3, 20,
                                                                    quantize_encoders=quantize)))
    a, b = f(js, tau_prev, qd_cmd), g(js, tau_prev, qd_cmd)
    assert float(jnp.max(b[1].n_saturated)) > 0  # the saturated branch ran
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-12)


@pytest.mark.long  # ~12 s; CI: the per-step equality tests of the fused hold and the lean step; pytest -m long
def test_closed_loop_metrics_equal_with_the_fused_hold():
    """Whole rollout, float64: fused vs reference joint loop, metrics to 1e-10."""
    sc = ij.make_scenario(feed_rate=240.0, laps=1, n_steps=120, quantize_encoders=False)
    keys = ij.seed_keys(2, 2)

    both = under_switch(sim, "FUSED_JOINT_LOOP", jax.vmap(batch.rollout_metrics, in_axes=(None, 0)))
    m_fused, m_ref = jax.jit(both)(sc, keys)
    for name in ("tracking_rms", "contour_rms", "contour_max", "tau_peak", "chatter", "depth_err_mean"):
        np.testing.assert_allclose(np.asarray(getattr(m_fused, name)), np.asarray(getattr(m_ref, name)),
                                   rtol=1e-10, err_msg=name)
    assert np.array_equal(np.asarray(m_fused.n_saturated), np.asarray(m_ref.n_saturated))


# (The default configuration, SMC-tanh + command-input observer, is "faults" with the faults off: those
# are traced values, so it is covered by that case's program; one substep by the measured-input cases.)
LEAN_CASES = {
    "pi-fixed": dict(controller="pi", depth_mode="fixed"),
    "p-true": dict(controller="p", depth_mode="true"),
    "smc_sign-fixed": dict(controller="smc_sign", depth_mode="fixed"),
    "measured-delay2": dict(observer_input="measured", noise=ij.make_noise(sigma_px=0.5, delay_steps=2)),
    "measured-delay0": dict(observer_input="measured", noise=ij.make_noise(sigma_px=0.5, delay_steps=0)),
    "filter-predictive": dict(feature_filter_bw=12.0, noise=ij.make_noise(sigma_px=0.5, delay_steps=2),
                              calib=sim.make_calibration(mu_scale=1.05, l_scale=(1.01, 0.99))),
    "filter-lowpass": dict(feature_filter_bw=12.0, feature_filter="lowpass", controller="pi"),
    "filter-predictive-delay0": dict(feature_filter_bw=12.0, noise=ij.make_noise(sigma_px=0.5, delay_steps=0)),
    "filter-calibrating": dict(feature_filter_bw=2.0, feature_filter="calibrating",
                               noise=ij.make_noise(sigma_px=0.5, delay_steps=2),
                               calib=sim.make_calibration(mu_scale=1.03, cam_rot=(0.01, 0.0, -0.02), l_scale=(1.01, 0.99))),
    "filter-predictive-measured": dict(feature_filter_bw=12.0, observer_input="measured", controller="smc_sign"),
    "faults": dict(noise=ij.make_noise(sigma_px=0.5, drop_prob=0.1, outlier_prob=0.05, outlier_px=20.0),
                   calib=sim.make_calibration(mu_scale=1.05, cam_rot=(0.01, -0.02, 0.005), l_scale=(1.01, 0.99)),
                   e_int_limit=0.5, observer_substeps=2),
}


@pytest.mark.parametrize("case", list(LEAN_CASES))
def test_lean_visual_step_equals_the_readable_step(case):
    """sim.LEAN_STEP (ibvs_jax._lean) vs the composition of the component
    functions: every Rollout field, float64, quantisation off, to 1e-10 of its peak
    (the round-off between the two programs: ≤ 3.2e-12 of it on an AVX-512 CPU)."""
    sc = ij.make_scenario(feed_rate=240.0, laps=1, n_steps=90, quantize_encoders=False, **LEAN_CASES[case])
    key = jax.random.key(4)
    lean, ref = jax.jit(under_switch(sim, "LEAN_STEP", sim._simulate))(sc, key)  # both steps, one program
    assert not np.array_equal(np.asarray(lean.v_c), np.asarray(ref.v_c)) or sc.n_steps == 0  # two programs ran
    for name in sim.Rollout._fields:
        a, b = np.asarray(getattr(lean, name)), np.asarray(getattr(ref, name))
        if a.dtype.kind in "biu":
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:  # 1e-10 of the field's peak: a sample near zero keeps the others' round-off (AVX-512
            # machines contract other FMAs: 3.4e-10 of a 0.0067 sample, 3e-12 of the peak)
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * max(float(np.max(np.abs(b))), 1e-2),
                                       err_msg=name)


def test_runtime_one_is_exactly_one_and_staging_is_exact():
    """_fusion.runtime_one: exactly 1.0 for any input (a NaN or 0 there would poison every staged
    value); stage() leaves values and gradients unchanged."""
    from ibvs_jax import _fusion

    for dt in (jnp.float32, jnp.float64):
        for x in (0.85, 1e-30, 3e38, 0.0, -2.0, np.inf, np.nan):
            assert float(jax.jit(_fusion.runtime_one)(jnp.asarray(x, dt))) == 1.0, (dt, x)
    v = jnp.asarray([0.3, -1.7e-8, 4.2e5])
    one = _fusion.runtime_one(jnp.asarray(0.85))
    (staged,) = jax.jit(lambda a, o: _fusion.stage((a,), o))(v, one)
    assert np.array_equal(np.asarray(staged), np.asarray(v))
    g = jax.grad(lambda a: jnp.sum(_fusion.stage((a * a,), _fusion.runtime_one(a[0]))[0]))(v)
    np.testing.assert_array_equal(np.asarray(g), np.asarray(2 * v))


@pytest.mark.long  # ~13 s (two full gradients); the remat is the autodiff path's (robot.HOLD_STEP_JVP off)
def test_rematerialised_joint_step_gives_the_same_gradient(monkeypatch):
    """robot.REMAT_JOINT_STEP (jax.checkpoint of the fused hold's scan body, autodiff of the hold:
    ``HOLD_STEP_JVP`` off) changes what a reverse pass stores, not what it computes: the gradient of
    the loss w.r.t. the arm and the SMC gains, float64, quantisation off, on and off in one program,
    to 1e-9 relative (the backward's summation order: 5e-11 seen; and not all zero)."""
    monkeypatch.setattr(robot, "HOLD_STEP_JVP", False)
    sc = ij.make_scenario(feed_rate=240.0, laps=1, n_steps=40, quantize_encoders=False)
    keys = ij.seed_keys(0, 2)
    f = jax.grad(lambda p, k: batch._loss(sc.replace(robot=p["robot"], smc=p["smc"]), k))
    on, off = jax.jit(under_switch(robot, "REMAT_JOINT_STEP", f))({"robot": sc.robot, "smc": sc.smc}, keys)
    leaves_on, leaves_off = jax.tree.leaves(on), jax.tree.leaves(off)
    assert any(float(jnp.max(jnp.abs(x))) > 0 for x in leaves_off)
    for a, b in zip(leaves_on, leaves_off):
        peak = float(jnp.max(jnp.abs(b)))
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12 * max(peak, 1e-30))
