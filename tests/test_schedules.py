"""Curvature-scheduled gains and feed rate (ibvs_jax.schedules, issue 15).

References: scipy's B-spline basis element (the basis), the constant S-curve (zero
weights), central finite differences in float64 (gradients w.r.t. the schedule
weights, the warped profile's speed and acceleration), a direct numpy evaluation of
the gain schedule's formula, the S-curve's point symmetry (lap time).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import BSpline

import ibvs_jax as ij
from ibvs_jax import schedules as S
from ibvs_jax import sim, tuning

from conftest import run_cli


@pytest.fixture(scope="module")
def sc():
    return ij.default_scenario(quantize_encoders=False)


def test_basis_is_scipy_cubic_bspline_normalised(sc):
    sch = S.make_schedule(sc.path, n_basis=6)
    kap = np.geomspace(1e-5, 0.5, 400)
    B = np.asarray(S.basis(sch, jnp.asarray(kap)))
    np.testing.assert_allclose(B.sum(-1), 1.0, atol=1e-12)
    # Reference: scipy's cardinal cubic B-spline on knots −2…2, centres spaced h in u = log(ε + κ), clipped.
    u = np.clip(np.log(sch.eps + kap), float(sch.u_lo), float(sch.u_hi))
    h = (float(sch.u_hi) - float(sch.u_lo)) / 5
    el = BSpline.basis_element(np.arange(-2.0, 3.0), extrapolate=False)
    raw = np.nan_to_num(np.stack([el((u - (float(sch.u_lo) + j * h)) / h) for j in range(6)], -1))
    np.testing.assert_allclose(B, raw / raw.sum(-1, keepdims=True), rtol=1e-10, atol=1e-12)
    one = S.make_schedule(sc.path, n_basis=1)
    np.testing.assert_array_equal(np.asarray(S.basis(one, jnp.asarray(kap))), 1.0)


def test_gain_multipliers_follow_the_formula(sc):
    w = np.array([0.4, -0.2, 0.1, 0.3, -0.5, 0.2])
    s2 = S.apply(sc, kind="gains", weights={"Ks": w}, n_steps=50)
    L = float(sc.path.length)
    s = np.linspace(0.0, 2.5 * L, 37)
    got = np.asarray(S.gain_multipliers(s2, jnp.asarray(s))["Ks"])
    # numpy: κ̄ on the arc grid, periodic linear interpolation, basis, exp.
    kap_grid = np.asarray(s2.schedule.kappa)
    g = kap_grid.shape[0]
    phi_grid = np.asarray(S.basis(s2.schedule, jnp.asarray(kap_grid))) @ w
    want = np.exp(np.interp(s % L, np.arange(g) * (L / g), phi_grid, period=L))
    np.testing.assert_allclose(got, want, rtol=1e-10)
    # the smoothed curvature is |κ| of the spline convolved with a unit-mass Gaussian: same mean
    xi = sc.path.parameter_at(jnp.asarray(np.arange(g) * (L / g)))
    raw = np.abs(np.asarray(sc.path.curvature(xi)))
    np.testing.assert_allclose(kap_grid.mean(), raw.mean(), rtol=1e-9)
    assert kap_grid.max() < raw.max()


@pytest.mark.long  # ~20 s (two float64 compilations); pytest -m long
def test_zero_gain_weights_are_todays_loop_exactly(sc):
    # Zero weights: every per-step multiplier is exactly 1, so the scheduled loop is today's maths.
    # The two rollouts are two compiled programs: with XLA:CPU's small-loop option the whole loop is
    # one LLVM function, whose FMA contractions depend on the surrounding code, so they agree to
    # round-off (tip ≤ 1e-15 relative, torque ≤ 5e-13 A: the 1 kHz velocity estimate amplifies it),
    # not bit for bit. Weights of 1e-9 on K_s (the gain × (1 + 1e-9)) move v_c and τ by 4e-10 and
    # 2e-9 of their peak: 40–160× the tolerance below.
    key = jax.random.key(4)
    short = sc.replace(n_steps=80, truncated=True)
    scheduled = S.apply(short, kind="gains", n_steps=80)
    s = jnp.linspace(0.0, 3.0 * float(sim.profile(short).length), 500)
    for name, m in S.gain_multipliers(scheduled, s).items():
        assert np.array_equal(np.asarray(m), np.ones(s.shape)), name
    r0 = sim.simulate(short, key)
    r1 = sim.simulate(scheduled, key)
    for f in ("f", "q", "v_c", "tau"):
        a, b = np.asarray(getattr(r1, f)), np.asarray(getattr(r0, f))
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11 * np.abs(b).max(), err_msg=f)


def test_zero_feed_weights_are_the_s_curve(sc):
    # zero feed weights: the warped profile is the S-curve (r ≡ 1, τ = t).
    s3 = S.apply(sc, kind="feed")
    p = jax.jit(S.warped_profile)(s3)
    nom = sim._profile(sc.feed, sc.path)
    t = np.arange(p.s.shape[0]) * sc.Tv
    np.testing.assert_allclose(np.asarray(p.s), np.asarray(nom.distance(t)), rtol=1e-11, atol=1e-9)
    np.testing.assert_allclose(np.asarray(p.v), np.asarray(nom.velocity(t)), rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(np.asarray(p.a), np.asarray(nom.acceleration(t)), rtol=1e-9, atol=1e-8)
    assert abs(float(p.duration) - float(nom.duration)) < 1e-9
    assert float(S.penalty(s3)) == 0.0
    # lap 2 of the symmetric 2-lap S-curve is its second half
    np.testing.assert_allclose(float(S.lap_time(sc)), 0.5 * float(nom.duration), rtol=1e-6)
    np.testing.assert_allclose(float(S.lap_time(s3)), float(S.lap_time(sc)), rtol=1e-6)


def test_feed_schedule_keeps_the_lap_time_and_integrates_consistently(sc):
    w = np.array([0.3, 0.1, -0.2, -0.6, -0.9, -1.0])  # slower where the curvature is large
    s2 = S.apply(sc, kind="feed", weights={"feed": w})
    r, r0 = S.feed_shape(s2)
    L = float(sc.path.length)
    grid = np.arange(4096) * (L / 4096)
    rv = np.asarray(r(jnp.asarray(grid)))
    np.testing.assert_allclose(np.mean(1.0 / rv), 1.0, rtol=2e-4)  # a cruise lap takes L / V
    assert rv.max() / rv.min() > 2.0
    p = S.warped_profile(s2)
    s, v, a = (np.asarray(x) for x in (p.s, p.v, p.a))
    dt = sc.Tv
    moving = slice(5, int(float(p.duration) / dt) - 5)
    np.testing.assert_allclose(((s[2:] - s[:-2]) / (2 * dt))[moving], v[1:-1][moving], rtol=1e-2, atol=0.1)
    fd_a, a_mid = ((v[2:] - v[:-2]) / (2 * dt))[moving], a[1:-1][moving]
    close = np.abs(fd_a - a_mid) <= 6.0 + 0.05 * np.abs(a_mid)
    assert close.mean() > 0.995, np.flatnonzero(~close)  # (the S-curve's phase switches are kinks)
    # the lap time changes only through the ramps (the cruise part is L / V exactly)
    assert abs(float(S.lap_time(s2)) - float(S.lap_time(sc))) < 0.3
    # slower at the sharpest corner than on the straightest stretch
    kap = np.asarray(s2.schedule.kappa)
    assert rv[np.argmax(kap) * 2] < rv[np.argmin(kap) * 2]
    ra, rj = S.limit_ratios(s2)
    assert float(ra.max()) > 1.0  # such a schedule breaks the acceleration limit: the penalty counts it
    assert float(S.penalty(s2)) > 0.0


def test_enforce_limits_is_the_largest_weight_scale_within_the_tolerance(sc):
    w = np.array([0.3, 0.1, -0.2, -0.6, -0.9, -1.0])
    s2 = S.apply(sc, kind="feed", weights={"feed": w})
    log_feed = jnp.log(s2.schedule.feed)

    def worst(lam):  # limit_ratios is compiled once for every λ (and for enforce_limits' own check)
        return jnp.max(jnp.concatenate(S.limit_ratios(s2.replace(schedule=s2.schedule.replace(
            feed=jnp.exp(lam * log_feed).astype(log_feed.dtype))))))
    bound = 1.0 + S.ACCEL_TOL
    assert float(worst(1.0)) > bound  # the test needs a schedule over the limits
    out, lam = S.enforce_limits(s2)
    assert 0.0 < lam < 1.0
    ra, rj = S.limit_ratios(out)
    assert max(float(ra.max()), float(rj.max())) <= bound + 1e-6
    np.testing.assert_allclose(np.log(np.asarray(out.schedule.feed)), lam * np.asarray(log_feed), rtol=1e-6, atol=1e-9)
    # brute force over a λ grid: λ lies between the last grid point within the bound and the first beyond it
    grid = np.linspace(0.0, 1.0, 41)
    ok = np.array([float(worst(x)) <= bound for x in grid])
    first_bad = grid[np.argmin(ok)]
    assert grid[np.argmin(ok) - 1] - 1e-9 <= lam <= first_bad
    assert abs(float(S.lap_time(out)) - float(S.lap_time(s2))) < 0.3  # the lap time is the normalisation's
    # within the limits already (a tolerance above the schedule's excess), or no feed schedule: unchanged
    same, one = S.enforce_limits(s2, tol=float(worst(1.0)))
    assert one == 1.0 and same is s2
    assert S.enforce_limits(sc) == (sc, 1.0)
    with pytest.raises(ValueError, match="tol"):
        S.enforce_limits(s2, tol=-0.1)
    with pytest.raises(ValueError, match="iters"):
        S.enforce_limits(s2, iters=0)


@pytest.mark.long  # ~30 s (a float64 closed-loop gradient); CI: the lap-time gradient below and test_sim's closed-loop FD checks; pytest -m long
def test_gradients_wrt_schedule_weights_match_central_differences(sc):
    """float64, encoder quantisation off, a short run: d(loss)/d(log-multiplier) = d/dw, for the
    gain, feed and feature-filter schedules and the filter's base bandwidth."""
    base = ij.default_scenario(quantize_encoders=False, feed_rate=150.0)
    w = {"k": np.linspace(-0.3, 0.3, 6), "Ks": np.linspace(0.2, -0.2, 6), "feed": np.linspace(-0.4, 0.4, 6),
         "filter": np.linspace(0.5, -0.5, 6)}
    s2 = S.with_feature_filter(S.apply(base, kind="both", weights=w, n_steps=60), 15.0)
    key = jax.random.key(3)
    names = ("schedule.k", "schedule.Ks", "schedule.feed", "schedule.filter", "feature_filter_bw")

    def f(theta):
        x = s2
        for n in names:
            x = tuning.set_path(x, n, jnp.exp(theta[n]))
        roll = sim._simulate(x, key)
        err = roll.f - roll.f_star
        return jnp.mean(jnp.sum(err * err, -1)) + S.penalty(x)

    th = {n: jnp.log(tuning.get_path(s2, n)) for n in names}
    vg = jax.jit(jax.value_and_grad(f))  # one compilation: the differences use its value
    g = vg(th)[1]

    def fj(t):
        return vg(t)[0]

    h = 1e-5
    for n in names:
        for j in ((1, 4) if th[n].ndim else (None,)):
            e = jnp.zeros(6).at[j].set(h) if j is not None else jnp.asarray(h, th[n].dtype)
            fd = (fj({**th, n: th[n] + e}) - fj({**th, n: th[n] - e})) / (2 * h)
            gj = g[n][j] if j is not None else g[n]
            np.testing.assert_allclose(float(gj), float(fd), rtol=1e-5, atol=1e-9, err_msg=f"{n}[{j}]")
        assert float(jnp.max(jnp.abs(g[n]))) > 0, n


