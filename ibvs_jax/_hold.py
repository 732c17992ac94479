"""One joint step of the fused hold (:func:`ibvs_jax.robot.joint_hold_flat`) and its
closed-form derivative (issue 12).

Autodiff of the step is right but dear in a reverse pass: XLA:CPU emits one kernel per
cotangent of the transposed step (17 carried scalars and 22 hold constants) and fuses into
each the whole primal expression it needs, so a backward joint step ran 85 kernels and 1,104
fused operations per seed, plus 27 and 248 to recompute it, against the forward's 17 and 238
(HLO of the arm's gradient, B = 64; BENCHMARKS.md, fourteenth pass: 40 and 537, plus 60 and 368
for the stored partial derivatives, with this rule). Here the
tangent map is written by hand as the sparse Jacobian it is: every partial derivative a
product of values the step has already computed (no Horner chain of the polynomial sincos
differentiated, d tanh = 1 − tanh²), with the nodes that several outputs share — the
torques, the sincos, the joint-space forces — staged once (:func:`ibvs_jax._fusion.stage`),
in the tangent as in the primal; a staged tangent transposes to a staged cotangent. JAX
transposes the rule for reverse mode, and forward mode (``grad_mode="forward"``) runs it as
written. Tangents of inputs nobody differentiates arrive as symbolic zeros and are skipped:
the tuner's gradient (the gains only) carries none of the 22 constants' terms.

Non-smooth points follow JAX's own conventions, so the rule equals autodiff of the step
exactly in the maths (to round-off, tests/test_hold_jvp.py): ``|x|'`` is +1 at 0, ``max`` and
the clip's ``min``/``max`` split a tie 1/2 : 1/2, the encoder's rounding has zero derivative
(its straight-through form passes ``dq`` and ``round(x) − x`` times the resolution's tangent).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_derivatives import SymbolicZero

from . import _compile
from ._batching import batched_like
from ._fusion import stage as _stage
from ._trig import sincos

#: The hold constants, in the order of ``th`` (each a scalar of the state's dtype).
CONSTANTS = ("res1", "res2", "alpha", "kp1", "kp2", "ki1", "ki2", "kis1", "kis2", "aw1", "aw2", "tmax1", "tmax2",
             "base1", "kk", "m12c", "m22", "fv1", "fv2", "fc1", "fc2", "eps")


#: Stage the nodes of the tangent map where the hold constants' tangents enter (the encoder
#: counts, the PI's raw torques, the mass matrix and its determinant, Cramer's numerators) in a
#: program of at least this many seeds per device (``_compile.trace_seeds``; unknown: staged).
#: A reverse pass then reads each node's cotangent once instead of re-deriving it in every
#: constant's accumulator: the transposed joint step of every leaf's gradient has 322 fused
#: operations per seed instead of 537 (47 kernels instead of 40; B = 256, float32; ``python
#: benchmarks/bench_parts.py --hlo-grad``). At 64 and 256 seeds every leaf's gradient ran
#: 1.01-1.06x faster and compiled 1.2-1.9 s sooner (float64 1.03x), at 16 seeds 0.93x (the seven
#: kernels more cost more than the duplicates; BENCHMARKS.md, nineteenth pass).
STAGE_CONSTANT_MIN_SEEDS = 64


def _stage_constant_nodes(dth) -> bool:
    if not any(t is not None for t in dth):  # the tuner's gradients: nothing enters there
        return False
    n = _compile.trace_seeds()
    return n is None or n >= STAGE_CONSTANT_MIN_SEEDS


def step_parts(dt: float, quantize: bool, th: tuple, aux: tuple, c1, c2, x: tuple, one):
    """The joint step and the intermediates its derivative needs.

    One 1 kHz step of :func:`ibvs_jax.robot.joint_hold_reference` (semi-implicit Euler):
    encoder rounding, differenced and filtered velocity, PI with saturation and
    back-calculation, M(q) q̈ = τ − C(q, q̇) q̇ − τ_f(q̇) solved for the two joints, the update;
    and the statistics the rollout reports (Σ τ, peak |τ|, Σ |Δτ|, saturated steps).

    Args:
      dt: the joint period T_j, s (static).
      quantize: round the encoders (static).
      th: the 22 hold constants (:data:`CONSTANTS`), scalars.
      aux: ``(has_i1, has_i2, tsat1, tsat2)``: integral action on (bool), the saturation
        count's threshold (no derivative).
      c1, c2: the held joint-velocity command, rad/s.
      x: the 18 carried scalars ``(q1, q2, q̇1, q̇2, q_m,prev 1, 2, q̇_est 1, 2, e_int 1, 2,
        τ_prev 1, 2, Στ1, Στ2, peak1, peak2, dtau, n_sat)``.
      one: the run-time 1.0 of :func:`ibvs_jax._fusion.stage`, or None (no staging).
    Returns:
      ``(x', parts)``: the 18 updated scalars and a dict of intermediates.
    """
    res1, res2, alpha, kp1, kp2, ki1, ki2, kis1, kis2, aw1, aw2, tmax1, tmax2, base1, kk, m12c, m22, fv1, fv2, \
        fc1, fc2, eps = th
    has_i1, has_i2 = aux[0], aux[1]
    q1, q2, qd1, qd2, qp1, qp2, qe1, qe2, ei1, ei2, tp1, tp2, ts1, ts2, pk1, pk2, dtau, nsat = x
    dtype = q1.dtype
    P = {}

    def enc(q, r, j):
        if not quantize:
            return q
        xx = q / r
        rnd = lax.stop_gradient(jnp.floor(xx + 0.5) - xx)
        P[f"S{j}"] = rnd
        return r * (xx + rnd)

    def pi(cmd, qe, ei, kp, ki, kis, aw, tmax, has_i, j):
        e = cmd - qe
        eb = ei + dt * e
        raw = kp * e + ki * eb
        m = jnp.maximum(-tmax, raw)  # jnp.clip(raw, -tmax, tmax), spelled out for the rule
        tau = jnp.minimum(tmax, m)
        F = aw * (tau - raw) / kis
        P.update({f"e{j}": e, f"eb{j}": eb, f"raw{j}": raw, f"m{j}": m, f"F{j}": F})
        return tau, eb + jnp.where(has_i, F, 0.0)

    qm1, qm2 = enc(q1, res1, 1), enc(q2, res2, 2)
    u1 = (qm1 - qp1) / dt - qe1
    u2 = (qm2 - qp2) / dt - qe2
    qe1 = qe1 + alpha * u1
    qe2 = qe2 + alpha * u2
    t1, ei1n = pi(c1, qe1, ei1, kp1, ki1, kis1, aw1, tmax1, has_i1, 1)
    t2, ei2n = pi(c2, qe2, ei2, kp2, ki2, kis2, aw2, tmax2, has_i2, 2)
    s2, cq2 = sincos(q2)
    if one is not None:
        t1, t2, s2, cq2 = _stage((t1, t2, s2, cq2), one)
    m11 = base1 + 2.0 * kk * cq2
    m12 = m12c + kk * cq2
    h = kk * s2
    pc = 2.0 * qd1 * qd2 + qd2 * qd2
    th1, th2 = jnp.tanh(qd1 / eps), jnp.tanh(qd2 / eps)
    r1 = (t1 - (-h * pc)) - (fv1 * qd1 + fc1 * th1)
    r2 = (t2 - h * qd1 * qd1) - (fv2 * qd2 + fc2 * th2)
    inv_det = 1.0 / (m11 * m22 - m12 * m12)
    if one is not None:
        r1, r2 = _stage((r1, r2), one)
    n1 = m22 * r1 - m12 * r2
    n2 = m11 * r2 - m12 * r1
    qd1n = qd1 + dt * (n1 * inv_det)
    qd2n = qd2 + dt * (n2 * inv_det)
    sat = _saturated(t1, t2, aux, dtype)
    a1, a2 = jnp.abs(t1), jnp.abs(t2)
    pk1n, pk2n = jnp.maximum(pk1, a1), jnp.maximum(pk2, a2)
    out = (q1 + dt * qd1n, q2 + dt * qd2n, qd1n, qd2n, qm1, qm2, qe1, qe2, ei1n, ei2n, t1, t2, ts1 + t1, ts2 + t2,
           pk1n, pk2n, dtau + (jnp.abs(t1 - tp1) + jnp.abs(t2 - tp2)), nsat + sat)
    P.update(u1=u1, u2=u2, t1=t1, t2=t2, s2=s2, cq2=cq2, m11=m11, m12=m12, h=h, pc=pc, th1=th1, th2=th2, r1=r1,
             r2=r2, inv=inv_det, n1=n1, n2=n2, a1=a1, a2=a2, pk1n=pk1n, pk2n=pk2n)
    return out, P


def step(dt: float, quantize: bool, th: tuple, aux: tuple, c1, c2, x: tuple, one):
    """:func:`step_parts`' updated carry, differentiated by :func:`_step_jvp` (the saturation
    count, which has no derivative, outside it: a custom rule's zero would be a carried one)."""
    out = _step(dt, quantize, th, aux, c1, c2, x[:17] + (lax.stop_gradient(x[17]),), one)
    return out + (lax.stop_gradient(x[17]) + _saturated(out[10], out[11], aux, x[17].dtype),)


def _saturated(t1, t2, aux, dtype):
    """1 where either joint's torque is at its limit (``aux``'s thresholds), else 0."""
    return ((jnp.abs(t1) >= aux[2]) | (jnp.abs(t2) >= aux[3])).astype(dtype)


@partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _step(dt, quantize, th, aux, c1, c2, x, one):
    return step_parts(dt, quantize, th, aux, c1, c2, x, one)[0][:17]


def _lin(*terms):
    """Σ coef · tangent over the terms whose tangent is not a zero (None); None if all are."""
    acc = None
    for c, t in terms:
        if t is None:
            continue
        v = t if c is None else c * t
        acc = v if acc is None else acc + v
    return acc


def _mul(c, t):
    """``c · t``, or None for a zero ``t``."""
    return None if t is None else c * t


def _staged(ts: tuple, one) -> tuple:
    """Stage the non-zero tangents of ``ts`` (their cotangents then stage in the transpose)."""
    if one is None:
        return ts
    idx = [i for i, t in enumerate(ts) if t is not None]
    got = _stage(tuple(ts[i] for i in idx), one) if idx else ()
    out = list(ts)
    for i, v in zip(idx, got):
        out[i] = v
    return tuple(out)


def _bal(x, z, y):
    """JAX's tie rule for ``z = max(x, y)`` / ``min``: ∂z/∂x = [x = z] / (1 + [y = z])."""
    return jnp.where(x == z, jnp.where(y == z, 0.5, 1.0), 0.0).astype(z.dtype)


def _sgn(x):
    """JAX's derivative of ``|x|``: +1 for x ≥ 0, else −1."""
    return jnp.where(x >= 0, jnp.ones_like(x), -jnp.ones_like(x))


def _nz(t):
    return None if type(t) is SymbolicZero else t


def _zeros_out(out, douts):  # a zero tangent instantiated (JAX's linearize of a rule takes no SymbolicZero out)
    return tuple(jnp.zeros_like(o) if d is None else d for o, d in zip(out, douts))


@partial(_step.defjvp, symbolic_zeros=True)
def _step_jvp(dt, quantize, primals, tangents):
    th, aux, c1, c2, x, one = primals
    dth, _, dc1, dc2, dx, _ = tangents
    out, P = step_parts(dt, quantize, th, aux, c1, c2, x, one)
    C = coefficients(dt, quantize, th, aux, x, P)
    douts = tangent(dt, quantize, th, aux, C, one, tuple(map(_nz, dth)), _nz(dc1), _nz(dc2), tuple(map(_nz, dx)))
    return out[:17], _zeros_out(out[:17], douts[:17])


def coefficients(dt: float, quantize: bool, th: tuple, aux: tuple, x: tuple, P: dict) -> dict:
    """The step's partial derivatives at ``x`` that vary per seed (the products :func:`tangent`
    multiplies tangents by), from :func:`step_parts`' intermediates ``P``."""
    _, _, _, _, _, _, _, kis1, kis2, aw1, aw2, tmax1, tmax2, _, _, _, _, fv1, fv2, fc1, fc2, eps = th
    has_i1, has_i2, _, _ = aux
    qd1, qd2, tp1, tp2, pk1, pk2 = x[2], x[3], x[10], x[11], x[14], x[15]
    C = {"u1": P["u1"], "u2": P["u2"]}
    if quantize:
        C.update(S1=P["S1"], S2=P["S2"])
    for j, kis, aw, tmax, has_i in ((1, kis1, aw1, tmax1, has_i1), (2, kis2, aw2, tmax2, has_i2)):
        t, raw, m, F = P[f"t{j}"], P[f"raw{j}"], P[f"m{j}"], P[f"F{j}"]
        g_raw, g_lo = _bal(raw, m, -tmax), _bal(-tmax, m, raw)
        h_m, h_hi = _bal(m, t, tmax), _bal(tmax, t, m)
        w = has_i.astype(t.dtype)
        C.update({f"e{j}": P[f"e{j}"], f"eb{j}": P[f"eb{j}"], f"kr{j}": h_m * g_raw, f"kt{j}": h_hi - h_m * g_lo,
                  f"cw{j}": w * (t - raw) / kis, f"cf{j}": -w * F / kis})
    s2, cq2, h, th1, th2 = P["s2"], P["cq2"], P["h"], P["th1"], P["th2"]
    r1, r2, inv, m11, m12 = P["r1"], P["r2"], P["inv"], P["m11"], P["m12"]
    inv_eps = 1.0 / eps
    g1, g2 = (1.0 - th1 * th1) * inv_eps, (1.0 - th2 * th2) * inv_eps
    C.update(s2=s2, cq2=cq2, pc=P["pc"], h=h, qd1=qd1, qd2=qd2, g1=g1, g2=g2, th1=th1, th2=th2, m11=m11, m12=m12,
             r1=r1, r2=r2, inv=inv, n1=P["n1"], n2=P["n2"],
             bp1=_bal(pk1, P["pk1n"], P["a1"]), ba1=_bal(P["a1"], P["pk1n"], pk1) * _sgn(P["t1"]),
             bp2=_bal(pk2, P["pk2n"], P["a2"]), ba2=_bal(P["a2"], P["pk2n"], pk2) * _sgn(P["t2"]),
             sd1=_sgn(P["t1"] - tp1), sd2=_sgn(P["t2"] - tp2))
    return C


def tangent(dt: float, quantize: bool, th: tuple, aux: tuple, C: dict, one, dth: tuple, dc1, dc2,
            dx: tuple) -> tuple:
    """The step's tangent map (``C``: its :func:`coefficients` there; the rest of the Jacobian
    is made of the constants ``th``): the 18 output tangents, linear in ``(dth, dc1, dc2, dx)``;
    None stands for an exact zero, in and out."""
    _, _, alpha, kp1, kp2, ki1, ki2, kis1, kis2, aw1, aw2, _, _, _, kk, _, m22, fv1, fv2, fc1, fc2, eps = th
    d_res1, d_res2, d_alpha, d_kp1, d_kp2, d_ki1, d_ki2, d_kis1, d_kis2, d_aw1, d_aw2, d_tmax1, d_tmax2, d_base1, \
        d_kk, d_m12c, d_m22, d_fv1, d_fv2, d_fc1, d_fc2, d_eps = dth
    has_i1, has_i2, _, _ = aux
    dq1, dq2, dqd1, dqd2, dqp1, dqp2, dqe1, dqe2, dei1, dei2, dtp1, dtp2, dts1, dts2, dpk1, dpk2, ddtau, _ = dx

    # Encoders and the velocity filter: q̂̇' = q̂̇ + α ((q_m − q_m,prev)/T_j − q̂̇).
    dqm1 = _lin((None, dq1), (C["S1"], d_res1)) if quantize else dq1
    dqm2 = _lin((None, dq2), (C["S2"], d_res2)) if quantize else dq2
    sk = one if _stage_constant_nodes(dth) else None
    if quantize:
        dqm1, dqm2 = _staged((dqm1, dqm2), sk)
    a_dt = alpha / dt

    def filt(dqm, dqp, dqe, u):
        return _lin((1.0 - alpha, dqe), (u, d_alpha), (a_dt, dqm), (-a_dt, dqp))

    dqe1n, dqe2n = filt(dqm1, dqp1, dqe1, C["u1"]), filt(dqm2, dqp2, dqe2, C["u2"])

    # PI with the clip and back-calculation (ibvs_jax.robot.joint_pi).
    def pi(j, dcmd, dqe, dei, kp, ki, kis, aw, has_i, d_kp, d_ki, d_kis, d_aw, d_tmax):
        de = _lin((None, dcmd), (-1.0, dqe))
        deb = _lin((None, dei), (dt, de))
        draw = _lin((kp, de), (C[f"e{j}"], d_kp), (ki, deb), (C[f"eb{j}"], d_ki))
        (draw,) = _staged((draw,), sk)
        dtau = _lin((C[f"kr{j}"], draw), (C[f"kt{j}"], d_tmax))
        c_tr = has_i.astype(kis.dtype) * aw / kis
        dei_n = _lin((None, deb), (c_tr, dtau), (-c_tr, draw), (C[f"cw{j}"], d_aw), (C[f"cf{j}"], d_kis))
        return dtau, dei_n

    dt1, dei1n = pi(1, dc1, dqe1n, dei1, kp1, ki1, kis1, aw1, has_i1, d_kp1, d_ki1, d_kis1, d_aw1, d_tmax1)
    dt2, dei2n = pi(2, dc2, dqe2n, dei2, kp2, ki2, kis2, aw2, has_i2, d_kp2, d_ki2, d_kis2, d_aw2, d_tmax2)
    # Products of stored factors are applied to the tangent one factor at a time (``_mul``): each
    # factor is stored once, and the lin scan has no arithmetic on known values for JAX to split
    # into a loop of its own.
    m = sc = _mul
    s2, cq2, qd1, qd2, h, m12, inv = C["s2"], C["cq2"], C["qd1"], C["qd2"], C["h"], C["m12"], C["inv"]
    ds2, dcq2 = _lin((cq2, dq2)), _lin((s2, sc(-1.0, dq2)))
    dt1, dt2, ds2, dcq2 = _staged((dt1, dt2, ds2, dcq2), one)

    # M(q) q̈ = τ − C q̇ − τ_f, solved by Cramer's rule, and the semi-implicit Euler update.
    dm11 = _lin((None, d_base1), (cq2, sc(2.0, d_kk)), (2.0 * kk, dcq2))
    dm12 = _lin((None, d_m12c), (cq2, d_kk), (kk, dcq2))
    dh = _lin((s2, d_kk), (kk, ds2))
    dm11, dm12, dh = _staged((dm11, dm12, dh), sk)
    dpc = _lin((qd2, sc(2.0, dqd1)), (qd1, sc(2.0, dqd2)), (qd2, sc(2.0, dqd2)))
    inv_eps = 1.0 / eps
    dr1 = _lin((None, dt1), (C["pc"], dh), (h, dpc), (qd1, sc(-1.0, d_fv1)), (-fv1, dqd1),
               (C["g1"], sc(-fc1, dqd1)), (C["th1"], sc(-1.0, d_fc1)), (C["g1"], m(qd1, sc(fc1 * inv_eps, d_eps))))
    dr2 = _lin((None, dt2), (qd1, m(qd1, sc(-1.0, dh))), (h, m(qd1, sc(-2.0, dqd1))), (qd2, sc(-1.0, d_fv2)),
               (-fv2, dqd2), (C["g2"], sc(-fc2, dqd2)), (C["th2"], sc(-1.0, d_fc2)),
               (C["g2"], m(qd2, sc(fc2 * inv_eps, d_eps))))
    dr1, dr2 = _staged((dr1, dr2), one)
    ddet = _lin((m22, dm11), (C["m11"], d_m22), (m12, sc(-2.0, dm12)))
    dn1 = _lin((C["r1"], d_m22), (m22, dr1), (C["r2"], sc(-1.0, dm12)), (m12, sc(-1.0, dr2)))
    dn2 = _lin((C["r2"], dm11), (C["m11"], dr2), (C["r1"], sc(-1.0, dm12)), (m12, sc(-1.0, dr1)))
    ddet, dn1, dn2 = _staged((ddet, dn1, dn2), sk)
    dqd1n = _lin((None, dqd1), (inv, sc(dt, dn1)), (C["n1"], m(inv, m(inv, sc(-dt, ddet)))))
    dqd2n = _lin((None, dqd2), (inv, sc(dt, dn2)), (C["n2"], m(inv, m(inv, sc(-dt, ddet)))))
    dq1n = _lin((None, dq1), (dt, dqd1n))
    dq2n = _lin((None, dq2), (dt, dqd2n))

    # The statistics: Σ τ, peak |τ| = max(peak, |τ|), Σ |τ − τ_prev|; the count has no derivative.
    dpk1n = _lin((C["bp1"], dpk1), (C["ba1"], dt1))
    dpk2n = _lin((C["bp2"], dpk2), (C["ba2"], dt2))
    sd1, sd2 = C["sd1"], C["sd2"]
    ddtau_n = _lin((None, ddtau), (sd1, dt1), (-sd1, dtp1), (sd2, dt2), (-sd2, dtp2))
    return (dq1n, dq2n, dqd1n, dqd2n, dqm1, dqm2, dqe1n, dqe2n, dei1n, dei2n, dt1, dt2,
            _lin((None, dts1), (None, dt1)), _lin((None, dts2), (None, dt2)), dpk1n, dpk2n, ddtau_n, None)


#: Differentiate a hold by the scan of its steps' tangent maps with the constants' tangents tied
#: to the seed (:func:`_hold_jvp`); off: the jvp of the scan of :func:`step` (per-step sums).
TIE_CONSTANTS = True

def _scan_steps(dt, quantize, n, remat, th, aux, c1, c2, x0, one):
    def body(c, _):
        return step(dt, quantize, th, aux, c1, c2, c, one), None

    if remat:  # prevent_cse=False: inside a scan there is nothing to protect (JAX's advice)
        body = jax.checkpoint(body, prevent_cse=False)
    return lax.scan(body, tuple(x0), None, length=n)[0]


@partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def hold(dt: float, quantize: bool, n: int, th: tuple, aux: tuple, c1, c2, x0: tuple, one):
    """``n`` joint steps (:func:`step`) with the command ``(c1, c2)`` held: the carry after them.

    Differentiated (:func:`_hold_jvp`) as a scan of the steps' tangent maps over their stored
    intermediates, with the hold constants' tangents seen per seed: a reverse pass then adds their
    cotangents up per seed in its carry and sums over the seeds once per hold, not in every joint
    step (22 reductions over the batch per step otherwise). Without any constant's tangent (the
    tuner's gradients: the gains only) it is the plain jvp of the scan of :func:`step`."""
    return _scan_steps(dt, quantize, n, False, th, aux, c1, c2, x0, one)


@partial(hold.defjvp, symbolic_zeros=True)
def _hold_jvp(dt, quantize, n, primals, tangents):
    th, aux, c1, c2, x0, one = primals
    dth, _, dc1, dc2, dx0, _ = tangents
    if not TIE_CONSTANTS or all(type(t) is SymbolicZero for t in dth):  # jvp of the scan, the zero tangents left symbolic
        prim, tang = tuple(th) + (c1, c2) + tuple(x0), tuple(dth) + (dc1, dc2) + tuple(dx0)
        nz = [i for i, t in enumerate(tang) if type(t) is not SymbolicZero]
        k = len(th)

        def f(*vals):
            v = list(prim)
            for i, val in zip(nz, vals):
                v[i] = val
            return _scan_steps(dt, quantize, n, False, tuple(v[:k]), aux, v[k], v[k + 1], tuple(v[k + 2:]), one)

        return jax.jvp(f, tuple(prim[i] for i in nz), tuple(tang[i] for i in nz))

    def fwd(c, _):
        out, P = step_parts(dt, quantize, th, aux, c1, c2, c, one)
        return out, coefficients(dt, quantize, th, aux, c, P)

    out, ys = lax.scan(fwd, tuple(x0), None, length=n)
    # Each constant's tangent tied to the seed (``select(True, ṫ, q1)``: its value, batched like q1).
    dth_seed = tuple(None if type(t) is SymbolicZero else batched_like(t, x0[0]) for t in dth)
    dc1, dc2 = _nz(dc1), _nz(dc2)
    dx = tuple(jnp.zeros_like(v) if type(t) is SymbolicZero else t for v, t in zip(x0, dx0))[:17]

    def lin(d, C):
        return tangent(dt, quantize, th, aux, C, one, dth_seed, dc1, dc2, d + (None,))[:17], None

    dx, _ = lax.scan(lin, dx, ys)
    return out, _zeros_out(out, tuple(dx) + (None,))


__all__ = ["CONSTANTS", "hold", "step", "step_parts", "tangent"]
