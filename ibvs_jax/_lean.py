"""The visual step of the closed loop, written for XLA:CPU (issue 12).

Same model, same equations and the same order of operations as the readable
step in :func:`ibvs_jax.sim._simulate` (which composes ``camera.project``,
``camera.measure``, ``controllers.visual_control``,
``controllers.feature_to_tip_velocity``, ``robot.jacobian``,
``controllers.dls_solve``, ``observer.observer_step`` and
``robot.joint_hold``), but on per-component scalars carried as one flat
tuple. Under ``vmap`` every carried quantity is then one contiguous (B,)
vector and the step has no length-2/3 reductions, stacks, slices or
concatenates inside the loop — the ops XLA:CPU cannot fuse or vectorise
(each became its own kernel, often with a layout copy). The per-step signals
are returned unpacked (``sim._simulate`` packs them into one vector per step;
the in-loop metrics of ``batch.rollout_metrics`` read them directly).

Equality with the readable step: ``tests/test_fused.py`` (float64, encoder
quantisation off: every Rollout field to 1e-10 relative, for every
controller, depth mode, observer input and delays 0–2; the low-pass and the
predictive feature filters with delays 0 and 2, the measured-input observer
and a gain schedule on the filter; the calibrating filter with delay 2).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import observer as _observer
from . import robot as _robot
from ._fusion import runtime_one
from ._fusion import stage as _stage
from ._trig import sincos

#: The calibrating filter's regressor scale, px (= sim.CAL_REGRESSOR_PX; sim imports this module).
_sim_cal_regressor_px = 100.0

#: Materialise the values the parts of the step share (:func:`ibvs_jax._fusion.stage`).
STAGES = True


def flatten_carry(c, d: int, measured_obs: bool) -> tuple:
    """The readable loop's carry (``sim._Carry``) as the flat scalar tuple."""
    js = c.joint
    flat = [js.q[0], js.q[1], js.qd[0], js.qd[1], js.q_meas_prev[0], js.q_meas_prev[1], js.qd_est[0], js.qd_est[1],
            js.e_int[0], js.e_int[1], c.tau_prev[0], c.tau_prev[1],
            c.e_int[0], c.e_int[1], c.x_hat[0], c.x_hat[1], c.x_hat[2], c.f_last[0], c.f_last[1]]
    for i in range(max(d, 1)):
        flat += [c.meas_buf[i, 0], c.meas_buf[i, 1]]
    if measured_obs:
        for i in range(d):
            flat += [c.vc_buf[i, 0], c.vc_buf[i, 1], c.vc_buf[i, 2]]
    if c.p_buf is not None:
        for i in range(d + 1):
            flat += [c.p_buf[i, 0], c.p_buf[i, 1]]
    if c.e_hat is not None:
        flat += [c.e_hat[0], c.e_hat[1]]
    if c.cal is not None:
        th, P = c.cal
        flat += [th[i, j] for i in range(2) for j in range(3)] + [P[i, j] for i in range(3) for j in range(i, 3)]
    return tuple(flat)


