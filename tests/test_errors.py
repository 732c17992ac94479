"""Bad input is refused at the boundary, before tracing, with a message that
names the field, the value and what is allowed (issue 6).

One table of library calls, one of CLI invocations (in-process ``cli.main``
for the cheap argparse and path checks; a few real subprocesses for the
end-to-end contract: exit status 2, exactly one line on stderr, no
traceback), the boundary checks of :mod:`ibvs_jax.checks`, and the checked
mode on hand-built rollouts.
"""

import math
import os
import subprocess
import sys

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ibvs_jax as ij
from ibvs_jax import checks, contour, feedrate, ph_spline, sim
from ibvs_jax import tuning as tune_mod
from ibvs_jax._pytree import as_float

from conftest import run_cli

NAN, INF = math.nan, math.inf


@pytest.fixture(scope="module")
def sc():
    return ij.default_scenario(feed_rate=240.0, depth_mode="fixed")


@pytest.fixture(scope="module")
def pts():
    return contour.from_image(contour.default_image())


def _square(n=40, side=60.0, corner=(300.0, 200.0)):
    t = np.linspace(0, 4, 4 * n, endpoint=False)
    seg, f = np.floor(t), t - np.floor(t)
    x = np.select([seg == 0, seg == 1, seg == 2, seg == 3], [f, 1 + 0 * f, 1 - f, 0 * f])
    y = np.select([seg == 0, seg == 1, seg == 2, seg == 3], [0 * f, f, 1 + 0 * f, 1 - f])
    return np.stack([corner[0] + side * x, corner[1] + side * y], axis=1)


def _img_border():
    im = np.zeros((120, 160), np.uint8)
    im[0:60, 0:80] = 255
    return im


def _img_tiny():
    im = np.zeros((120, 160), np.uint8)
    im[60:66, 80:86] = 255  # survives the 3×3 opening; its contour has ~20 pixels
    return im


def _text_file(tmp):
    p = os.path.join(tmp, "not_an_image.png")
    with open(p, "w") as fh:
        fh.write("hello")
    return p


# ----------------------------------------------------------------------------- library table
# (id, call(sc, pts, tmpdir), exception type, regex the message must match)

