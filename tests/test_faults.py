"""Faults inside the jitted loop keep it running, are counted, and stay bounded (issue 6).

Every run here uses one static configuration — ``default_scenario(feed_rate=240,
depth_mode="fixed")``: 2 laps of the built-in contour in ~10 s simulated, lap-2
metrics — so the closed loop compiles once and each variant (noise, torque
limit, link lengths, initial offset: all leaves) costs ~0.05 s. (At 240 px/s
the depth *observer* with its default gains loses the depth, so the fixed
depth is used; the faults are independent of the depth mode.)

Bounds (measured on seeds ``seed_keys(0, 4)``, float64, for two noise
realisations — before and after the draws moved to float32 — and asserted
with margin):

==========================  ==================================  ==========
fault                       lap-2 RMS contour error / clean      asserted
==========================  ==================================  ==========
10 % dropped frames         1.03 – 1.09                          ≤ 1.25
1 % outliers (σ = 20 px)    1.00 – 1.34                          ≤ 1.60
both                        1.04 – 1.39                          ≤ 1.70
==========================  ==================================  ==========

(clean run: 2.20 – 2.27 px RMS; the RMS tracking error obeys the same
bounds; with outliers the lap-2 max contour error grows by at most 5.2 px,
asserted ≤ 10 px.)
"""

import os
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

import ibvs_jax as ij
from ibvs_jax import camera as cam_
from ibvs_jax import checks, sim
from ibvs_jax._pytree import as_float

FEED = 240.0
KEYS = ij.seed_keys(0, 4)
MC_KEYS = ij.seed_keys(0, 6)


@pytest.fixture(scope="module")
def base():
    return ij.default_scenario(feed_rate=FEED, depth_mode="fixed")


def _run(sc, key):
    roll = ij.simulate(sc, key)
    return roll, ij.evaluate(sc, roll)


@pytest.fixture(scope="module")
def clean(base):
    return [_run(base, k) for k in KEYS]


def _assert_finite(roll, m):
    checks.check_rollout(roll)  # raises NonFiniteError naming the signal and time
    checks.check_metrics(m)
    assert bool(m.all_finite)


def _visible(sc, f):
    f = np.asarray(f)
    W, H = sc.camera.width, sc.camera.height
    return (f[:, 0] >= 0) & (f[:, 0] <= W - 1) & (f[:, 1] >= 0) & (f[:, 1] <= H - 1)


# ----------------------------------------------------------------------------- noise faults

NOISE_CASES = {
    # name: (make_noise kwargs, bound on contour_rms / clean)
    "drop10": (dict(drop_prob=0.1), 1.25),
    "outlier1": (dict(outlier_prob=0.01, outlier_px=20.0), 1.60),
    "both": (dict(drop_prob=0.1, outlier_prob=0.01, outlier_px=20.0), 1.70),
}


@pytest.mark.parametrize("case", list(NOISE_CASES))
def test_dropped_frames_and_outliers_bounded(base, clean, case):
    kw, bound = NOISE_CASES[case]
    sc = base.replace(noise=ij.make_noise(**kw))
    T = sc.n_steps
    for key, (roll0, m0) in zip(KEYS, clean):
        roll, m = _run(sc, key)
        _assert_finite(roll, m)
        # Counts against the random draws themselves (same key → same draws as the loop).
        d = cam_.draw_measurement(key, T, roll.t.dtype)
        drop = np.asarray(d.drop_u) < kw.get("drop_prob", 0.0)
        outl = (np.asarray(d.outlier_u) < kw.get("outlier_prob", 0.0)) & ~drop
        assert _visible(sc, roll.f).all()
        assert int(m.n_dropped) == int(drop.sum())
        assert int(m.n_outliers) == int(outl.sum())
        if drop.any():
            assert int(m.n_dropped) > 0.05 * T
        # A dropped frame holds the last measurement (seen one step later: delay 1).
        fm = np.asarray(roll.f_meas)
        k = np.flatnonzero(drop[:-1])
        np.testing.assert_array_equal(fm[k + 1], fm[k])
        # An outlier moves the measurement by outlier_px × N(0, I) on top of the noise.
        if outl.any():
            k = np.flatnonzero(outl[:-1])
            jump = fm[k + 1] - np.asarray(roll.f)[k] - sc.noise.sigma_px * np.asarray(d.gauss)[k]
            np.testing.assert_allclose(jump, 20.0 * np.asarray(d.outlier_dir)[k], atol=1e-9)
        # The documented bound (module docstring).
        ratio = float(m.contour_rms) / float(m0.contour_rms)
        assert ratio <= bound, (case, ratio)
        assert float(m.tracking_rms) <= bound * float(m0.tracking_rms)
        assert float(m.contour_max) <= float(m0.contour_max) + 10.0
        assert int(m.lap2_steps) == int(m0.lap2_steps) > 200