def test_lap_time_gradient_matches_central_differences(sc):
    s2 = S.apply(sc, kind="feed", weights={"feed": np.linspace(-0.5, 0.5, 6)})

    def lap(logv, c):
        x = s2.replace(feed=s2.feed.replace(v=jnp.exp(logv)), schedule=s2.schedule.replace(feed=jnp.exp(c)))
        return S.lap_time(x)

    lv, c = jnp.log(s2.feed.v), jnp.log(s2.schedule.feed)
    gv, gc = jax.jit(jax.grad(lap, argnums=(0, 1)))(lv, c)
    lap = jax.jit(lap)
    # The lap time interpolates the 50 Hz samples: piecewise smooth, so the differences wobble at
    # the 1e-4 level with the step (measured: h = 1e-3 … 1e-6 gives −17.23 … −17.14 for −17.141).
    h = 1e-5
    np.testing.assert_allclose(float(gv), float((lap(lv + h, c) - lap(lv - h, c)) / (2 * h)), rtol=1e-3)
    np.testing.assert_allclose(float(gv), -float(S.lap_time(s2)), rtol=0.02)  # T ∝ 1/V (ramps aside)
    e = jnp.zeros(6).at[3].set(h)
    np.testing.assert_allclose(float(gc[3]), float((lap(lv, c + e) - lap(lv, c - e)) / (2 * h)), rtol=1e-2,
                               atol=1e-4)