def make_step(sc, cam_m, rob_m, n_sub: int, d: int, measured_obs: bool, filtered: bool = False, c_reg=None):
    """``step(flat, xs) -> (flat, signals)`` for ``lax.scan``; ``xs`` =
    ``(f_star, f_star_dot, f_ref, draws, gain multipliers, filter inputs (α, Δf_ref or None)
    or None)`` of one visual step, as in the readable loop (``filtered``: the feature filter is
    on; its state ends the carry: the predictive filter's d + 1 encoder image points then ê, the
    calibrating filter's d + 1 encoder image points then θ (6, row-major) and the upper triangle of
    P (6); ``c_reg``: the calibrating filter's regressor centre, px); ``signals``: the dict of ``sim._SIGNAL_SIZES`` (two-component
    signals as pairs of scalars; ``sim._pack`` packs them)."""
    dtype = sc.fixed_depth.dtype
    cam, rob, noise = sc.camera, sc.robot, sc.noise
    Tv = sc.Tv
    # True camera: world → camera, R_cw = R_wcᵀ; model camera likewise.
    R, t = cam.R_wc, cam.t_wc
    Rm = cam_m.R_wc  # J_I and V_c need the model camera's rotation only
    mu, u0, v0 = cam.mu, cam.u0, cam.v0
    mu_m, u0m, v0m = cam_m.mu, cam_m.u0, cam_m.v0
    l1, l2 = rob.l[0], rob.l[1]
    lm1, lm2 = rob_m.l[0], rob_m.l[1]
    res = _robot.joint_resolution(rob).astype(jnp.result_type(sc.fixed_depth, rob.G))
    lim = sc.e_int_limit
    og = sc.observer
    kind = sc.controller
    n_meas = max(d, 1)
    predictive = filtered and sc.feature_filter == "predictive"
    calibrating = filtered and sc.feature_filter == "calibrating"
    n_filter = (2 * (d + 1) + 12 if calibrating else 2 + (2 * (d + 1) if predictive else 0)) if filtered else 0

    def depth_estimate(xh3, Z):
        if sc.depth_mode == "observer":
            ok = xh3 > _observer.INV_DEPTH_MIN
            return jnp.where(ok, 1.0 / jnp.where(ok, xh3, 1.0), 1.0 / _observer.INV_DEPTH_MIN)
        if sc.depth_mode == "true":
            return Z
        return sc.fixed_depth

    tm = cam_m.t_wc

    def model_image(x, y):
        # Π̂(x, y, 0): the model camera's projection of a planar point, px.
        dx, dy, dz = x - tm[0], y - tm[1], 0.0 - tm[2]
        X = dx * Rm[0, 0] + dy * Rm[1, 0] + dz * Rm[2, 0]
        Y = dx * Rm[0, 1] + dy * Rm[1, 1] + dz * Rm[2, 1]
        iz = 1.0 / (dx * Rm[0, 2] + dy * Rm[1, 2] + dz * Rm[2, 2])
        return mu_m * X * iz + u0m, mu_m * Y * iz + v0m

    def image_jacobian(uu, uv, z_hat):
        # J_I = L(ū, v̄, Ẑ) R_cw[:, :2] on the model camera (eq. 28).
        ub, vb = uu - u0m, uv - v0m
        izh = 1.0 / z_hat
        L00, L02, L12 = mu_m * izh, -ub * izh, -vb * izh
        return (L00 * Rm[0, 0] + L02 * Rm[0, 2], L00 * Rm[1, 0] + L02 * Rm[1, 2],
                L00 * Rm[0, 1] + L12 * Rm[0, 2], L00 * Rm[1, 1] + L12 * Rm[1, 2])

    def enc(q, r):
        if not sc.quantize_encoders:
            return q
        x = q / r
        return r * (x + jax.lax.stop_gradient(jnp.floor(x + 0.5) - x))

    def control(e, ei, fsd, j, g):
        # g: this step's curvature-schedule multipliers (issue 15), {} without a gain schedule.
        def gain(x, name):
            return x * g[name] if name in g else x

        if kind == "p":
            v = -sc.p_gain * e
            return v + fsd if sc.p_feedforward else v
        if kind == "pi":
            return fsd - gain(sc.pi.Kp[j], "Kp") * e - gain(sc.pi.Ki[j], "Ki") * ei
        k = gain(sc.smc.k, "k")
        S = e + k * ei  # eq. 17
        if kind == "smc_sign":
            return fsd - k * e - gain(sc.smc.Ks[j], "Ks") * jnp.sign(S)  # eq. 25
        return fsd - k * e - gain(sc.smc.Ks[j], "Ks") * jnp.tanh(gain(sc.smc.Kb[j], "Kb") * S)  # eq. 27

    def step(c, xs):
        f_star, f_star_dot, f_ref, draw, g, fx = xs
        # A 1.0 that XLA cannot fold (see _fusion.stage), from this step's Gaussian draw: the
        # scenario may be a compile-time constant (the tuner closes over it), the Gaussian draws
        # never are (the drop and outlier draws are constants when the scenario has none).
        one = runtime_one(jnp.abs(draw.gauss[0]) + 1.0).astype(dtype) if STAGES else None
        joint = c[:12]
        q1, q2, qd1, qd2 = joint[0], joint[1], joint[2], joint[3]
        qe1, qe2 = joint[6], joint[7]
        vi1, vi2, xh1, xh2, xh3, fl1, fl2 = c[12:19]
        buf = c[19:19 + 2 * n_meas]
        vcb = c[19 + 2 * n_meas:len(c) - n_filter]
        # Encoders and true tip (SPEC §2.7, §2.4).
        qm1, qm2 = enc(q1, res[0]), enc(q2, res[1])
        s1, c1 = sincos(q1)
        s12, c12 = sincos(q1 + q2)
        if STAGES:  # each of sin, cos needs both polynomials (by quadrant): compute them once
            s1, c1, s12, c12 = _stage((s1, c1, s12, c12), one)
        px, py = l1 * c1 + l2 * c12, l1 * s1 + l2 * s12
        dx, dy, dz = px - t[0], py - t[1], 0.0 - t[2]
        X = dx * R[0, 0] + dy * R[1, 0] + dz * R[2, 0]
        Y = dx * R[0, 1] + dy * R[1, 1] + dz * R[2, 1]
        Z = dx * R[0, 2] + dy * R[1, 2] + dz * R[2, 2]
        iz = 1.0 / Z
        fu, fv = mu * X * iz + u0, mu * Y * iz + v0
        if STAGES:
            fu, fv, Z, qm1, qm2 = _stage((fu, fv, Z, qm1, qm2), one)
        # Measurement (camera.measure): noise, outlier, drop / out of view → hold the last one.
        outlier = draw.outlier_u < noise.outlier_prob
        mu_, mv_ = fu + noise.sigma_px * draw.gauss[0], fv + noise.sigma_px * draw.gauss[1]
        mu_ = jnp.where(outlier, mu_ + noise.outlier_px * draw.outlier_dir[0], mu_)
        mv_ = jnp.where(outlier, mv_ + noise.outlier_px * draw.outlier_dir[1], mv_)
        visible = (fu >= 0.0) & (fu <= cam.width - 1) & (fv >= 0.0) & (fv <= cam.height - 1)
        dropped = draw.drop_u < noise.drop_prob
        hold = dropped | ~visible
        mu_, mv_ = jnp.where(hold, fl1, mu_), jnp.where(hold, fl2, mv_)
        if d > 0:
            uu, uv = buf[0], buf[1]
            buf = tuple(buf[2:]) + (mu_, mv_)
        else:
            uu, uv = mu_, mv_
        # Visual controller (eq. 17–27).
        e1, e2 = uu - f_ref[0], uv - f_ref[1]
        vi1 = jnp.clip(vi1 + e1 * Tv, -lim, lim)
        vi2 = jnp.clip(vi2 + e2 * Tv, -lim, lim)
        ftail = ()
        if predictive or calibrating:  # the encoders' image points f̂ of steps k−d−1 … k
            sq1, cq1 = sincos(qm1)
            sq12, cq12 = sincos(qm1 + qm2)
            pb = c[len(c) - n_filter:len(c) - n_filter + 2 * (d + 1)]
            full = tuple(pb) + model_image(lm1 * cq1 + lm2 * cq12, lm1 * sq1 + lm2 * sq12)
        if calibrating:  # sim.calibrating_update on scalars; the controller sees f̂ − f* (now)
            a, _ = fx
            t00, t01, t02, t10, t11, t12, p00, p01, p02, p11, p12, p22 = c[-12:]
            ox, oy = full[2], full[3]  # the encoders at the frame's instant
            sreg = _sim_cal_regressor_px
            x0, x1 = (ox - c_reg[0]) / sreg, (oy - c_reg[1]) / sreg
            q = a * a
            m00, m11, m22 = p00 + q, p11 + q, p22 + q
            P0, P1, P2 = m00 * x0 + p01 * x1 + p02, p01 * x0 + m11 * x1 + p12, p02 * x0 + p12 * x1 + m22
            den = 1.0 + (x0 * P0 + x1 * P1 + P2)
            g0, g1, g2 = P0 / den, P1 / den, P2 / den
            ru = (uu - ox) - (t00 * x0 + t01 * x1 + t02)
            rv = (uv - oy) - (t10 * x0 + t11 * x1 + t12)
            t00, t01, t02 = t00 + ru * g0, t01 + ru * g1, t02 + ru * g2
            t10, t11, t12 = t10 + rv * g0, t11 + rv * g1, t12 + rv * g2
            p00, p01, p02 = m00 - g0 * P0, p01 - g0 * P1, p02 - g0 * P2
            p11, p12, p22 = m11 - g1 * P1, p12 - g1 * P2, m22 - g2 * P2
            fe1, fe2 = full[-2], full[-1]
            n0, n1 = (fe1 - c_reg[0]) / sreg, (fe2 - c_reg[1]) / sreg
            e1 = fe1 + (t00 * n0 + t01 * n1 + t02) - f_star[0]
            e2 = fe2 + (t10 * n0 + t11 * n1 + t12) - f_star[1]
            ftail = full[2:] + (t00, t01, t02, t10, t11, t12, p00, p01, p02, p11, p12, p22)
        elif filtered:  # the feature filter (sim.filtered_error): the controller sees ê, ∫ keeps e
            a, dref = fx
            p1, p2 = c[-2], c[-1]
            if predictive:  # ê⁻ = ê + (f̂_{k−d} − f̂_{k−d−1}) − Δf_ref
                p1 = p1 + (full[2] - full[0]) - dref[0]
                p2 = p2 + (full[3] - full[1]) - dref[1]
                ftail = full[2:]
            e1, e2 = p1 + a * (e1 - p1), p2 + a * (e2 - p2)
            ftail = ftail + (e1, e2)
        vc1, vc2 = control(e1, vi1, f_star_dot[0], 0, g), control(e2, vi2, f_star_dot[1], 1, g)
        if STAGES:
            uu, uv, mu_, mv_, vi1, vi2, vc1, vc2 = _stage((uu, uv, mu_, mv_, vi1, vi2, vc1, vc2), one)
        z_hat = depth_estimate(xh3, Z)
        # ṙ = J_I⁻¹ v_c (eq. 28), J_I = L(ū, v̄, Ẑ) R_cw[:, :2] on the model camera.
        a11, a12, a21, a22 = image_jacobian(uu, uv, z_hat)
        det = a11 * a22 - a12 * a21
        rx, ry = (a22 * vc1 - a12 * vc2) / det, (a11 * vc2 - a21 * vc1) / det
        # q̇_cmd = J_R(q_m)⁻¹ ṙ by damped least squares (controllers.dls_solve).
        sm1, cm1 = sincos(qm1)
        sm12, cm12 = sincos(qm1 + qm2)
        if STAGES:
            sm1, cm1, sm12, cm12 = _stage((sm1, cm1, sm12, cm12), one)
        ja, jb = -lm1 * sm1 - lm2 * sm12, -lm2 * sm12
        jc, jd = lm1 * cm1 + lm2 * cm12, lm2 * cm12
        w = jnp.abs(ja * jd - jb * jc)
        lam2 = (sc.dls_lambda * jnp.clip(1.0 - w / sc.dls_w0, 0.0, 1.0)) ** 2
        A11, A12, A22 = ja * ja + jb * jb + lam2, ja * jc + jb * jd, jc * jc + jd * jd + lam2
        dA = A11 * A22 - A12 * A12
        y1, y2 = (A22 * rx - A12 * ry) / dA, (A11 * ry - A12 * rx) / dA
        qc1, qc2 = ja * y1 + jc * y2, jb * y1 + jd * y2
        near_sing = w < sc.dls_w0
        if STAGES:
            qc1, qc2, ja, jb, jc, jd, z_hat = _stage((qc1, qc2, ja, jb, jc, jd, z_hat), one)
        # Model tip velocity from the encoders, J q̇_est; the observer (eq. 13–15).
        pd1, pd2 = ja * qe1 + jb * qe2, jc * qe1 + jd * qe2
        if sc.depth_mode == "observer":
            Vx = -(pd1 * Rm[0, 0] + pd2 * Rm[1, 0])
            Vy = -(pd1 * Rm[0, 1] + pd2 * Rm[1, 1])
            Vz = -(pd1 * Rm[0, 2] + pd2 * Rm[1, 2])
            if measured_obs:
                ox, oy, oz = vcb[0], vcb[1], vcb[2]
                vcb = tuple(vcb[3:]) + (Vx, Vy, Vz)
            else:
                ox, oy, oz = Vx, Vy, Vz
            if sc.observer_input == "command":
                yy1, yy2 = f_star[0] - u0m, f_star[1] - v0m
            else:
                yy1, yy2 = uu - u0m, uv - v0m
            h = jnp.asarray(Tv, dtype) / sc.observer_substeps
            k1, k2, k3 = og.k1, og.k2, og.k3
            for _ in range(sc.observer_substeps):
                oe1, oe2 = yy1 - xh1, yy2 - xh2
                aa1 = -mu_m * ox + yy1 * oz
                aa2 = -mu_m * oy + yy2 * oz
                n1 = xh1 + h * (aa1 * xh3 + k1 * oe1)
                n2 = xh2 + h * (aa2 * xh3 + k2 * oe2)
                n3 = xh3 + h * (xh3 * xh3 * oz + k3 * (aa1 * oe1 + aa2 * oe2))
                lo, hi = _observer.INV_DEPTH_MIN, _observer.INV_DEPTH_MAX
                n3 = jnp.where(n3 < lo, jnp.asarray(lo, n3.dtype), jnp.where(n3 > hi, jnp.asarray(hi, n3.dtype), n3))
                xh1, xh2, xh3 = n1, n2, n3
        # The 20 joint steps with q̇_cmd held.
        out = _robot.joint_hold_flat(rob, joint, qc1, qc2, sc.Tj, n_sub, quantize_encoders=sc.quantize_encoders,
                                     one=one)
        nj = out[:12]
        ts1, ts2, pk1, pk2, dtau, nsat = out[12:]
        fin = jnp.isfinite(nj[0]) & jnp.isfinite(nj[1]) & jnp.isfinite(nj[2]) & jnp.isfinite(nj[3])
        fin = fin & jnp.isfinite(xh1) & jnp.isfinite(xh2) & jnp.isfinite(xh3)
        f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        # Two-component signals stay pairs of scalars: a stack would be a
        # concatenate fusion, which XLA:CPU does not vectorise and which
        # recomputes each operand's whole cone (sim._pack stacks them once, at the end).
        sig = dict(
            f=(fu, fv), f_meas=(uu, uv), v_c=(vc1, vc2), q=(q1, q2), qd=(qd1, qd2), qd_cmd=(qc1, qc2), p_dot=(pd1, pd2),
            tau=(ts1 / n_sub, ts2 / n_sub), tau_peak=(pk1, pk2), dtau=dtau, z_hat=f(z_hat), z_true=Z,
            dropped=dropped, outlier=outlier & ~hold, out_of_view=~visible, near_singular=near_sing, saturated=nsat,
            finite=fin)
        new = tuple(nj) + (vi1, vi2, xh1, xh2, xh3, mu_, mv_) + tuple(buf) + tuple(vcb) + ftail
        return new, sig

    return step


__all__ = ["flatten_carry", "make_step"]
