"""Review findings (issue 11): the lap-2 mask, smc_sign tuning, the measured-input
observer's timing, the contour search window, failed studies. Each test fails on
the code before the fix.
"""

import argparse
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ibvs_jax as ij
from ibvs_jax import camera, metrics, observer, reproduce, sim

METHODS = ("taylor1", "taylor2", "rk4", "exact")


class _Times:
    """The two fields ``lap_mask`` reads, from the interpolator alone (no closed loop)."""

    def __init__(self, sc):
        cmd = sim.command_trajectory(sc)
        self.t, self.xi = cmd.t, cmd.xi


def _time_at_distance(prof, target: float) -> float:
    """Bisection (float64) for D(t) = target on [0, duration]."""
    lo, hi = 0.0, float(prof.duration)
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if float(prof.distance(jnp.asarray(mid, jnp.float64))) < target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@pytest.mark.parametrize("x64", [True, False], ids=["float64", "float32"])
@pytest.mark.parametrize("method", METHODS)
def test_lap2_sample_count_is_the_lap_duration(method, x64):
    """Lap 2 = L ≤ D(t) < 2L, t ≤ duration: as many samples as the lap lasts / Tv (±1),
    whatever the interpolator and the precision (the old ξ-mask counted ~13 rest samples
    of the float32 exact interpolator)."""
    with jax.enable_x64(x64):
        sc = ij.make_scenario(interp_method=method)
        prof = sim.profile(sc)
        L = float(sc.path.length)
        with jax.enable_x64(True):
            prof64 = sim._feedrate.scurve(2 * L, 60.0, 300.0, 3000.0)
            t1, t2 = _time_at_distance(prof64, L), float(prof64.duration)
        mask = np.asarray(metrics.lap_mask(sc, _Times(sc)))
        expect = (t2 - t1) / sc.Tv
        assert abs(int(mask.sum()) - expect) <= 1.0, (int(mask.sum()), expect)
        t = np.asarray(_Times(sc).t)[mask]
        assert t.max() <= float(prof.duration) + 1e-6  # no settle-phase sample
        # Lap 1 with laps=1 (the only lap): the whole profile.
        sc1 = ij.make_scenario(interp_method=method, laps=1)
        m1 = np.asarray(metrics.lap_mask(sc1, _Times(sc1), 1))
        assert abs(int(m1.sum()) - float(sim.profile(sc1).duration) / sc1.Tv) <= 1.0


def test_float32_exact_old_mask_was_biased():
    """The reason for the fix, pinned: with the ξ-based mask the float32 exact
    interpolator counted settle-phase samples; the profile mask does not."""
    with jax.enable_x64(False):
        sc = ij.make_scenario()
        tm = _Times(sc)
        N = sc.path.n_segments
        old = (np.asarray(tm.xi) >= N) & (np.asarray(tm.xi) < 2 * N)
        new = np.asarray(metrics.lap_mask(sc, tm))
        dur = float(sim.profile(sc).duration)
        assert np.sum(old & (np.asarray(tm.t) > dur)) > 5  # rest samples in the old mask
        assert np.sum(new & (np.asarray(tm.t) > dur)) == 0


def test_smc_sign_is_refused_by_tune():
    sc = ij.make_scenario(controller="smc_sign", depth_mode="fixed", n_steps=20)
    with pytest.raises(ValueError, match=r"smc_sign.*smc_tanh"):
        ij.tune(sc, steps=1, n_seeds=1, progress=False)


def _replay_observer(sc, roll, d):
    """Observer (eq. 13–15) re-run offline on the rollout's logged signals: feature
    y_k = the measurement used at step k (of instant k − d), V_c of instant k − d."""
    cam_m = sim.model_camera(sc)
    c0 = jnp.stack([cam_m.u0, cam_m.v0])
    f_used = roll.f_meas
    vc = camera.camera_velocity(cam_m, roll.p_dot)  # (T, 3)
    x = observer.observer_init(f_used[0] - c0, sc.observer_z0)
    z = [float(observer.depth_estimate(x))]
    for k in range(roll.t.shape[0] - 1):
        V = vc[k - d] if k >= d else jnp.zeros(3)
        x = observer.observer_step(sc.observer, x, f_used[k] - c0, V, cam_m.mu, sc.Tv,
                                   substeps=sc.observer_substeps)
        z.append(float(observer.depth_estimate(x)))
    return np.asarray(z)


