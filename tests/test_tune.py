"""Gradient-based gain tuning (issue 5): ``ibvs_jax.tuning`` (``ij.tune``).

One short scenario for everything (240 px/s, one lap, fixed depth: ~6 s of
closed loop), so the objective is compiled once for the whole module —
``tuning.cached_objective`` is keyed on the scenario with its tuned gains
normalised, so runs from different starting gains and the in-process CLI run
share the compilation. "Poor" gains are the default SMC gains divided by 10
(14.7 px lap RMS contour error here, against 1.8 px for the defaults).

References used below: the held-out ``before``/``after`` metrics are checked
against an independent :func:`ibvs_jax.monte_carlo` of the start / tuned
scenario on the same test keys; resume is checked against an uninterrupted
run (float64, 1e-10); CVaR against a numpy sort.
"""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import ibvs_jax as ij
from ibvs_jax import batch, cli
from ibvs_jax import tuning as T

from conftest import count_compiles

SEEDS = 4  # training = validation = test set size everywhere: one compiled shape
LR = 0.1


def _div_smc(sc, d):
    return sc.replace(smc=sc.smc.replace(k=sc.smc.k / d, Ks=sc.smc.Ks / d, Kb=sc.smc.Kb / d))


@pytest.fixture(scope="module")
def short():
    return ij.default_scenario(feed_rate=240.0, laps=1, depth_mode="fixed")


@pytest.fixture(scope="module")
def poor(short):
    return _div_smc(short, 10.0)


@pytest.fixture(scope="module")
def tuned(poor):
    return T.tune(poor, steps=24, n_seeds=SEEDS, val_seeds=SEEDS, lr=LR, val_every=4, seed=0, progress=False)


def _run(sc, **kw):
    args = dict(steps=6, n_seeds=SEEDS, val_seeds=SEEDS, lr=LR, val_every=2, seed=1, progress=False)
    args.update(kw)
    return T.tune(sc, **args)


# ----------------------------------------------------------------------------- tuning works


def test_tuning_from_poor_gains_lowers_heldout_loss(tuned):
    before = float(np.mean(tuned.before.contour_rms))
    after = float(np.mean(tuned.after.contour_rms))
    assert before > 10.0  # the start really is poor (~14.7 px)
    assert after < before / 5.0, (before, after)  # measured: ~1 px after 24 steps (~14x)
    assert np.all(tuned.after.contour_rms < tuned.before.contour_rms)  # every held-out seed improves
    assert tuned.steps_done == 24 and not tuned.stopped_early
    v = np.asarray(tuned.history["val_loss"])
    assert tuned.history["val_step"] == [0, 4, 8, 12, 16, 20, 24]
    assert v[-1] < v[0] / 5.0
    assert len(tuned.history["loss"]) == 24 and np.all(np.isfinite(tuned.history["grad_norm"]))
    t = np.asarray(tuned.history["val_wall_s"])  # the wall clock of each validation
    assert t.shape == (7,) and t[0] > 0 and np.all(np.diff(t) > 0) and t[-1] <= tuned.wall_s


def test_tuned_gains_positive_finite_and_in_the_scenario(poor, tuned):
    assert set(tuned.gains_after) == {"smc.k", "smc.Ks", "smc.Kb"}
    for name, g in tuned.gains_after.items():
        g = np.asarray(g)
        assert np.all(np.isfinite(g)) and np.all(g > 0), (name, g)
        np.testing.assert_array_equal(g, np.asarray(T.get_path(tuned.scenario, name)))
        assert not np.allclose(g, tuned.gains_before[name])
    # nothing but the tuned gains changed
    a, b = (jax.tree_util.tree_leaves(sc.replace(smc=None)) for sc in (tuned.scenario, poor))
    assert len(a) == len(b) > 10 and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert jax.tree_util.tree_structure(tuned.scenario) == jax.tree_util.tree_structure(poor)


def _adam_then_reverse(k, scale=-5.0):
    """Adam(LR) for k steps, then 5× its step backwards: validation improves up to
    step k and gets worse after it, so the best gains are in the middle of the run."""
    inner = optax.adam(LR)

    def init(params):
        return inner.init(params), jnp.zeros([], jnp.int32)

    def update(g, state, params=None):
        s, n = state
        u, s = inner.update(g, s, params)
        f = jnp.where(n < k, 1.0, scale)
        return jax.tree_util.tree_map(lambda x: f * x, u), (s, n + 1)

    return optax.GradientTransformation(init, update)


def _assert_best_by_validation_returned(start, res, seed):
    """best_step is the argmin of the validation history, and the returned scenario's
    gains re-evaluated on the validation seeds score exactly that best validation loss."""
    h = res.history
    i = int(np.argmin(h["val_loss"]))
    assert res.best_step == h["val_step"][i]
    names = tuple(res.gains_after)
    _, ev = T.cached_objective(start, names, loss=res.settings.get("loss", "contour"))  # the objective tune used
    val_keys, u_val = T.heldout_seeds(seed, SEEDS)["val"]
    theta = {n: jnp.log(T.get_path(res.scenario, n)) for n in names}
    for n in names:
        np.testing.assert_array_equal(res.gains_after[n], np.asarray(T.get_path(res.scenario, n)))
    v = float(ev(theta, val_keys, u_val)[0])
    # measured: equal to the last bit; the other validations differ by >= 5 %
    np.testing.assert_allclose(v, h["val_loss"][i], rtol=1e-6)
    others = np.delete(np.asarray(h["val_loss"]), i)
    assert np.min(np.abs(others / v - 1)) > 1e-3, (v, h["val_loss"])  # the check above tells the steps apart


