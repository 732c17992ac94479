"""Lap-2 metrics: the contour error is a true closest-point distance (issue 4)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ibvs_jax as ij
from ibvs_jax import metrics, sim


@pytest.fixture(scope="module")
def spline():
    return sim.default_path()


@jax.jit
def _dense_min_distance(spl, f, s_lo):
    s = s_lo + jnp.linspace(0.0, 30.0, 60001)  # 2000 samples per segment over 30 segments
    return jnp.min(jnp.linalg.norm(spl.point(s) - f, axis=-1))


def _brute_force_distance(spl, f, s_lo, s_hi):
    assert s_hi - s_lo <= 40.0
    return float(_dense_min_distance(spl, jnp.asarray(f), jnp.asarray(float(s_lo))))


def test_contour_distance_matches_brute_force(spline):
    rng = np.random.default_rng(0)
    N = spline.n_segments
    s_true = rng.uniform(0, 2 * N, 60)  # both laps (unwrapped parameters)
    r = np.asarray(spline.point(jnp.asarray(s_true)))
    d1 = np.asarray(spline.derivative(jnp.asarray(s_true)))
    normal = np.stack([-d1[:, 1], d1[:, 0]], 1) / np.linalg.norm(d1, axis=1, keepdims=True)
    offset = rng.uniform(-3.0, 3.0, 60)
    f = r + offset[:, None] * normal + rng.normal(0, 0.3, (60, 2))
    s0 = s_true + rng.uniform(-4.0, 4.0, 60)  # the interpolator's ξ is off by a few segments
    d = np.asarray(metrics.contour_distance(spline, jnp.asarray(f), jnp.asarray(s0)))
    for i in range(60):
        ref = _brute_force_distance(spline, f[i], s_true[i] - 15, s_true[i] + 15)
        assert abs(d[i] - ref) < 1e-3, (i, d[i], ref)
    # the sharpest corner, points on its inside and outside
    kap = np.abs(np.asarray(spline.curvature(jnp.linspace(0, N, 20 * N))))
    s_c = float(np.argmax(kap)) / 20
    for off in (-4.0, -1.0, 1.0, 4.0):
        rc = np.asarray(spline.point(jnp.asarray(s_c)))
        dc = np.asarray(spline.derivative(jnp.asarray(s_c)))
        nc = np.array([-dc[1], dc[0]]) / np.linalg.norm(dc)
        fc = rc + off * nc
        got = float(metrics.contour_distance(spline, jnp.asarray(fc), jnp.asarray(s_c + 2.0)))
        assert abs(got - _brute_force_distance(spline, fc, s_c - 15, s_c + 15)) < 1e-3, off


def test_contour_distance_gradient_is_the_unit_normal(spline):
    s = jnp.asarray(123.4)
    r = spline.point(s)
    d1 = spline.derivative(s)
    n = jnp.array([-d1[1], d1[0]]) / jnp.linalg.norm(d1)
    f = r + 0.7 * n
    g = jax.grad(lambda f: metrics.contour_distance(spline, f, s))(f)
    np.testing.assert_allclose(np.asarray(g), np.asarray(n), atol=1e-6)
    h = 1e-5
    fd = [(metrics.contour_distance(spline, f + h * e, s) - metrics.contour_distance(spline, f - h * e, s)) / (2 * h)
          for e in jnp.eye(2)]
    np.testing.assert_allclose(np.asarray(g), np.asarray(fd), atol=1e-6)


def test_masked_statistics_against_numpy():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 2, 500)
    mask = rng.uniform(size=500) < 0.4
    mean, rms, mx = metrics._masked_stats(jnp.asarray(x), jnp.asarray(mask))
    assert float(mean) == pytest.approx(x[mask].mean(), rel=1e-12)
    assert float(rms) == pytest.approx(np.sqrt((x[mask] ** 2).mean()), rel=1e-12)
    assert float(mx) == pytest.approx(x[mask].max(), rel=1e-12)


def test_evaluate_counts_faults_and_tracking_by_hand():
    sc = ij.make_scenario(feed_rate=240.0, noise=ij.make_noise(drop_prob=0.1, outlier_prob=0.05))
    roll = ij.simulate(sc, jax.random.key(3))
    m = ij.evaluate(sc, roll)
    mask = np.asarray(metrics.lap_mask(sc, roll))
    track = np.linalg.norm(np.asarray(roll.f) - np.asarray(roll.f_star), axis=1)[mask]
    assert float(m.tracking_mean) == pytest.approx(track.mean(), rel=1e-9)
    assert float(m.tracking_max) == pytest.approx(track.max(), rel=1e-9)
    assert int(m.n_dropped) == int(np.asarray(roll.dropped).sum()) > 0
    assert int(m.n_outliers) == int(np.asarray(roll.outlier).sum()) > 0
    assert int(m.lap2_steps) == int(mask.sum())
    assert float(m.contour_mean) <= float(m.tracking_mean)  # the closest point is never farther than f*


def test_segment_derivatives_equal_autodiff():
    """metrics._xy_d1_d2 (the Newton step's r, r', r'') against jax.grad of the value:
    a wrong r'' slows Newton down without moving its fixed point, so only this catches it."""
    from ibvs_jax import metrics as M

    c = ij.default_scenario().path.coef[5]
    for comp in (0, 1):
        f = lambda t: M._xy_d1_d2(c, t)[comp][0]  # noqa: E731
        for t in (0.0, 0.37, 0.99):
            t = jnp.asarray(t)
            x, x1, x2 = M._xy_d1_d2(c, t)[comp]
            np.testing.assert_allclose(float(x1), float(jax.grad(f)(t)), rtol=1e-12)
            np.testing.assert_allclose(float(x2), float(jax.grad(jax.grad(f))(t)), rtol=1e-12)
