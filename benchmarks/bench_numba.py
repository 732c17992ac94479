"""A numba ``prange`` peer of the JAX forward (issue 12: "JAX ≥ 2× a same-run numba loop of the same model").

The same closed loop as ``ibvs_jax`` on the default scenario, written as plain
scalar loops in numba: ``@njit(parallel=True, fastmath=False)``, ``prange``
over seeds, then a plain loop over the visual steps and, inside it, the 20
joint steps. It transcribes, operation for operation and in the same order,

* the visual step ``ibvs_jax._lean.make_step`` (encoders, true tip, camera,
  measurement with noise / outliers / drops / out-of-view hold, the delay
  buffer of ``noise.delay_steps`` frames, SMC (tanh) controller with the
  visual integral clamp, ``J_I⁻¹``, damped-least-squares ``J_R⁻¹``, model tip
  velocity, the depth observer with its clamps, the finite flag) with the
  polynomial ``sincos`` of ``ibvs_jax._trig``;
* the joint loop ``ibvs_jax.robot.joint_hold_flat`` (quantised encoder with
  ``floor(x + ½)``, differenced + low-pass velocity, PI with saturation and
  back-calculation anti-windup, mass matrix, Coriolis, viscous + tanh-Coulomb
  friction, the 2×2 solve, semi-implicit Euler, hold statistics: Στ, peak |τ|,
  Σ|Δτ|, saturated-step count);
* the lap-2 metrics ``ibvs_jax.metrics._evaluate`` (what ``batch._batched``
  computes after the rollout): tracking and contour error mean/RMS/max with the
  ±10-knot windowed nearest-knot search and 4 Newton steps on the PH spline
  (including its ``n_contour_far`` count), depth-error mean/max/final, peak
  torque, chattering index, event counts, ``all_finite``, ``lap2_steps``.

Per seed and visual step it writes the 27 packed signals of
``sim._SIGNAL_SIZES`` into a preallocated (B, T, 27) array, and the 19
``Metrics`` fields into (B, 19).

What the numba loop is given, and the JAX forward computes itself: the inputs
that ``sim._simulate`` builds before its scan — the interpolated command
``f*``, ``ḟ*``, the delayed reference, ξ (``sim.command_trajectory``), each
seed's noise draws (``camera.draw_measurement``, threefry), the initial state
(IK, observer init) — and the lap-2 mask (``metrics.lap_mask``, which depends
on the feed-rate profile only). They are made once with JAX, converted to numpy
outside the timed region, and the "JAX inputs s" column times them (jitted, same
B) so the difference can be read off. The metrics differ in one respect that
does not change a value: numba evaluates the contour distance on the lap-2
steps only (the JAX program evaluates it at every step and masks). The global
closest-point fallback of ``monte_carlo`` is not part of ``batch._batched``, so
neither side runs it.

Supported scenario options (checked): controller ``smc_tanh``, depth mode
``observer``, observer input ``command``, integrator ``euler`` with one joint
substep, any ``observer_substeps``, any delay ``d ≥ 0``, encoder quantisation
on or off, any noise / drop / outlier levels and calibration errors.

Validation (always, before any timing, in a float64 subprocess; the script
exits 1 without printing timings if any check fails):

1. exact, with encoder quantisation off: the numba rollout of 3 seeds (the
   default delay, 1) and 2 seeds each at delays 0 and 2 against
   ``ij.simulate(sc, key)``, all 27 packed signals at every step, and the numba
   metrics against ``batch._batched``: a continuous value passes when
   |Δ| / max(1, max |JAX|) ≤ 1e-9, a flag or a count when equal (measured:
   ≤ 2e-12 relative);
2. the encoder alone, exactly: numba's ``floor(x + ½)`` quantiser against
   ``robot.quantize`` on ~10⁶ angles (0 mismatches required);
3. the scenario as it is (quantisation on), 3 seeds: bit-for-bit equality is
   not reachable — XLA:CPU contracts ``a·b + c`` into FMAs (numba with
   ``fastmath=False`` does not; ``--contract`` lets LLVM do it, which still
   does not reproduce XLA's choices or its ``tanh``), so the two differ by an
   ulp from step 0 and the first encoder count that rounds differently
   (about step 20) makes the trajectories part by a count (1.3e-5 rad) and
   then statistically. Printed: where they part and the metrics of both;
   loose gate: seed-mean lap-2 contour and tracking RMS within 1 %, the
   lap-2 step count and the finite flags equal. This is what
   ``tests/test_fused.py`` does too (exact equality with quantisation off).

Timing: for each B the numba first call (compile + one run) and run time
(min over ``--repeats``), with ``--threads`` numba threads (default: all
cores) and with 1 thread; the JAX forward ``batch._batched`` (jit ∘ vmap of
simulate + evaluate, as ``bench_sim.py`` times it, via its helpers) on one
XLA device and with the seed axis sharded over ``--devices`` host devices
(``jax_num_cpu_devices``; B must be a multiple). Rates are M seed·joint-steps/s
= B × n_steps × joint_steps_per_visual / time.

``--dtype f32`` (default, what the issue's targets are stated in): numba runs
on float32 arrays with float32 constants (every literal in the kernels is a
``np.float32``, so no silent promotion to float64; numba's float32 ``tanh``
is libm's ``tanhf``, XLA uses its own approximation, so f32 runs agree with
JAX statistically, not to round-off — the agreement of the metrics is printed
for information). ``--dtype f64``: both sides in float64.

Usage::

    python benchmarks/bench_numba.py                        # B = 1, 16, 256, float32 (~2-3 min on 2 cores)
    python benchmarks/bench_numba.py --batch 256 --dtype f64 --threads 2 --repeats 5
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import bench_sim  # noqa: E402  (its timing helpers: _compile, _time, _cpu_model)

DEFAULT_OUT = HERE.parent / "results" / "bench_numba.json"
_RESULT = "@@RESULT "
TOL = 1e-9  # validation: max |Δ| / max(1, max |ref|)

#: Packed per-step signals, in the order of ``sim._SIGNAL_SIZES`` (27 columns).
SIGNALS = (("f", 2), ("f_meas", 2), ("v_c", 2), ("q", 2), ("qd", 2), ("qd_cmd", 2), ("p_dot", 2), ("tau", 2),
           ("tau_peak", 2), ("dtau", 1), ("z_hat", 1), ("z_true", 1), ("dropped", 1), ("outlier", 1),
           ("out_of_view", 1), ("near_singular", 1), ("saturated", 1), ("finite", 1))
N_SIG = sum(n for _, n in SIGNALS)
FLAG_SIGNALS = ("dropped", "outlier", "out_of_view", "near_singular", "saturated", "finite")
#: ``metrics.Metrics`` fields, in order (the numba metrics array's columns).
METRIC_FIELDS = ("tracking_mean", "tracking_rms", "tracking_max", "contour_mean", "contour_rms", "contour_max",
                 "depth_err_mean", "depth_err_max", "depth_err_final", "tau_peak", "chatter", "n_dropped",
                 "n_outliers", "n_out_of_view", "n_near_singular", "n_saturated", "all_finite", "lap2_steps",
                 "n_contour_far")
COUNT_FIELDS = METRIC_FIELDS[11:]
WINDOW = 10  # metrics' contour-search window (batch.rollout_metrics default)
NEWTON_ITERS = 4

#: Scenario constants handed to the kernels (a namedtuple of one float dtype: numba's NamedUniTuple).
CONST_FIELDS = (
    # true camera (world → camera rotation R_wc, centre t_wc, intrinsics, image size − 1)
    "R00", "R01", "R02", "R10", "R11", "R12", "R20", "R21", "R22", "t0", "t1", "t2", "mu", "u0", "v0", "wm1", "hm1",
    # model camera (J_I, V_c) and model / true link lengths
    "Rm00", "Rm01", "Rm02", "Rm10", "Rm11", "Rm12", "mu_m", "u0m", "v0m", "l1", "l2", "lm1", "lm2",
    # noise
    "sigma", "outlier_prob", "outlier_px", "drop_prob",
    # visual loop, controller, DLS, observer
    "Tv", "lim", "smc_k", "Ks1", "Ks2", "Kb1", "Kb2", "dls_lambda", "dls_w0", "k1", "k2", "k3", "h_obs",
    "inv_min", "inv_max", "z_max",
    # joint loop (joint_hold_flat's precomputed constants)
    "res1", "res2", "dt", "alpha", "kp1", "kp2", "ki1", "ki2", "kis1", "kis2", "hasi1", "hasi2", "aw1", "aw2",
    "tmax1", "tmax2", "tsat1", "tsat2", "base1", "kk", "m12c", "m22", "fv1", "fv2", "fc1", "fc2", "eps", "nsub_f",
    # metrics
    "newton_hi",
)
Consts = collections.namedtuple("Consts", CONST_FIELDS)
_INIT = ("q1", "q2", "qm1", "qm2", "xh1", "xh2", "xh3", "f1", "f2")  # initial state vector


# --------------------------------------------------------------------------- numba kernels


def make_forward(np_dtype, fastmath=False):
    """The jitted ``forward(C, ints, init, fstar, fsd, fref, gauss, drop_u, outlier_u, outlier_dir, xi, mask,
    knots, coef, out, met)`` for ``np_dtype`` (float32 or float64; every literal is a scalar of that dtype), and
    ``quantize(q, res)`` (its encoder, for the validation). ``fastmath``: numba's flag (False, or a set of LLVM
    flags such as ``{"contract"}``)."""
    try:
        import numba
    except ImportError:
        raise SystemExit('bench_numba: numba is not installed (pip install -e ".[bench]"); it is not a core '
                         "dependency.") from None
    from numba import njit, prange

    F = np_dtype
    is64 = np_dtype == np.float64
    ZERO, ONE, HALF, TWO, FOUR, QUARTER = F(0.0), F(1.0), F(0.5), F(2.0), F(4.0), F(0.25)
    NEG_HALF, NEG_ONE, NEG_INF = F(-0.5), F(-1.0), F(-np.inf)
    # ibvs_jax._trig.sincos: Cody–Waite reduction, Horner Taylor polynomials (9 terms f64, 5 f32).
    TWO_OVER_PI = F(2.0 / math.pi)
    PIO2_HI, PIO2_LO = F(1.5707963267948966), F(6.123233995736766e-17)
    P32A, P32B, P32C = F(1.5703125), F(4.837512969970703125e-4), F(7.54978995489188216e-8)
    NT = 9 if is64 else 5
    SDIV = np.array([(2 * k) * (2 * k + 1) for k in range(NT, 0, -1)], F)
    CDIV = np.array([(2 * k - 1) * (2 * k) for k in range(NT, 0, -1)], F)
    # metrics._xy_d1_d2: derivative coefficients.
    J1 = np.array([1, 2, 3, 4, 5], F)

    jit = njit(fastmath=fastmath, cache=False, inline="always")

    @jit
    def sincos(x):
        n = np.floor(x * TWO_OVER_PI + HALF)
        if is64:
            r = (x - n * PIO2_HI) - n * PIO2_LO
        else:
            r = ((x - n * P32A) - n * P32B) - n * P32C
        r2 = r * r
        s = ONE
        c = ONE
        for i in range(NT):
            s = ONE - r2 / SDIV[i] * s
            c = ONE - r2 / CDIV[i] * c
        s = r * s
        q = int(n - FOUR * np.floor(n * QUARTER))
        if q == 0:
            return s, c
        if q == 1:
            return c, -s
        if q == 2:
            return -s, -c
        return -c, s

    @jit
    def enc(q, r, quant):
        if not quant:
            return q
        x = q / r
        return r * (x + (np.floor(x + HALF) - x))

    @jit
    def clip(x, lo, hi):
        return min(max(x, lo), hi)

    @jit
    def rollout(C, d, nsub, nobs, quant, init, fstar, fsd, fref, gauss, dropu, outu, outdir, out):
        T = fstar.shape[0]
        q1, q2, qp1, qp2 = init[0], init[1], init[2], init[3]
        xh1, xh2, xh3, fl1, fl2 = init[4], init[5], init[6], init[7], init[8]
        qd1 = qd2 = qe1 = qe2 = ei1 = ei2 = tp1 = tp2 = vi1 = vi2 = ZERO
        nb = max(d, 1)
        buf = np.empty((nb, 2), F)
        for i in range(nb):
            buf[i, 0] = fl1
            buf[i, 1] = fl2
        ptr = 0
        twokk = TWO * C.kk
        for k in range(T):
            # Encoders and true tip (_lean.make_step).
            qm1 = enc(q1, C.res1, quant)
            qm2 = enc(q2, C.res2, quant)
            s1, c1 = sincos(q1)
            s12, c12 = sincos(q1 + q2)
            px = C.l1 * c1 + C.l2 * c12
            py = C.l1 * s1 + C.l2 * s12
            dx = px - C.t0
            dy = py - C.t1
            dz = ZERO - C.t2
            X = dx * C.R00 + dy * C.R10 + dz * C.R20
            Y = dx * C.R01 + dy * C.R11 + dz * C.R21
            Z = dx * C.R02 + dy * C.R12 + dz * C.R22
            iz = ONE / Z
            fu = C.mu * X * iz + C.u0
            fv = C.mu * Y * iz + C.v0
            # Measurement: noise, outlier, drop / out of view → hold the last one; delay buffer.
            outlier = outu[k] < C.outlier_prob
            mu_ = fu + C.sigma * gauss[k, 0]
            mv_ = fv + C.sigma * gauss[k, 1]
            if outlier:
                mu_ = mu_ + C.outlier_px * outdir[k, 0]
                mv_ = mv_ + C.outlier_px * outdir[k, 1]
            visible = (fu >= ZERO) and (fu <= C.wm1) and (fv >= ZERO) and (fv <= C.hm1)
            dropped = dropu[k] < C.drop_prob
            hold = dropped or not visible
            if hold:
                mu_ = fl1
                mv_ = fl2
            if d > 0:
                uu = buf[ptr, 0]
                uv = buf[ptr, 1]
                buf[ptr, 0] = mu_
                buf[ptr, 1] = mv_
                ptr += 1
                if ptr == d:
                    ptr = 0
            else:
                uu = mu_
                uv = mv_
            # SMC with tanh (eq. 17, 27) and the clamped visual integral.
            e1 = uu - fref[k, 0]
            e2 = uv - fref[k, 1]
            vi1 = clip(vi1 + e1 * C.Tv, -C.lim, C.lim)
            vi2 = clip(vi2 + e2 * C.Tv, -C.lim, C.lim)
            S1 = e1 + C.smc_k * vi1
            S2 = e2 + C.smc_k * vi2
            vc1 = fsd[k, 0] - C.smc_k * e1 - C.Ks1 * np.tanh(C.Kb1 * S1)
            vc2 = fsd[k, 1] - C.smc_k * e2 - C.Ks2 * np.tanh(C.Kb2 * S2)
            # Observer depth.
            if xh3 > C.inv_min:
                z_hat = ONE / xh3
            else:
                z_hat = C.z_max
            # ṙ = J_I⁻¹ v_c on the model camera.
            ub = uu - C.u0m
            vb = uv - C.v0m
            izh = ONE / z_hat
            L00 = C.mu_m * izh
            L02 = -ub * izh
            L12 = -vb * izh
            a11 = L00 * C.Rm00 + L02 * C.Rm02
            a12 = L00 * C.Rm10 + L02 * C.Rm12
            a21 = L00 * C.Rm01 + L12 * C.Rm02
            a22 = L00 * C.Rm11 + L12 * C.Rm12
            det = a11 * a22 - a12 * a21
            rx = (a22 * vc1 - a12 * vc2) / det
            ry = (a11 * vc2 - a21 * vc1) / det
            # q̇_cmd = J_R(q_m)⁻¹ ṙ by damped least squares.
            sm1, cm1 = sincos(qm1)
            sm12, cm12 = sincos(qm1 + qm2)
            ja = -C.lm1 * sm1 - C.lm2 * sm12
            jb = -C.lm2 * sm12
            jc = C.lm1 * cm1 + C.lm2 * cm12
            jd = C.lm2 * cm12
            w = abs(ja * jd - jb * jc)
            lam = C.dls_lambda * clip(ONE - w / C.dls_w0, ZERO, ONE)
            lam2 = lam * lam
            A11 = ja * ja + jb * jb + lam2
            A12 = ja * jc + jb * jd
            A22 = jc * jc + jd * jd + lam2
            dA = A11 * A22 - A12 * A12
            y1 = (A22 * rx - A12 * ry) / dA
            y2 = (A11 * ry - A12 * rx) / dA
            qc1 = ja * y1 + jc * y2
            qc2 = jb * y1 + jd * y2
            near_sing = w < C.dls_w0
            # Model tip velocity J q̇_est and the observer (eq. 13–15), command input.
            pd1 = ja * qe1 + jb * qe2
            pd2 = jc * qe1 + jd * qe2
            ox = -(pd1 * C.Rm00 + pd2 * C.Rm10)
            oy = -(pd1 * C.Rm01 + pd2 * C.Rm11)
            oz = -(pd1 * C.Rm02 + pd2 * C.Rm12)
            yy1 = fstar[k, 0] - C.u0m
            yy2 = fstar[k, 1] - C.v0m
            for _ in range(nobs):
                oe1 = yy1 - xh1
                oe2 = yy2 - xh2
                aa1 = -C.mu_m * ox + yy1 * oz
                aa2 = -C.mu_m * oy + yy2 * oz
                n1 = xh1 + C.h_obs * (aa1 * xh3 + C.k1 * oe1)
                n2 = xh2 + C.h_obs * (aa2 * xh3 + C.k2 * oe2)
                n3 = xh3 + C.h_obs * (xh3 * xh3 * oz + C.k3 * (aa1 * oe1 + aa2 * oe2))
                if n3 < C.inv_min:
                    n3 = C.inv_min
                elif n3 > C.inv_max:
                    n3 = C.inv_max
                xh1 = n1
                xh2 = n2
                xh3 = n3
            # The joint steps with q̇_cmd held (robot.joint_hold_flat).
            out[k, 6] = q1
            out[k, 7] = q2
            out[k, 8] = qd1
            out[k, 9] = qd2
            ts1 = ts2 = pk1 = pk2 = dtau = nsat = ZERO
            for _ in range(nsub):
                jm1 = enc(q1, C.res1, quant)
                jm2 = enc(q2, C.res2, quant)
                qe1 = qe1 + C.alpha * ((jm1 - qp1) / C.dt - qe1)
                qe2 = qe2 + C.alpha * ((jm2 - qp2) / C.dt - qe2)
                er1 = qc1 - qe1
                eb1 = ei1 + C.dt * er1
                raw1 = C.kp1 * er1 + C.ki1 * eb1
                t1 = clip(raw1, -C.tmax1, C.tmax1)
                ei1 = eb1 + (C.aw1 * (t1 - raw1) / C.kis1 if C.hasi1 > ZERO else ZERO)
                er2 = qc2 - qe2
                eb2 = ei2 + C.dt * er2
                raw2 = C.kp2 * er2 + C.ki2 * eb2
                t2 = clip(raw2, -C.tmax2, C.tmax2)
                ei2 = eb2 + (C.aw2 * (t2 - raw2) / C.kis2 if C.hasi2 > ZERO else ZERO)
                s2, cq2 = sincos(q2)
                m11 = C.base1 + twokk * cq2
                m12 = C.m12c + C.kk * cq2
                hh = C.kk * s2
                r1 = (t1 - (-hh * (TWO * qd1 * qd2 + qd2 * qd2))) - (C.fv1 * qd1 + C.fc1 * np.tanh(qd1 / C.eps))
                r2 = (t2 - hh * qd1 * qd1) - (C.fv2 * qd2 + C.fc2 * np.tanh(qd2 / C.eps))
                inv_det = ONE / (m11 * C.m22 - m12 * m12)
                qd1 = qd1 + C.dt * ((C.m22 * r1 - m12 * r2) * inv_det)
                qd2 = qd2 + C.dt * ((m11 * r2 - m12 * r1) * inv_det)
                if abs(t1) >= C.tsat1 or abs(t2) >= C.tsat2:
                    nsat += ONE
                q1 = q1 + C.dt * qd1
                q2 = q2 + C.dt * qd2
                qp1 = jm1
                qp2 = jm2
                ts1 += t1
                ts2 += t2
                pk1 = max(pk1, abs(t1))
                pk2 = max(pk2, abs(t2))
                dtau = dtau + (abs(t1 - tp1) + abs(t2 - tp2))
                tp1 = t1
                tp2 = t2
            fin = (np.isfinite(q1) and np.isfinite(q2) and np.isfinite(qd1) and np.isfinite(qd2)
                   and np.isfinite(xh1) and np.isfinite(xh2) and np.isfinite(xh3))
            out[k, 0] = fu
            out[k, 1] = fv
            out[k, 2] = uu
            out[k, 3] = uv
            out[k, 4] = vc1
            out[k, 5] = vc2
            out[k, 10] = qc1
            out[k, 11] = qc2
            out[k, 12] = pd1
            out[k, 13] = pd2
            out[k, 14] = ts1 / C.nsub_f
            out[k, 15] = ts2 / C.nsub_f
            out[k, 16] = pk1
            out[k, 17] = pk2
            out[k, 18] = dtau
            out[k, 19] = z_hat
            out[k, 20] = Z
            out[k, 21] = ONE if dropped else ZERO
            out[k, 22] = ONE if (outlier and not hold) else ZERO
            out[k, 23] = ZERO if visible else ONE
            out[k, 24] = ONE if near_sing else ZERO
            out[k, 25] = nsat
            out[k, 26] = ONE if fin else ZERO
            fl1 = mu_
            fl2 = mv_

    @jit
    def horner5(c, comp, t):
        # Σ_j c[j, comp] t^j, j = 0..5 (metrics._horner / ph_spline._horner_vec)
        acc = c[5, comp]
        for j in range(4, -1, -1):
            acc = acc * t + c[j, comp]
        return acc

    @jit
    def xy_d1_d2(c, comp, t):
        # metrics._xy_d1_d2, one component: value, first and second derivative.
        x = horner5(c, comp, t)
        c1_4 = c[5, comp] * J1[4]
        acc1 = c1_4
        for i in range(3, -1, -1):
            acc1 = acc1 * t + c[i + 1, comp] * J1[i]
        # c2[i] = c1[i + 1] * (i + 1) = c[i + 2] * (i + 2) * (i + 1), i = 0..3
        acc2 = (c[5, comp] * J1[4]) * J1[3]
        for i in range(2, -1, -1):
            acc2 = acc2 * t + (c[i + 2, comp] * J1[i + 1]) * J1[i]
        return x, acc1, acc2

    @jit
    def safe_sqrt(d2):
        if d2 > ZERO:
            return np.sqrt(d2)
        if np.isnan(d2):
            return d2
        return ZERO

    @jit
    def contour_distance(knots, coef, fx, fy, s0, window, hi):
        # metrics.contour_distance(window) = _nearest_knot + closest_parameter (Newton) + spline.point.
        n = knots.shape[0]
        nf = F(n)
        base = np.floor(s0)
        best = ZERO
        bj = 0
        for j in range(2 * window + 1):
            cc = base + F(j - window)
            idx = int(cc - nf * np.floor(cc / nf)) % n
            ddx = knots[idx, 0] - fx
            ddy = knots[idx, 1] - fy
            d2 = ddx * ddx + ddy * ddy
            if j == 0 or d2 < best:
                best = d2
                bj = j
        m = base + F(bj - window)
        far = bj == 0 or bj == 2 * window
        kseg = int(m - nf * np.floor(m / nf)) % n
        ka = (kseg - 1) % n
        u = ZERO
        for _ in range(NEWTON_ITERS):
            if u < ZERO:
                ca = coef[ka]
                t = u + ONE
            else:
                ca = coef[kseg]
                t = u
            x, x1, x2 = xy_d1_d2(ca, 0, t)
            y, y1, y2 = xy_d1_d2(ca, 1, t)
            ex = x - fx
            ey = y - fy
            g = ex * x1 + ey * y1
            sp = x1 * x1 + y1 * y1
            gp = sp + ex * x2 + ey * y2
            if not gp > ZERO:
                gp = sp
            u = clip(u - clip(g / gp, NEG_HALF, HALF), NEG_ONE, hi)
        s = m + u
        mf = np.floor(s)
        lap = np.floor(mf / nf)
        kp = min(max(int(mf - lap * nf), 0), n - 1)
        t = s - mf
        ddx = fx - horner5(coef[kp], 0, t)
        ddy = fy - horner5(coef[kp], 1, t)
        return safe_sqrt(ddx * ddx + ddy * ddy), far

    @jit
    def metrics(C, nsub, window, fstar, xi, mask, knots, coef, out, met):
        T = fstar.shape[0]
        n_lap = 0
        ts1 = ts2 = ZERO
        tmx = NEG_INF
        cs1 = cs2 = ZERO
        cmx = NEG_INF
        ds1 = ZERO
        dmx = NEG_INF
        chat = ZERO
        n_far = 0
        last = 0
        tau_peak = NEG_INF
        n_drop = n_out = n_oov = n_ns = n_sat = 0
        all_fin = True
        for k in range(T):
            tau_peak = max(tau_peak, max(out[k, 16], out[k, 17]))
            n_drop += 1 if out[k, 21] > HALF else 0
            n_out += 1 if out[k, 22] > HALF else 0
            n_oov += 1 if out[k, 23] > HALF else 0
            n_ns += 1 if out[k, 24] > HALF else 0
            n_sat += int(np.round(out[k, 25]))
            all_fin = all_fin and out[k, 26] > HALF
            if not mask[k]:
                continue
            n_lap += 1
            last = k
            fx = out[k, 0]
            fy = out[k, 1]
            ex = fx - fstar[k, 0]
            ey = fy - fstar[k, 1]
            tr = safe_sqrt(ex * ex + ey * ey)
            ts1 += tr
            ts2 += tr * tr
            tmx = max(tmx, tr)
            cd, far = contour_distance(knots, coef, fx, fy, xi[k], window, C.newton_hi)
            cs1 += cd
            cs2 += cd * cd
            cmx = max(cmx, cd)
            n_far += 1 if far else 0
            de = abs(out[k, 19] - out[k, 20]) / out[k, 20]
            ds1 += de
            dmx = max(dmx, de)
            chat += out[k, 18]
        nn = F(max(n_lap, 1))
        met[0] = ts1 / nn
        met[1] = safe_sqrt(ts2 / nn)
        met[2] = tmx if n_lap > 0 else ZERO
        met[3] = cs1 / nn
        met[4] = safe_sqrt(cs2 / nn)
        met[5] = cmx if n_lap > 0 else ZERO
        met[6] = ds1 / nn
        met[7] = dmx if n_lap > 0 else ZERO
        met[8] = abs(out[last, 19] - out[last, 20]) / out[last, 20]
        met[9] = tau_peak
        met[10] = chat / F(max(n_lap * nsub, 1))
        met[11] = n_drop
        met[12] = n_out
        met[13] = n_oov
        met[14] = n_ns
        met[15] = n_sat
        met[16] = ONE if (all_fin and np.isfinite(met[4]) and np.isfinite(met[1])) else ZERO
        met[17] = n_lap
        met[18] = n_far

    @njit(parallel=True, fastmath=fastmath, cache=False)
    def forward(C, ints, init, fstar, fsd, fref, gauss, dropu, outu, outdir, xi, mask, knots, coef, out, met):
        d, nsub, nobs, quant, window = ints[0], ints[1], ints[2], ints[3] != 0, ints[4]
        for b in prange(out.shape[0]):
            rollout(C, d, nsub, nobs, quant, init, fstar, fsd, fref, gauss[b], dropu[b], outu[b], outdir[b], out[b])
            metrics(C, nsub, window, fstar, xi, mask, knots, coef, out[b], met[b])

    @njit(fastmath=fastmath, cache=False)
    def quantize(q, r):
        o = np.empty_like(q)
        for i in range(q.shape[0]):
            o[i] = enc(q[i], r, True)
        return o

    return _Kernels(forward, quantize, numba)


_Kernels = collections.namedtuple("_Kernels", "forward quantize numba")


# --------------------------------------------------------------------------- inputs from the JAX scenario


def check_supported(sc) -> None:
    bad = []
    for name, want in (("controller", "smc_tanh"), ("depth_mode", "observer"), ("observer_input", "command"),
                       ("integrator", "euler"), ("joint_substeps", 1)):
        if getattr(sc, name) != want:
            bad.append(f"{name}={getattr(sc, name)!r} (supported: {want!r})")
    if 2 * WINDOW + 1 >= sc.path.n_segments:
        bad.append(f"path with {sc.path.n_segments} segments (the windowed contour search needs > {2 * WINDOW + 1})")
    if bad:
        raise SystemExit("bench_numba: unsupported scenario: " + "; ".join(bad))


def scenario_constants(sc, np_dtype):
    """All the scenario's constants as a :class:`Consts` of ``np_dtype`` scalars, plus the int parameters."""
    from ibvs_jax import observer, robot, sim

    check_supported(sc)
    g = lambda x: np.asarray(x, np.float64)  # noqa: E731
    cam, cam_m = sc.camera, sim.model_camera(sc)
    rob, rob_m = sc.robot, sim.model_robot(sc)
    R, t, Rm = g(cam.R_wc), g(cam.t_wc), g(cam_m.R_wc)
    res = g(robot.joint_resolution(rob))
    dt = float(sc.Tj)
    Kp, Ki, tmax, Tt = g(rob.Kp), g(rob.Ki), g(rob.tau_max), g(rob.Tt)
    has_i = Ki > 0
    m, l, lc, I, G, Jm = g(rob.m), g(rob.l), g(rob.lc), g(rob.I), np.abs(g(rob.G)), g(rob.Jm)
    m2, l1, lc2, I2 = m[1], l[0], lc[1], I[1]
    lm = g(rob_m.l)
    v = dict(
        R00=R[0, 0], R01=R[0, 1], R02=R[0, 2], R10=R[1, 0], R11=R[1, 1], R12=R[1, 2], R20=R[2, 0], R21=R[2, 1],
        R22=R[2, 2], t0=t[0], t1=t[1], t2=t[2], mu=g(cam.mu), u0=g(cam.u0), v0=g(cam.v0),
        wm1=cam.width - 1, hm1=cam.height - 1,
        Rm00=Rm[0, 0], Rm01=Rm[0, 1], Rm02=Rm[0, 2], Rm10=Rm[1, 0], Rm11=Rm[1, 1], Rm12=Rm[1, 2],
        mu_m=g(cam_m.mu), u0m=g(cam_m.u0), v0m=g(cam_m.v0), l1=l[0], l2=l[1], lm1=lm[0], lm2=lm[1],
        sigma=g(sc.noise.sigma_px), outlier_prob=g(sc.noise.outlier_prob), outlier_px=g(sc.noise.outlier_px),
        drop_prob=g(sc.noise.drop_prob),
        Tv=sc.Tv, lim=g(sc.e_int_limit), smc_k=g(sc.smc.k), Ks1=g(sc.smc.Ks)[0], Ks2=g(sc.smc.Ks)[1],
        Kb1=g(sc.smc.Kb)[0], Kb2=g(sc.smc.Kb)[1], dls_lambda=g(sc.dls_lambda), dls_w0=g(sc.dls_w0),
        k1=g(sc.observer.k1), k2=g(sc.observer.k2), k3=g(sc.observer.k3),
        h_obs=np_dtype(sc.Tv) / np_dtype(sc.observer_substeps),
        inv_min=observer.INV_DEPTH_MIN, inv_max=observer.INV_DEPTH_MAX, z_max=1.0 / observer.INV_DEPTH_MIN,
        res1=res[0], res2=res[1], dt=dt, alpha=dt / (g(rob.vel_filter_tau) + dt),
        kp1=Kp[0], kp2=Kp[1], ki1=Ki[0], ki2=Ki[1], kis1=Ki[0] if has_i[0] else 1.0, kis2=Ki[1] if has_i[1] else 1.0,
        hasi1=float(has_i[0]), hasi2=float(has_i[1]), aw1=min(dt / Tt[0], 1.0), aw2=min(dt / Tt[1], 1.0),
        tmax1=tmax[0], tmax2=tmax[1], tsat1=tmax[0] * (1.0 - 1e-6), tsat2=tmax[1] * (1.0 - 1e-6),
        base1=I[0] + m[0] * lc[0] ** 2 + I2 + m2 * (l1 * l1 + lc2 * lc2) + G[0] ** 2 * Jm[0],
        kk=m2 * l1 * lc2, m12c=I2 + m2 * lc2 * lc2, m22=I2 + m2 * lc2 * lc2 + G[1] ** 2 * Jm[1],
        fv1=G[0] * G[0] * g(rob.B)[0], fv2=G[1] * G[1] * g(rob.B)[1], fc1=G[0] * g(rob.Tc)[0],
        fc2=G[1] * g(rob.Tc)[1], eps=g(rob.coulomb_eps), nsub_f=sc.joint_steps_per_visual,
        newton_hi=1.0 - 1e-12 if np_dtype == np.float64 else 1.0 - 1e-6,
    )
    C = Consts(**{k: np_dtype(v[k]) for k in CONST_FIELDS})
    ints = np.array([sc.noise.delay_steps, sc.joint_steps_per_visual, sc.observer_substeps,
                     int(bool(sc.quantize_encoders)), WINDOW], np.int64)
    return C, ints