def test_best_by_validation_is_returned(poor, tuned):
    _assert_best_by_validation_returned(poor, tuned, seed=0)


def test_best_by_validation_in_mid_run_is_returned(poor):
    # The best validation is at step 3 of 6: returning the last (or any other) gains fails.
    res = _run(poor, steps=6, val_every=1, optimizer=_adam_then_reverse(3))
    v = np.asarray(res.history["val_loss"])
    assert res.best_step == 3 and v[-1] > v[3] * 1.2, v  # measured: 12.1 px at step 3, 21.2 px at step 6
    _assert_best_by_validation_returned(poor, res, seed=1)


def test_gains_from_every_source_reach_the_programs_placed_alike():
    """The tuner's gains come from the scenario (uncommitted, or committed to the seed mesh
    as the reproduce studies place them), from the optimiser and from a multi-start pick;
    a jitted program is compiled once per input placement, so before
    ``tuning._placed_like`` the held-out program compiled twice per tune."""
    keys = T._shard(ij.seed_keys(0, 2 * len(jax.devices())), None)
    mesh = jax.sharding.NamedSharding(batch.seed_mesh(), jax.sharding.PartitionSpec())
    sources = [jnp.asarray(0.5), jax.device_put(jnp.asarray(0.5), mesh), jax.device_put(jnp.asarray(0.5), jax.devices()[0])]
    f = jax.jit(lambda th, k: th["a"] * jax.random.key_data(k).shape[0])
    with count_compiles() as raw:
        for x in sources:
            f({"a": x}, keys)
    assert raw.of("jit(<lambda>)") >= 2, raw  # the control: placements do split the cache
    g = jax.jit(lambda th, k: th["a"] * jax.random.key_data(k).shape[0] + 1.0)
    with count_compiles() as placed:
        for x in sources:
            assert float(g(T._placed_like({"a": x}, keys), keys)) == 0.5 * keys.shape[0] + 1.0
    assert placed.of("jit(<lambda>)") == 1, placed


def test_other_starting_gains_share_the_compiled_objective(poor):
    # cached_objective is keyed on the scenario with its tuned gains normalised:
    # a run from other starting gains must compile nothing (counted through
    # jax.monitoring, see conftest.count_compiles).
    _run(poor, steps=1, val_every=1)  # the objective for this scenario, compiled (or already in the cache)
    with count_compiles() as log:
        res = _run(_div_smc(poor, 2.0), steps=1, val_every=1)
        jax.jit(lambda x: x + 1.0)(1.0)  # positive control: a fresh jit is seen
    assert log.of("jit(<lambda>)") == 1, log
    assert log.of("one_seed") == 0, log  # the objective's programs are jit(one_seed)
    assert res.steps_done == 1


@pytest.mark.long  # ~11 s; CI: the README block and the reproduce quick run tune and score on held-out seeds; pytest -m long
def test_heldout_metrics_match_independent_monte_carlo(poor, tuned):
    keys, _ = T.heldout_seeds(0, SEEDS)["test"]
    # The objective writes exp(log g) (within an ulp of g): compare like with like.
    start = T.with_log_gains(poor, {n: jnp.log(g) for n, g in tuned.gains_before.items()})
    ref_before = ij.monte_carlo(start, keys=keys)
    ref_after = ij.monte_carlo(tuned.scenario, keys=keys)
    # Two differently compiled programs (the objective closes over the scenario,
    # monte_carlo takes it as an argument) round differently, and quantised
    # encoders turn ulp differences into ~1e-5 relative ones. The seed-to-seed
    # spread is ~2e-3 relative, so 1e-4 still pins down the seeds and the gains.
    np.testing.assert_allclose(tuned.before.contour_rms, ref_before.contour_rms, rtol=1e-4)
    np.testing.assert_allclose(tuned.after.contour_rms, ref_after.contour_rms, rtol=1e-4)
    assert np.ptp(ref_before.contour_rms) / np.mean(ref_before.contour_rms) > 1e-3
    # the test seeds are not the validation or training seeds
    val_keys, _ = T.heldout_seeds(0, SEEDS)["val"]
    train_keys, _ = T.training_seeds(0, 0, SEEDS)
    kd = lambda k: {tuple(r) for r in np.asarray(jax.random.key_data(k)).reshape(SEEDS, -1)}  # noqa: E731
    assert not (kd(keys) & kd(val_keys)) and not (kd(keys) & kd(train_keys)) and not (kd(val_keys) & kd(train_keys))


