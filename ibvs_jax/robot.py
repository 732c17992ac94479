"""2-link planar arm, joint velocity loop and encoders (SPEC §2.7).

The arm moves in a horizontal plane (no gravity). Base at the world origin,
tip = end of link 2, all in ``z = 0``. Joint angles ``q = (q1, q2)`` (rad,
``q2`` relative to link 1, counter-clockwise positive seen from +z).

Dynamics (Spong & Vidyasagar, *Robot Dynamics and Control*, §6.4; the same
model as roboticstoolbox-python ``DHRobot`` with ``RevoluteDH`` links, which is
the test oracle)::

    M(q) q̈ + C(q, q̇) q̇ + τ_f(q̇) = τ

    M11 = I1 + m1 lc1² + I2 + m2 (l1² + lc2² + 2 l1 lc2 cos q2) + G1² Jm1
    M12 = I2 + m2 (lc2² + l1 lc2 cos q2)
    M22 = I2 + m2 lc2² + G2² Jm2
    C q̇ = h (−2 q̇1 q̇2 − q̇2², q̇1²),      h = m2 l1 lc2 sin q2
    τ_f = G² B q̇ + |G| Tc tanh(q̇ / ε)     (link side, opposes motion)

``B`` and ``Tc`` are motor-side values (rtb convention): the gear scales
viscous friction by G² and Coulomb friction by |G|. ``τ_f`` equals
``−rtb.friction(q̇)`` for ``|q̇| ≫ ε`` (rtb returns the friction torque that is
*added* to the motor torque, hence negative for ``q̇ > 0``).

Joint loop (1 kHz, paper Fig. 1 "velocity loop"): the encoder (``ppr`` pulses
per motor revolution, gear ``G``) is read and quantised, the joint velocity is
estimated by backward differencing (optionally low-pass filtered), a PI
controller with back-calculation anti-windup gives the torque, saturated at
``±tau_max``, which is held while the dynamics are integrated (semi-implicit
Euler or RK4, optionally with substeps).

All functions are pure, jittable, vmappable and differentiable, and follow the
dtype of their inputs (float32 or float64). 2×2 inverses are written out.

Size (~850 lines): kinematics, dynamics, encoders and the joint loop are one
plant model with shared parameters; the fused hold period is kept next to
its readable reference; about a third is docstrings.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _hold
from ._batching import batched_like
from ._fusion import runtime_one
from ._trig import sincos
from ._pytree import (
    as_float,
    check_choice,
    check_nonnegative,
    check_positive,
    is_tracer,
    pytree_dataclass,
    static_field,
)

__all__ = [
    "RobotParams", "make_robot", "default_robot", "pi_gains_for_crossover",
    "forward_kinematics", "jacobian", "jacobian_det", "manipulability", "inverse_kinematics",
    "mass_matrix", "coriolis_matrix", "coriolis", "friction", "forward_dynamics",
    "kinetic_energy", "joint_resolution", "quantize", "joint_pi", "dynamics_step",
    "JointState", "JointStepOut", "init_joint_state", "joint_step", "joint_rollout",
    "HoldStats", "joint_hold", "joint_hold_reference",
    "DEFAULTS", "METHODS",
]

METHODS = ("euler", "rk4")
TWO_PI = 2.0 * math.pi

# --------------------------------------------------------------------------- #
# Default parameters (the one documented place; see docs/robot.md)
# --------------------------------------------------------------------------- #

#: Motor data (Delta ECMA-C10804E7, 400 W; ECMA-C10602AS, 200 W; catalogue
#: values without brake): rotor inertia kg·m², rated torque N·m.
MOTOR_JM = (2.77e-5, 1.77e-5)
MOTOR_RATED_TORQUE = (1.27, 0.64)
GEAR = 50.0  # 1:50 planetary reducers (paper)

#: Defaults of :func:`default_robot` (SPEC §3 plus the choices documented in
#: docs/robot.md). Gains are not here: they follow from the design rule in
#: :func:`pi_gains_for_crossover` with the values below.
DEFAULTS: dict[str, Any] = dict(
    l=(0.30, 0.25),                       # m, SPEC §3 (assumed)
    m=(2.0, 1.2),                         # kg, SPEC §3 (assumed)
    Jm=MOTOR_JM,                          # kg·m², motor catalogue
    G=(GEAR, GEAR),                       # paper
    B=(1.0e-4, 0.6e-4),                   # N·m·s/rad motor side, assumed
    Tc=(0.020, 0.010),                    # N·m motor side, ≈ 1.6 % of rated, assumed
    tau_max=(MOTOR_RATED_TORQUE[0] * GEAR, MOTOR_RATED_TORQUE[1] * GEAR),  # N·m link side
    coulomb_eps=0.01,                     # rad/s
    vel_filter_tau=0.001,                 # s
    Tt=0.005,                             # s, anti-windup tracking time
    encoder_ppr=10000,                    # pulses/rev motor side (paper)
    crossover_hz=30.0,                    # velocity-loop crossover, design rule
    zero_ratio=4.0,                       # ω_c / ω_i, design rule
)


@pytree_dataclass
class RobotParams:
    """Planar 2R arm with geared motors and a joint velocity PI loop.

    Conventions are roboticstoolbox-python's ``RevoluteDH`` (``a = l``,
    ``r = (lc − l, 0, 0)``, ``I = diag(0, 0, I)``, ``Jm``, ``G``, ``B``,
    ``Tc = (Tc, −Tc)``). Build with :func:`make_robot` / :func:`default_robot`
    (validated); the constructor itself does no checks.

    Attributes:
      l: (2,) link lengths, m.
      m: (2,) link masses, kg.
      lc: (2,) joint-to-COM distances along each link, m (0 < lc ≤ l).
      I: (2,) link inertias about the z axis through the COM, kg·m².
      Jm: (2,) motor rotor inertias, kg·m² (reflected: G² Jm).
      G: (2,) gear ratios (motor : link), > 0.
      B: (2,) motor-side viscous friction, N·m·s/rad (link side: G² B).
      Tc: (2,) motor-side Coulomb friction, N·m (link side: |G| Tc).
      tau_max: (2,) link-side torque limit, N·m.
      Kp: (2,) velocity PI proportional gain, N·m·s/rad (link side).
      Ki: (2,) velocity PI integral gain, N·m/rad.
      Tt: (2,) back-calculation anti-windup tracking time constant, s.
      coulomb_eps: () velocity scale of the tanh smoothing of sign(q̇), rad/s.
      vel_filter_tau: () time constant of the first-order low-pass on the
        differenced encoder velocity, s (0 = off).
      encoder_ppr: static, encoder pulses (counts) per motor revolution.
    """

    l: jax.Array
    m: jax.Array
    lc: jax.Array
    I: jax.Array  # noqa: E741  (rtb's name)
    Jm: jax.Array
    G: jax.Array
    B: jax.Array
    Tc: jax.Array
    tau_max: jax.Array
    Kp: jax.Array
    Ki: jax.Array
    Tt: jax.Array
    coulomb_eps: jax.Array
    vel_filter_tau: jax.Array
    encoder_ppr: int = static_field(default=10000)


_UNITS = dict(
    l="m", m="kg", lc="m", I="kg·m²", Jm="kg·m²", G="", B="N·m·s/rad", Tc="N·m",
    tau_max="N·m", Kp="N·m·s/rad", Ki="N·m/rad", Tt="s", coulomb_eps="rad/s",
    vel_filter_tau="s",
)


def pi_gains_for_crossover(
    l, m, lc, I, Jm, G, *, crossover_hz: float = DEFAULTS["crossover_hz"],
    zero_ratio: float = DEFAULTS["zero_ratio"], q2: float = math.pi / 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Velocity-loop PI gains from a crossover-frequency design rule (numpy).

    Each joint is treated as a decoupled rigid inertia ``J_i = M_ii(q2)``
    (motor inertia reflected, taken at the mid-range elbow angle ``q2 = π/2``
    where ``cos q2 = 0``; ``M11`` varies by ±~35 % over the elbow range). With
    ``L(s) = (Kp s + Ki) / (J s²)`` the crossover is ``ω_c ≈ Kp / J`` once the
    integral zero ``ω_i = Ki / Kp`` is well below it::

        Kp_i = J_i ω_c,    Ki_i = Kp_i ω_c / zero_ratio

    giving a continuous-time phase margin ``atan(zero_ratio)`` (76° for 4),
    less the 1 kHz sample/difference delay and the velocity filter: the
    discrete decoupled model gives 61° at a 31–33 Hz crossover and a 53–58 Hz
    closed-loop bandwidth with the defaults (docs/robot.md).

    Returns:
      (Kp (2,), Ki (2,)) in N·m·s/rad and N·m/rad.
    """
    l, m, lc, I, Jm, G = (np.asarray(v, dtype=np.float64) for v in (l, m, lc, I, Jm, G))
    c2 = math.cos(q2)
    J1 = I[0] + m[0] * lc[0] ** 2 + I[1] + m[1] * (l[0] ** 2 + lc[1] ** 2 + 2 * l[0] * lc[1] * c2) + G[0] ** 2 * Jm[0]
    J2 = I[1] + m[1] * lc[1] ** 2 + G[1] ** 2 * Jm[1]
    wc = TWO_PI * float(crossover_hz)
    kp = np.array([J1, J2]) * wc
    return kp, kp * wc / float(zero_ratio)