def test_tune_names_and_starts_of_schedule_weights():
    # (tuning a schedule by name runs in the schedules study's quick level, tests/test_reproduce.py)
    s2 = S.apply(ij.default_scenario(feed_rate=150.0), kind="both", n_steps=120)
    assert tuning.default_gains(s2)[-4:] == ("schedule.k", "schedule.Ks", "schedule.Kb", "schedule.feed")
    assert S.schedule_names(ij.default_scenario(controller="pi").replace(schedule=s2.schedule)) == (
        "schedule.Kp", "schedule.Ki", "schedule.feed")
    # multi-start draws the gains only: the schedule weights start at their value in every start
    th = tuning._draw_starts({"smc.k": jnp.zeros(()), "schedule.k": jnp.zeros(6)}, 4, (1e-3, 3.0), 0,
                             fixed=("schedule.k",))
    assert np.all(np.asarray(th["schedule.k"]) == 0) and np.ptp(np.asarray(th["smc.k"])) > 0


@pytest.mark.parametrize("kwargs, what", [
    (dict(n_basis=0), "n_basis must be an integer in [1, 32]; got 0"),
    (dict(weights={"k": [np.nan] * 6}), "schedule weights['k'] must be finite"),
    (dict(weights={"k": [0.0] * 5}), "must have shape (6,)"),
    (dict(weights={"gain": [0.0] * 6}), "unknown name 'gain'"),
    (dict(eps=0.0), "schedule eps must be > 0 1/px; got 0.0"),
    (dict(kappa_range=(0.1, 0.05)), "kappa_range must be (lo, hi) with 0 <= lo < hi"),
    (dict(smooth_px=-1.0), "smooth_px must be >= 0 px"),
    (dict(kind="speed"), "kind must be one of 'gains', 'feed', 'both'; got 'speed'"),
])
def test_bad_schedule_input_names_the_field(sc, kwargs, what):
    with pytest.raises(ValueError) as e:
        S.make_schedule(sc.path, **kwargs)
    assert what in str(e.value)