def test_fov_loss_is_flagged_and_recovered(base, clean):
    # Start 300 px below the first contour point: below the image's bottom edge
    # (v > 511) but inside the arm's reach. The tip is out of view at first.
    sc = ij.default_scenario(feed_rate=FEED, depth_mode="fixed", init_offset_px=(0.0, 300.0))
    checks.check_scenario(sc)  # the desired contour is in view: a valid scenario
    roll, m = _run(sc, KEYS[0])
    _assert_finite(roll, m)
    vis = _visible(sc, roll.f)
    assert not vis[0]
    assert int(m.n_out_of_view) > 0
    np.testing.assert_array_equal(np.asarray(roll.out_of_view), ~vis)
    # While out of view the measurement is held (delay 1: at the next step).
    fm = np.asarray(roll.f_meas)
    k = np.flatnonzero(~vis[:-1])
    np.testing.assert_array_equal(fm[k + 1], fm[k])
    # It comes back: the lap-2 errors are those of a normal run.
    assert float(m.contour_rms) < 2.0 * float(clean[0][1].contour_rms)


@pytest.mark.parametrize("tau_max", [(2.0, 1.0), (0.2, 0.1)])
def test_torque_saturation_no_nan(base, tau_max):
    sc = ij.default_scenario(feed_rate=FEED, depth_mode="fixed", robot=ij.make_robot(tau_max=tau_max))
    roll, m = _run(sc, KEYS[0])
    _assert_finite(roll, m)
    tmax = np.asarray(tau_max)
    steps = sc.n_steps * sc.joint_steps_per_visual
    assert 0 < int(m.n_saturated) <= steps
    # Never above the limit; a step counts as saturated iff its peak reached the limit.
    peak = np.asarray(roll.tau_peak)
    assert np.all(peak <= tmax * (1 + 1e-12))
    assert np.all(np.abs(np.asarray(roll.tau)) <= tmax * (1 + 1e-12))
    hit = (peak >= tmax * (1 - 1e-6)).any(axis=1)
    np.testing.assert_array_equal(np.asarray(roll.saturated) > 0, hit)
    np.testing.assert_allclose(float(m.tau_peak), tmax.max())
    if tau_max[0] >= 1.0:  # 2 N·m still follows the contour; 0.2 N·m cannot beat friction
        assert float(m.contour_rms) < 5.0
    else:
        assert int(m.n_saturated) > 0.9 * steps


def _max_reach(sc, per_segment=64):
    # The spline's power basis r_k(t) = Σ_j coef[k, j] t^j, densely, in numpy.
    coef = np.asarray(sc.path.coef)
    t = np.arange(per_segment) / per_segment
    px = np.einsum("sj,njd->nsd", t[:, None] ** np.arange(6), coef).reshape(-1, 2)
    np.testing.assert_allclose(px[::per_segment], np.asarray(sc.path.knots), atol=1e-9)
    w = np.asarray(cam_.back_project(sc.camera, jnp.asarray(px)))
    return float(np.hypot(w[:, 0], w[:, 1]).max())


def test_elbow_singularity_no_nan(base):
    # Links 10 µm longer than the farthest contour point: the arm passes within
    # a fraction of a degree of full stretch (det J → 0); DLS keeps q̇ finite.
    r_max = _max_reach(base)
    rob = ij.make_robot(l=(0.30, r_max - 0.30 + 1e-5))
    sc = ij.default_scenario(feed_rate=FEED, depth_mode="fixed", robot=rob)
    checks.check_scenario(sc)  # still (barely) reachable: valid
    roll, m = _run(sc, KEYS[0])
    _assert_finite(roll, m)
    q2 = np.asarray(roll.q)[:, 1]
    assert np.abs(np.sin(q2)).min() < 0.01  # within 0.6° of the singularity
    assert int(m.n_near_singular) > 0
    # The flag is |det J(q_encoder)| < dls_w0; recompute it from the true q
    # (encoder rounding flips at most a borderline step or two).
    l1, l2 = np.asarray(rob.l)
    w = np.abs(l1 * l2 * np.sin(q2))
    flag = np.asarray(roll.near_singular)
    assert np.sum(flag != (w < float(sc.dls_w0))) <= 2
    assert np.all(np.isfinite(np.asarray(roll.qd_cmd)))
    assert float(m.contour_rms) < 5.0


# ----------------------------------------------------------------------------- checked mode, NaN forced


@pytest.fixture(scope="module")
def nan_run(base):
    """A NaN outlier size, smuggled past validation: the first outlier turns the
    measurement into NaN, and everything downstream follows."""
    # (as_float: a weakly typed jnp.asarray(nan) would retrace the loop)
    noise = ij.make_noise(outlier_prob=0.05).replace(outlier_px=as_float(np.nan))
    bad = base.replace(noise=noise)
    return bad, sim._simulate_jit(bad, KEYS[0])  # bypasses validation