LIB_CASES = [
    # arm
    ("robot-mass-negative", lambda s, p, d: ij.make_robot(m=(2.0, -1.0)),
     ValueError, r"robot\.m must be > 0 kg; got \(2\.0, -1\.0\)"),
    ("robot-length-nan", lambda s, p, d: ij.make_robot(l=(0.3, NAN)),
     ValueError, r"robot\.l must be finite; got \(0\.3, nan\)"),
    ("robot-length-shape", lambda s, p, d: ij.make_robot(l=(0.3, 0.2, 0.1)),
     ValueError, r"robot\.l must have shape \(2,\); got shape \(3,\)"),
    ("robot-tau-max-zero", lambda s, p, d: ij.make_robot(tau_max=0.0), ValueError, r"robot\.tau_max must be > 0 N·m"),
    ("robot-friction-negative", lambda s, p, d: ij.make_robot(B=-1e-4), ValueError, r"robot\.B must be >= 0"),
    ("robot-unknown-field", lambda s, p, d: ij.make_robot(mass=1.0),
     ValueError, r"unknown field\(s\) \['mass'\]; allowed"),
    ("robot-ppr-float", lambda s, p, d: ij.make_robot(encoder_ppr=2.5),
     TypeError, r"robot\.encoder_ppr must be an int"),
    ("robot-length-str", lambda s, p, d: ij.make_robot(l="long"), TypeError, r"robot\.l must be numeric; got 'long'"),
    # camera and noise
    ("camera-focal-zero", lambda s, p, d: ij.make_camera(mu=0.0), ValueError, r"camera\.mu must be > 0 px; got 0\.0"),
    ("camera-focal-inf", lambda s, p, d: ij.make_camera(mu=INF), ValueError, r"camera\.mu must be finite; got inf"),
    ("camera-not-rotation", lambda s, p, d: ij.make_camera(R_wc=np.ones((3, 3))),
     ValueError, r"camera\.R_wc must be a rotation matrix"),
    ("camera-too-small", lambda s, p, d: ij.make_camera(width=8),
     ValueError, r"camera\.width must be an integer >= 16 px; got 8"),
    ("noise-drop-prob-1", lambda s, p, d: ij.make_noise(drop_prob=1.0),
     ValueError, r"noise\.drop_prob must be in \[0, 1\); got 1\.0"),
    ("noise-sigma-negative", lambda s, p, d: ij.make_noise(sigma_px=-0.5),
     ValueError, r"noise\.sigma_px must be >= 0 px"),
    ("noise-delay-negative", lambda s, p, d: ij.make_noise(delay_steps=-1),
     ValueError, r"noise\.delay_steps must be an integer in \[0, 50\]"),
    # gains
    ("smc-k-negative", lambda s, p, d: ij.make_smc_gains(k=-1.0), ValueError, r"smc\.k must be > 0 1/s; got -1\.0"),
    ("smc-Ks-shape", lambda s, p, d: ij.make_smc_gains(Ks=(1.0, 2.0, 3.0)),
     ValueError, r"smc\.Ks must have shape \(2,\)"),
    ("pi-Kp-zero", lambda s, p, d: ij.make_pi_gains(Kp=0.0), ValueError, r"pi\.Kp must be > 0 1/s"),
    ("observer-k3-zero", lambda s, p, d: ij.make_observer_gains(k3=0.0), ValueError, r"observer\.k3 must be > 0"),
    # scenario
    ("scenario-controller", lambda s, p, d: ij.make_scenario(controller="pid"), ValueError,
     r"controller must be one of 'p', 'pi', 'smc_sign', 'smc_tanh'; got 'pid'"),
    ("scenario-depth-mode", lambda s, p, d: ij.make_scenario(depth_mode="stereo"), ValueError,
     r"depth_mode must be one of 'fixed', 'observer'.*; got 'stereo'"),
    ("scenario-interpolator", lambda s, p, d: ij.make_scenario(interp_method="rk5"), ValueError,
     r"interp_method must be one of 'taylor1', 'taylor2', 'rk4', 'exact'; got 'rk5'"),
    ("scenario-rates", lambda s, p, d: ij.make_scenario(Tv=0.02, Tj=0.003), ValueError,
     r"Tv must be an integer multiple of Tj; got Tv=0\.02 s, Tj=0\.003 s"),
    ("scenario-feed-zero", lambda s, p, d: ij.make_scenario(feed_rate=0.0),
     ValueError, r"feed_rate must be > 0 px/s; got 0\.0"),
    ("scenario-acc-nan", lambda s, p, d: ij.make_scenario(feed_acc=NAN),
     ValueError, r"feed_acc must be finite; got nan"),
    ("scenario-laps-zero", lambda s, p, d: ij.make_scenario(laps=0),
     ValueError, r"laps must be an integer in \[1, 20\]; got 0"),
    ("scenario-p-gain", lambda s, p, d: ij.make_scenario(p_gain=-4.0),
     ValueError, r"p_gain must be > 0 1/s; got -4\.0"),
    ("scenario-offset-shape", lambda s, p, d: ij.make_scenario(init_offset_px=(1.0, 2.0, 3.0)), ValueError,
     r"init_offset_px must have shape \(2,\); got shape \(3,\)"),
    ("scenario-start-unreachable", lambda s, p, d: ij.make_scenario(init_offset_px=(0.0, 3000.0)), ValueError,
     r"start point .* is outside the arm's reach"),
    ("scenario-robot-type", lambda s, p, d: ij.make_scenario(robot="arm"),
     TypeError, r"robot must be a RobotParams; got str"),
    # simulate / monte_carlo / loss / tune
    ("simulate-not-scenario", lambda s, p, d: ij.simulate({"controller": "p"}, jax.random.key(0)),
     TypeError, r"Scenario"),
    ("simulate-bad-static", lambda s, p, d: ij.simulate(s.replace(controller="pid"), jax.random.key(0)), ValueError,
     r"controller must be one of .*got 'pid'"),
    ("simulate-nan-leaf", lambda s, p, d: ij.simulate(s.replace(smc=s.smc.replace(k=as_float(NAN))), jax.random.key(0)),
     ValueError, r"smc\.k must be finite"),
    ("simulate-key-int", lambda s, p, d: ij.simulate(s, 0), TypeError, r"PRNG key"),
    ("simulate-too-short", lambda s, p, d: ij.simulate(s.replace(n_steps=10), jax.random.key(0)), ValueError,
     r"n_steps = 10 visual steps .* is shorter than the feed-rate profile"),
    ("mc-seeds-zero", lambda s, p, d: ij.monte_carlo(s, n_seeds=0),
     ValueError, r"n_seeds must be an integer >= 1; got 0"),
    ("mc-chunk-zero", lambda s, p, d: ij.monte_carlo(s, n_seeds=2, chunk_size=0), ValueError,
     r"chunk_size must be an integer >= 1, None or 'auto'; got 0"),
    ("mc-chunk-word", lambda s, p, d: ij.monte_carlo(s, n_seeds=2, chunk_size="big"), ValueError,
     r"chunk_size must be an integer >= 1, None or 'auto'; got 'big'"),
    ("mc-seed-float", lambda s, p, d: ij.monte_carlo(s, n_seeds=2, seed=1.5),
     TypeError, r"seed must be an integer; got 1\.5"),
    ("loss-bad-scenario", lambda s, p, d: ij.loss(s.replace(depth_mode="sonar"), ij.seed_keys(0, 2)), ValueError,
     r"depth_mode must be one of"),
    ("sharded-grad-bad-scenario", lambda s, p, d: ij.sharded_value_and_grad(s.replace(depth_mode="sonar"),
                                                                              ij.seed_keys(0, 2)),
     ValueError, r"depth_mode must be one of"),
    ("sharded-grad-key-int", lambda s, p, d: ij.sharded_value_and_grad(s, 0), TypeError, r"PRNG keys"),
    ("tune-steps-zero", lambda s, p, d: tune_mod.tune(s, steps=0), ValueError, r"steps must be an integer >= 1; got 0"),
    ("tune-seeds-zero", lambda s, p, d: tune_mod.tune(s, steps=1, n_seeds=0),
     ValueError, r"n_seeds must be an integer >= 1; got 0"),
    ("tune-unknown-gain", lambda s, p, d: tune_mod.tune(s, steps=1, gains=["smc.zz"]), ValueError,
     r"unknown gain name\(s\) \['smc\.zz'\]; valid: smc\.k, smc\.Ks"),
    ("tune-lr-negative", lambda s, p, d: tune_mod.tune(s, steps=1, lr=-0.1),
     ValueError, r"lr \(learning rate\) must be a finite number > 0"),
    # spline and feed rate
    ("spline-too-few", lambda s, p, d: ph_spline.fit_closed([[0, 0], [1, 0], [0, 1]]), ValueError,
     r"N >= 4 points for a closed spline; got N = 3"),
    ("spline-repeated", lambda s, p, d: ph_spline.fit_closed([[0, 0], [1, 0], [1, 0], [1, 1], [0, 1]]), ValueError,
     r"must not repeat consecutively.*points\[1\] == points\[2\]"),
    ("spline-shape", lambda s, p, d: ph_spline.fit_closed(np.zeros((10, 3))),
     ValueError, r"shape \(N, 2\).*got shape \(10, 3\)"),
    ("spline-nan", lambda s, p, d: ph_spline.fit_closed([[0, 0], [1, 0], [1, NAN], [0, 1]]),
     ValueError, r"points must be finite"),
    ("spline-strings", lambda s, p, d: ph_spline.fit_closed("square"),
     TypeError, r"points must be a numeric \(N, 2\) array"),
    ("feed-v-zero", lambda s, p, d: feedrate.trapezoid(100.0, 0.0, 300.0),
     ValueError, r"feedrate v must be > 0 px/s; got 0\.0"),
    ("feed-j-nan", lambda s, p, d: feedrate.scurve(100.0, 60.0, 300.0, NAN), ValueError, r"feedrate j must be finite"),
    ("feed-v-str", lambda s, p, d: feedrate.trapezoid(100.0, "60", 300.0),
     TypeError, r"feedrate v must be a real number in px/s"),
    # images and contours
    ("image-empty", lambda s, p, d: contour.from_image(np.zeros((0, 0), np.uint8)), ValueError, r"image is empty"),
    ("image-blank", lambda s, p, d: contour.from_image(np.full((64, 64), 7, np.uint8)),
     ValueError, r"image is blank \(all pixels 7\)"),
    ("image-1d", lambda s, p, d: contour.from_image(np.zeros(100, np.uint8)), ValueError,
     r"image must be H×W \(grayscale\) or H×W×3 \(BGR\); got shape \(100,\)"),
    ("image-border", lambda s, p, d: contour.from_image(_img_border()), ValueError, r"object touches the image border"),
    ("image-too-small", lambda s, p, d: contour.from_image(_img_tiny()),
     ValueError, r"contour too short: \d+ pixels < min_points=32"),
    ("image-missing", lambda s, p, d: contour.from_image(os.path.join(d, "nope.png")),
     ValueError, r"cannot read image file .*nope\.png"),
    ("image-unreadable", lambda s, p, d: contour.from_image(_text_file(d)),
     ValueError, r"cannot read image file .*not_an_image\.png"),
    ("contour-out-of-view", lambda s, p, d: contour.check_in_workspace(p + [0.0, 250.0], s.camera), ValueError,
     r"contour leaves the field of view: point \d+ at"),
    ("contour-out-of-reach", lambda s, p, d: contour.check_in_workspace(p, s.camera, reach_max=0.30), ValueError,
     r"contour leaves the robot's reachable workspace"),
]