@pytest.mark.parametrize("delay", [0, 1])
def test_measured_observer_pairs_feature_and_velocity_of_one_instant(delay):
    """observer_input="measured": the delayed feature goes with the camera velocity of
    the same instant. Reference: an offline replay that aligns them explicitly; with
    delay 0 it is the undelayed observer."""
    sc = ij.make_scenario(observer_input="measured", noise=ij.make_noise(sigma_px=0.0, delay_steps=delay),
                          feed_rate=240.0, laps=1, n_steps=60, quantize_encoders=False)
    roll = ij.simulate(sc, jax.random.key(0))
    ref = _replay_observer(sc, roll, delay)
    np.testing.assert_allclose(np.asarray(roll.z_hat), ref, rtol=1e-9)
    assert np.ptp(ref) > 1e-3  # the estimate moves: the check has teeth


def _brute_contour(spline, f, n_per=40):
    s = np.linspace(0.0, spline.n_segments, spline.n_segments * n_per, endpoint=False)
    pts = np.asarray(spline.point(jnp.asarray(s)))
    d = np.sqrt(((f[:, None, :] - pts[None, :, :]) ** 2).sum(-1))
    return d.min(1)


def test_contour_error_with_the_tip_far_behind_the_command():
    """A tip 40 knots behind the command, 0.3 px off the curve: the ±10-knot window
    alone overstates the contour error by ~tens of px; evaluate flags it and falls
    back to a global search (brute force to 1e-3 px)."""
    sc = ij.make_scenario(feed_rate=240.0, laps=1, n_steps=120, quantize_encoders=False, sigma_px=0.0)
    roll = ij.simulate(sc, jax.random.key(0))
    spl = sc.path
    s_tip = jnp.maximum(roll.xi - 40.0, 0.0)
    normal = jnp.stack([-spl.derivative(s_tip)[:, 1], spl.derivative(s_tip)[:, 0]], -1)
    normal = normal / jnp.linalg.norm(normal, axis=-1, keepdims=True)
    f = spl.point(s_tip) + 0.3 * normal
    roll = roll._replace(f=f)
    windowed = metrics.evaluate_jit(sc, roll)
    m = ij.evaluate(sc, roll)
    mask = np.asarray(metrics.lap_mask(sc, roll, 1))
    brute = _brute_contour(spl, np.asarray(f)[mask])
    assert int(m.n_contour_far) > 50
    assert float(windowed.contour_max) > 10.0  # what the window alone reports
    assert float(m.contour_max) == pytest.approx(brute.max(), abs=1e-3)
    assert float(m.contour_mean) == pytest.approx(brute.mean(), abs=1e-3)
    assert float(m.contour_max) == pytest.approx(0.3, abs=0.02)


def test_monte_carlo_falls_back_to_the_global_search():
    """Poor gains (k = 0.3 /s, switching term tiny): the tip lags far behind the
    command; monte_carlo's contour errors equal brute force on the same seed. (The
    static settings are the previous test's: its compiled simulate is reused.)"""
    sc = ij.make_scenario(feed_rate=240.0, laps=1, n_steps=120, quantize_encoders=False, sigma_px=0.0,
                          smc=ij.make_smc_gains(k=0.3, Ks=0.1, Kb=0.1))
    key = ij.seed_keys(5, 2)
    mb = ij.monte_carlo(sc, keys=key)
    roll = ij.simulate(sc, key[1])
    mask = np.asarray(metrics.lap_mask(sc, roll, 1))
    brute = _brute_contour(sc.path, np.asarray(roll.f)[mask])
    assert int(mb.n_contour_far[1]) > 0
    assert float(mb.contour_max[1]) == pytest.approx(brute.max(), abs=1e-3)
    assert float(mb.contour_rms[1]) == pytest.approx(math.sqrt(np.mean(brute ** 2)), abs=1e-3)


def test_failed_study_fails_reproduce_and_keeps_the_others(tmp_path, monkeypatch, capsys):
    """A study that raises: the others still run and are written, reproduce exits 1
    with one line naming the failed study."""
    def boom(run):
        raise RuntimeError("simulated failure")

    monkeypatch.setattr(reproduce, "_STUDY_FNS", {"boom": boom, "fine": lambda run: {"value": 1.5}})
    args = argparse.Namespace(out=str(tmp_path), quick=False, level="smoke", json=True, studies=["boom", "fine"])  # json: no progress bar
    rc = reproduce.cli(args)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1
    assert len(err) == 1 and "'boom'" in err[0] and "simulated failure" in err[0]
    import json

    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["studies"]["fine"] == {"value": 1.5}
    assert "boom" in doc["meta"]["failed"] and "boom" not in doc["studies"]
    assert "Failed studies" in (tmp_path / "report.md").read_text()