def test_robust_objective_draws_a_calibration_error_per_seed(short, tuned):
    # Robust tuning: with an Uncertainty each seed also draws its own model/plant
    # mismatch. Reference: monte_carlo of sim.perturb_scenario with the same
    # calibration key, seed by seed (shares monte_carlo's compilation above).
    unc = ij.sim.make_uncertainty(mu_scale=0.05, cam_rot=0.01, cam_pos=0.005, l_scale=0.02, depth_scale=0.1,
                                  friction_scale=0.3)
    names = T.default_gains(short)
    _, ev = T.cached_objective(short, names, unc)
    keys, ukeys = T.training_seeds(0, 0, SEEDS)
    theta = {n: jnp.log(T.get_path(short, n)) for n in names}
    loss, m = ev(theta, keys, ukeys)
    ref = np.array([ij.monte_carlo(ij.sim.perturb_scenario(short, unc, ukeys[i]), keys=keys).contour_rms[i]
                    for i in range(SEEDS)])
    np.testing.assert_allclose(m.contour_rms, ref, rtol=1e-4)
    np.testing.assert_allclose(loss, np.mean(ref), rtol=1e-4)
    nominal = np.asarray(ij.monte_carlo(short, keys=keys).contour_rms)
    assert np.min(np.abs(ref / nominal - 1)) > 1e-3  # every seed's calibration error matters
    assert len({round(float(x), 4) for x in ref}) == SEEDS  # and differs from seed to seed


def test_start_gains_returned_when_no_step_beats_them(short):
    # Gradient *ascent* makes every step worse on validation: best-by-validation
    # must then hand back the starting gains (best_step 0).
    res = _run(short, steps=2, val_every=1, optimizer=optax.sgd(-1.0), clip_norm=1.0)  # ascent: always worse
    assert res.best_step == 0
    assert min(res.history["val_loss"][1:]) > res.history["val_loss"][0]
    for name, g in res.gains_after.items():
        np.testing.assert_array_equal(g, res.gains_before[name])
    np.testing.assert_allclose(res.after.contour_rms, res.before.contour_rms, rtol=0, atol=0)


def test_huge_steps_keep_gains_positive_and_finite(poor):
    res = _run(poor, steps=3, val_every=1, optimizer=optax.sgd(8.0), clip_norm=1.0)  # |Δθ| = 8 per step
    for name, g in res.gains_after.items():
        assert np.all(np.isfinite(g)) and np.all(np.asarray(g) > 0), (name, g)


@pytest.mark.long  # ~20 s; deselected in CI for its 7-minute budget: pytest -m long
def test_nonfinite_step_is_skipped_and_does_not_poison_adam(poor, monkeypatch):
    vg, ev = T.cached_objective(poor, T.default_gains(poor))
    calls = {"n": 0}

    def bad_at_step_1(theta, keys, ukeys):
        val, g, m = vg(theta, keys, ukeys)
        calls["n"] += 1
        if calls["n"] == 2:
            g = jax.tree_util.tree_map(lambda x: x * jnp.nan, g)
        return val, g, m

    monkeypatch.setattr(T, "cached_objective", lambda *a, **k: (bad_at_step_1, ev))
    res = _run(poor, steps=4, val_every=1)
    assert np.isnan(res.history["grad_norm"][1]) and np.all(np.isfinite(np.delete(res.history["grad_norm"], 1)))
    # validation after the bad step equals the one before it: θ did not move
    assert res.history["val_loss"][2] == res.history["val_loss"][1]
    # and Adam kept working afterwards (its moments are not NaN)
    assert np.isfinite(res.history["val_loss"][-1]) and res.history["val_loss"][-1] < res.history["val_loss"][2]
    for g in res.gains_after.values():
        assert np.all(np.isfinite(g)) and np.all(np.asarray(g) > 0)


def test_cvar_is_the_mean_of_the_worst_fraction():
    x = jnp.asarray([3.0, 1.0, 7.0, 2.0, 5.0, 4.0, 6.0, 0.5])
    np.testing.assert_allclose(T._aggregate(x, "cvar", 0.25), np.mean(np.sort(np.asarray(x))[-2:]))
    np.testing.assert_allclose(T._aggregate(x, "cvar", 1.0), np.mean(x))
    np.testing.assert_allclose(T._aggregate(x, "cvar", 0.01), 7.0)  # at least one seed
    np.testing.assert_allclose(T._aggregate(x, "mean", 0.25), np.mean(x))
    g = jax.grad(lambda y: T._aggregate(y, "cvar", 0.25))(x)  # gradient only into the worst seeds
    np.testing.assert_allclose(g, np.where(np.isin(np.asarray(x), [7.0, 6.0]), 0.5, 0.0))


def test_fixed_training_seeds_are_one_set():
    a, _ = T.training_seeds(3, 0, SEEDS, fresh_seeds=False)
    b, _ = T.training_seeds(3, 7, SEEDS, fresh_seeds=False)
    c, _ = T.training_seeds(3, 7, SEEDS, fresh_seeds=True)
    kd = lambda k: np.asarray(jax.random.key_data(k))  # noqa: E731
    np.testing.assert_array_equal(kd(a), kd(b))
    assert not np.array_equal(kd(b), kd(c))


# ----------------------------------------------------------------------------- long runs lose nothing