@pytest.mark.parametrize("cid,call,exc,match", LIB_CASES, ids=[c[0] for c in LIB_CASES])
def test_library_rejects_bad_input(sc, pts, tmp_path, cid, call, exc, match):
    with pytest.raises(exc, match=match):
        call(sc, pts, str(tmp_path))


# ----------------------------------------------------------------------------- checks.check_scenario / keys / rollouts


def _rep(sc, path, value):
    return tune_mod.set_path(sc, path, value)


SCENARIO_CASES = [
    ("gain-negative", lambda s: _rep(s, "p_gain", as_float(-1.0)),
     ValueError, r"scenario\.p_gain must be > 0 1/s; got -1\.0"),
    ("gain-shape", lambda s: _rep(s, "smc.Ks", as_float(np.ones(3))),
     ValueError, r"scenario\.smc\.Ks must have shape \(2,\); got shape \(3,\)"),
    ("gain-int-dtype", lambda s: _rep(s, "smc.k", jnp.asarray(8)),
     TypeError, r"scenario\.smc\.k must be a floating-point array.*int"),
    ("gain-str", lambda s: _rep(s, "p_gain", "4"),
     TypeError, r"scenario\.p_gain must be a floating-point number or array; got str"),
    ("mixed-dtypes", lambda s: _rep(s, "observer.k1", jnp.asarray(10.0, jnp.float32)), TypeError,
     r"scenario\.observer\.k1 has dtype float32 but scenario\.robot\.l has float64"),
    ("mass-zero", lambda s: s.replace(robot=s.robot.replace(m=as_float([2.0, 0.0]))),
     ValueError, r"scenario\.robot\.m must be > 0 kg"),
    ("torque-limit-zero", lambda s: s.replace(robot=s.robot.replace(tau_max=as_float([0.0, 1.0]))), ValueError,
     r"scenario\.robot\.tau_max must be > 0 N·m \(\+inf allowed\)"),
    ("focal-zero", lambda s: s.replace(camera=s.camera.replace(mu=as_float(0.0))),
     ValueError, r"scenario\.camera\.mu must be > 0 px"),
    ("prob-above-1", lambda s: s.replace(noise=s.noise.replace(drop_prob=as_float(1.5))), ValueError,
     r"scenario\.noise\.drop_prob must be a probability in \[0, 1\); got 1\.5"),
    ("depth-inf", lambda s: s.replace(fixed_depth=as_float(INF)),
     ValueError, r"scenario\.fixed_depth must be finite; got inf"),
    ("rates", lambda s: s.replace(Tj=0.0015), ValueError, r"scenario\.Tv must be an integer multiple of scenario\.Tj"),
    ("horizon-huge", lambda s: s.replace(n_steps=10**9),
     ValueError, r"scenario\.n_steps = 1000000000 visual steps .* exceeds the limit"),
    ("steps-zero", lambda s: s.replace(n_steps=0),
     ValueError, r"scenario\.n_steps must be an integer >= 1 visual steps; got 0"),
    ("integrator", lambda s: s.replace(integrator="leapfrog"),
     ValueError, r"scenario\.integrator must be one of 'euler', 'rk4'; got 'leapfrog'"),
    ("contour-out-of-reach", lambda s: s.replace(robot=ij.make_robot(l=(0.25, 0.15))), ValueError,
     r"desired contour leaves the arm's reach: .* allowed 0\.1000 m < r < 0\.4000 m"),
    ("not-a-scenario", lambda s: s.robot, TypeError, r"expected an ibvs_jax Scenario .*got RobotParams"),
]


