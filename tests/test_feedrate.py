"""Tests for ibvs_jax.feedrate: trapezoid and S-curve rest-to-rest profiles.

References: ruckig (time-optimal jerk-limited 1-DOF trajectories), the
trapezoid's closed form, finite differences, and invariants (limits, monotone
distance, boundary values, continuity).
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from ruckig import InputParameter, Result, Ruckig, Trajectory

from ibvs_jax import feedrate as fr

# ----------------------------------------------------------------- references


def ruckig_traj(length: float, v: float, a: float, j: float) -> Trajectory:
    """ruckig's time-optimal rest-to-rest 1-DOF trajectory."""
    inp = InputParameter(1)
    inp.current_position = [0.0]
    inp.current_velocity = [0.0]
    inp.current_acceleration = [0.0]
    inp.target_position = [float(length)]
    inp.target_velocity = [0.0]
    inp.target_acceleration = [0.0]
    inp.max_velocity = [float(v)]
    inp.max_acceleration = [float(a)]
    inp.max_jerk = [float(j)]
    otg = Ruckig(1)
    traj = Trajectory(1)
    result = otg.calculate(inp, traj)
    assert result == Result.Working, result
    return traj


def case_reference(length, v, a, j):
    """Case 1..4 from the textbook conditions, in numpy (independent of the module)."""
    length, v, a, j = (np.asarray(x, np.float64) for x in (length, v, a, j))
    a_first = v >= a**2 / j
    l_v = np.where(a_first, v * (v / a + a / j), 2 * v * np.sqrt(v / j))
    return np.where(length >= l_v, np.where(a_first, 1, 2), np.where(length >= 2 * a**3 / j**2, 3, 4))


def log_uniform(rng, lo, hi, n):
    return np.exp(rng.uniform(np.log(lo), np.log(hi), n))


def random_limits(n, seed):
    """(L, v, a, j) log-uniform over a few decades so all four cases occur."""
    rng = np.random.default_rng(seed)
    return (
        log_uniform(rng, 1.0, 3000.0, n),  # px
        log_uniform(rng, 1.0, 300.0, n),  # px/s
        log_uniform(rng, 1.0, 3000.0, n),  # px/s²
        log_uniform(rng, 1.0, 1e5, n),  # px/s³
    )


# Points exactly on case boundaries (a = 200, j = 2000: a²/j = 20, 2a³/j² = 4).
BOUNDARY_LIMITS = np.array(
    [
        [4.0, 20.0, 200.0, 2000.0],  # triple point: v = a²/j, L = L_v = L_a
        [2080.0, 20.0, 200.0, 2000.0],  # v = a²/j, cruising
        [60.0 * (0.3 + 0.1), 60.0, 200.0, 2000.0],  # L = L_v, case (i)/(iii)
        [4.0, 60.0, 200.0, 2000.0],  # L = L_a, case (iii)/(iv)
        [2 * 10.0 * math.sqrt(10.0 / 2000.0), 10.0, 200.0, 2000.0],  # L = L_v, case (ii)/(iv)
    ]
)


# ---------------------------------------------------------- batched evaluation

# (L, v, a, j) well inside each case region.
CASE_LIMITS = {
    1: (2080.0, 60.0, 200.0, 2000.0),  # a²/j = 20 < v, L ≫ L_v = 24
    2: (2080.0, 60.0, 200.0, 500.0),  # a²/j = 80 > v
    3: (50.0, 60.0, 20.0, 2000.0),  # L < L_v = 180.6, L > L_a = 0.004
    4: (1.0, 60.0, 200.0, 2000.0),  # L < L_v = 24, L < L_a = 4
}
# (L, v, a, unused j): cruise, triangle.
TRAPEZOID_LIMITS = {1: (2080.0, 60.0, 200.0, 1.0), 3: (10.0, 60.0, 200.0, 1.0)}

CHUNK = 1 << 14  # every batched evaluation runs in chunks of one shape: one compile per kind/dtype