def test_bad_use_is_refused_before_tracing(sc):
    with pytest.raises(ValueError, match="needs controller in"):
        S.apply(ij.default_scenario(controller="p"), kind="gains")
    with pytest.raises(ValueError, match="needs profile='scurve'"):
        S.apply(ij.default_scenario(profile="trapezoid"), kind="feed")
    with pytest.raises(TypeError, match="schedule must be None or a Schedule"):
        sim.validate_scenario(sc.replace(schedule="fast"))
    with pytest.raises(ValueError, match="max_contour_error must be a finite number > 0 px; got -1"):
        ij.tune(sc, steps=1, max_contour_error=-1)
    with pytest.raises(ValueError, match="max_contour_error runs one start"):
        ij.tune(sc, max_contour_error=1.0, starts=2, steps=1)
    with pytest.raises(ValueError, match="'feed.v' is tuned only with max_contour_error"):
        ij.tune(sc, steps=1, gains=("smc.k", "feed.v"))
    with pytest.raises(ValueError, match="have no effect"):
        ij.tune(sc, steps=1, gains=("schedule.k",))  # no schedule attached
    # a feed schedule whose command cannot finish in the horizon
    s2 = S.apply(sc, kind="feed")
    with pytest.raises(ValueError, match="shorter than the feed-rate profile"):
        sim.validate_scenario(s2.replace(feed=s2.feed.replace(v=s2.feed.v * 0.5)))