@pytest.mark.parametrize("cid,make,exc,match", SCENARIO_CASES, ids=[c[0] for c in SCENARIO_CASES])
def test_check_scenario_rejects(sc, cid, make, exc, match):
    bad = make(sc)
    with pytest.raises(exc, match=match):
        checks.check_scenario(bad)


def test_check_scenario_accepts_valid(sc):
    assert checks.check_scenario(sc) is sc
    checks.check_scenario(sc.replace(robot=sc.robot.replace(tau_max=as_float([INF, INF]))))  # no saturation
    checks.check_scenario(sc.replace(init_offset_px=as_float([0.0, 300.0])))  # start out of view: a fault, allowed
    b = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (3,) + jnp.shape(x)), sc)
    checks.check_scenario(b, batch_ndim=1)


def test_checked_runners_are_one_set_of_functions():
    # the checked runners live in batch; the documented names in checks are the same functions
    from ibvs_jax import batch

    for name in ("simulate_checked", "evaluate_checked", "monte_carlo_checked"):
        assert getattr(checks, name) is getattr(batch, name) is getattr(ij, name), name


def test_contour_out_of_view_is_rejected(pts):
    # Shifted 250 px down: the start point is still in view and reachable, so
    # make_scenario accepts it today; the contour's lower part is below the image.
    # (With patch sim-3 make_scenario itself raises.)
    with pytest.raises(ValueError, match=r"desired contour leaves the field of view: .* outside the 640×512 image"):
        checks.check_scenario(ij.make_scenario(path=ph_spline.fit_closed(pts + [0.0, 250.0]), feed_rate=240.0))