def _make(kind, x):
    """Profile from x = (L, v, a, j); the trapezoid ignores j."""
    return fr.scurve(x[0], x[1], x[2], x[3]) if kind == "scurve" else fr.trapezoid(x[0], x[1], x[2])


@partial(jax.jit, static_argnums=0)
def _eval_chunk(kind, x, t):
    """One profile per row of x (CHUNK, 4), evaluated at t (CHUNK,) (built inside jit)."""

    def one(xi, ti):
        p = _make(kind, xi)
        fields = jnp.stack([p.duration, p.distance(ti), p.velocity(ti), p.acceleration(ti), p.jerk(ti)])
        return fields, p.switch_times, p.case

    return jax.vmap(one)(x, t)


def ev(kind, lim, t, dtype=np.float64):
    """Evaluate profiles lim (N, 4) at times t (N, M); dict of numpy arrays.

    duration (N,), case (N,), switch (N, n_phases + 1), s, v, a, jerk (N, M).
    """
    lim = np.asarray(lim, np.float64)
    t = np.asarray(t, np.float64)
    n, m = t.shape
    x = np.repeat(lim, m, axis=0)
    tf = t.reshape(-1)
    pad = -len(tf) % CHUNK
    x = np.concatenate([x, np.ones((pad, 4))]).astype(dtype)
    tf = np.concatenate([tf, np.zeros(pad)]).astype(dtype)
    outs = [_eval_chunk(kind, x[k : k + CHUNK], tf[k : k + CHUNK]) for k in range(0, len(tf), CHUNK)]
    fields, switch, case = (np.concatenate([np.asarray(o[i]) for o in outs])[: n * m] for i in range(3))
    fields = fields.reshape(n, m, 5)
    out = dict(duration=fields[:, 0, 0], case=case.reshape(n, m)[:, 0], switch=switch.reshape(n, m, -1)[:, 0])
    out.update({k: fields[..., i] for i, k in enumerate(("s", "v", "a", "jerk"), start=1)})
    return out


def stack_limits(length, v, a, j=None):
    return np.stack([length, v, a, np.ones_like(length) if j is None else j], axis=1)


def durations_of(kind, lim):
    return ev(kind, lim, np.zeros((len(lim), 1)))["duration"]


# ------------------------------------------------------------- ruckig oracle


def near_boundary_limits(n, seed):
    """3n limits within ±3 % of a case boundary: v ≈ a²/j, L ≈ L_v, L ≈ L_a."""
    rng = np.random.default_rng(seed)
    length, v, a, j = random_limits(3 * n, seed)
    f = np.exp(rng.uniform(-0.03, 0.03, 3 * n))
    first, second, third = slice(0, n), slice(n, 2 * n), slice(2 * n, 3 * n)
    j[first] = a[first] ** 2 / (f[first] * v[first])  # v ≈ a²/j
    # L ≈ L_a needs a²/j < v (a reached before v): a²/j = v/u, u in [2, 100].
    j[third] = a[third] ** 2 / v[third] * log_uniform(rng, 2.0, 100.0, n)
    a_first = v >= a**2 / j
    l_v = np.where(a_first, v * (v / a + a / j), 2 * v * np.sqrt(v / j))
    length[first] = 3 * l_v[first]  # cruising
    length[second] = f[second] * l_v[second]
    length[third] = f[third] * 2 * a[third] ** 3 / j[third] ** 2
    return length, v, a, j