@pytest.mark.parametrize("argv, what", [
    (["--schedule", "speed"], "argument --schedule: invalid choice: 'speed'"),
    (["--max-contour-error", "0"], "--max-contour-error"),
    (["--feature-filter", "-2"], "--feature-filter"),
    (["--filter-kind", "lowpass"], "--filter-kind lowpass needs --feature-filter"),
])
def test_cli_tune_schedule_options_bad_input(argv, what, capsys):
    rc, err = run_cli(["tune", *argv], capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and what in lines[0], lines


def test_curvature_behind_is_a_causal_exponential_window(sc):
    sch = S.make_schedule(sc.path, kind="both", behind_px=40.0, grid=512)
    assert sch.n_weights == 12 and np.asarray(sch.k).shape == (12,)
    kap, beh = np.asarray(sch.kappa), np.asarray(sch.kappa_behind)
    L, g = float(sc.path.length), 512
    ds = L / g
    i = int(np.argmax(kap)) + 20  # 20 grid points past the sharpest point
    x = np.arange(g) * ds
    w = np.exp(-x / 40.0)
    direct = np.sum(kap[(i - np.arange(g)) % g] * w) / w.sum()  # only what lies behind point i
    np.testing.assert_allclose(beh[i % g], direct, rtol=1e-9)
    assert beh[i % g] > kap[i % g]  # the corner just passed still counts behind, not locally
    B = np.asarray(S._grid_basis(sch))
    assert B.shape == (512, 12)
    np.testing.assert_allclose(B[:, :6].sum(-1), 1.0) and np.testing.assert_allclose(B[:, 6:].sum(-1), 1.0)
    with pytest.raises(ValueError, match="behind_px must be >= 0 px"):
        S.make_schedule(sc.path, behind_px=-1.0)


def test_lap_time_of_a_lap_cut_by_the_horizon_keeps_growing(sc):
    # The minimum-lap-time tuner must not shorten lap 2 (and its errors) by slowing down until the
    # horizon cuts it: past the horizon the lap time runs on at the last speed, and the shortfall
    # is reported (and penalised by tune(max_contour_error=...)).
    s2 = S.apply(sc, kind="feed")
    assert float(S.horizon_shortfall(s2)) == 0.0
    laps = []
    for f in (1.0, 0.9, 0.8):
        s3 = s2.replace(feed=s2.feed.replace(v=s2.feed.v * f))  # the same horizon: cut when slower
        laps.append(float(S.lap_time(s3)))
        short = float(S.horizon_shortfall(s3))
        assert (short > 0) == (f < 1.0), (f, short)
    assert laps[0] < laps[1] < laps[2], laps
    np.testing.assert_allclose(laps[2] / laps[0], 1 / 0.8, rtol=0.05)  # T ∝ 1/V, ramps aside


def test_dual_update_is_projected_ascent_on_the_mean_constraint():
    assert tuning.dual_update(1.0, [0.3, 0.5], 0.4) == pytest.approx(1.0 + tuning.DUAL_LR * 0.0)
    assert tuning.dual_update(1.0, [0.6, 0.6], 0.4) == pytest.approx(1.0 + tuning.DUAL_LR * 0.5)
    assert tuning.dual_update(0.2, [0.1, 0.1], 0.4) == 0.0  # projected onto λ >= 0


def _min_time_run(eps):
    s = ij.make_scenario(feed_rate=240.0, laps=1)
    kw = dict(steps=2, n_seeds=2, val_seeds=2, test_seeds=2, val_every=1, lr=0.1, gains=("feed.v",), progress=False)
    return s, ij.tune(s, max_contour_error=eps, **kw)


@pytest.mark.long  # ~20-30 s (two tuner compiles); CI runs dual_update's closed form above
def test_min_lap_time_multiplier_drops_under_a_loose_bound_and_the_lap_gets_faster():
    # A bound far above the error: λ drops to ~0 after one dual step (λ ← max(0, λ + mean max/ε − 1))
    # and the lap gets faster (selected on validation). ε = 1e9, not 1e5: at 240 px/s the loop's
    # contour max is not smooth in the feed rate (float64, quantised encoders: central differences
    # at h = 1e-2 … 1e-5 give 1.8e4, 1.4e3, −3.2e5, 4.4e4 px per unit log v), and on an AVX-512 CPU
    # the first step's λ₀ = 1 term, 1e-5 of a per-seed gradient of ~3e6, outweighed the lap's −0.67:
    # Adam's momentum then slowed the feed for both steps.
    s, loose = _min_time_run(1e9)
    lam = loose.history["multiplier"]
    assert lam[0] < 1e-2 and all(x >= 0 for x in lam)
    assert float(S.lap_time(loose.scenario)) < float(S.lap_time(s)) and loose.best_step > 0


@pytest.mark.long  # ~25 s
def test_min_lap_time_multiplier_grows_under_a_tight_bound():
    _, tight = _min_time_run(1e-3)
    lam = np.asarray(tight.history["multiplier"])
    assert lam[0] > tuning.MULTIPLIER_START and np.all(np.diff(lam) > 0), lam


def test_study_moves_gains_filter_and_schedule_to_another_feed_rate_within_the_limits(sc):
    from ibvs_jax.studies.schedules import _moved

    w = np.array([0.3, 0.1, -0.2, -0.6, -0.9, -1.0])
    src = S.with_feature_filter(S.apply(sc.replace(smc=sc.smc.replace(k=jnp.asarray(5.0, sc.smc.k.dtype))),
                                        kind="both", weights={"feed": w, "k": w[::-1] * 0.5}), 2.0, "calibrating")
    dst = ij.default_scenario(feed_rate=90.0, quantize_encoders=False)
    out, lam_moved = _moved(src, dst)
    assert float(out.feed.v) == 90.0 and out.feature_filter == "calibrating"
    assert float(out.feature_filter_bw) == 2.0 and float(out.smc.k) == 5.0
    np.testing.assert_array_equal(np.asarray(out.schedule.k), np.asarray(src.schedule.k))
    # the feed weights only shrink (λ ∈ (0, 1]) and the result is within the limits at 90 px/s
    lf, lf0 = np.log(np.asarray(out.schedule.feed)), np.log(np.asarray(src.schedule.feed))
    lam = float(lf[0] / lf0[0])
    assert lam == pytest.approx(lam_moved, rel=1e-5)
    assert 0.0 < lam <= 1.0
    np.testing.assert_allclose(lf, lam * lf0, rtol=1e-5, atol=1e-8)
    ra, rj = S.limit_ratios(out)
    assert max(float(ra.max()), float(rj.max())) <= 1.0 + S.ACCEL_TOL + 1e-6