_PREP = []


def _jax_prep():
    """(prep(sc), draws(sc, keys)), jitted once per process: what ``sim._simulate`` computes before its scan."""
    if _PREP:
        return _PREP[0]
    import jax
    import jax.numpy as jnp

    from ibvs_jax import camera, metrics, observer, robot, sim

    def prep(sc):
        dtype = sc.fixed_depth.dtype
        T, d = sc.n_steps, sc.noise.delay_steps
        cmd = sim.command_trajectory(sc)
        f_ref = cmd.f_star
        if sc.compare_delayed and d > 0:
            f_ref = jnp.concatenate([jnp.repeat(cmd.f_star[:1], d, axis=0), cmd.f_star[:-d]], axis=0)
        cam_m = sim.model_camera(sc)
        c0m = jnp.stack([cam_m.u0, cam_m.v0])
        q0 = sim.initial_joint_angles(sc)
        js0 = robot.init_joint_state(sc.robot, q0, quantize_encoders=sc.quantize_encoders)
        f0 = camera.project(sc.camera, robot.forward_kinematics(sc.robot, q0))
        y0 = cmd.f_star[0] if sc.observer_input == "command" else f0
        x0 = observer.observer_init(y0 - c0m, sc.observer_z0)
        init = jnp.concatenate([js0.q, js0.q_meas_prev, x0, f0]).astype(dtype)
        t = jnp.arange(T, dtype=dtype) * sc.Tv
        mask = metrics.lap_mask(sc, type("R", (), {"t": t})(), min(2, sc.feed.laps))
        return dict(init=init, fstar=cmd.f_star, fsd=cmd.f_star_dot, fref=f_ref, xi=cmd.xi, mask=mask,
                    knots=sc.path.knots, coef=sc.path.coef)

    def draws(sc, keys):
        return jax.vmap(lambda k: camera.draw_measurement(k, sc.n_steps, sc.fixed_depth.dtype))(keys)

    _PREP.append((jax.jit(prep), jax.jit(draws)))
    return _PREP[0]