def make_robot(**overrides: Any) -> RobotParams:
    """Validated :class:`RobotParams`: :data:`DEFAULTS` with ``overrides``.

    Any :class:`RobotParams` field may be overridden; scalars broadcast to (2,)
    for the per-joint fields. ``lc`` defaults to ``l/2`` and ``I`` to
    ``m l²/12`` (uniform rods) computed from the final ``l`` and ``m``; ``Kp``
    and ``Ki`` default to :func:`pi_gains_for_crossover` of the final
    mechanical parameters (``crossover_hz`` / ``zero_ratio`` may be passed too).

    Raises:
      ValueError: naming the field, for non-positive lengths, masses, inertias,
        gear ratios, torque limits, Kp, Tt, ε; negative friction, Ki or filter
        time constant; NaN/inf; wrong shapes; ``lc`` outside ``(0, l]``;
        unknown field names.
      TypeError: non-numeric values or a non-integer ``encoder_ppr``.
    """
    known = {f for f in RobotParams.__dataclass_fields__} | {"crossover_hz", "zero_ratio"}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"make_robot got unknown field(s) {unknown}; allowed: {sorted(known)}.")
    cfg = {**DEFAULTS, **overrides}

    def vec(name, check):
        return check(f"robot.{name}", cfg[name], _UNITS[name], shape=(2,))

    l = vec("l", check_positive)
    m = vec("m", check_positive)
    lc = l / 2.0 if cfg.get("lc") is None else check_positive("robot.lc", cfg["lc"], "m", shape=(2,))
    if np.any(lc > l * (1 + 1e-12)):
        raise ValueError(f"robot.lc must be in (0, l] m with l = {l.tolist()}; got {cfg['lc']!r}.")
    I = m * l**2 / 12.0 if cfg.get("I") is None else check_positive("robot.I", cfg["I"], "kg·m²", shape=(2,))
    Jm = vec("Jm", check_positive)
    G = vec("G", check_positive)
    B = vec("B", check_nonnegative)
    Tc = vec("Tc", check_nonnegative)
    tau_max = vec("tau_max", check_positive)
    Tt = vec("Tt", check_positive)
    crossover_hz = float(check_positive("robot.crossover_hz", cfg["crossover_hz"], "Hz", shape=()))
    zero_ratio = float(check_positive("robot.zero_ratio", cfg["zero_ratio"], "", shape=()))
    kp_d, ki_d = pi_gains_for_crossover(l, m, lc, I, Jm, G, crossover_hz=crossover_hz, zero_ratio=zero_ratio)
    Kp = kp_d if cfg.get("Kp") is None else check_positive("robot.Kp", cfg["Kp"], "N·m·s/rad", shape=(2,))
    Ki = ki_d if cfg.get("Ki") is None else check_nonnegative("robot.Ki", cfg["Ki"], "N·m/rad", shape=(2,))
    eps = check_positive("robot.coulomb_eps", cfg["coulomb_eps"], "rad/s", shape=())
    tf = check_nonnegative("robot.vel_filter_tau", cfg["vel_filter_tau"], "s", shape=())
    ppr = cfg["encoder_ppr"]
    if isinstance(ppr, bool) or not isinstance(ppr, (int, np.integer)):
        raise TypeError(f"robot.encoder_ppr must be an int (pulses/rev); got {ppr!r}.")
    if ppr < 1:
        raise ValueError(f"robot.encoder_ppr must be >= 1 pulses/rev; got {ppr!r}.")
    return RobotParams(
        l=as_float(l), m=as_float(m), lc=as_float(lc), I=as_float(I), Jm=as_float(Jm),
        G=as_float(G), B=as_float(B), Tc=as_float(Tc), tau_max=as_float(tau_max),
        Kp=as_float(Kp), Ki=as_float(Ki), Tt=as_float(Tt), coulomb_eps=as_float(eps),
        vel_filter_tau=as_float(tf), encoder_ppr=int(ppr),
    )


