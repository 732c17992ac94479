"""Visual-loop controllers and the image → joint velocity mapping (SPEC §2.6).

All run at the visual rate (50 Hz). The image error is ``e = f_meas − f*`` (px)
and the controllers output the desired image-feature velocity ``v_c`` (px/s):

* ``"p"``        (eq. 5–7):  ``v_c = −λ e`` (+ ``ḟ*`` with feed-forward)
* ``"pi"``       (paper baseline): ``v_c = ḟ* − K_p e − K_i ∫e``
* ``"smc_sign"`` (eq. 17–25): ``S = e + k∫e``, ``v_c = ḟ* − k e − K_s sgn(S)``
* ``"smc_tanh"`` (eq. 26–27): ``v_c = ḟ* − k e − K_s tanh(K_b S)``

``K_s``, ``K_b``, ``K_p``, ``K_i`` are diagonal and stored as their (2,)
diagonals. Then eq. 28 and eq. 8: ``ṙ = J_I⁺ v_c`` (``J_I`` is the square 2×2
eye-to-hand image Jacobian, so ``J_I⁺ = J_I⁻¹``) and ``q̇_cmd = J_R(q)⁻¹ ṙ``,
with damped least squares near the elbow singularity.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import camera as _camera
from ._pytree import as_float, check_nonnegative, check_positive, pytree_dataclass

#: The visual-loop laws, the values of ``Scenario.controller`` (static): ``"p"`` (eq. 5–7),
#: ``"pi"`` (the paper's baseline), ``"smc_sign"`` (eq. 17–25), ``"smc_tanh"`` (eq. 26–27, the default).
CONTROLLERS = ("p", "pi", "smc_sign", "smc_tanh")


@pytree_dataclass
class SMCGains:
    """Sliding-mode gains (eq. 17, 26).

    Attributes:
      k: () sliding-surface integral weight and equivalent-control gain, 1/s.
      Ks: (2,) switching gain (diagonal of K_s), px/s.
      Kb: (2,) tanh slope (diagonal of K_b), 1/px.
    """

    k: jax.Array
    Ks: jax.Array
    Kb: jax.Array


@pytree_dataclass
class PIGains:
    """Visual PI gains (diagonals of K_p, K_i).

    Attributes:
      Kp: (2,) proportional gains, 1/s.
      Ki: (2,) integral gains, 1/s².
    """

    Kp: jax.Array
    Ki: jax.Array


def make_smc_gains(k=8.0, Ks=(30.0, 30.0), Kb=(0.5, 0.5)) -> SMCGains:
    """Validated :class:`SMCGains` (all entries > 0).

    Hand-tuned defaults: boundary layer ``1/K_b = 2 px`` (4σ of the default
    image noise), switching gain ``K_s = 30 px/s`` (half the feed rate: over three
    times the 9 px/s feed-forward deficit a 15 % depth error causes at 60 px/s),
    ``k = 8 /s`` (sliding-surface time constant 125 ms).

    Args:
      k: () sliding-surface integral weight and equivalent-control gain, 1/s.
      Ks: (2,) switching gain (diagonal of K_s), px/s.
      Kb: (2,) tanh slope (diagonal of K_b), 1/px.
    Returns:
      :class:`SMCGains` (``Scenario.smc``).
    """
    return SMCGains(
        k=as_float(check_positive("smc.k", k, "1/s")),
        Ks=as_float(check_positive("smc.Ks", Ks, "px/s", shape=(2,))),
        Kb=as_float(check_positive("smc.Kb", Kb, "1/px", shape=(2,))),
    )


def make_pi_gains(Kp=(23.0, 23.0), Ki=(120.0, 120.0)) -> PIGains:
    """Validated :class:`PIGains` (Kp > 0, Ki ≥ 0).

    Default = the small-signal linearisation of the default SMC-tanh
    (:func:`matched_pi_gains`): for |K_b S| ≪ 1, eq. 27 is a PI with
    ``K_p = k + K_s K_b`` and ``K_i = k K_s K_b``. With these gains PI and
    SMC-tanh respond identically to small errors, so a comparison between them
    isolates the one thing SMC adds — the bounded (saturating) switching term.

    Args:
      Kp: (2,) proportional gains (diagonal of K_p), 1/s.
      Ki: (2,) integral gains (diagonal of K_i), 1/s².
    Returns:
      :class:`PIGains` (``Scenario.pi``).
    """
    kp = check_positive("pi.Kp", Kp, "1/s", shape=(2,))
    ki = check_nonnegative("pi.Ki", Ki, "1/s²", shape=(2,))
    return PIGains(Kp=as_float(kp), Ki=as_float(ki))


def matched_pi_gains(smc: SMCGains) -> PIGains:
    """PI with the same small-signal behaviour as the SMC-tanh ``smc`` (see :func:`make_pi_gains`)."""
    kskb = smc.Ks * smc.Kb
    return PIGains(Kp=smc.k + kskb, Ki=smc.k * kskb)


def visual_control(
    kind: str,
    e: jax.Array,
    e_int: jax.Array,
    f_star_dot: jax.Array,
    *,
    smc: SMCGains,
    pi: PIGains,
    p_gain: jax.Array,
    feedforward: bool = True,
) -> jax.Array:
    """Feature-velocity command ``v_c`` (px/s) of the chosen visual controller.

    Args:
      kind: one of :data:`CONTROLLERS` (static).
      e: (2,) image error f_meas − f*, px.
      e_int: (2,) ∫e dt including the current sample, px·s.
      f_star_dot: (2,) commanded feature velocity ḟ*, px/s.
      feedforward: add ḟ* to the P controller (the others always have it).
    Returns:
      (2,) v_c, px/s.
    """
    if kind == "p":
        v = -p_gain * e
        return v + f_star_dot if feedforward else v
    if kind == "pi":
        return f_star_dot - pi.Kp * e - pi.Ki * e_int
    S = e + smc.k * e_int  # eq. 17
    if kind == "smc_sign":
        return f_star_dot - smc.k * e - smc.Ks * jnp.sign(S)  # eq. 20 + 25
    if kind == "smc_tanh":
        return f_star_dot - smc.k * e - smc.Ks * jnp.tanh(smc.Kb * S)  # eq. 27
    raise ValueError(f"controller must be one of {CONTROLLERS}; got {kind!r}.")


def inv2(A: jax.Array) -> jax.Array:
    """Closed-form inverse of (…, 2, 2) matrices (cheaper than LU inside the loop)."""
    a, b, c, d = A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1]
    det = a * d - b * c
    inv = jnp.stack([jnp.stack([d, -b], -1), jnp.stack([-c, a], -1)], -2)
    return inv / det[..., None, None]


def solve2(A: jax.Array, b: jax.Array) -> jax.Array:
    """``A⁻¹ b`` for (…, 2, 2) A and (…, 2) b, closed form."""
    a11, a12, a21, a22 = A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1]
    det = a11 * a22 - a12 * a21
    return jnp.stack([a22 * b[..., 0] - a12 * b[..., 1], a11 * b[..., 1] - a21 * b[..., 0]], -1) / det[..., None]


def dls_solve(J: jax.Array, x: jax.Array, w0: jax.Array, lam_max: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Damped least squares ``Jᵀ(J Jᵀ + λ² I)⁻¹ x`` (Nakamura & Hanafusa 1986).

    The damping is zero away from the singularity and grows smoothly as the
    manipulability ``w = |det J|`` drops below ``w0``:
    ``λ² = λ_max² (1 − w/w0)²`` for ``w < w0``. With λ = 0 this is ``J⁻¹ x``.

    Args:
      J: (2, 2) robot Jacobian, m/rad.  x: (2,) tip velocity, m/s.
      w0: () manipulability threshold, m².  lam_max: () max damping, m.
    Returns:
      (q̇ (2,) rad/s, near_singular () bool).
    """
    w = jnp.abs(J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0])
    ratio = jnp.clip(1.0 - w / w0, 0.0, 1.0)
    lam2 = (lam_max * ratio) ** 2
    # 2×2 products written out (tiny dots do not fuse on XLA:CPU).
    a, b, c, d = J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1]
    JJt = jnp.stack([jnp.stack([a * a + b * b + lam2, a * c + b * d], -1),
                     jnp.stack([a * c + b * d, c * c + d * d + lam2], -1)], -2)
    y = solve2(JJt, x)
    return jnp.stack([a * y[..., 0] + c * y[..., 1], b * y[..., 0] + d * y[..., 1]], -1), w < w0


def feature_to_tip_velocity(cam: _camera.CameraParams, f: jax.Array, Z: jax.Array, v_c: jax.Array) -> jax.Array:
    """Eq. 28: ``ṙ = J_I⁺ v_c`` with ``J_I = interaction_matrix(cam, f, Z)`` (2×2).

    Args:
      f: (2,) feature where the Jacobian is evaluated, px.  Z: () depth, m.
      v_c: (2,) feature velocity command, px/s.
    Returns:
      (2,) planar tip velocity, m/s.
    """
    return solve2(_camera.interaction_matrix(cam, f, Z), v_c)