def scenario_inputs(sc, keys, np_dtype):
    """The precomputed loop inputs of ``sim._simulate`` (seed-independent ones once, the draws per key), and the
    lap-2 mask, as numpy arrays of ``np_dtype``. Returns (dict of arrays, seconds the JAX part took)."""
    import jax

    prep, draws = _jax_prep()
    t0 = time.perf_counter()
    base = jax.block_until_ready(prep(sc))
    dr = jax.block_until_ready(draws(sc, keys))
    jax_s = time.perf_counter() - t0
    a = {k: np.ascontiguousarray(np.asarray(x), np_dtype if k != "mask" else np.bool_) for k, x in base.items()}
    a.update(gauss=np.ascontiguousarray(np.asarray(dr.gauss), np_dtype),
             drop_u=np.ascontiguousarray(np.asarray(dr.drop_u), np_dtype),
             outlier_u=np.ascontiguousarray(np.asarray(dr.outlier_u), np_dtype),
             outlier_dir=np.ascontiguousarray(np.asarray(dr.outlier_dir), np_dtype))
    assert len(a["init"]) == len(_INIT)
    return a, jax_s


def run_numba(forward, C, ints, a, np_dtype):
    """One call of the numba forward on fresh output arrays; returns (out (B, T, 27), met (B, 19))."""
    B, T = a["gauss"].shape[:2]
    out = np.empty((B, T, N_SIG), np_dtype)
    met = np.empty((B, len(METRIC_FIELDS)), np_dtype)
    forward(C, ints, a["init"], a["fstar"], a["fsd"], a["fref"], a["gauss"], a["drop_u"], a["outlier_u"],
            a["outlier_dir"], a["xi"], a["mask"], a["knots"], a["coef"], out, met)
    return out, met