def default_robot() -> RobotParams:
    """The SPEC §3 arm with the documented defaults (see docs/robot.md).

    l = (0.30, 0.25) m, m = (2.0, 1.2) kg, lc = l/2, I = m l²/12,
    Jm = (2.77e-5, 1.77e-5) kg·m², G = 50, B = (1.0e-4, 0.6e-4) N·m·s/rad,
    Tc = (0.020, 0.010) N·m (motor side), tau_max = (63.5, 32.0) N·m,
    PI designed for a 30 Hz crossover with the integral zero 4× lower
    (Kp ≈ (49.43, 13.05) N·m·s/rad, Ki ≈ (2329.5, 615.1) N·m/rad), Tt = 5 ms,
    ε = 0.01 rad/s, velocity filter 1 ms, 10,000 pulses/rev.
    """
    return make_robot()


# --------------------------------------------------------------------------- #
# Kinematics
# --------------------------------------------------------------------------- #


def _pj(v, x):
    """Per-joint (2,) parameter broadcast explicitly to ``x``'s (..., 2) shape
    (keeps batched calls valid under ``jax_numpy_rank_promotion="raise"``)."""
    return jnp.broadcast_to(v, jnp.shape(x))


def _safe_sqrt(x):
    """sqrt(max(x, 0)) with a finite gradient at 0 (double-where)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def forward_kinematics(p: RobotParams, q: jax.Array) -> jax.Array:
    """Tip position ``(l1 c1 + l2 c12, l1 s1 + l2 s12)``.

    Args:
      q: (..., 2) joint angles, rad.
    Returns:
      (..., 2) tip position in the base (world) plane, m.
    """
    q1, q2 = q[..., 0], q[..., 1]
    q12 = q1 + q2
    # Visual-rate function: XLA's sin/cos (smaller programs, faster compile);
    # the fast polynomial sincos is kept for the 1 kHz dynamics.
    x = p.l[0] * jnp.cos(q1) + p.l[1] * jnp.cos(q12)
    y = p.l[0] * jnp.sin(q1) + p.l[1] * jnp.sin(q12)
    return jnp.stack([x, y], axis=-1)


def jacobian(p: RobotParams, q: jax.Array) -> jax.Array:
    """Tip Jacobian ``∂x/∂q`` (paper's J_R for the planar arm, eq. 8).

    Args:
      q: (..., 2) joint angles, rad.
    Returns:
      (..., 2, 2) with rows (ẋ, ẏ) and columns (q̇1, q̇2), m/rad.
    """
    q1, q2 = q[..., 0], q[..., 1]
    q12 = q1 + q2
    s1, c1, s12, c12 = jnp.sin(q1), jnp.cos(q1), jnp.sin(q12), jnp.cos(q12)
    l1, l2 = p.l[0], p.l[1]
    row0 = jnp.stack([-l1 * s1 - l2 * s12, -l2 * s12], axis=-1)
    row1 = jnp.stack([l1 * c1 + l2 * c12, l2 * c12], axis=-1)
    return jnp.stack([row0, row1], axis=-2)


def jacobian_det(p: RobotParams, q: jax.Array) -> jax.Array:
    """``det J = l1 l2 sin q2`` (…), m²; zero at the elbow singularity."""
    return p.l[0] * p.l[1] * jnp.sin(q[..., 1])


def manipulability(p: RobotParams, q: jax.Array) -> jax.Array:
    """Yoshikawa manipulability ``√det(J Jᵀ) = |det J| = l1 l2 |sin q2|`` (…), m²."""
    return jnp.abs(jacobian_det(p, q))


def _is_concrete(x) -> bool:
    return not is_tracer(x)


def inverse_kinematics(p: RobotParams, x: jax.Array, elbow: str = "up") -> jax.Array:
    """Closed-form inverse kinematics of the planar 2R arm.

    ``D = (|x|² − l1² − l2²) / (2 l1 l2)``, ``q2 = atan2(∓√(1 − D²), D)``,
    ``q1 = atan2(y, x) − atan2(l2 sin q2, l1 + l2 cos q2)``.

    ``elbow="up"`` puts the elbow on the counter-clockwise (left) side of the
    base→tip ray, i.e. ``q2 ∈ [−π, 0]`` (for a target on +x the elbow is at
    y > 0); ``"down"`` gives ``q2 ∈ [0, π]``.

    Args:
      x: (..., 2) tip target, m.
      elbow: "up" or "down" (static).
    Returns:
      (..., 2) joint angles, rad; ``q1`` in (−π, π], ``q2`` in [−π, π].
    Raises:
      ValueError: for concrete (non-traced) inputs, when a target lies outside
        the annulus ``|l1 − l2| ≤ |x| ≤ l1 + l2`` (1e-9 relative tolerance).
        Under ``jit``/``vmap``/``grad`` nothing can be raised: ``D`` is
        clamped to [−1, 1], so an unreachable target gives the fully stretched
        (or folded) arm pointing at it, with a finite gradient.
    """
    check_choice("elbow", elbow, ("up", "down"))
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = as_float(x)
    px, py = x[..., 0], x[..., 1]
    l1, l2 = p.l[0], p.l[1]
    r2 = px * px + py * py
    D = (r2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    if _is_concrete(D):
        d = np.asarray(D, dtype=np.float64)
        bad = ~(np.abs(d) <= 1.0 + 1e-9)
        if np.any(bad):
            r = np.sqrt(np.asarray(r2, dtype=np.float64))[bad]
            lo, hi = abs(float(l1) - float(l2)), float(l1) + float(l2)
            raise ValueError(
                f"inverse_kinematics target unreachable: |x| must be in [{lo:.6g}, {hi:.6g}] m; "
                f"got |x| = {np.atleast_1d(r)[:5].tolist()} m."
            )
    D = jnp.clip(D, -1.0, 1.0)
    s = _safe_sqrt(1.0 - D * D)
    s2 = -s if elbow == "up" else s
    q2 = jnp.arctan2(s2, D)
    # atan2(y, x) at the origin: only reachable when l1 == l2; keep gradients finite.
    at0 = r2 > 0
    q1 = jnp.arctan2(jnp.where(at0, py, 0.0), jnp.where(at0, px, 1.0)) - jnp.arctan2(l2 * s2, l1 + l2 * D)
    q1 = jnp.arctan2(jnp.sin(q1), jnp.cos(q1))  # wrap to (−π, π]
    return jnp.stack([q1, q2], axis=-1)


# --------------------------------------------------------------------------- #
# Dynamics
# --------------------------------------------------------------------------- #


def _mass_entries(p: RobotParams, q, c2=None):
    if c2 is None:
        c2 = sincos(q[..., 1])[1]
    m2, l1, lc2, I2 = p.m[1], p.l[0], p.lc[1], p.I[1]
    base1 = p.I[0] + p.m[0] * p.lc[0] ** 2 + I2 + m2 * (l1 * l1 + lc2 * lc2) + p.G[0] ** 2 * p.Jm[0]
    k = m2 * l1 * lc2
    m11 = base1 + 2.0 * k * c2
    m12 = I2 + m2 * lc2 * lc2 + k * c2
    m22 = I2 + m2 * lc2 * lc2 + p.G[1] ** 2 * p.Jm[1] + 0.0 * c2
    return m11, m12, m22


def mass_matrix(p: RobotParams, q: jax.Array) -> jax.Array:
    """Joint-space inertia ``M(q)`` including the reflected rotors ``G² Jm``.

    Equals roboticstoolbox ``DHRobot.inertia(q)``.

    Args:
      q: (..., 2) joint angles, rad.
    Returns:
      (..., 2, 2) symmetric positive definite, kg·m².
    """
    m11, m12, m22 = _mass_entries(p, q)
    return jnp.stack([jnp.stack([m11, m12], -1), jnp.stack([m12, m22], -1)], -2)


def coriolis_matrix(p: RobotParams, q: jax.Array, qd: jax.Array) -> jax.Array:
    """Christoffel-symbol Coriolis/centrifugal matrix ``C(q, q̇)``.

    ``C = h [[−q̇2, −(q̇1 + q̇2)], [q̇1, 0]]``, ``h = m2 l1 lc2 sin q2``; with this
    choice ``Ṁ − 2C`` is skew-symmetric.

    Args:
      q, qd: (..., 2) rad, rad/s.
    Returns:
      (..., 2, 2), N·m·s/rad.
    """
    h = p.m[1] * p.l[0] * p.lc[1] * jnp.sin(q[..., 1])
    qd1, qd2 = qd[..., 0], qd[..., 1]
    row0 = jnp.stack([-h * qd2, -h * (qd1 + qd2)], -1)
    row1 = jnp.stack([h * qd1, jnp.zeros_like(h * qd1)], -1)
    return jnp.stack([row0, row1], -2)


def coriolis(p: RobotParams, q: jax.Array, qd: jax.Array) -> jax.Array:
    """Coriolis/centrifugal torque ``C(q, q̇) q̇ = h (−2 q̇1 q̇2 − q̇2², q̇1²)``.

    Equals roboticstoolbox ``DHRobot.coriolis(q, qd) @ qd``.

    Args:
      q, qd: (..., 2) rad, rad/s.
    Returns:
      (..., 2) N·m.
    """
    return _coriolis(p, qd, sincos(q[..., 1])[0])


def _coriolis(p: RobotParams, qd, s2):
    h = p.m[1] * p.l[0] * p.lc[1] * s2
    qd1, qd2 = qd[..., 0], qd[..., 1]
    return jnp.stack([-h * (2.0 * qd1 * qd2 + qd2 * qd2), h * qd1 * qd1], -1)


def friction(p: RobotParams, qd: jax.Array) -> jax.Array:
    """Link-side friction torque opposing motion (SPEC §2.7).

    ``τ_f = G² B q̇ + |G| Tc tanh(q̇ / ε)``. For ``|q̇| ≫ ε`` this equals
    ``−rtb.friction(q̇)`` with ``Tc = (Tc, −Tc)`` (rtb returns the torque that
    is *added* to the motor torque; it is negative for ``q̇ > 0``).

    Args:
      qd: (..., 2) joint velocities, rad/s.
    Returns:
      (..., 2) N·m (same sign as ``qd``).
    """
    G = _pj(jnp.abs(p.G), qd)
    return G * G * _pj(p.B, qd) * qd + G * _pj(p.Tc, qd) * jnp.tanh(qd / p.coulomb_eps)


def forward_dynamics(p: RobotParams, q: jax.Array, qd: jax.Array, tau: jax.Array) -> jax.Array:
    """Joint accelerations ``q̈ = M⁻¹ (τ − C q̇ − τ_f)`` (explicit 2×2 inverse).

    Args:
      q, qd, tau: (..., 2) rad, rad/s, N·m (link side).
    Returns:
      (..., 2) rad/s².
    """
    # One sincos of the elbow angle serves M and C: trig dominates the joint step's cost.
    s2, c2 = sincos(q[..., 1])
    m11, m12, m22 = _mass_entries(p, q, c2)
    rhs = tau - _coriolis(p, qd, s2) - friction(p, qd)
    r1, r2 = rhs[..., 0], rhs[..., 1]
    inv_det = 1.0 / (m11 * m22 - m12 * m12)  # > 0: M is positive definite
    return jnp.stack([(m22 * r1 - m12 * r2) * inv_det, (m11 * r2 - m12 * r1) * inv_det], -1)


def kinetic_energy(p: RobotParams, q: jax.Array, qd: jax.Array) -> jax.Array:
    """``½ q̇ᵀ M(q) q̇`` (…), J (rotor energy included)."""
    m11, m12, m22 = _mass_entries(p, q)
    qd1, qd2 = qd[..., 0], qd[..., 1]
    return 0.5 * (m11 * qd1 * qd1 + 2.0 * m12 * qd1 * qd2 + m22 * qd2 * qd2)


def dynamics_step(
    p: RobotParams, q: jax.Array, qd: jax.Array, tau: jax.Array, dt: float, method: str = "euler"
) -> tuple[jax.Array, jax.Array]:
    """One integration step of the arm with ``τ`` held (zero-order hold).

    ``"euler"``: semi-implicit (symplectic) Euler, ``q̇ += dt q̈(q, q̇); q += dt q̇``.
    ``"rk4"``: classical 4th-order Runge–Kutta on ``(q, q̇)``.

    Args:
      q, qd, tau: (..., 2) rad, rad/s, N·m.
      dt: step, s.
      method: "euler" or "rk4" (static).
    Returns:
      (q, qd) after ``dt``.
    """
    check_choice("method", method, METHODS)
    if method == "euler":
        qd_new = qd + dt * forward_dynamics(p, q, qd, tau)
        return q + dt * qd_new, qd_new
    f = lambda q_, qd_: forward_dynamics(p, q_, qd_, tau)  # noqa: E731
    k1v, k1a = qd, f(q, qd)
    k2v, k2a = qd + 0.5 * dt * k1a, f(q + 0.5 * dt * k1v, qd + 0.5 * dt * k1a)
    k3v, k3a = qd + 0.5 * dt * k2a, f(q + 0.5 * dt * k2v, qd + 0.5 * dt * k2a)
    k4v, k4a = qd + dt * k3a, f(q + dt * k3v, qd + dt * k3a)
    q_new = q + (dt / 6.0) * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    qd_new = qd + (dt / 6.0) * (k1a + 2.0 * k2a + 2.0 * k3a + k4a)
    return q_new, qd_new


# --------------------------------------------------------------------------- #
# Encoders and joint velocity loop
# --------------------------------------------------------------------------- #


def joint_resolution(p: RobotParams) -> jax.Array:
    """Joint-side encoder resolution ``2π / (ppr · G)`` (2,), rad per count."""
    return TWO_PI / (p.encoder_ppr * jnp.abs(p.G))


def quantize(p: RobotParams, q: jax.Array) -> jax.Array:
    """Encoder reading: ``q`` rounded to a whole number of counts.

    Straight-through gradient: the value is ``res · round(q / res)`` but
    ``∂/∂q = 1`` (``c + stop_gradient(round(c) − c)`` on the count ``c``).

    Args:
      q: (..., 2) joint angles, rad.
    Returns:
      (..., 2) quantised angles, rad (multiples of :func:`joint_resolution`).
    """
    res = _pj(joint_resolution(p), q).astype(jnp.result_type(q, p.G))
    c = q / res
    # floor(c + ½) (round half up) rather than jnp.round (half to even): same
    # counts except on exact ties, and several times cheaper on XLA:CPU.
    return res * (c + lax.stop_gradient(jnp.floor(c + 0.5) - c))


def joint_pi(
    p: RobotParams, qd_cmd: jax.Array, qd_meas: jax.Array, e_int: jax.Array, dt: float
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Joint velocity PI with saturation and back-calculation anti-windup.

    ::

        e      = q̇_cmd − q̇_m
        ē      = e_int + dt e                      (backward-Euler integral)
        τ_raw  = Kp e + Ki ē
        τ      = clip(τ_raw, −τ_max, τ_max)
        e_int' = ē + min(dt/Tt, 1) (τ − τ_raw) / Ki     (back-calculation)

    The back-calculation term is zero while unsaturated; when saturated it
    bleeds the integral towards the value at which the controller output
    leaves the limit with time constant ``Tt`` (Åström & Hägglund, *Advanced
    PID Control*, §3.5). It is continuous in the state, so the loop stays
    differentiable almost everywhere (``clip`` has a kink at ±τ_max). A very
    large ``Tt`` disables it (plain clamped-output PI). ``Ki = 0`` gives a P
    loop (the division is guarded).

    Args:
      qd_cmd, qd_meas: (..., 2) rad/s.
      e_int: (..., 2) integral of the velocity error, rad.
      dt: sample time, s.
    Returns:
      (tau (..., 2) N·m saturated, e_int_new (..., 2) rad, tau_raw (..., 2) N·m).
    """
    e = qd_cmd - qd_meas
    e_bar = e_int + dt * e
    kp, ki, tmax = _pj(p.Kp, e), _pj(p.Ki, e), _pj(p.tau_max, e)
    tau_raw = kp * e + ki * e_bar
    tau = jnp.clip(tau_raw, -tmax, tmax)
    has_i = ki > 0
    ki_safe = jnp.where(has_i, ki, 1.0)
    gain = jnp.minimum(dt / _pj(p.Tt, e), 1.0)
    e_int_new = e_bar + jnp.where(has_i, gain * (tau - tau_raw) / ki_safe, 0.0)
    return tau, e_int_new, tau_raw


class JointState(NamedTuple):
    """Carry of the 1 kHz joint loop (each (..., 2)).

    Attributes:
      q: true joint angles, rad.
      qd: true joint velocities, rad/s.
      q_meas_prev: last encoder reading (quantised if quantisation is on), rad.
      qd_est: velocity estimate (differenced, filtered), rad/s.
      e_int: PI integral of the velocity error, rad.
    """

    q: jax.Array
    qd: jax.Array
    q_meas_prev: jax.Array
    qd_est: jax.Array
    e_int: jax.Array


class JointStepOut(NamedTuple):
    """Per-step outputs of :func:`joint_step` (each (..., 2)).

    Attributes:
      tau: applied (saturated) torque, N·m.
      tau_raw: PI output before saturation, N·m.
      q_meas: encoder reading used this step, rad.
      qd_est: velocity estimate used by the PI this step, rad/s.
    """

    tau: jax.Array
    tau_raw: jax.Array
    q_meas: jax.Array
    qd_est: jax.Array


def init_joint_state(p: RobotParams, q0: jax.Array, quantize_encoders: bool = True) -> JointState:
    """Arm at rest at ``q0`` ((..., 2) rad), filters and integrators empty.

    The dtype follows ``q0`` (integers become the default float).
    """
    q0 = jnp.asarray(q0)
    if not jnp.issubdtype(q0.dtype, jnp.floating):
        q0 = as_float(q0)
    z = jnp.zeros_like(q0)
    q_meas = quantize(p, q0).astype(q0.dtype) if quantize_encoders else q0
    return JointState(q=q0, qd=z, q_meas_prev=q_meas, qd_est=z, e_int=z)


def joint_step(
    p: RobotParams,
    state: JointState,
    qd_cmd: jax.Array,
    dt: float,
    method: str = "euler",
    quantize_encoders: bool = True,
    substeps: int = 1,
) -> tuple[JointState, JointStepOut]:
    """One period of the joint velocity loop (1 kHz in the default scenario).

    1. read the encoder: ``q_m = quantize(q)`` (or ``q`` when off);
    2. velocity by backward difference ``v = (q_m − q_m,prev) / dt``, then the
       first-order low-pass ``q̇_est += α (v − q̇_est)``, ``α = dt/(τ_f + dt)``
       (backward-Euler discretisation; ``τ_f = 0`` gives ``α = 1``, no filter);
    3. PI → ``τ`` (saturated, anti-windup; :func:`joint_pi`);
    4. integrate the arm ``substeps`` times with ``dt/substeps``, ``τ`` held.

    Args:
      state: :class:`JointState` carry.
      qd_cmd: (..., 2) commanded joint velocity, rad/s (held by the visual loop).
      dt: joint-loop period, s (static Python float).
      method: "euler" (semi-implicit) or "rk4" (static).
      quantize_encoders: static; False skips the rounding (for gradient checks).
      substeps: static int ≥ 1, integration substeps per period.
    Returns:
      (new state, :class:`JointStepOut`).
    """
    check_choice("method", method, METHODS)
    if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
        raise ValueError(f"substeps must be an int >= 1; got {substeps!r}.")
    q_meas = quantize(p, state.q).astype(state.q.dtype) if quantize_encoders else state.q
    v_raw = (q_meas - state.q_meas_prev) / dt
    alpha = dt / (p.vel_filter_tau + dt)
    qd_est = state.qd_est + alpha * (v_raw - state.qd_est)
    tau, e_int, tau_raw = joint_pi(p, qd_cmd, qd_est, state.e_int, dt)
    h = dt / substeps
    if substeps == 1:
        q, qd = dynamics_step(p, state.q, state.qd, tau, h, method)
    else:
        q, qd = lax.fori_loop(
            0, int(substeps), lambda _, c: dynamics_step(p, c[0], c[1], tau, h, method), (state.q, state.qd)
        )
    dtype = state.q.dtype
    new = JointState(
        q=q.astype(dtype), qd=qd.astype(dtype), q_meas_prev=q_meas.astype(dtype),
        qd_est=qd_est.astype(dtype), e_int=e_int.astype(dtype),
    )
    return new, JointStepOut(tau=tau.astype(dtype), tau_raw=tau_raw.astype(dtype),
                             q_meas=q_meas.astype(dtype), qd_est=qd_est.astype(dtype))


def joint_rollout(
    p: RobotParams,
    state: JointState,
    qd_cmd: jax.Array,
    dt: float,
    method: str = "euler",
    quantize_encoders: bool = True,
    substeps: int = 1,
) -> tuple[JointState, JointState, JointStepOut]:
    """:func:`joint_step` scanned over a command sequence (convenience).

    Args:
      state: initial :class:`JointState`.
      qd_cmd: (N, ..., 2) joint velocity commands, one per period, rad/s.
    Returns:
      (final state, states after each step (N, ..., 2 per field),
      outputs (N, ..., 2 per field)).
    """

    def body(s, u):
        s, out = joint_step(p, s, u, dt, method, quantize_encoders, substeps)
        return s, (s, out)

    final, (states, outs) = lax.scan(body, state, qd_cmd)
    return final, states, outs


# --------------------------------------------------------------------------- #
# The visual step's 20 joint steps, fused (what the closed loop runs)
# --------------------------------------------------------------------------- #


class HoldStats(NamedTuple):
    """Statistics of the joint steps of one hold period (:func:`joint_hold`).

    Attributes:
      tau_last: (2,) torque of the last joint step, N·m.
      tau_mean: (2,) mean torque over the period, N·m.
      tau_peak: (2,) max |τ| over the period, N·m.
      dtau: () Σ_steps Σ_joints |τ_k − τ_{k−1}| (chattering), N·m.
      n_saturated: () joint steps with a saturated torque (float count).
    """

    tau_last: jax.Array
    tau_mean: jax.Array
    tau_peak: jax.Array
    dtau: jax.Array
    n_saturated: jax.Array


def joint_hold_reference(p: RobotParams, state: JointState, tau_prev: jax.Array, qd_cmd: jax.Array, dt: float,
                         n: int, method: str = "euler", quantize_encoders: bool = True,
                         substeps: int = 1) -> tuple[JointState, HoldStats]:
    """``n`` :func:`joint_step` calls with ``qd_cmd`` held (zero-order hold of the
    visual loop's command), accumulating :class:`HoldStats`. Any method and
    substep count; the readable reference for :func:`joint_hold`.

    Args:
      state: :class:`JointState` of one arm (each field (2,)).  tau_prev: (2,) N·m,
        the torque of the step before (for ``dtau``).  qd_cmd: (2,) rad/s.  n: static int.
    """
    dtype = state.q.dtype
    tmax = p.tau_max * (1.0 - 1e-6)

    def body(c, _):
        js, tp, tsum, tpk, dtau, nsat = c
        js, out = joint_step(p, js, qd_cmd, dt, method=method, quantize_encoders=quantize_encoders,
                             substeps=substeps)
        tau = out.tau
        sat = jnp.any(jnp.abs(tau) >= tmax).astype(dtype)
        return (js, tau, tsum + tau, jnp.maximum(tpk, jnp.abs(tau)), dtau + jnp.abs(tau - tp).sum(), nsat + sat), None

    z2 = jnp.zeros(2, dtype)
    init = (state, tau_prev, z2, z2, jnp.zeros((), dtype), jnp.zeros((), dtype))
    (js, tl, tsum, tpk, dtau, nsat), _ = lax.scan(body, init, None, length=n)
    return js, HoldStats(tau_last=tl, tau_mean=tsum / n, tau_peak=tpk, dtau=dtau, n_saturated=nsat)


def joint_hold(p: RobotParams, state: JointState, tau_prev: jax.Array, qd_cmd: jax.Array, dt: float, n: int,
               quantize_encoders: bool = True) -> tuple[JointState, HoldStats]:
    """:func:`joint_hold_reference` for the default integrator (semi-implicit
    Euler, one substep), written for XLA:CPU.

    The same arithmetic in the same order (encoder rounding, differenced and
    filtered velocity, PI with saturation and back-calculation, M, C q̇, τ_f,
    the 2×2 solve, the update), but on per-joint scalars: under ``vmap`` every
    carried quantity is one contiguous (B,) vector, and the body has no
    slices, stacks, concatenates or length-2 reductions for XLA to split
    kernels at. Everything that does not change within the hold period (the
    mass-matrix constants, PI gains, resolution, friction coefficients) is
    computed once outside the loop. Measured on the joint loop alone
    (``python benchmarks/bench_parts.py --cores 0``, float32, B = 256, one
    core): 10.8 vs 13.1 ns per seed and joint step. XLA emits one fusion per
    carried scalar (24 fusions + 13 copies per inner iteration vs 12 + 7), so
    at small B (≤ 16), where kernel launches dominate, it is slower than the
    reference (BENCHMARKS.md). Equal to the reference to round-off
    (tests/test_fused.py, float64: 1e-12 relative).

    Args / returns: as :func:`joint_hold_reference` (state fields (2,)).
    """
    s = state
    flat = (s.q[0], s.q[1], s.qd[0], s.qd[1], s.q_meas_prev[0], s.q_meas_prev[1], s.qd_est[0], s.qd_est[1],
            s.e_int[0], s.e_int[1], tau_prev[0], tau_prev[1])
    out = joint_hold_flat(p, flat, qd_cmd[0], qd_cmd[1], dt, n, quantize_encoders)
    q1, q2, qd1, qd2, qp1, qp2, qe1, qe2, ei1, ei2, tp1, tp2, ts1, ts2, pk1, pk2, dtau, nsat = out
    st = jnp.stack
    new = JointState(q=st([q1, q2]), qd=st([qd1, qd2]), q_meas_prev=st([qp1, qp2]), qd_est=st([qe1, qe2]),
                     e_int=st([ei1, ei2]))
    return new, HoldStats(tau_last=st([tp1, tp2]), tau_mean=st([ts1, ts2]) / n, tau_peak=st([pk1, pk2]),
                          dtau=dtau, n_saturated=nsat)


#: Materialise the torques, sincos and joint-space forces once per joint step (``_lean._stage``).
HOLD_STAGES = True

#: Differentiate the fused hold by its closed-form Jacobian (``ibvs_jax._hold``: a ``jax.custom_jvp``
#: per joint step and one per hold, which JAX transposes for reverse mode) instead of autodiff of
#: its arithmetic: per joint step a reverse pass reads the step's 41 stored partial derivatives and
#: multiplies (40 kernels, 537 fused operations per seed, against autodiff's 85 and 1,104 plus its
#: recompute's 27 and 248; HLO of the arm's gradient, B = 64), and the hold constants' cotangents
#: add up per seed over the hold, summed over the seeds once per visual step. At 256 seeds the
#: tuner's gradient 1.31x, the arm's 1.38x, every leaf's 1.33x faster; at 16 the tuner 1.04x, its
#: forward mode 1.17x, the arm and every leaf 0.92-0.94x (``python benchmarks/bench_switch.py
#: --switch robot.HOLD_STEP_JVP=0,1``, BENCHMARKS.md fourteenth pass). A forward run computes the
#: same arithmetic: bit for bit with the switch on or off (tests/test_hold_jvp.py).
HOLD_STEP_JVP = True

#: With ``HOLD_STEP_JVP`` off: rematerialise each joint step in a reverse pass (``jax.checkpoint``
#: of the fused hold's scan body): the backward of a visual step then recomputes its 20 joint steps
#: from their carries instead of storing every intermediate — 27 instead of 86 kernels in that
#: recompute loop (HLO of the arm's gradient, B = 64). At 16 seeds the tuner's reverse gradient
#: 1.13x faster (float64 1.24x), the arm's leaves 1.32x, every leaf 1.23x (1.11x at 256 seeds;
#: ``python benchmarks/bench_switch.py --switch robot.HOLD_STEP_JVP=0,0 --switch
#: robot.REMAT_JOINT_STEP=0,1``, BENCHMARKS.md thirteenth pass).
REMAT_JOINT_STEP = True


def hold_constants(p: RobotParams, dt: float, dtype) -> tuple[tuple, tuple]:
    """What the fused hold's step (``ibvs_jax._hold.step_parts``) keeps fixed over a hold:
    ``(th, aux)``, the 22 constants of ``ibvs_jax._hold.CONSTANTS`` (encoder resolution, filter
    gain α = T_j/(τ_v + T_j), PI gains, anti-windup gain min(T_j/T_t, 1) and the safe K_i, torque
    limits, the mass-matrix constants, viscous and Coulomb friction at the joint, ε) and ``(has_i1,
    has_i2, tsat1, tsat2)``."""
    res = joint_resolution(p).astype(jnp.result_type(dtype, p.G))
    alpha = dt / (p.vel_filter_tau + dt)
    kp, ki, tmax = p.Kp, p.Ki, p.tau_max
    has_i = ki > 0
    ki_safe = jnp.where(has_i, ki, 1.0)
    aw_gain = jnp.minimum(dt / p.Tt, 1.0)
    m2, l1, lc2, I2 = p.m[1], p.l[0], p.lc[1], p.I[1]
    base1 = p.I[0] + p.m[0] * p.lc[0] ** 2 + I2 + m2 * (l1 * l1 + lc2 * lc2) + p.G[0] ** 2 * p.Jm[0]
    kk = m2 * l1 * lc2
    m12c = I2 + m2 * lc2 * lc2
    m22 = I2 + m2 * lc2 * lc2 + p.G[1] ** 2 * p.Jm[1]
    G = jnp.abs(p.G)
    fv = G * G * p.B
    fc = G * p.Tc
    tsat = tmax * (1.0 - 1e-6)
    th = (res[0], res[1], alpha, kp[0], kp[1], ki[0], ki[1], ki_safe[0], ki_safe[1], aw_gain[0], aw_gain[1],
          tmax[0], tmax[1], base1, kk, m12c, m22, fv[0], fv[1], fc[0], fc[1], p.coulomb_eps)
    return th, (has_i[0], has_i[1], tsat[0], tsat[1])


def joint_hold_flat(p: RobotParams, flat: tuple, c1: jax.Array, c2: jax.Array, dt: float, n: int,
                    quantize_encoders: bool = True, one=None) -> tuple:
    """:func:`joint_hold` on a flat tuple of per-joint scalars (what the lean
    closed loop carries): ``flat = (q1, q2, q̇1, q̇2, q_m,prev 1, 2, q̇_est 1, 2,
    e_int 1, 2, τ_prev 1, 2)`` and the held command ``(c1, c2)``; returns those
    12 updated, then ``(Στ1, Στ2, peak1, peak2, dtau, n_saturated)``. ``one``: the
    run-time 1.0 of :func:`ibvs_jax._fusion.stage` (default: from ``p.tau_max``)."""
    dtype = flat[0].dtype
    th, aux = hold_constants(p, dt, dtype)
    if HOLD_STAGES and one is None:  # a 1.0 XLA cannot fold, for _stage (folded if p is a constant)
        one = runtime_one(p.tau_max[0])
    one_ = one if HOLD_STAGES else None
    q = bool(quantize_encoders)

    # The statistics start at zero, tied to the state (one vmap and jvp pass of the body,
    # ibvs_jax._batching); the saturation count has no derivative, so it is tied to the
    # state's value only (with a tangent it would be carried as one).
    z = jnp.zeros((), dtype)
    zt, zn = batched_like(z, flat[0]), batched_like(z, lax.stop_gradient(flat[0]))
    x0 = tuple(flat) + (zt, zt, zt, zt, zt, zn)
    if HOLD_STEP_JVP:  # the count's tangent (an instantiated zero) dropped here
        out = _hold.hold(dt, q, n, th, aux, c1, c2, x0, one_)
        return out[:17] + (lax.stop_gradient(out[17]),)

    def body(c, _):
        return _hold.step_parts(dt, q, th, aux, c1, c2, c, one_)[0], None

    if REMAT_JOINT_STEP:  # prevent_cse=False: inside a scan there is nothing to protect (JAX's advice)
        body = jax.checkpoint(body, prevent_cse=False)
    c, _ = lax.scan(body, x0, None, length=n)
    return c
