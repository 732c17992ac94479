"""The fused hold's closed-form derivative (ibvs_jax._hold) against autodiff of the same step.

The rule is hand-written (issue 12): every partial derivative of the 1 kHz step, and the
hold-level scan that ties the constants' tangents to the seed. The reference is JAX's own
derivative of the same arithmetic (``_hold.step_parts``), in float64, at states that exercise
every branch: torque inside and clipped at ±τ_max, integral action on and off, the encoders
rounded or not, a peak that changes and one that does not.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

import ibvs_jax as ij
from ibvs_jax import _hold, batch, robot

from conftest import under_switch


def _case(seed: int, B: int, clipped: bool, integral: bool, dtype=jnp.float64):
    """(th, aux, c1, c2, x) for B seeds: random states around a moving arm."""
    p = ij.make_robot() if integral else ij.make_robot(Ki=(0.0, 0.0))
    th, aux = robot.hold_constants(p, 1e-3, dtype)
    th = tuple(jnp.asarray(v, dtype) for v in th)
    r = np.random.default_rng(seed)
    u = lambda lo, hi: jnp.asarray(r.uniform(lo, hi, B), dtype)  # noqa: E731
    big = 40.0 if clipped else 0.3  # a command error that saturates the PI (τ_max) or not
    x = (u(-1, 1), u(-2, 2), u(-1, 1), u(-1, 1), u(-1, 1), u(-2, 2), u(-1, 1), u(-1, 1), u(-0.1, 0.1), u(-0.1, 0.1),
         u(-1, 1), u(-1, 1), u(-5, 5), u(-5, 5), u(0, 3), u(0, 3), u(0, 10), jnp.zeros(B, dtype))
    c1, c2 = u(-big, big), u(-big, big)
    return th, aux, c1, c2, x


def _tangents(seed, tree):
    leaves, tdef = jax.tree.flatten(tree)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    return jax.tree.unflatten(tdef, [jax.random.normal(k, jnp.shape(v), jnp.result_type(v))
                                     for k, v in zip(keys, leaves)])


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


@pytest.mark.parametrize("clipped,integral,quantize", [(False, True, True), (True, True, True),
                                                        (True, False, False), (False, False, True)])
def test_step_derivative_equals_autodiff(clipped, integral, quantize):
    """One step: jvp (forward mode) and vjp (the rule transposed, reverse mode) w.r.t. every
    input — the 22 constants, the command and the 18 carried scalars — equal JAX's derivative of
    ``step_parts`` to 1e-10 of each output's peak, vmapped over 64 seeds. (The reference's own
    round-off: autodiff of the encoder's r·(q/r + round(q/r) − q/r) cancels terms of |q/r| ~ 1e5
    times the resolution's tangent, 1e-11 of the peak seen; the rule's dq + (round − x)·dr does not.)"""
    th, aux, c1, c2, x = _case(0, 64, clipped, integral)
    one = jnp.ones((), jnp.float64)
    if clipped:  # the case must hit the clip, else it tests nothing of it
        e = np.abs(np.asarray(_hold.step_parts(1e-3, quantize, th, aux, c1, c2, x, one)[0][10]))
        assert np.mean(e >= float(th[11]) * (1 - 1e-12)) > 0.3
    ref = jax.vmap(lambda t, a, b, s: _hold.step_parts(1e-3, quantize, t, aux, a, b, s, one)[0], (None, 0, 0, 0))
    new = jax.vmap(lambda t, a, b, s: _hold.step(1e-3, quantize, t, aux, a, b, s, one), (None, 0, 0, 0))
    primals = (th, c1, c2, x)
    tans = _tangents(1, primals)
    ct = _tangents(2, jax.eval_shape(ref, *primals))
    # op by op: after the first case's dispatch warm-up, cheaper than compiling each case
    (y0, dy0), (y1, dy1) = jax.jvp(ref, primals, tans), jax.jvp(new, primals, tans)
    g0, g1 = jax.vjp(ref, *primals)[1](ct), jax.vjp(new, *primals)[1](ct)
    for a, b in zip(jax.tree.leaves(y1), jax.tree.leaves(y0)):
        assert _rel(a, b) < 1e-14  # the same primal arithmetic (1 ulp between op-by-op jvp traces)
    for i, (a, b) in enumerate(zip(dy1, dy0)):
        if i == 17:  # the saturation count: no derivative
            assert float(jnp.max(jnp.abs(a))) == 0.0
            continue
        assert float(jnp.max(jnp.abs(b))) > 0, i
        assert _rel(a, b) < 1e-10, (i, _rel(a, b))
    g0, g1 = g0[:3] + (g0[3][:17],), g1[:3] + (g1[3][:17],)  # the count's input: no derivative by design
    for i, (a, b) in enumerate(zip(jax.tree.leaves(g1), jax.tree.leaves(g0))):
        # the resolutions' (leaves 0, 1): the reference's cancellation above, summed over the seeds
        assert _rel(a, b) < (1e-9 if i < 2 else 1e-10), (i, _rel(a, b))


def _plain_hold(dt, quantize, n, th, aux, c1, c2, x0, one):
    def body(c, _):
        return _hold.step_parts(dt, quantize, th, aux, c1, c2, c, one)[0], None

    return lax.scan(body, tuple(x0), None, length=n)[0]


def test_hold_derivative_equals_autodiff():
    """A 7-step hold, 4 seeds, the constants shared by all (as in the closed loop): the gradient
    of a weighted sum of the outputs w.r.t. the constants, the command and the start equals
    autodiff of the plain scan to 1e-9 of its peak — with the constants' tangents tied to the
    seed (one sum over the seeds per hold, ``TIE_CONSTANTS``) and without, and with the nodes
    where they enter staged (``STAGE_CONSTANT_MIN_SEEDS``: traced outside ``ij.jit``, the
    batch is unknown and they are) and not — and so does forward mode w.r.t. the constants and
    the start (the variants in one program)."""
    th, aux, c1, c2, x = _case(3, 4, False, True)
    one = jnp.ones((), jnp.float64)
    w = _tangents(4, x)

    def loss(hold):
        def f(t, a, b, s):
            out = jax.vmap(lambda a_, b_, s_: hold(1e-3, True, 7, t, aux, a_, b_, s_, one))(a, b, s)
            return sum(jnp.sum(o * wi) for o, wi in zip(out, w))
        return f

    primals = (th, c1, c2, x)
    tans = _tangents(5, (th, x))
    tans = (tans[0], tans[1][:17] + (jnp.zeros_like(x[17]),))  # the count: no derivative by design

    def derivs(primals, tans, hold):
        t_, a_, b_, s_ = primals
        return (jax.grad(loss(hold), argnums=(0, 1, 2, 3))(*primals),
                jax.jvp(lambda t, s: loss(hold)(t, a_, b_, s), (t_, s_), tans))

    ref = derivs(primals, tans, _plain_hold)
    staged = under_switch(_hold, "TIE_CONSTANTS", lambda p, t: derivs(p, t, _hold.hold))
    variants = jax.jit(under_switch(_hold, "STAGE_CONSTANT_MIN_SEEDS", staged, values=(0, 10**9)))(primals, tans)
    (g0, f0) = ref
    for g1, f1 in (v for pair in variants for v in pair):
        g0_, g1_ = g0[:3] + (g0[3][:17],), g1[:3] + (g1[3][:17],)  # the count's input: no derivative by design
        for i, (a, b) in enumerate(zip(jax.tree.leaves(g1_), jax.tree.leaves(g0_))):
            assert _rel(a, b) < 1e-9, (i, _rel(a, b))
        assert abs(float(f1[0]) - float(f0[0])) < 1e-14 * abs(float(f0[0]))  # jitted vs op by op: 1 ulp
        assert abs(float(f1[1]) - float(f0[1])) < 1e-9 * abs(float(f0[1])), (f1[1], f0[1])
    assert max(float(jnp.max(jnp.abs(v))) for v in g0[0]) > 0


def test_hold_leaves_a_forward_run_bit_for_bit():
    """``robot.HOLD_STEP_JVP`` changes derivatives only: a closed-loop rollout's metrics are bit
    for bit the same with it on and off (float64, quantised encoders, noise on)."""
    sc = ij.make_scenario(n_steps=120, laps=1)
    keys = ij.seed_keys(0, 3)
    outs = jax.jit(under_switch(robot, "HOLD_STEP_JVP", jax.vmap(batch.rollout_metrics, in_axes=(None, 0))))(sc, keys)
    for a, b in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.long  # ~15 s (two whole-Scenario gradients); CI's gradient-vs-finite-difference tests use the rule
def test_closed_loop_gradient_equals_autodiff_of_the_hold():
    """The loss's gradient w.r.t. every leaf of the Scenario, float64, encoders rounded, with
    ``robot.HOLD_STEP_JVP`` on (the rule, the constants tied per seed) and off (autodiff of the
    same hold), in one program: equal to 1e-9 of each leaf's peak (1e-12 seen over the full
    default horizon; the encoders' resolution leaves carry the reference's round-off), and not
    all zero."""
    sc = ij.make_scenario(feed_rate=240.0, laps=1, n_steps=40)
    keys = ij.seed_keys(0, 2)
    on, off = jax.jit(under_switch(robot, "HOLD_STEP_JVP", jax.grad(batch._loss)))(sc, keys)
    leaves_on, leaves_off = jax.tree.leaves(on), jax.tree.leaves(off)
    assert any(float(jnp.max(jnp.abs(x))) > 0 for x in jax.tree.leaves(off.robot))
    for a, b in zip(leaves_on, leaves_off):
        peak = float(jnp.max(jnp.abs(b)))
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-9 * max(peak, 1e-30))