def test_scurve_duration_matches_ruckig_all_cases():
    length, v, a, j = random_limits(300, seed=0)
    # Then rows near and exactly on the case boundaries (case choice matters there).
    extra = np.concatenate([np.stack(near_boundary_limits(30, seed=11), axis=1), BOUNDARY_LIMITS])
    length, v, a, j = (np.concatenate([x, extra[:, k]]) for k, x in enumerate((length, v, a, j)))
    ref = np.array([ruckig_traj(*row).duration for row in zip(length, v, a, j)])
    out = ev("scurve", stack_limits(length, v, a, j), np.zeros((len(length), 1)))
    dur, case = out["duration"], out["case"]
    counts = {c: int(np.sum(case[:300] == c)) for c in (1, 2, 3, 4)}
    print(f"S-curve cases hit (i..iv): {counts}; max |T - T_ruckig| = {np.max(np.abs(dur - ref)):.3e} s")
    for c in (1, 2, 3, 4):
        assert counts[c] >= 10, f"case {c} hit only {counts[c]} times: {counts}"
    # Away from exact boundaries the module's case must match the textbook conditions.
    ref_case = case_reference(length, v, a, j)
    np.testing.assert_array_equal(case[:-5], ref_case[:-5])
    assert len(set(ref_case[300:-5])) == 4  # the near-boundary rows straddle all boundaries
    np.testing.assert_allclose(dur, ref, rtol=0, atol=1e-8)
    # Total time is the sum of the 7 phases 4 Tj + 2 Ta + Tv, all ≥ 0.
    assert np.all(np.diff(out["switch"], axis=-1) >= 0)


def test_scurve_states_match_ruckig_at_sampled_times():
    length, v, a, j = random_limits(120, seed=1)
    frac = np.concatenate([np.linspace(0.0, 1.0, 21), np.random.default_rng(2).uniform(0, 1, 20)])
    refs = [ruckig_traj(*row) for row in zip(length, v, a, j)]
    t = np.array([[f * r.duration for f in frac] for r in refs])
    ref = np.array([[r.at_time(tk) for tk in row] for r, row in zip(refs, t)])[..., 0]  # (N, M, 3)
    out = ev("scurve", stack_limits(length, v, a, j), t)
    for k, key, scale in ((0, "s", length), (1, "v", v), (2, "a", a)):
        err = np.abs(out[key] - ref[..., k]) / scale[:, None]
        assert err.max() < 1e-7, (key, err.max())


def test_scurve_known_values():
    # Case (i): T = L/v + v/a + a/j.
    p = fr.scurve(2080.0, 60.0, 200.0, 2000.0)
    assert int(p.case) == 1
    assert float(p.duration) == pytest.approx(2080 / 60 + 60 / 200 + 200 / 2000, rel=1e-14)
    np.testing.assert_allclose(p.phase_durations[:3], [0.1, 0.2, 0.1], rtol=1e-12)
    assert float(p.velocity(10.0)) == pytest.approx(60.0, rel=1e-14)
    # Case (iv): L = 2 j Tj³ with Tj = 0.05 s: T = 4 Tj, peak velocity j Tj².
    p = fr.scurve(2 * 2000.0 * 0.05**3, 60.0, 200.0, 2000.0)
    assert int(p.case) == 4
    assert float(p.duration) == pytest.approx(0.2, rel=1e-13)
    assert float(p.peak_velocity) == pytest.approx(2000.0 * 0.05**2, rel=1e-12)
    # Paper default feed rate, 2 laps of ~1040 px.
    p = fr.scurve(2 * 1040.0, 60.0, 600.0, 6000.0)
    assert float(p.peak_velocity) == pytest.approx(60.0, rel=1e-14)


# -------------------------------------------------------------- trapezoid


def test_trapezoid_matches_closed_form():
    length, v, a, _ = random_limits(300, seed=3)
    closed = np.where(length >= v**2 / a, length / v + v / a, 2 * np.sqrt(length / a))
    lim = stack_limits(length, v, a)
    out = ev("trapezoid", lim, np.zeros((len(length), 1)))
    np.testing.assert_allclose(out["duration"], closed, rtol=1e-13)
    case = out["case"]
    np.testing.assert_array_equal(case, np.where(length >= v**2 / a, 1, 3))
    assert 30 < np.sum(case == 3) < 270  # both cruise and triangular moves sampled
    # Peak velocity min(v, sqrt(L a)) at mid-move.
    mid = ev("trapezoid", lim, out["duration"][:, None] / 2)
    np.testing.assert_allclose(mid["v"][:, 0], np.minimum(v, np.sqrt(length * a)), rtol=1e-12)


