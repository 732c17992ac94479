"""The polynomial sincos of the 1 kHz loop (ibvs_jax._trig): values against numpy, and its
closed-form derivative against numpy's cos/−sin and against differentiating the polynomials."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ibvs_jax import _trig


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def _grid(dtype):
    # the joint angles' range (|q| ≲ 10³ rad), quadrant boundaries included
    x = np.concatenate([np.linspace(-1e3, 1e3, 20001), np.arange(-8, 9) * (np.pi / 4)])
    return jnp.asarray(x, dtype)


def test_values_match_numpy(x64):
    x = _grid(jnp.float64)
    s, c = jax.jit(_trig.sincos)(x)
    xn = np.asarray(x)
    np.testing.assert_allclose(np.asarray(s), np.sin(xn), rtol=0, atol=4e-16 * 1e3)
    np.testing.assert_allclose(np.asarray(c), np.cos(xn), rtol=0, atol=4e-16 * 1e3)
    s32, c32 = jax.jit(_trig.sincos)(x.astype(jnp.float32))
    x32 = np.asarray(x.astype(jnp.float32), np.float64)  # the float32 argument, exactly
    np.testing.assert_allclose(np.asarray(s32, np.float64), np.sin(x32), rtol=0, atol=3e-7)
    np.testing.assert_allclose(np.asarray(c32, np.float64), np.cos(x32), rtol=0, atol=3e-7)


def test_derivative_is_cos_and_minus_sin(x64, monkeypatch):
    x = _grid(jnp.float64)
    dx = jnp.asarray(np.random.default_rng(0).normal(size=x.shape))
    (s, c), (ds, dc) = jax.jvp(_trig.sincos, (x,), (dx,))
    xn, dxn = np.asarray(x), np.asarray(dx)
    np.testing.assert_allclose(np.asarray(ds), np.cos(xn) * dxn, rtol=0, atol=1e-12 * np.abs(dxn).max())
    np.testing.assert_allclose(np.asarray(dc), -np.sin(xn) * dxn, rtol=0, atol=1e-12 * np.abs(dxn).max())
    # the same as differentiating the Horner polynomials (the switch off), to round-off
    s1, c1 = jax.jit(_trig.sincos)(x)
    monkeypatch.setattr(_trig, "EXACT_JVP", False)
    s2, c2 = jax.jit(_trig.sincos)(x)  # a forward program: the same bit for bit
    np.testing.assert_array_equal(np.asarray(s2), np.asarray(s1))
    np.testing.assert_array_equal(np.asarray(c2), np.asarray(c1))
    (s0, c0), (ds0, dc0) = jax.jvp(_trig.sincos, (x,), (dx,))
    np.testing.assert_allclose(np.asarray(s0), np.asarray(s), rtol=0, atol=2.3e-16)  # 1 ulp (op by op)
    np.testing.assert_allclose(np.asarray(c0), np.asarray(c), rtol=0, atol=2.3e-16)
    np.testing.assert_allclose(np.asarray(ds0), np.asarray(ds), rtol=0, atol=1e-13 * np.abs(dxn).max())
    np.testing.assert_allclose(np.asarray(dc0), np.asarray(dc), rtol=0, atol=1e-13 * np.abs(dxn).max())


def test_reverse_mode_under_vmap_and_checkpoint_matches_central_differences(x64):
    # the closed loop's use: a vmapped, rematerialised scan differentiated in reverse mode
    def f(a, x0):
        def step(x, _):
            s, c = _trig.sincos(a * x)
            return x + 0.1 * (s * c + c), None
        return jax.lax.scan(jax.checkpoint(step), x0, None, length=30)[0]

    x0 = jnp.linspace(-3.0, 3.0, 7)
    loss = lambda a: jnp.sum(jax.vmap(f, in_axes=(None, 0))(a, x0) ** 2)  # noqa: E731
    a, h = 1.3, 1e-6
    g = float(jax.jit(jax.grad(loss))(a))
    fd = (float(loss(a + h)) - float(loss(a - h))) / (2 * h)
    assert g == pytest.approx(fd, rel=1e-7)