# The same checks through the public API (the checks of docs/errors.md §1, through the public API).


@pytest.mark.parametrize("cid,make,exc,match", SCENARIO_CASES[:10], ids=[c[0] for c in SCENARIO_CASES[:10]])
def test_validate_scenario_applies_the_checks(sc, cid, make, exc, match):
    with pytest.raises(exc, match=match):
        sim.validate_scenario(make(sc))


def test_make_scenario_rejects_out_of_view_path_and_huge_horizon(pts):
    with pytest.raises(ValueError, match=r"field of view"):
        ij.make_scenario(path=ph_spline.fit_closed(pts + [0.0, 250.0]))
    with pytest.raises(ValueError, match=r"n_steps .* exceeds the limit"):
        ij.make_scenario(feed_rate=1e-6)
    with pytest.raises(ValueError, match=r"e_int_limit must be (finite|> 0)"):
        ij.make_scenario(e_int_limit=-INF)


def test_make_scenario_from_image():
    # (was broken: make_scenario passed the robot to check_in_workspace, which did not take it)
    im = contour.default_image()
    sc_img = ij.make_scenario(image=im, feed_rate=240.0)
    assert sc_img.path.n_segments > 100
    bad = np.zeros_like(im)
    cv2.circle(bad, (615, 25), 18, 255, -1)  # top-right corner: in view, beyond the arm's reach (r > 0.55 m)
    with pytest.raises(ValueError, match=r"reachable workspace"):
        ij.make_scenario(image=bad)