def test_trapezoid_is_ruckig_limit_of_huge_jerk():
    # With jerk j, ruckig needs at most a/j longer than the trapezoid (case (i)
    # exactly a/j; shorter moves less).
    length, v, a, _ = random_limits(40, seed=4)
    j = 1e6 * a
    ref = np.array([ruckig_traj(*row).duration for row in zip(length, v, a, j)])
    trap = durations_of("trapezoid", stack_limits(length, v, a))
    assert np.all(ref >= trap - 1e-9)
    assert np.all(ref - trap <= a / j + 1e-9)
    # ... and the S-curve tends to the trapezoid the same way.
    np.testing.assert_allclose(durations_of("scurve", stack_limits(length, v, a, j)), ref, atol=1e-8, rtol=0)


# ------------------------------------------------------------- invariants


@pytest.mark.parametrize("kind", ["scurve", "trapezoid"])
def test_limits_monotone_and_boundary_values(kind):
    length, v, a, j = random_limits(100, seed=5)
    n_t = 4001
    lim = stack_limits(length, v, a, j)
    dur = durations_of(kind, lim)
    # Dense sampling on [-0.05 T, 1.05 T] plus the exact ends.
    frac = np.concatenate([np.linspace(-0.05, 1.05, n_t), [0.0, 1.0]])
    t = dur[:, None] * frac[None, :]
    out = ev(kind, lim, t)
    s, vel, acc, jerk = (out[k] for k in ("s", "v", "a", "jerk"))
    tol = 1e-10
    assert np.all(np.abs(vel) <= v[:, None] * (1 + tol))
    assert np.all(np.abs(acc) <= a[:, None] * (1 + tol))
    if kind == "scurve":
        assert np.all(np.abs(jerk) <= j[:, None] * (1 + tol))
        assert np.all(np.isin(jerk / j[:, None], [-1.0, 0.0, 1.0]))
    else:
        assert np.all(jerk == 0)
    assert np.all(vel >= 0)
    ds = np.diff(s[:, :n_t], axis=1)
    assert np.all(ds >= -1e-12 * length[:, None])
    # Exact ends and clamping outside [0, T].
    np.testing.assert_array_equal(s[:, -2], 0.0)
    np.testing.assert_allclose(s[:, -1], length, rtol=1e-15)
    before, after = frac[:n_t] < 0, frac[:n_t] > 1
    assert np.all(s[:, :n_t][:, before] == 0) and np.all(vel[:, :n_t][:, before] == 0)
    assert np.all(acc[:, :n_t][:, before] == 0) and np.all(jerk[:, :n_t][:, before] == 0)
    np.testing.assert_array_equal(s[:, :n_t][:, after], np.broadcast_to(length[:, None], s[:, :n_t][:, after].shape))
    assert np.all(vel[:, :n_t][:, after] == 0) and np.all(acc[:, :n_t][:, after] == 0)
    assert np.all(jerk[:, :n_t][:, after] == 0)
    np.testing.assert_array_equal(vel[:, -2:], 0.0)