def _assert_same_run(a, b):
    for k in ("step", "val_step"):
        assert a.history[k] == b.history[k], k
    for k in ("loss", "grad_norm", "val_loss"):
        np.testing.assert_allclose(a.history[k], b.history[k], rtol=1e-10, atol=0, err_msg=k)
    assert a.best_step == b.best_step and a.steps_done == b.steps_done
    for name in a.gains_after:
        np.testing.assert_allclose(a.gains_after[name], b.gains_after[name], rtol=1e-10, atol=0, err_msg=name)
    np.testing.assert_allclose(a.after.contour_rms, b.after.contour_rms, rtol=1e-10, atol=0)


@pytest.fixture(scope="module")
def uninterrupted(poor):
    return _run(poor)


def test_interrupt_and_resume_equals_uninterrupted(poor, uninterrupted, tmp_path, monkeypatch):
    ckpt = tmp_path / "tune.npz"
    part = _run(poor, checkpoint_path=ckpt, checkpoint_every=2, stop_after=3)  # "killed" during step 4
    assert part.steps_done == 3 and ckpt.exists()
    with np.load(ckpt) as z:
        assert json.loads(bytes(z["state_json"]).decode())["step"] == 2  # step 3 was not checkpointed: redone
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp")]

    # A crash in the middle of writing the next checkpoint leaves the previous one intact.
    good = ckpt.read_bytes()

    def dying_savez(fh, **arrays):
        fh.write(good[: len(good) // 2])  # half a file ...
        raise OSError(28, "No space left on device")  # ... then the disk fills up

    monkeypatch.setattr(T._io.np, "savez", dying_savez)
    with pytest.raises(OSError, match="No space"):
        _run(poor, checkpoint_path=ckpt, checkpoint_every=2, resume=True)
    monkeypatch.undo()
    assert ckpt.read_bytes() == good
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp")]

    resumed = _run(poor, checkpoint_path=ckpt, checkpoint_every=2, resume=True)
    _assert_same_run(resumed, uninterrupted)
    # resuming a finished run is a no-op that returns the same result
    _assert_same_run(_run(poor, checkpoint_path=ckpt, checkpoint_every=2, resume=True), uninterrupted)


def test_ctrl_c_checkpoints_the_last_finished_step(poor, uninterrupted, tmp_path):
    ckpt = tmp_path / "tune.npz"

    def adam_interrupted_at(k):
        inner, count = optax.adam(LR), {"n": 0}

        def update(g, state, params=None):
            count["n"] += 1
            if count["n"] == k:
                raise KeyboardInterrupt
            return inner.update(g, state, params)

        return optax.GradientTransformation(inner.init, update)

    with pytest.raises(KeyboardInterrupt):  # Ctrl-C during step 5; checkpoint_every would only save at 100
        _run(poor, checkpoint_path=ckpt, checkpoint_every=100, optimizer=adam_interrupted_at(5))
    with np.load(ckpt) as z:
        assert json.loads(bytes(z["state_json"]).decode())["step"] == 4
    resumed = _run(poor, checkpoint_path=ckpt, checkpoint_every=100, optimizer=adam_interrupted_at(-1), resume=True)
    _assert_same_run(resumed, uninterrupted)  # the custom Adam is the default Adam


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty", "not_a_checkpoint"])
def test_damaged_checkpoint_is_never_read(poor, uninterrupted, tmp_path, damage):
    ckpt = tmp_path / "tune.npz"
    _run(poor, checkpoint_path=ckpt, checkpoint_every=2, stop_after=2)
    good = ckpt.read_bytes()
    bad = {"truncated": good[: len(good) * 2 // 3], "garbage": os.urandom(len(good)), "empty": b""}.get(damage)
    if bad is None:
        np.savez(ckpt, theta=np.zeros(3))  # a valid npz, but not ours
    else:
        ckpt.write_bytes(bad)
    before = ckpt.read_bytes()
    with pytest.raises(T.CheckpointError, match=r"unreadable .*delete it to start over"):
        _run(poor, checkpoint_path=ckpt, checkpoint_every=2, resume=True)
    assert ckpt.read_bytes() == before  # left for the user to inspect, not overwritten


def test_checkpoint_of_other_settings_is_refused(poor, tmp_path):
    ckpt = tmp_path / "tune.npz"
    _run(poor, checkpoint_path=ckpt, checkpoint_every=2, stop_after=2)
    for change in (dict(lr=0.05), dict(n_seeds=2), dict(seed=2), dict(fresh_seeds=False), dict(val_every=3)):
        with pytest.raises(T.CheckpointError, match="different tuning run"):
            _run(poor, checkpoint_path=ckpt, checkpoint_every=2, resume=True, **change)
    with pytest.raises(T.CheckpointError, match="different tuning run"):  # other starting gains
        _run(_div_smc(poor, 2.0), checkpoint_path=ckpt, checkpoint_every=2, resume=True)


# ----------------------------------------------------------------------------- multi-start


@pytest.fixture(scope="module")
def multi(poor):
    # 6 steps, validation every 2: halving at steps 2 and 4; a named loss (one compile either way)
    return _run(poor, starts=4, loss="contour+tracking")


def test_multistart_starts_in_bounds_halving_keeps_the_better_half(poor, multi):
    g0 = T.gains_of(poor, T.default_gains(poor))
    assert len(multi.starts) == 4
    for name, v in multi.starts[0]["gains_start"].items():  # start 0 is the given gains
        np.testing.assert_allclose(v, g0[name], rtol=1e-12)
    ratios = np.array([np.concatenate([np.ravel(np.asarray(s["gains_start"][n]) / np.asarray(g0[n])) for n in g0])
                       for s in multi.starts[1:]])
    lo, hi = T.START_BOUNDS
    assert np.all(ratios >= lo * (1 - 1e-12)) and np.all(ratios <= hi * (1 + 1e-12))
    # log-uniform over the whole range: 12 scalars x 3 draws reach both ends' tenths
    u = np.log(ratios / lo) / np.log(hi / lo)
    assert u.min() < 0.1 and u.max() > 0.9
    assert len({tuple(np.round(r, 9)) for r in ratios}) == 3  # distinct draws
    assert T.halving_steps(6, 2, 4) == [2, 4] and T.halving_steps(100, 5, 8) == [25, 50, 75]
    alive = np.asarray(multi.history["alive"])  # after the validations at steps 0, 2, 4, 6
    assert multi.history["val_step"] == [0, 2, 4, 6] and alive.sum(1).tolist() == [4, 2, 1, 1]
    sv = np.asarray(multi.history["start_val"])
    for k in (1, 2):  # at each halving no dropped start was better than a kept one
        dropped, kept = alive[k - 1] & ~alive[k], alive[k]
        assert sv[k][dropped].min() >= sv[k][kept].max()
    assert [s["eliminated_at"] for s in multi.starts].count(None) == 1
    # the result: the best start's best-by-validation gains, and better than the poor start on test seeds
    j = int(np.argmin([s["best_val"] for s in multi.starts]))
    for name, v in multi.gains_after.items():
        np.testing.assert_allclose(v, multi.starts[j]["gains_best"][name], rtol=1e-10)
    # measured 0.57x after 6 steps with START_BOUNDS (1e-3, 3) (0.43x with (1e-3, 10))
    assert np.mean(multi.after.contour_rms) < 0.75 * np.mean(multi.before.contour_rms)
    assert multi.settings["loss"] == "contour+tracking"
    # the named loss is what was optimised: start 0's validation loss at step 0 is its contour + tracking RMS
    vk, vu = T.heldout_seeds(1, SEEDS)["val"]
    _, ev = T.cached_objective(poor, T.default_gains(poor))
    m0 = ev({n: jnp.log(T.get_path(poor, n)) for n in T.default_gains(poor)}, vk, vu)[1]
    # (another compiled program of the same rollouts: equal to round-off amplified by the encoders; the
    # contour term alone is ~14 of the ~37)
    np.testing.assert_allclose(multi.history["start_val"][0][0], np.mean(m0.contour_rms + m0.tracking_rms), rtol=1e-4)


def test_multistart_interrupt_and_resume_equals_uninterrupted(poor, multi, tmp_path):
    ckpt = tmp_path / "multi.npz"
    kw = dict(starts=4, loss="contour+tracking", checkpoint_path=ckpt, checkpoint_every=1)
    part = _run(poor, stop_after=3, **kw)  # after the first halving
    assert part.steps_done == 3
    res = _run(poor, resume=True, **kw)
    assert res.history["alive"] == multi.history["alive"]
    assert [s["eliminated_at"] for s in res.starts] == [s["eliminated_at"] for s in multi.starts]
    np.testing.assert_allclose(res.history["val_loss"], multi.history["val_loss"], rtol=1e-10)
    np.testing.assert_allclose(res.history["loss"], multi.history["loss"], rtol=1e-10)
    for name in multi.gains_after:
        np.testing.assert_allclose(res.gains_after[name], multi.gains_after[name], rtol=1e-10)


# ----------------------------------------------------------------------------- named losses


def test_named_losses_and_the_tradeoff_warning():
    m = ij.Metrics(**{f: np.float64(i + 1.0) for i, f in enumerate(ij.Metrics._fields)})
    sc = ij.default_scenario()
    assert float(T._per_seed_loss(sc, m, "contour")) == float(m.contour_rms)
    assert float(T._per_seed_loss(sc, m, "contour+tracking")) == float(m.contour_rms + m.tracking_rms)
    assert float(T._per_seed_loss(sc, m, "corners")) == float(m.contour_max)
    parser_choices = [a for a in cli.build_parser()._subparsers._group_actions[0].choices["tune"]._actions
                      if a.dest == "loss"][0].choices
    assert tuple(parser_choices) == T.LOSSES
    s = lambda c, t, cm=1.0: {"contour_rms": {"mean": c}, "tracking_rms": {"mean": t}, "contour_max": {"mean": cm}}  # noqa: E731
    w = T.tradeoff_warning(s(0.41, 0.59), s(0.11, 0.92), "contour")
    assert w.startswith("warning: tuning lowered the loss (contour) by 73 % but raised the tracking rms by 56 %")
    assert T.tradeoff_warning(s(0.41, 0.59), s(0.11, 0.70), "contour") is None  # +19 %: no warning
    assert T.tradeoff_warning(s(0.41, 0.59), s(0.45, 0.92), "contour") is None  # the loss did not improve
    w = T.tradeoff_warning(s(0.41, 0.59, 1.2), s(0.60, 0.50, 0.9), "corners")
    assert w is None  # corners: tracking improved; the RMS is not the 'other' error of that loss
    # contour+tracking: the sum fell 1.00 -> 0.90, but the contour error rose 46 %
    assert "raised the contour rms by 46 %" in T.tradeoff_warning(s(0.41, 0.59), s(0.6, 0.3), "contour+tracking")


# ----------------------------------------------------------------------------- invalid settings


@pytest.mark.parametrize("kw, exc, match", [
    (dict(steps=0), ValueError, r"steps must be an integer >= 1; got 0"),
    (dict(steps=2.5), ValueError, r"steps must be an integer"),
    (dict(n_seeds=0), ValueError, r"n_seeds must be an integer >= 1; got 0"),
    (dict(val_seeds=0), ValueError, r"val_seeds must be an integer >= 1"),
    (dict(gains=["smc.k", "smc.Kz"]), ValueError, r"unknown gain name\(s\) \['smc.Kz'\]; valid: smc.k"),
    (dict(gains=["observer.k1"]), ValueError, r"no effect with controller='smc_tanh', depth_mode='fixed'"),
    (dict(gains=["smc.k", "smc.k"]), ValueError, r"must not repeat"),
    (dict(gains=[]), ValueError, r"at least one gain"),
    (dict(gains=[3]), TypeError, r"sequence of gain names"),
    (dict(lr=-0.1), ValueError, r"lr \(learning rate\) must be a finite number > 0; got -0.1"),
    (dict(lr=0.0), ValueError, r"lr \(learning rate\) must be"),
    (dict(lr=float("nan")), ValueError, r"lr \(learning rate\) must be"),
    (dict(clip_norm=0.0), ValueError, r"clip_norm must be"),
    (dict(risk="max"), ValueError, r"risk must be 'mean' or 'cvar'"),
    (dict(risk="cvar", cvar_alpha=0.0), ValueError, r"cvar_alpha must be in \(0, 1\]"),
    (dict(patience=0), ValueError, r"patience must be an integer >= 1"),
    (dict(resume=True), ValueError, r"resume=True needs checkpoint_path"),
    (dict(optimizer="adam"), TypeError, r"optax.GradientTransformation; got str"),
    (dict(loss="lag"), ValueError, r"loss must be one of contour, contour\+tracking, corners, max\+rms; got 'lag'"),
    (dict(starts=0), ValueError, r"starts must be an integer >= 1; got 0"),
    (dict(starts=2.5), ValueError, r"starts must be an integer >= 1"),
    (dict(starts=True), ValueError, r"starts must be an integer >= 1"),
    (dict(starts=4, start_bounds=(2.0, 10.0)), ValueError, r"start_bounds must be factors .* given start lies inside"),
    (dict(starts=4, start_bounds=(0.1,)), ValueError, r"start_bounds must be two numbers"),
    (dict(robust=True, uncertainty=ij.sim.make_uncertainty(mu_scale=0.01)), ValueError,
     r"give robust=True or uncertainty=\.\.\., not both"),
    (dict(robust="yes"), TypeError, r"robust must be True or False; got 'yes'"),
])
def test_invalid_settings_raise_clear_errors(short, kw, exc, match):
    args = dict(steps=2, n_seeds=2, progress=False)
    args.update(kw)
    with pytest.raises(exc, match=match):
        T.tune(short, **args)


def test_robust_is_the_calibration_uncertainty_with_cvar(short, monkeypatch):
    """robust=True hands the objective tuning.ROBUST's uncertainty and CVaR (checked where
    tune() asks for its compiled objective, so nothing is compiled here)."""
    seen = {}

    class Built(Exception):
        pass

    def spy(sc, names, unc=None, risk="mean", cvar_alpha=0.25, *a, **kw):
        seen.update(unc=unc, risk=risk, alpha=cvar_alpha)
        raise Built

    monkeypatch.setattr(T, "cached_objective", spy)
    with pytest.raises(Built):
        T.tune(short, steps=1, n_seeds=2, robust=True, progress=False)
    assert seen["risk"] == "cvar" and seen["alpha"] == 0.25
    assert float(seen["unc"].mu_scale) == T.ROBUST["mu_scale"] == 0.05
    assert all(float(getattr(seen["unc"], f)) == 0.0 for f in ("cam_rot", "cam_pos", "l_scale", "depth_scale"))
    with pytest.raises(Built):
        T.tune(short, steps=1, n_seeds=2, robust=True, risk="mean", progress=False)  # an explicit risk wins
    assert seen["risk"] == "mean"
    with pytest.raises(Built):
        T.tune(short, steps=1, n_seeds=2, progress=False)
    assert seen["unc"] is None and seen["risk"] == "mean"
    args = cli.build_parser().parse_args(["tune", "--robust"])
    assert args.robust is True and cli.build_parser().parse_args(["tune"]).robust is False


def test_basins_group_starts_by_their_end_gains():
    from ibvs_jax.studies.tuning import basins

    def st(k, Ks, Kb, val, dropped=None):
        g = {"smc.k": np.array(k), "smc.Ks": np.full(2, Ks), "smc.Kb": np.full(2, Kb)}
        return {"gains_start": g, "gains_best": g, "best_val": val, "eliminated_at": dropped}

    starts = [st(6.0, 22.0, 0.37, 0.30), st(6.3, 21.0, 0.38, 0.31, 20),  # one basin: within a few %
              st(7.7, 1e-3, 1e-3, 0.16),                                   # switching off: far away
              st(6.0 * 1.8, 22.0 * 1.8, 0.37 * 1.8, 0.5, 10)]              # 0.59 RMS log-units from start 0
    b = basins("smc_tanh", starts)
    assert [x["starts"] for x in b["basins"]] == [[2], [0, 1], [3]]  # ordered by best validation loss
    assert [r["basin"] for r in b["starts"]] == [1, 1, 0, 2]
    assert b["basins"][0]["structure"] == "switching off (P + feed-forward)"
    assert b["basins"][1]["structure"] == "sliding mode" and b["basins"][1]["best_val"] == 0.30
    assert [r["dropped_at"] for r in b["starts"]] == [None, 20, None, 10]
    # single linkage: a chain of near neighbours is one basin
    chain = [st(6.0 * 1.5 ** i, 22.0, 0.37, 0.3 + i) for i in range(4)]
    assert len(basins("smc_tanh", chain)["basins"]) == 1


def test_comparison_summary_counts_levels_and_ratios():
    from ibvs_jax.studies import cmaes

    assert cmaes._running_min([0.5, None, 0.7, 0.2, float("nan"), 0.3]) == [0.5, 0.5, 0.5, 0.2, 0.2, 0.2]
    assert cmaes._first_reach([0, 10, 20, 30], [0.4, 0.2, 0.3, 0.1], 0.25) == 10
    assert cmaes._first_reach([0, 10], [0.4, 0.3], 0.25) is None
    ms = {"rep": 0, "test_after": 0.14, "curve": {"time_s": [0, 10, 20], "val_loss": [0.4, 0.15, 0.14]}}
    ms1 = {"rep": 1, "test_after": 0.15, "curve": {"time_s": [0, 10, 20], "val_loss": [0.4, 0.2, 0.144]}}
    cm = {"rep": 0, "test_after": 0.146, "budget_s": 120, "curve": {"time_s": [0, 60, 100], "val_loss": [0.4, 0.2, 0.145]}}
    cm1 = {"rep": 1, "test_after": 0.2, "budget_s": 120, "curve": {"time_s": [0, 60], "val_loss": [0.4, 0.2]}}
    sm = cmaes._summary({"multistart": [ms, ms1], "cma": [cm, cm1]}, "observer", np)
    assert sm["level_px"] == 0.145 and sm["multistart_reached"] == 1 and sm["cma_reached"] == 0
    r0, r1 = sm["rows"]
    assert (r0["multistart_time_s"], r0["cma_time_s"], r0["time_ratio"]) == (20, 100, 5.0)
    assert r1["time_ratio"] is None and r1["time_ratio_at_least"] == 6.0  # CMA-ES never got there in 120 s
    # fixed depth: the level is 2 % above the best test loss of any run, either method
    assert cmaes._summary({"multistart": [ms], "cma": [cm]}, "fixed", np)["level_px"] == pytest.approx(1.02 * 0.14)


def test_nonpositive_gain_cannot_be_tuned_in_log_space(short):
    sc = short.replace(controller="pi", pi=short.pi.replace(Ki=jnp.zeros(2)))
    with pytest.raises(ValueError, match=r"gain pi.Ki must be > 0 to be tuned in log space"):
        T.tune(sc, steps=1, n_seeds=1, progress=False)


# ----------------------------------------------------------------------------- command line


@pytest.mark.parametrize("argv, match", [
    (["--steps", "0"], r"--steps must be an integer >= 1; got '0'"),
    (["--seeds", "0"], r"--seeds must be an integer >= 1; got '0'"),
    (["--val-seeds", "0"], r"--val-seeds must be an integer >= 1"),
    (["--lr", "-0.1"], r"--lr must be a finite number > 0; got '-0.1'"),
    (["--controller", "lqr"], r"invalid choice: 'lqr'"),
    (["--depth", "true"], r"invalid choice: 'true'"),
    (["--resume"], r"--resume needs --out DIR"),
    (["--starts", "0"], r"--starts must be an integer in \[1, 4096\]; got '0'"),
    (["--loss", "lag"], r"invalid choice: 'lag'"),
    (["--scale-gains", "0"], r"--scale-gains must be a finite number > 0; got '0'"),
])
def test_cli_bad_arguments_exit_2_with_one_line(argv, match, capsys):
    try:
        rc = cli.main(["tune"] + argv)
    except SystemExit as e:  # argparse-level errors
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith("ibvs-jax: error: ")
    import re

    assert re.search(match, err), err


def test_cli_damaged_checkpoint_exits_2_with_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # restored afterwards
    (tmp_path / "tune_checkpoint.npz").write_bytes(b"PK\x03\x04 half a zip")
    rc = cli.main(["tune", "--depth", "fixed", "--feed-rate", "240", "--laps", "1", "--steps", "2", "--seeds", "4",
                   "--val-seeds", "4", "--devices", "1", "--out", str(tmp_path), "--resume", "--json"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "is unreadable" in err and "tune_checkpoint.npz" in err


def test_cli_scale_gains_starts_from_scaled_gains(short, monkeypatch):
    """--scale-gains F: tune() gets the scenario with every tuned gain times F (nothing else)."""
    seen = {}

    class Called(Exception):
        pass

    def fake_tune(sc, **kw):
        seen.update(sc=sc, kw=kw)
        raise Called

    monkeypatch.setattr(T, "tune", fake_tune)
    args = cli.build_parser().parse_args(["tune", "--scale-gains", "0.1", "--robust", "--starts", "3"])
    with pytest.raises(Called):
        T.cli(args, lambda a, **extra: short, summary=None)
    for n in T.default_gains(short):
        np.testing.assert_allclose(T.get_path(seen["sc"], n), 0.1 * np.asarray(T.get_path(short, n)), rtol=1e-6)
    assert seen["sc"].replace(smc=short.smc) == short.replace(smc=short.smc)
    assert seen["kw"]["robust"] is True and seen["kw"]["starts"] == 3 and seen["kw"]["loss"] == "contour+tracking"


def test_cli_tune_end_to_end(tmp_path, capsys, monkeypatch, short):
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # the CLI sets its device flag; restore it
    out = tmp_path / "run"
    rc = cli.main(["tune", "--depth", "fixed", "--feed-rate", "240", "--laps", "1", "--steps", "2", "--seeds",
                   str(SEEDS), "--val-seeds", str(SEEDS), "--devices", "1", "--out", str(out), "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    d = json.loads(cap.out)
    for part in ("before", "after"):
        assert np.isfinite(d[part]["contour_rms"]["mean"]) and d[part]["contour_rms"]["max"] > 0
    assert len(d["history"]["loss"]) == 2 and d["steps_done"] == 2
    assert set(d["gains_after"]) == {"smc.k", "smc.Ks", "smc.Kb"}
    assert d["settings"]["depth_mode"] == "fixed" and d["settings"]["feed_rate"] == 240.0
    assert d["tune_settings"]["n_seeds"] == SEEDS and d["tune_settings"]["steps"] == 2
    on_disk = json.loads((out / "tune.json").read_text())
    assert on_disk["before"] == d["before"] and on_disk["after"] == d["after"]
    png = (out / "tune_loss.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    assert d["figure"] == str(out / "tune_loss.png")
    # the JSON's before equals the library on the same scenario and seeds
    res = T.tune(short, steps=2, n_seeds=SEEDS, val_seeds=SEEDS, lr=0.05, progress=False)
    np.testing.assert_allclose(d["before"]["contour_rms"]["mean"], np.mean(res.before.contour_rms), rtol=1e-9)
    np.testing.assert_allclose(d["after"]["contour_rms"]["mean"], np.mean(res.after.contour_rms), rtol=1e-9)


@pytest.mark.long  # ~22 s; deselected in CI for its 7-minute budget: pytest -m long
def test_forward_mode_gradient_equals_reverse_mode():
    """grad_mode="forward" (one jvp per scalar gain) = reverse mode to 1e-8 (float64),
    per seed, for all 8 default scalars of SMC-tanh + observer; "auto" picks forward
    for small parameter × seed counts. Quantisation off: with it, two differently compiled programs flip
    encoder counts (~1e-5), which is not what is compared here."""
    sc = ij.make_scenario(feed_rate=240.0, laps=1, n_steps=80, quantize_encoders=False)
    names = T.default_gains(sc)
    assert T.n_scalar_params(sc, names) == 8 and T.resolve_grad_mode("auto", 8, 2) == "forward"
    assert T.resolve_grad_mode("auto", 8, 16) == "reverse" and T.resolve_grad_mode("reverse", 1, 1) == "reverse"
    theta = {n: jnp.log(T.get_path(sc, n)) for n in names}
    keys, ukeys = T.training_seeds(0, 0, 2)
    vf, _ = T.make_objective(sc, names, None, "mean", 0.25, grad_mode="forward")
    vr, _ = T.make_objective(sc, names, None, "mean", 0.25, grad_mode="reverse")
    (lf, _), gf = vf.per_seed(theta, keys, ukeys)
    (lr, _), gr = vr.per_seed(theta, keys, ukeys)
    np.testing.assert_allclose(np.asarray(lf), np.asarray(lr), rtol=1e-12)
    for n in names:
        assert np.all(np.abs(np.asarray(gr[n])) > 0), n
        np.testing.assert_allclose(np.asarray(gf[n]), np.asarray(gr[n]), rtol=1e-8, err_msg=n)
    with pytest.raises(ValueError, match="grad_mode"):
        ij.tune(sc, steps=1, n_seeds=1, grad_mode="sideways", progress=False)