def test_public_api_checks_keys_and_rollouts(sc):
    with pytest.raises(ValueError, match=r"keys must be a batch of PRNG keys"):
        ij.loss(sc, jax.random.key(0))
    with pytest.raises(ValueError, match=r"key must be a single PRNG key"):
        ij.simulate(sc, ij.seed_keys(0, 3))
    with pytest.raises(ValueError, match=r"rollout has T = 20 visual steps but the scenario simulates"):
        ij.evaluate(sc, _fake_rollout(20))
    with pytest.raises(TypeError, match=r"roll must be an ibvs_jax Rollout"):
        ij.evaluate(sc, {"t": np.zeros(3)})


KEY_CASES = [
    ("int", lambda: checks.check_key(0),
     TypeError, r"key must be a single PRNG key, e\.g\. jax\.random\.key\(0\); got int 0"),
    ("batch", lambda: checks.check_key(ij.seed_keys(0, 3)), ValueError, r"got a batch of keys of shape \(3,\)"),
    ("float", lambda: checks.check_key(np.zeros(2)), TypeError, r"got dtype float64"),
    ("raw-batch", lambda: checks.check_key(jax.random.split(jax.random.PRNGKey(0), 3)),
     ValueError, r"raw uint32 key has shape \(2,\)"),
    ("keys-single", lambda: checks.check_keys(jax.random.key(0)), ValueError, r"wrap it as keys\[None\]"),
    ("keys-empty", lambda: checks.check_keys(ij.seed_keys(0, 1)[:0]), ValueError, r"empty batch \(n = 0\)"),
]


@pytest.mark.parametrize("cid,call,exc,match", KEY_CASES, ids=[c[0] for c in KEY_CASES])
def test_key_checks(cid, call, exc, match):
    with pytest.raises(exc, match=match):
        call()


def test_key_checks_accept_valid():
    # A valid key is handed back unchanged (the very object: no copy, no conversion).
    for key in (jax.random.key(0), jax.random.PRNGKey(0), jax.random.split(jax.random.key(1), 3)[2]):
        assert checks.check_key(key) is key
    assert checks.check_keys(ij.seed_keys(0, 5)) == 5
    assert checks.check_keys(jax.random.split(jax.random.PRNGKey(0), 4)) == 4


# ----------------------------------------------------------------------------- checked mode on hand-built rollouts


def _fake_rollout(T=100, batch=(), Tv=0.02):
    def z(*shape):
        return np.zeros(batch + (T,) + shape)

    t = np.broadcast_to(np.arange(T) * Tv, batch + (T,)).copy()
    fields = {}
    for name in sim.Rollout._fields:
        if name in ("dropped", "outlier", "out_of_view", "near_singular"):
            fields[name] = np.zeros(batch + (T,), bool)
        elif name == "finite":
            fields[name] = np.ones(batch + (T,), bool)
        elif name == "saturated":
            fields[name] = np.zeros(batch + (T,), np.int32)
        elif name in ("dtau", "z_hat", "z_true", "xi"):
            fields[name] = z() + (1.0 if name.startswith("z") else 0.0)
        else:
            fields[name] = z(2)
    fields["t"] = t
    return sim.Rollout(**fields)