def jax_metrics_array(m) -> np.ndarray:
    return np.stack([np.asarray(getattr(m, f), np.float64) for f in METRIC_FIELDS], axis=-1)


# --------------------------------------------------------------------------- validation (float64 subprocess)


def _compare_signals(sc, keys, out) -> dict:
    """Every packed signal of the numba rollout against ``ij.simulate(sc, key)``, seed by seed."""
    import ibvs_jax as ij

    sig, flags_bad, first_bad = {}, {}, None
    for s in range(len(keys)):
        roll = ij.simulate(sc, keys[s])
        col = 0
        for nm, w in SIGNALS:
            ref = np.asarray(getattr(roll, nm), np.float64).reshape(sc.n_steps, w)
            got = out[s, :, col:col + w].astype(np.float64)
            col += w
            if nm in FLAG_SIGNALS:
                flags_bad[nm] = flags_bad.get(nm, 0) + int(np.sum(ref != got))
                continue
            scale = max(1.0, float(np.max(np.abs(ref))))
            per_step = np.max(np.abs(got - ref), axis=1)
            diff = float(np.max(per_step))
            prev = sig.get(nm, (0.0, 0.0))
            sig[nm] = (max(prev[0], diff), max(prev[1], diff / scale))
            bad = np.flatnonzero(per_step / scale > TOL)
            if bad.size:
                first_bad = int(bad[0]) if first_bad is None else min(first_bad, int(bad[0]))
    return dict(signals=sig, flag_mismatches=flags_bad, first_bad_step=first_bad)