@pytest.mark.parametrize("kind", ["scurve", "trapezoid"])
def test_derivatives_match_finite_differences(kind):
    length, v, a, j = random_limits(60, seed=6)
    lim = stack_limits(length, v, a, j)
    dur = durations_of(kind, lim)
    rng = np.random.default_rng(7)
    t = dur[:, None] * rng.uniform(0.0, 1.0, (len(length), 50))
    h = 1e-6 * dur[:, None]
    both = ev(kind, np.concatenate([lim] * 3), np.concatenate([t, t - h, t + h]))
    n = len(lim)
    mid, lo, hi = ({k: x[i * n : (i + 1) * n] for k, x in both.items()} for i in range(3))
    fd_v = (hi["s"] - lo["s"]) / (2 * h)
    fd_a = (hi["v"] - lo["v"]) / (2 * h)
    np.testing.assert_allclose(fd_v, mid["v"], rtol=0, atol=1e-6 * v.max())
    # Away from the switch times (where a (trapezoid) or jerk (S-curve) jumps).
    sw = mid["switch"]
    far = np.min(np.abs(t[:, :, None] - sw[:, None, :]), axis=-1) > 2 * h
    assert far.mean() > 0.9
    err_a = np.abs(fd_a - mid["a"]) / a[:, None]
    assert np.all(err_a[far] < 1e-5), np.max(err_a[far])
    if kind == "scurve":
        fd_j = (hi["a"] - lo["a"]) / (2 * h)
        err_j = np.abs(fd_j - mid["jerk"]) / j[:, None]
        assert np.all(err_j[far] < 1e-5), np.max(err_j[far])
    # AD w.r.t. t agrees with the analytic derivatives (first half and mirrored half).
    x = np.asarray(CASE_LIMITS[1])
    ts = np.linspace(0.0, 0.999 * durations_of(kind, x[None])[0], 97)
    grads = _time_grads(jnp.asarray(x), jnp.asarray(ts))
    ds, dv = grads[0:2] if kind == "scurve" else grads[2:4]
    y = ev(kind, x[None], ts[None])
    np.testing.assert_allclose(ds, y["v"][0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(dv[1:], y["a"][0, 1:], atol=1e-9)


@jax.jit
def _time_grads(x, ts):
    """d/dt of distance and velocity (AD) for both kinds."""
    out = []
    for kind in ("scurve", "trapezoid"):
        p = _make(kind, x)
        out += [jax.vmap(jax.grad(p.distance))(ts), jax.vmap(jax.grad(p.velocity))(ts)]
    return out


def test_scurve_velocity_and_acceleration_continuous():
    length, v, a, j = random_limits(100, seed=8)
    lim = stack_limits(length, v, a, j)
    base = ev("scurve", lim, np.zeros((len(lim), 1)))
    sw, dur = base["switch"], base["duration"]
    delta = 1e-7 * dur[:, None]
    left = ev("scurve", lim, sw - delta)
    right = ev("scurve", lim, sw + delta)
    # With |jerk| ≤ j: |Δa| ≤ 2 j δ and |ΔV| ≤ 2 a δ across an interval 2δ.
    d_acc = np.abs(right["a"] - left["a"])
    d_vel = np.abs(right["v"] - left["v"])
    assert np.all(d_acc <= 2 * j[:, None] * delta * (1 + 1e-6) + 1e-9 * a[:, None])
    assert np.all(d_vel <= 2 * a[:, None] * delta * (1 + 1e-6) + 1e-9 * v[:, None])
    # The same check detects the trapezoid's acceleration jump (so it can fail).
    t_sw = ev("trapezoid", lim, np.zeros((len(lim), 1)))["switch"][:, 1:2]
    jump = np.abs(ev("trapezoid", lim, t_sw + delta[:, :1])["a"] - ev("trapezoid", lim, t_sw - delta[:, :1])["a"])
    assert np.all(jump >= 0.99 * a[:, None])


# -------------------------------------------------------------- gradients


@partial(jax.jit, static_argnums=0)
def quantities(kind, x, ts):
    """[T, s(ts), V(ts)] of the profile built (inside jit) from x = (L, v, a, j)."""
    p = _make(kind, x)
    return jnp.concatenate([p.duration[None], p.distance(ts), p.velocity(ts)])


# Reverse mode: row k is jax.grad of output k (duration, distance(t_i), velocity(t_i)).
jac_quantities = jax.jit(jax.jacrev(quantities, argnums=1), static_argnums=0)


def _midpoints(switch, n=7):
    """Midpoints of the non-empty phases, padded to n (fixed shape: one compile)."""
    sw = np.asarray(switch)
    mids = 0.5 * (sw[:-1] + sw[1:])
    mids = mids[np.diff(sw) > 1e-3 * sw[-1]]
    return np.resize(mids, n)


def _check_grads_against_fd(kind, lim):
    """AD Jacobian of [T, s(ts), V(ts)] w.r.t. (L, v, a, j) vs central differences."""
    lim = np.asarray(lim, np.float64)
    ts = _midpoints(ev(kind, lim[None], np.zeros((1, 1)))["switch"][0])
    jac = np.asarray(jac_quantities(kind, jnp.asarray(lim), jnp.asarray(ts)))
    h = 1e-6 * lim
    xs = np.concatenate([lim + np.diag(h), lim - np.diag(h)])
    out = ev(kind, xs, np.broadcast_to(ts, (8, len(ts))))
    vals = np.concatenate([out["duration"][:, None], out["s"], out["v"]], axis=1)
    fd = ((vals[:4] - vals[4:]) / (2 * h[:, None])).T
    assert np.all(np.isfinite(jac))
    scale = np.abs(fd).max(axis=1, keepdims=True) + 1e-12
    np.testing.assert_allclose(jac / scale, fd / scale, atol=1e-6)
    np.testing.assert_allclose(jac[0], fd[0], rtol=1e-6, atol=1e-10)
    return jac


@pytest.mark.parametrize("case", [1, 2, 3, 4])
def test_scurve_gradients_match_finite_differences(case):
    lim = CASE_LIMITS[case]
    assert int(fr.scurve(*lim).case) == case
    jac = _check_grads_against_fd("scurve", lim)  # columns: d/dL, d/dv, d/da, d/dj
    if case == 1:  # T = L/v + v/a + a/j
        L, v, a, j = lim
        np.testing.assert_allclose(jac[0], [1 / v, -L / v**2 + 1 / a, -v / a**2 + 1 / j, -a / j**2], rtol=1e-10)
    if case == 2:  # nothing depends on a
        np.testing.assert_array_equal(jac[:, 2], 0.0)
    if case == 4:  # nothing depends on v or a
        np.testing.assert_array_equal(jac[:, 1:3], 0.0)


@pytest.mark.parametrize("case", [1, 3])
def test_trapezoid_gradients_match_finite_differences(case):
    lim = TRAPEZOID_LIMITS[case]
    assert int(fr.trapezoid(*lim[:3]).case) == case
    jac = _check_grads_against_fd("trapezoid", lim)
    L, v, a, _ = lim
    np.testing.assert_array_equal(jac[:, 3], 0.0)  # no jerk limit
    if case == 1:  # T = L/v + v/a
        np.testing.assert_allclose(jac[0, :3], [1 / v, -L / v**2 + 1 / a, -v / a**2], rtol=1e-10)
    else:  # T = 2 sqrt(L/a)
        np.testing.assert_allclose(jac[0, :3], [1 / math.sqrt(L * a), 0.0, -math.sqrt(L) / a**1.5], rtol=1e-10)


def _sum_fields(x, t):
    """Sum of T, s(t), V(t), A(t) of both profiles built from x = (L, v, a, j)."""
    p = fr.scurve(x[0], x[1], x[2], x[3])
    q = fr.trapezoid(x[0], x[1], x[2])
    total = p.duration + q.duration
    for prof in (p, q):
        total = total + jnp.sum(prof.distance(t) + prof.velocity(t) + prof.acceleration(t))
    return total


# A NaN or inf in any partial derivative makes the gradient of the sum non-finite.
_grad_fields = jax.jit(jax.vmap(jax.grad(_sum_fields, argnums=(0, 1))))


def test_gradients_finite_everywhere():
    # Exactly on case boundaries, at every switch time, at t = 0, T/2, T and outside.
    rows = np.concatenate([BOUNDARY_LIMITS, np.stack(random_limits(20, seed=9), axis=1)])
    zeros = np.zeros((len(rows), 1))
    sw = np.concatenate([ev("scurve", rows, zeros)["switch"], ev("trapezoid", rows, zeros)["switch"]], axis=1)
    t = np.concatenate([sw, -1.0 + 0 * sw[:, :1], 0.5 * sw[:, 7:8], sw[:, 7:8] + 1.0], axis=1)
    gx, gt = _grad_fields(jnp.asarray(rows), jnp.asarray(t))
    assert gx.shape == rows.shape and gt.shape == t.shape
    assert np.all(np.isfinite(np.asarray(gx)))
    assert np.all(np.isfinite(np.asarray(gt)))
    # Not trivially zero: the duration depends on the limits.
    assert np.all(np.abs(np.asarray(gx)[:, 0]) > 0)


def test_safe_roots_have_finite_gradients_at_zero():
    for fn in (fr._safe_sqrt, fr._safe_cbrt):
        g = jax.jit(jax.vmap(jax.grad(fn)))(jnp.array([0.0, -1.0, 8.0]))
        np.testing.assert_array_equal(np.isfinite(g), True)
        assert float(g[0]) == 0.0 and float(g[1]) == 0.0 and float(g[2]) > 0
        np.testing.assert_allclose(fn(jnp.array([0.0, 4.0])), [0.0, 2.0 if fn is fr._safe_sqrt else 4.0 ** (1 / 3)])


# ---------------------------------------------------- transforms and dtypes


def test_jit_vmap_over_t_and_limits():
    p = fr.scurve(2080.0, 60.0, 200.0, 2000.0)
    t = jnp.linspace(-1.0, float(p.duration) + 1.0, 301).reshape(7, 43)
    eager = p.distance(t)
    assert eager.shape == (7, 43)
    np.testing.assert_allclose(jax.jit(lambda pp, tt: pp.distance(tt))(p, t), eager, rtol=1e-15, atol=1e-12)
    np.testing.assert_allclose(jax.vmap(p.distance)(t.ravel()).reshape(7, 43), eager, rtol=1e-15, atol=1e-12)
    assert p.velocity(3.0).shape == () and p.acceleration(np.zeros((2, 0))).shape == (2, 0)
    # vmap over the limits (profiles built inside, ev) equals a loop of eager profiles.
    lim = np.stack(random_limits(5, seed=10), axis=1)
    tt = np.linspace(0.0, 5.0, 11)
    batched = ev("scurve", lim, np.broadcast_to(tt, (5, 11)))
    for row, s_b, v_b in zip(lim, batched["s"], batched["v"]):
        q = fr.scurve(*row)
        np.testing.assert_allclose(q.distance(tt), s_b, rtol=1e-14, atol=1e-12)
        np.testing.assert_allclose(q.velocity(tt), v_b, rtol=1e-14, atol=1e-12)
    # A Profile passes through jit as a pytree; kind is static.
    q = jax.jit(lambda pp: pp.replace(v=2 * pp.v))(fr.trapezoid(5.0, 1.0, 2.0))
    assert q.kind == "trapezoid" and jnp.isinf(q.j) and float(q.v) == 2.0


@pytest.mark.parametrize("kind", ["scurve", "trapezoid"])
def test_float32_close_to_float64(kind):
    lim = np.array(CASE_LIMITS[1] if kind == "scurve" else TRAPEZOID_LIMITS[1])
    t32 = np.linspace(0.0, 35.2, 2001, dtype=np.float32)
    t64 = t32.astype(np.float64)  # same times: compares the arithmetic only
    ends32 = ev(kind, lim[None], np.zeros((1, 1)), dtype=np.float32)
    y32 = ev(kind, lim[None], t32[None], dtype=np.float32)
    y64 = ev(kind, lim[None], t64[None])
    assert y32["s"].dtype == np.float32 and y64["s"].dtype == np.float64
    sw32, sw64 = y32["switch"][0], y64["switch"][0]
    np.testing.assert_allclose(sw32, sw64, rtol=1e-6)
    # Away from switch times (float32 rounding of a switch time moves a jump).
    far = np.min(np.abs(t64[:, None] - sw64[None, :]), axis=1) > 1e-3
    err = [np.abs(y32[k][0].astype(np.float64) - y64[k][0])[far].max() / lim[i] for i, k in enumerate("sva")]
    print(f"{kind}: float32 vs float64 max rel error (s/L, V/v, A/a): {err}")
    # Float32 switch times are off by ~ulp(T), which moves V by ~a·ulp(T) and A
    # by ~j·ulp(T); positions are good to a few ulp(L).
    ulp_t = float(np.spacing(np.float32(sw64[-1])))
    jmax = lim[3] if kind == "scurve" else 0.0
    tol = [4 * float(np.spacing(np.float32(lim[0]))) / lim[0], 4 * lim[2] * ulp_t / lim[1], 4 * jmax * ulp_t / lim[2] + 1e-6]
    assert sw64[-1] > 30 and all(e < tl for e, tl in zip(err, tol)), (err, tol)
    end = ev(kind, lim[None], ends32["duration"][:, None], dtype=np.float32)
    assert end["s"][0, 0] == np.float32(lim[0]) and end["v"][0, 0] == 0.0


def test_default_dtype_float32_without_x64():
    with jax.enable_x64(False):
        p = fr.scurve(2080.0, 60.0, 200.0, 2000.0)  # python floats -> default float32
        assert p.duration.dtype == jnp.float32 and p.distance(3.0).dtype == jnp.float32
        assert float(p.duration) == pytest.approx(2080 / 60 + 0.4, rel=1e-6)
        g = jax.jit(jax.grad(lambda v: fr.scurve(2080.0, v, 200.0, 2000.0).distance(20.0)))(60.0)
        assert g.dtype == jnp.float32 and np.isfinite(g)
        assert fr.trapezoid(10, 2, 3).duration.dtype == jnp.float32  # ints -> float


# -------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    "arg, value, match",
    [
        ("length", 0.0, r"feedrate length must be > 0 px; got 0.0"),
        ("length", -5.0, r"feedrate length must be > 0 px; got -5.0"),
        ("length", float("nan"), r"feedrate length must be finite; got nan"),
        ("v", -1.0, r"feedrate v must be > 0 px/s; got -1.0\."),
        ("v", 0, r"feedrate v must be > 0 px/s; got 0.0"),
        ("v", float("inf"), r"feedrate v must be finite; got inf"),
        ("a", 0.0, r"feedrate a must be > 0 px/s²; got 0.0"),
        ("a", float("-inf"), r"feedrate a must be finite"),
        ("j", -2.0, r"feedrate j must be > 0 px/s³; got -2.0"),
        ("j", float("nan"), r"feedrate j must be finite"),
        ("v", "60", r"feedrate v must be a real number in px/s; got '60'"),
        ("a", None, r"feedrate a must be a real number in px/s²; got None"),
        ("j", True, r"feedrate j must be a real number"),
        ("length", 1 + 2j, r"feedrate length must be a real number"),
        ("v", [60.0, 30.0], r"feedrate v must be a scalar \(px/s\); got shape \(2,\)"),
        ("v", np.array([-1.0]), r"feedrate v must be a scalar"),
    ],
)
def test_bad_inputs_raise(arg, value, match):
    kw = dict(length=100.0, v=60.0, a=200.0, j=2000.0)
    kw[arg] = value
    with pytest.raises(ValueError, match=match):
        fr.scurve(**kw)
    if arg != "j":
        with pytest.raises(ValueError, match=match):
            fr.trapezoid(kw["length"], kw["v"], kw["a"])


def test_wrong_type_is_also_type_error():
    with pytest.raises(TypeError, match="feedrate v must be a real number"):
        fr.scurve(100.0, "fast", 200.0, 2000.0)


def test_validation_skipped_for_tracers_and_make_profile():
    # Traced limits build fine (no Python check on tracer values).
    d = jax.jit(lambda v: fr.scurve(100.0, v, 200.0, 2000.0).duration)(jnp.float64(60.0))
    assert np.isfinite(d)
    # make_profile dispatches by name and validates the kind.
    assert fr.make_profile("trapezoid", 10.0, 1.0, 1.0).kind == "trapezoid"
    p = fr.make_profile("scurve", 10.0, 1.0, 1.0, 1.0)
    assert float(p.duration) == pytest.approx(ruckig_traj(10.0, 1.0, 1.0, 1.0).duration, abs=1e-8)
    with pytest.raises(ValueError, match="feedrate kind must be one of 'trapezoid', 'scurve'; got 'linear'"):
        fr.make_profile("linear", 10.0, 1.0, 1.0, 1.0)