def test_check_rollout_names_signal_time_and_step():
    r = _fake_rollout()
    checks.check_rollout(r)  # all finite: silent
    r.qd[71, 1] = np.nan
    r.f[75] = np.inf  # later: not the first
    r.tau[71, 0] = np.nan  # same step: mentioned too
    with pytest.raises(checks.NonFiniteError, match=r"^non-finite value in rollout\.qd at t = 1\.420 s \(step 71\); "
                       r"also non-finite at that step: tau\.$") as ei:
        checks.check_rollout(r)
    e = ei.value
    assert (e.signal, e.step, e.seed) == ("rollout.qd", 71, None) and e.time == pytest.approx(1.42)
    assert isinstance(e, FloatingPointError) and isinstance(e, ValueError)
    with pytest.raises(checks.NonFiniteError, match=r"rollout\.f at t = 1\.500 s \(step 75\)"):
        checks.check_rollout(r, names=["f", "t"])
    with pytest.raises(ValueError, match=r"unknown rollout signal\(s\) \['qdd'\]; valid: t, f, f_star"):
        checks.check_rollout(r, names=["qdd"])


def test_check_rollout_batched_and_state_flag():
    r = _fake_rollout(T=50, batch=(4,))
    r.z_hat[3, 40] = np.nan
    r.v_c[2, 30, 0] = -np.inf
    with pytest.raises(checks.NonFiniteError, match=r"rollout\.v_c at t = 0\.600 s \(step 30\) \(seed 2\)") as ei:
        checks.check_rollout(r)
    assert ei.value.seed == 2
    r = _fake_rollout(T=50)
    r.finite[12] = False  # state went non-finite after the last stored step's signals
    with pytest.raises(checks.NonFiniteError, match=r"non-finite simulator state \(rollout\.finite is False\) after "
                       r"t = 0\.240 s \(step 12\)"):
        checks.check_rollout(r)


def test_check_metrics_and_evaluate_checked(sc):
    fields = {k: np.zeros(3) for k in ij.Metrics._fields}
    fields["all_finite"] = np.ones(3, bool)
    checks.check_metrics(ij.Metrics(**fields))
    f2 = dict(fields, contour_rms=np.array([1.0, np.nan, 2.0]))
    with pytest.raises(checks.NonFiniteError, match=r"non-finite metric Metrics\.contour_rms = nan for seed 1"):
        checks.check_metrics(ij.Metrics(**f2))
    f3 = dict(fields, all_finite=np.array([True, True, False]))
    with pytest.raises(checks.NonFiniteError, match=r"rollout of seed 2 had a non-finite state"):
        checks.check_metrics(ij.Metrics(**f3))
    with pytest.raises(ValueError, match=r"rollout has T = 20 visual steps but the scenario simulates n_steps = 505"):
        checks.evaluate_checked(sc, _fake_rollout(20))
    with pytest.raises(TypeError, match=r"roll must be an ibvs_jax Rollout"):
        checks.check_rollout_matches(sc, {"t": np.zeros(3)})
    with pytest.raises(ValueError, match=r"scenario\.p_gain must be > 0"):
        checks.simulate_checked(_rep(sc, "p_gain", as_float(-1.0)), jax.random.key(0))
    with pytest.raises(ValueError, match=r"key must be a single PRNG key"):
        checks.simulate_checked(sc, ij.seed_keys(0, 2))


# ----------------------------------------------------------------------------- CLI


