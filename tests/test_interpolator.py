"""Feed-rate interpolator (ibvs_jax.interpolator), paper eq. 9–11, SPEC §2.3.

The path is a PH spline through 200 points of an ellipse sampled uniformly in
angle (so the parametric speed σ varies ~2×; perimeter ≈ 995 px). Profiles:
local stand-ins with closed forms (constant feed; a smooth, never-zero feed)
and ``ibvs_jax.feedrate.trapezoid``. References: closed-form arc-length
inversion (``parameter_at``), finite differences, ``jax.jvp``, observed order
of convergence.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ibvs_jax import interpolator as ip
from ibvs_jax._pytree import pytree_dataclass
from ibvs_jax.ph_spline import fit_closed

DT = 0.02  # s, the paper's 50 Hz visual rate


@pytree_dataclass
class ConstantProfile:
    """V(t) = v for all t ≥ 0 (no rest phases)."""

    v: jax.Array
    duration: jax.Array

    def distance(self, t):
        return self.v * t

    def velocity(self, t):
        return self.v * jnp.ones_like(t)

    def acceleration(self, t):
        return jnp.zeros_like(t)


@pytree_dataclass
class SmoothProfile:
    """V(t) = v (1 + ½ sin ωt): smooth, never zero, with closed-form D and A."""

    v: jax.Array
    omega: jax.Array
    duration: jax.Array

    def distance(self, t):
        return self.v * (t + 0.5 * (1.0 - jnp.cos(self.omega * t)) / self.omega)

    def velocity(self, t):
        return self.v * (1.0 + 0.5 * jnp.sin(self.omega * t))

    def acceleration(self, t):
        return 0.5 * self.v * self.omega * jnp.cos(self.omega * t)


def constant(v, duration=100.0, dtype=jnp.float64):
    return ConstantProfile(v=jnp.asarray(v, dtype), duration=jnp.asarray(duration, dtype))


def smooth(v=60.0, period=5.0, duration=100.0, dtype=jnp.float64):
    return SmoothProfile(
        v=jnp.asarray(v, dtype), omega=jnp.asarray(2 * np.pi / period, dtype), duration=jnp.asarray(duration, dtype)
    )


@pytest.fixture(scope="module")
def ellipse():
    th = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    pts = np.stack([320 + 200 * np.cos(th), 256 + 110 * np.sin(th)], axis=-1)
    return pts, fit_closed(pts)


def trapezoid_or_skip(length, v, a):
    feedrate = pytest.importorskip("ibvs_jax.feedrate")
    return feedrate.trapezoid(length, v, a)


def all_methods(sp, prof, n_steps, dt=DT):
    """Paths and arc/chord fluctuations of every method in one compiled call."""

    @jax.jit
    def run(sp, prof):
        out = {}
        for m in ip.METHODS:
            path = ip.interpolate(sp, prof, dt, n_steps, m)
            out[m] = (
                path,
                ip.feedrate_fluctuation(sp, prof, path),
                ip.feedrate_fluctuation(sp, prof, path, measure="chord"),
            )
        return out

    return run(sp, prof)


def check_ordering(res):
    arc = {m: (float(res[m][1].mean), float(res[m][1].max)) for m in ip.METHODS}
    assert arc["exact"][0] <= 1e-9 and arc["exact"][1] <= 1e-9, arc
    assert arc["taylor2"][0] * 10 <= arc["taylor1"][0], arc
    assert arc["rk4"][0] < arc["taylor2"][0], arc
    assert arc["taylor1"][0] > 1e-6  # the comparison is not vacuous
    return arc


# --------------------------------------------------------------------------- accuracy per method


def test_fluctuation_ordering_constant_feed(ellipse):
    _, sp = ellipse
    L = float(sp.length)
    n = int(L / (60.0 * DT))  # one lap at 60 px/s
    res = all_methods(sp, constant(60.0), n)
    check_ordering(res)
    # Exact: successive commands are V·dt apart along the curve, and ≈ V·dt as a chord
    # (the chord falls short of the arc by ≈ κ²Δs²/24 < 2e-5 here).
    path = res["exact"][0]
    chord = np.linalg.norm(np.diff(np.asarray(path.f_star), axis=0), axis=-1)
    np.testing.assert_allclose(chord, 60.0 * DT, rtol=1e-4)
    assert float(res["exact"][2].max) < 1e-4 and float(res["exact"][2].max) > 1e-9  # chord measure ≠ arc measure
    # Every command lies on the curve: its parameter maps back to the same point.
    np.testing.assert_allclose(np.asarray(sp.arc_length(path.xi)), 60.0 * np.asarray(path.t), atol=1e-9)


def test_fluctuation_ordering_smooth_feed(ellipse):
    _, sp = ellipse
    res = all_methods(sp, smooth(), 600)
    check_ordering(res)


def test_fluctuation_ordering_trapezoid(ellipse):
    _, sp = ellipse
    L = float(sp.length)
    prof = trapezoid_or_skip(2 * L, 60.0, 100.0)  # two laps, rest to rest
    n = int(np.ceil(float(prof.duration) / DT)) + 5
    res = all_methods(sp, prof, n)
    arc = check_ordering(res)
    path = res["exact"][0]
    # At the end (at rest after two laps) the command is back on the start knot.
    assert abs(float(path.xi[-1]) - 2 * sp.n_segments) < 1e-9
    np.testing.assert_allclose(np.asarray(path.f_star[-1]), np.asarray(sp.knots[0]), atol=1e-9)
    assert arc["taylor1"][1] > 0.5  # taylor1 does not move on the first step (V(0) = 0)


def test_observed_order_of_convergence(ellipse):
    """One-step error against the exact step: O(dt²) taylor1, O(dt³) taylor2, O(dt⁵) rk4."""
    _, sp = ellipse
    prof = smooth()
    ts = jnp.asarray([0.3, 1.7, 3.1, 4.4])
    xi0 = sp.parameter_at(prof.distance(ts))  # points on the exact trajectory
    methods = ("taylor1", "taylor2", "rk4")

    @jax.jit
    def errors(dt):
        exact = jax.vmap(lambda x, t: sp.parameter_at(prof.distance(t + dt)))(xi0, ts)
        return {m: jnp.abs(jax.vmap(lambda x, t: ip.step(sp, prof, x, t, dt, m))(xi0, ts) - exact) for m in methods}

    e1, e2 = errors(0.08), errors(0.04)
    for m, order in (("taylor1", 2), ("taylor2", 3), ("rk4", 5)):
        p = np.log2(np.mean(np.asarray(e1[m])) / np.mean(np.asarray(e2[m])))
        assert order - 0.5 < p < order + 0.7, (m, p)


def test_exact_step_matches_arc_length_inversion(ellipse):
    _, sp = ellipse
    prof = smooth()
    t = jnp.asarray(2.345)
    xi = sp.parameter_at(prof.distance(t))
    nxt = ip.step(sp, prof, xi, t, DT, "exact")
    np.testing.assert_allclose(float(sp.arc_length(nxt)), float(prof.distance(t + DT)), atol=1e-10)
    np.testing.assert_allclose(float(nxt), float(sp.parameter_at(prof.distance(t + DT))), atol=1e-11)


# --------------------------------------------------------------------------- command and laps


def test_laps_wrap(ellipse):
    pts, sp = ellipse
    n = 400
    v = float(sp.length) / (n * DT)  # exactly one lap in n steps
    run = jax.jit(lambda sp, prof: {m: ip.interpolate(sp, prof, DT, 2 * n + 1, m) for m in ("exact", "rk4")})
    out = run(sp, constant(v))
    path = out["exact"]
    N = sp.n_segments
    np.testing.assert_allclose(float(path.xi[n]), N, atol=1e-9)
    np.testing.assert_allclose(float(path.xi[2 * n]), 2 * N, atol=1e-9)
    np.testing.assert_allclose(np.asarray(path.f_star[n]), pts[0], atol=1e-9)
    np.testing.assert_allclose(np.asarray(path.f_star[2 * n]), pts[0], atol=1e-9)
    np.testing.assert_allclose(np.asarray(path.f_star[n : 2 * n]), np.asarray(path.f_star[:n]), atol=1e-8)
    assert np.all(np.diff(np.asarray(path.xi)) > 0)  # unwrapped, grows past N
    np.testing.assert_allclose(np.asarray(out["rk4"].f_star[n]), pts[0], atol=1e-3)


def test_f_star_dot_is_time_derivative_of_f_star(ellipse):
    _, sp = ellipse
    prof = smooth()
    dt = 1e-3
    path = jax.jit(lambda sp, prof: ip.interpolate(sp, prof, dt, 3000, "exact"))(sp, prof)
    f, fd = np.asarray(path.f_star), np.asarray(path.f_star_dot)
    central = (f[2:] - f[:-2]) / (2 * dt)
    np.testing.assert_allclose(central, fd[1:-1], rtol=0, atol=1e-5 * np.max(np.abs(fd)))
    # ḟ* is the unit tangent times the feed rate.
    np.testing.assert_allclose(np.linalg.norm(fd, axis=-1), np.asarray(prof.velocity(path.t)), rtol=1e-12)


def test_command_matches_jvp_of_exact_trajectory(ellipse):
    _, sp = ellipse
    prof = smooth()
    ts = jnp.linspace(0.05, 15.0, 40)

    def f_star(t):  # f*(t) = r(ξ(t)) with ξ(t) = s⁻¹(D(t)), differentiated exactly by jvp
        return sp.point(sp.parameter_at(prof.distance(t)))

    f, fdot = jax.jit(lambda t: jax.jvp(f_star, (t,), (jnp.ones_like(t),)))(ts)
    cf, cfd = ip.command(sp, prof, sp.parameter_at(prof.distance(ts)), ts)
    np.testing.assert_allclose(np.asarray(cf), np.asarray(f), atol=1e-12)
    np.testing.assert_allclose(np.asarray(cfd), np.asarray(fdot), rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------- transforms, dtype, errors


def test_gradient_wrt_feed_rate_matches_finite_difference(ellipse):
    _, sp = ellipse

    def final_point(v, method):
        path = ip.interpolate(sp, constant(v), DT, 50, method)
        return jnp.sum(path.f_star[-1] * jnp.asarray([1.0, 0.3]))

    for method in ("exact", "rk4", "taylor2"):
        g = float(jax.jit(jax.grad(final_point), static_argnums=1)(60.0, method))
        h = 1e-4
        fd = (float(final_point(60.0 + h, method)) - float(final_point(60.0 - h, method))) / (2 * h)
        assert np.isfinite(g)
        np.testing.assert_allclose(g, fd, rtol=1e-6, err_msg=method)


def test_jit_matches_eager(ellipse):
    _, sp = ellipse
    prof = smooth()
    eager = ip.interpolate(sp, prof, DT, 20, "taylor2")
    jitted = jax.jit(ip.interpolate, static_argnums=(3, 4))(sp, prof, DT, 20, "taylor2")
    for a, b in zip(eager, jitted):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=1e-12)
    assert jitted.t.shape == (20,) and jitted.f_star.shape == (20, 2) and float(jitted.xi[0]) == 0.0


def test_float32(ellipse):
    _, sp = ellipse
    sp32 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), sp)
    run = jax.jit(lambda sp, prof: ip.interpolate(sp, prof, DT, 300, "exact"))
    p32 = run(sp32, smooth(dtype=jnp.float32))
    p64 = run(sp, smooth())
    for a in p32:
        assert a.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(p32.f_star, np.float64), np.asarray(p64.f_star), atol=5e-3)
    np.testing.assert_allclose(np.asarray(p32.f_star_dot, np.float64), np.asarray(p64.f_star_dot), atol=5e-3)


def test_bad_arguments_raise(ellipse):
    _, sp = ellipse
    prof = constant(60.0)
    match = r"'taylor1', 'taylor2', 'rk4', 'exact'.*'euler'"
    with pytest.raises(ValueError, match=match):
        ip.step(sp, prof, 0.0, 0.0, DT, "euler")
    with pytest.raises(ValueError, match=match):
        ip.interpolate(sp, prof, DT, 10, "euler")
    with pytest.raises(ValueError, match="n_steps must be"):
        ip.interpolate(sp, prof, DT, 0, "exact")
    with pytest.raises(ValueError, match="dt must be > 0"):
        ip.interpolate(sp, prof, -0.02, 10, "exact")
    path = ip.interpolate(sp, prof, DT, 3, "exact")
    with pytest.raises(ValueError, match="measure must be one of"):
        ip.feedrate_fluctuation(sp, prof, path, measure="area")
    with pytest.raises(ValueError, match="at least 2 samples"):
        ip.feedrate_fluctuation(sp, prof, ip.interpolate(sp, prof, DT, 1, "exact"))