def _compare_metrics(sc, keys, met) -> dict:
    """The numba metrics against ``batch._batched`` (the JAX forward's simulate + evaluate)."""
    from ibvs_jax import batch

    mj = jax_metrics_array(batch._batched(sc, keys))
    mdiff = {}
    for i, f in enumerate(METRIC_FIELDS):
        ref, got = mj[:, i], met[:, i].astype(np.float64)
        if f in COUNT_FIELDS:
            mdiff[f] = ["count", int(np.sum(ref != got))]
        else:
            diff = float(np.max(np.abs(got - ref)))
            mdiff[f] = ["value", diff, diff / max(1.0, float(np.max(np.abs(ref)))),
                        float(np.mean(got)), float(np.mean(ref))]
    return mdiff


def _validate_worker(n_seeds: int, fastmath) -> dict:
    """float64 validation (run in a subprocess: x64 is fixed when JAX starts)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import ibvs_jax as ij
    from ibvs_jax import batch, robot

    K = make_forward(np.float64, fastmath)
    sc_q = ij.default_scenario()  # the scenario as it is (encoder quantisation on)
    sc_x = ij.default_scenario(quantize_encoders=False)
    d0 = sc_q.noise.delay_steps
    res = dict(dtype="float64", tol=TOL, numba=K.numba.__version__, fastmath=str(fastmath), cases=[])

    def run(sc, n):
        keys = batch.seed_keys(0, n)
        C, ints = scenario_constants(sc, np.float64)
        a, _ = scenario_inputs(sc, keys, np.float64)
        out, met = run_numba(K.forward, C, ints, a, np.float64)
        return keys, out, met

    # 1. Exact (gating): quantisation off, so that round-off cannot flip an encoder count.
    extra = [(d, 2, False) for d in (0, 2) if d != d0]  # the delay buffer's other branches; metrics do not depend on d
    for d, n, with_metrics in [(d0, n_seeds, True)] + extra:
        sc = sc_x if d == d0 else sc_x.replace(noise=sc_x.noise.replace(delay_steps=d))
        keys, out, met = run(sc, n)
        c = dict(name=f"exact: quantisation off, delay {d}", kind="exact", seeds=n, **_compare_signals(sc, keys, out))
        ok = c["first_bad_step"] is None and not any(c["flag_mismatches"].values())
        if with_metrics:
            c["metrics"] = _compare_metrics(sc, keys, met)
            ok = ok and all((v[1] == 0) if v[0] == "count" else (v[2] <= TOL) for v in c["metrics"].values())
        c["ok"] = bool(ok)
        res["cases"].append(c)

    # 2. The encoder (gating, exact): numba's floor(x + 1/2) quantiser against robot.quantize, on the true
    #    joint angles of the quantised rollouts and on 10^6 random angles.
    keys, out, met = run(sc_q, n_seeds)
    q = np.concatenate([out[:, :, 6:8].reshape(-1, 2),
                        np.random.default_rng(0).uniform(-4.0, 4.0, (500_000, 2))]).astype(np.float64)
    res_j = np.asarray(robot.joint_resolution(sc_q.robot), np.float64)
    ref = np.asarray(jax.jit(robot.quantize)(sc_q.robot, q))
    got = np.stack([K.quantize(np.ascontiguousarray(q[:, j]), res_j[j]) for j in (0, 1)], axis=-1)
    n_bad = int(np.sum(ref != got))
    res["cases"].append(dict(name="encoder quantiser vs robot.quantize", kind="encoder", n=int(q.size),
                             mismatches=n_bad, ok=n_bad == 0))

    # 3. The scenario as it is (quantisation on): equal until round-off (XLA contracts a·b + c into FMAs,
    #    numba with fastmath=False does not) flips an encoder count, then statistically. Loose gate on the
    #    seed-mean lap-2 RMS errors (≤ 1 % relative) and on the counts that do not depend on noise.
    c = dict(name=f"scenario as is: quantisation on, delay {d0}", kind="stat", seeds=n_seeds,
             **_compare_signals(sc_q, keys, out))
    c["metrics"] = _compare_metrics(sc_q, keys, met)
    m = c["metrics"]
    rel = lambda f: abs(m[f][3] - m[f][4]) / abs(m[f][4])  # noqa: E731
    c["ok"] = bool(rel("contour_rms") <= 0.01 and rel("tracking_rms") <= 0.01 and m["lap2_steps"][1] == 0
                   and m["all_finite"][1] == 0 and not any(c["flag_mismatches"].values()))
    res["cases"].append(c)
    res["ok"] = all(c["ok"] for c in res["cases"])
    return res


def _print_validation(v: dict) -> None:
    print(f"**Validation** (float64, numba fastmath={v['fastmath']} vs `ij.simulate` per seed — all 27 packed "
          f"signals — and `batch._batched` metrics; exact: max |Δ| / max(1, max |JAX|) ≤ {v['tol']:g} at every "
          "step, flags and counts equal):\n")
    for c in v["cases"]:
        head = f"* {'PASS' if c['ok'] else 'FAIL'} — {c['name']}"
        if c["kind"] == "encoder":
            print(f"{head}: {c['mismatches']} mismatches in {c['n']} values")
            continue
        print(f"{head}, {c['seeds']} seeds")
        worst = max(c["signals"].items(), key=lambda kv: kv[1][1])
        print("  * max |Δ|: " + ", ".join(f"{k} {d:.1e}" for k, (d, _) in c["signals"].items()))
        first = c["first_bad_step"]
        print(f"  * worst relative: {worst[0]} {worst[1][1]:.1e}; first step beyond {v['tol']:g}: "
              f"{'none' if first is None else first}; flag mismatches: "
              + (", ".join(f"{k} {n}" for k, n in c["flag_mismatches"].items() if n) or "none"))
        if "metrics" in c:
            m = c["metrics"]
            vals = {k: x for k, x in m.items() if x[0] == "value"}
            wm = max(vals.items(), key=lambda kv: kv[1][2])
            cm = {k: x[1] for k, x in m.items() if x[0] == "count" and x[1]}
            print(f"  * metrics: worst relative {wm[0]} {wm[1][2]:.1e}; count mismatches: {cm or 'none'}; seed means "
                  "numba / JAX: " + ", ".join(f"{k} {m[k][3]:.5g} / {m[k][4]:.5g}" for k in
                                              ("contour_rms", "tracking_rms", "depth_err_mean", "chatter", "tau_peak")))
    print()


# --------------------------------------------------------------------------- timing (main process)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", default="1,16,256", help="comma-separated batch sizes B (default 1,16,256)")
    ap.add_argument("--dtype", choices=("f32", "f64"), default="f32")
    ap.add_argument("--threads", type=int, default=None, help="numba threads (default: all cores)")
    ap.add_argument("--devices", type=int, default=os.cpu_count() or 1,
                    help="XLA host devices for the sharded JAX rows (default: all cores; 1: no sharded rows)")
    ap.add_argument("--repeats", type=int, default=3, help="timing repeats (min is reported)")
    ap.add_argument("--validate-seeds", type=int, default=3)
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="JSON output file")
    ap.add_argument("--contract", action="store_true",
                    help="numba fastmath={'contract'} (lets LLVM fuse a·b + c into FMAs, as XLA:CPU does) "
                         "instead of fastmath=False, for validation and timing")
    ap.add_argument("--_validate", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    fastmath = {"contract"} if args.contract else False

    if args._validate:
        print(_RESULT + json.dumps(_validate_worker(args.validate_seeds, fastmath)), flush=True)
        return 0

    batches = [int(b) for b in args.batch.split(",") if b.strip()]
    if not batches or min(batches) < 1:
        ap.error("--batch needs positive integers")
    t_start = time.perf_counter()

    # 1. Validation first, in float64 (a fresh process: x64 is fixed when JAX starts).
    print("[bench_numba] validating in float64 (subprocess) ...", file=sys.stderr, flush=True)
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    p = subprocess.run([sys.executable, os.path.abspath(__file__), "--_validate", "--validate-seeds",
                        str(args.validate_seeds)] + (["--contract"] if args.contract else []),
                       capture_output=True, text=True, env=env)
    val = next((json.loads(ln[len(_RESULT):]) for ln in p.stdout.splitlines() if ln.startswith(_RESULT)), None)
    if val is None:
        print(f"bench_numba: validation did not run (exit {p.returncode}):\n{p.stderr[-3000:]}", file=sys.stderr)
        return 1
    _print_validation(val)
    if not val["ok"]:
        print("bench_numba: VALIDATION FAILED — no timings printed.", file=sys.stderr)
        return 1

    # 2. Timing, in the requested dtype, JAX and numba in this process.
    import jax

    if args.dtype == "f64":
        jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_num_cpu_devices", max(1, args.devices))
    from jax.sharding import NamedSharding, PartitionSpec as P

    import ibvs_jax as ij
    from ibvs_jax import batch

    np_dtype = np.float64 if args.dtype == "f64" else np.float32
    K = make_forward(np_dtype, fastmath)
    forward, numba = K.forward, K.numba
    n_threads = args.threads or numba.config.NUMBA_NUM_THREADS
    sc = ij.default_scenario()
    C, ints = scenario_constants(sc, np_dtype)
    steps = sc.n_steps * sc.joint_steps_per_visual
    devs = jax.devices()
    n_dev = len(devs)
    mesh = batch.seed_mesh()
    seed_sh, repl = NamedSharding(mesh, P("seed")), NamedSharding(mesh, P())
    sc1 = jax.device_put(sc, devs[0])
    sc_r = jax.device_put(sc, repl)

    rows = []
    compiled_numba = False
    for B in batches:
        print(f"[bench_numba] B = {B} ...", file=sys.stderr, flush=True)
        keys = batch.seed_keys(0, B)
        a, _ = scenario_inputs(sc, keys, np_dtype)  # outside every timed region
        # The same inputs, timed as JAX makes them (jitted, warm): what numba is given precomputed.
        _, inp_s = scenario_inputs(sc, keys, np_dtype)
        row = dict(B=B, inputs_jax_s=inp_s)
        numba.set_num_threads(n_threads)
        t0 = time.perf_counter()
        out, met = run_numba(forward, C, ints, a, np_dtype)
        first = time.perf_counter() - t0
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            out, met = run_numba(forward, C, ints, a, np_dtype)
            ts.append(time.perf_counter() - t0)
        row.update(numba_first_s=first, numba_compile_s=(first - min(ts)) if not compiled_numba else 0.0,
                   numba_s=min(ts), numba_rate=B * steps / min(ts), numba_threads=n_threads)
        compiled_numba = True
        if n_threads > 1:
            numba.set_num_threads(1)
            ts1 = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                run_numba(forward, C, ints, a, np_dtype)
                ts1.append(time.perf_counter() - t0)
            numba.set_num_threads(n_threads)
            row.update(numba1_s=min(ts1), numba1_rate=B * steps / min(ts1))
        # JAX forward, one device (bench_sim's helpers: lower().compile(), min of timeit.repeat).
        k1 = jax.device_put(keys, devs[0])
        compiled, c_s, _ = bench_sim._compile(batch._batched, sc1, k1)
        mj = jax.block_until_ready(compiled(sc1, k1))
        run_s = bench_sim._time(lambda c=compiled, k=k1: c(sc1, k), args.repeats)
        row.update(jax1_compile_s=c_s, jax1_s=run_s, jax1_rate=B * steps / run_s)
        mja = jax_metrics_array(mj)
        ci = METRIC_FIELDS.index("contour_rms")
        row.update(contour_rms_numba=float(np.mean(met[:, ci])), contour_rms_jax=float(np.mean(mja[:, ci])),
                   all_finite_numba=bool(np.all(met[:, METRIC_FIELDS.index("all_finite")] > 0.5)))
        if n_dev > 1 and B % n_dev == 0:
            kN = jax.device_put(keys, seed_sh)
            compiled, c_s, _ = bench_sim._compile(batch._batched, sc_r, kN)
            jax.block_until_ready(compiled(sc_r, kN))
            run_s = bench_sim._time(lambda c=compiled, k=kN: c(sc_r, k), args.repeats)
            row.update(jaxN_compile_s=c_s, jaxN_s=run_s, jaxN_rate=B * steps / run_s)
        rows.append(row)
        del out, met

    from importlib.metadata import version

    machine = dict(cpu=bench_sim._cpu_model(), cores=os.cpu_count(), affinity=len(os.sched_getaffinity(0)),
                   python=platform.python_version(), jax=version("jax"), jaxlib=version("jaxlib"),
                   numba=numba.__version__, llvmlite=version("llvmlite"), numpy=np.__version__,
                   threading_layer=_threading_layer(numba), loadavg=os.getloadavg(),
                   date=time.strftime("%Y-%m-%d %H:%M:%S"))
    f = lambda x, p=2: "–" if x is None else f"{x:.{p}f}"  # noqa: E731
    lines = [
        f"**Machine:** {machine['cpu']}, {machine['cores']} cores (affinity {machine['affinity']}); Python "
        f"{machine['python']}, numpy {machine['numpy']}, numba {machine['numba']} (llvmlite {machine['llvmlite']}, "
        f"threading layer {machine['threading_layer']}), jax {machine['jax']} / jaxlib {machine['jaxlib']}; "
        f"load average {machine['loadavg'][0]:.1f}; {machine['date']}.",
        "",
        f"Default scenario, {args.dtype}: {sc.n_steps} visual × {sc.joint_steps_per_visual} joint steps. Both "
        "sides compute the rollout and the lap-2 metrics (numba: contour distance on lap-2 steps only, same "
        "values). numba gets f*, ḟ*, f_ref, ξ, the noise draws, the initial state and the lap-2 mask precomputed "
        "(JAX computes them inside its forward; 'JAX inputs s' is their jitted cost). Rates: M seed·joint-steps/s, "
        f"run time = min of {args.repeats}; numba 'compile' = first call − run time (first B only). "
        f"numba {n_threads} threads = `prange` over seeds; JAX {n_dev} dev = seed axis sharded over {n_dev} "
        "host devices (B a multiple of it).",
        "",
        f"| B | numba compile s | numba {n_threads} thr s | numba {n_threads} thr M/s | numba 1 thr M/s "
        f"| JAX 1 dev compile s | JAX 1 dev s | JAX 1 dev M/s | JAX {n_dev} dev M/s | JAX inputs s "
        f"| JAX 1 dev / numba 1 thr | JAX {n_dev} dev / numba {n_threads} thr | contour_rms numba / JAX px |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        n1 = r.get("numba1_rate", r["numba_rate"] if n_threads == 1 else None)
        jN = r.get("jaxN_rate", r["jax1_rate"] if n_dev == 1 else None)
        lines.append(
            f"| {r['B']} | {f(r['numba_compile_s'], 1) if r['numba_compile_s'] else '–'} | {f(r['numba_s'], 4)} "
            f"| {f(r['numba_rate'] / 1e6)} | {f(n1 and n1 / 1e6)} | {f(r['jax1_compile_s'], 1)} "
            f"| {f(r['jax1_s'], 4)} | {f(r['jax1_rate'] / 1e6)} | {f(jN and jN / 1e6)} | {f(r['inputs_jax_s'], 4)} "
            f"| {f(n1 and r['jax1_rate'] / n1)}× | {f(jN and jN / r['numba_rate'])}× "
            f"| {r['contour_rms_numba']:.4f} / {r['contour_rms_jax']:.4f} |")
    lines += ["", "Issue 12 target: JAX ≥ 2× numba (same run, all cores) — read the "
              f"'JAX {n_dev} dev / numba {n_threads} thr' column; printed, not asserted.",
              f"Total wall time {time.perf_counter() - t_start:.0f} s (validation included)."]
    print("\n".join(lines))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(dict(machine=machine, args=vars(args), validation=val, rows=rows, markdown="\n".join(lines)), fh,
                  indent=1)
    print(f"\nwrote {args.out}", file=sys.stderr)
    return 0


def _threading_layer(numba) -> str:
    try:
        return numba.threading_layer()
    except ValueError:  # no parallel region run yet
        return "?"


if __name__ == "__main__":
    sys.exit(main())