def test_nan_inside_the_loop_is_located(base, nan_run):
    bad, roll = nan_run
    with pytest.raises(ValueError, match=r"noise\.outlier_px.*finite"):
        ij.simulate(bad, KEYS[0])  # the public entry point refuses it
    with pytest.raises(ValueError, match=r"noise\.outlier_px.*finite"):
        checks.simulate_checked(bad, KEYS[0])
    d = cam_.draw_measurement(KEYS[0], bad.n_steps, roll.t.dtype)
    k0 = int(np.flatnonzero(np.asarray(d.outlier_u) < 0.05)[0])
    k = k0 + bad.noise.delay_steps  # the measurement reaches the controller one step later
    with pytest.raises(checks.NonFiniteError, match=rf"rollout\.f_meas at t = {k * bad.Tv:.3f} s \(step {k}\)") as ei:
        checks.check_rollout(roll)
    assert ei.value.step == k and ei.value.signal == "rollout.f_meas"
    assert np.all(np.isfinite(np.asarray(roll.f_meas)[:k]))
    with pytest.raises(checks.NonFiniteError, match=r"rollout\.f_meas"):
        checks.evaluate_checked(base, roll)
    m = ij.evaluate(base, roll)  # unchecked: returns, but says so
    assert not bool(m.all_finite)
    with pytest.raises(checks.NonFiniteError, match=r"Metrics\.\w+"):
        checks.check_metrics(m)


def test_diverged_run_does_not_score_zero_error(base, nan_run):
    # The double-where guards in metrics map NaN distances to 0: a diverged run
    # would report a perfect 0.0 px tracking and contour error.
    m = ij.evaluate(base, nan_run[1])
    for name in ("tracking_mean", "tracking_rms", "tracking_max", "contour_mean", "contour_rms", "contour_max"):
        assert np.isnan(float(getattr(m, name))), (name, float(getattr(m, name)))


# ----------------------------------------------------------------------------- chunking and devices

# Encoder quantisation (floor) is a discontinuity: the last-ulp differences
# between XLA's code for different batch shapes flip single encoder counts and
# move the metrics by ~1e-5 relative (measured: contour_rms 2.26481543 vs
# 2.26479111 for chunk 1 vs 3). Without quantisation the results agree to
# 1e-13; that is what these tests pin down (the chunking, padding, sharding and
# concatenation logic), at 1e-6 relative.


def _mc_scenario():
    return ij.default_scenario(feed_rate=FEED, depth_mode="fixed", quantize_encoders=False)


_DEVICE_SCRIPT = textwrap.dedent("""
    import os, sys, json
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import ibvs_jax as ij
    assert len(jax.devices()) == 4, jax.devices()
    sc = ij.default_scenario(feed_rate=%r, depth_mode="fixed", quantize_encoders=False)
    mb = ij.monte_carlo(sc, keys=ij.seed_keys(0, %d), chunk_size=None)   # 6 seeds, padded to 8, 2 per device
    np.savez(sys.argv[1], **{k: np.asarray(v) for k, v in mb._asdict().items()})
""")


@pytest.fixture(scope="module")
def device_run(tmp_path_factory, request):
    """Start the 4-device subprocess as soon as the module starts (it overlaps the in-process work)."""
    if not any(it.name.startswith("test_device_count") for it in request.session.items):
        yield None
        return
    out = tmp_path_factory.mktemp("devices") / "mb.npz"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "JAX_"))}
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    env["JAX_NUM_CPU_DEVICES"] = "4"
    env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    p = subprocess.Popen([sys.executable, "-c", _DEVICE_SCRIPT % (FEED, MC_KEYS.shape[0]), str(out)], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    yield p, out
    if p.poll() is None:
        p.kill()
        p.wait()


@pytest.fixture(scope="module", autouse=True)
def _start_device_run(device_run):
    return device_run


@pytest.fixture(scope="module")
def mc_chunked():
    sc = _mc_scenario()
    return {c: ij.monte_carlo(sc, keys=MC_KEYS, chunk_size=c) for c in (1, 3)}


def _assert_metrics_close(a, b, what):
    for name in a._fields:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert x.shape == y.shape == (MC_KEYS.shape[0],), (what, name, x.shape, y.shape)
        if x.dtype.kind in "iub":
            np.testing.assert_array_equal(x, y, err_msg=f"{what}: {name}")
        else:
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-12, err_msg=f"{what}: {name}")


def test_chunk_size_does_not_change_results(mc_chunked):
    m1, m3 = mc_chunked[1], mc_chunked[3]
    _assert_metrics_close(m1, m3, "chunk 1 vs 3")
    # Seeds differ from each other (the comparison is not trivially between copies).
    assert np.unique(np.asarray(m1.contour_rms)).size == MC_KEYS.shape[0]
    assert np.all(np.asarray(m1.all_finite))


def test_device_count_does_not_change_results(mc_chunked, device_run):
    p, out = device_run
    try:
        _, err = p.communicate(timeout=300)
    except subprocess.TimeoutExpired:
        p.kill()
        raise
    assert p.returncode == 0, err[-3000:]
    with np.load(out) as z:
        m4 = type(mc_chunked[1])(**{k: z[k] for k in mc_chunked[1]._fields})
    _assert_metrics_close(mc_chunked[1], m4, "1 device chunk 1 vs 4 devices, one chunk")
    _assert_metrics_close(mc_chunked[3], m4, "1 device chunk 3 vs 4 devices, one chunk")