CLI_CASES = [
    ("controller", ["simulate", "--controller", "pid"],
     r"argument --controller: invalid choice: 'pid' \(choose from 'p', 'pi', 'smc_sign', 'smc_tanh'\)"),
    ("depth", ["montecarlo", "--depth", "stereo"],
     r"argument --depth: invalid choice: 'stereo' \(choose from 'fixed', 'observer'\)"),
    ("feed-negative", ["simulate", "--feed-rate", "-5"], r"--feed-rate must be a finite number > 0; got '-5'"),
    ("feed-nan", ["simulate", "--feed-rate", "nan"], r"--feed-rate must be a finite number > 0; got 'nan'"),
    ("feed-word", ["simulate", "--feed-rate", "fast"], r"--feed-rate must be a number; got 'fast'"),
    ("noise-negative", ["simulate", "--noise", "-1"], r"--noise must be a finite number >= 0; got '-1'"),
    ("delay-range", ["simulate", "--delay", "99"], r"--delay must be an integer in \[0, 50\]; got '99'"),
    ("seeds-zero", ["montecarlo", "--seeds", "0"], r"--seeds must be an integer >= 1; got '0'"),
    ("chunk-zero", ["montecarlo", "--chunk", "0"], r"--chunk must be an integer >= 1 or 'auto'; got '0'"),
    ("chunk-word", ["montecarlo", "--chunk", "big"], r"--chunk must be an integer >= 1 or 'auto'; got 'big'"),
    ("steps-zero", ["tune", "--steps", "0"], r"--steps must be an integer >= 1; got '0'"),
    ("lr-inf", ["tune", "--lr", "inf"], r"--lr must be a finite number > 0; got 'inf'"),
    ("laps-range", ["tune", "--laps", "50"], r"--laps must be an integer in \[1, 20\]; got '50'"),
    ("devices-zero", ["simulate", "--devices", "0"], r"--devices must be an integer in \[1, 1024\]; got '0'"),
    ("unknown-option", ["simulate", "--resume"], r"unrecognized arguments: --resume"),
    ("no-command", [], r"the following arguments are required: cmd"),
    ("unknown-command", ["frobnicate"], r"invalid choice: 'frobnicate'"),
    ("resume-without-out", ["montecarlo", "--resume"], r"--resume needs --out DIR"),
    ("image-missing", ["simulate", "--image", "{tmp}/nope.png"], r"--image: no such file: '.*nope\.png'"),
    ("image-directory", ["simulate", "--image", "{tmp}"], r"--image must be an image file; '.*' is a directory"),
    ("out-is-a-file", ["montecarlo", "--out", "{tmp}/afile"],
     r"--out must be a directory; '.*afile' is an existing file"),
]


@pytest.mark.parametrize("cid,argv,match", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_cli_rejects_bad_arguments(tmp_path, capsys, monkeypatch, cid, argv, match):
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # restored even if main touched it
    (tmp_path / "afile").write_text("x")
    argv = [a.format(tmp=tmp_path) for a in argv]
    rc, err = run_cli(argv, capsys)
    assert rc == 2
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("ibvs-jax: error: "), err
    assert "Traceback" not in err
    assert __import__("re").search(match, lines[0]), lines[0]


# Real processes: the end-to-end contract (exit status 2, one line, no traceback).
PROC_CASES = {
    "argparse": (["simulate", "--controller", "pid"], r"invalid choice: 'pid'"),
    "image-unreadable": (["simulate", "--devices", "1", "--image", "{bad}"],
                         r"--image '.*not_an_image\.png': cannot read image file"),
    "horizon": (["simulate", "--devices", "1", "--feed-rate", "1e-7"],
                r"n_steps = \d+ visual steps .* exceeds the limit .* raise the feed rate"),
}


@pytest.fixture(scope="module")
def proc_results(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    bad = _text_file(str(d))
    blank = str(d / "blank.png")
    cv2.imwrite(blank, np.zeros((64, 64), np.uint8))
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "JAX_"))}
    procs = {}
    for name, (argv, _) in PROC_CASES.items():  # all at once: they mostly wait on imports
        argv = [a.format(bad=bad, blank=blank) for a in argv]
        procs[name] = subprocess.Popen([sys.executable, "-m", "ibvs_jax.cli", *argv], env=env,
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    res = {}
    for name, p in procs.items():
        out, err = p.communicate(timeout=300)
        res[name] = (p.returncode, out, err)
    return res


@pytest.mark.parametrize("name", list(PROC_CASES))
def test_cli_process_one_line_exit_2(proc_results, name):
    rc, out, err = proc_results[name]
    lines = err.splitlines()
    assert rc == 2, err
    assert out == ""
    assert len(lines) == 1 and lines[0].startswith("ibvs-jax: error: "), err
    assert "Traceback" not in err
    assert __import__("re").search(PROC_CASES[name][1], lines[0]), lines[0]
