r"""Nonlinear depth observer (paper eq. 12–16; De Luca, Oriolo & Robuffo Giordano 2008).

The camera is fixed (eye-to-hand) and the tip moves in the plane; the observer
uses the equivalent eye-in-hand camera velocity ``V_c = −R_cw ṗ`` with ``ω = 0``
(:func:`ibvs_jax.camera.camera_velocity`, SPEC §2.4–2.5). Its state is

    x̂ = (x̂1, x̂2, x̂3) ≈ (ū, v̄, 1/Z)                          (eq. 12, 16)

in centred pixels ``ū = u − u0``, ``v̄ = v − v0`` (px) and inverse depth (1/m).
The true state obeys eq. 12, whose first three columns are those of the 2×6
point interaction matrix :func:`ibvs_jax.camera.point_interaction_matrix`
(and ``d(1/Z)/dt = Vz/Z²``). With ``ω = 0``, eq. 13–15 are

    x̂̇1 = −μ x̂3 Vx + y1 x̂3 Vz + k1 e1
    x̂̇2 = −μ x̂3 Vy + y2 x̂3 Vz + k2 e2
    x̂̇3 =  x̂3² Vz + k3 [(−μ Vx + y1 Vz) e1 + (−μ Vy + y2 Vz) e2]

with ``e = y − x̂_{1,2}`` (px). Units: μ px, V m/s, k1, k2 1/s, and
k3 1/(px² m²) so that ``k3 · (px·m/s) · px`` is 1/(m s), the unit of x̂̇3.

Observability: the depth is observable whenever
``‖a‖² = (−μVx + y1Vz)² + (−μVy + y2Vz)² > 0``, i.e. whenever the tip moves
(:func:`excitation`). Linearised about the truth, the depth error obeys
``ë3 + k1 ė3 + k3 ‖a‖² e3 ≈ 0`` (k1 = k2, slowly rotating ``a``): the
convergence rate is ``≈ k3‖a‖²/k1`` when overdamped and ``k1/2`` at best
(critical damping, ``k3 ‖a‖² = k1²/4``). ``‖a‖ ≈ Z · (image speed)``: with
the default scenario (60 px/s at Z ≈ 1 m) ``‖a‖² ≈ 3600 px² m²/s²``.

Which measurement ``y`` to feed is the caller's choice: the measured feature
(noisy, delayed) or, as the paper does to keep image noise out of the
estimate (eq. 16), the commanded feature ``f*`` from the interpolator. The
latter is biased by the tracking error ``f − f*``; both are centred pixels.

Discretisation (at the visual period, ``dt = 0.02 s``): ``y`` and ``V_c`` are
only known at the samples and are held over the step. ``method="euler"``
(default, ``substeps=1``) uses them at the start of the step, which keeps the
true trajectory a fixed point of the update up to the O(dt²) change of the
image velocity over one step. ``method="rk4"`` (any ``substeps``) integrates the
held-input ODE more accurately, but a held ``y`` lags the moving feature by
``dt/2`` and that lag biases the depth estimate (measured in
``docs/camera_observer.md``); it is kept for comparison and for very high
gains, where explicit Euler loses stability. The 50 Hz Euler observer is
stable (linearised, Jury test) iff ``k1 dt < 2``, ``k2 dt < 2`` and
``k3 ‖a‖²_max dt < k1``; beyond that x̂3 runs into the clamp but stays finite.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._pytree import as_float, check_choice, check_positive, pytree_dataclass

#: Default gains (see docs/camera_observer.md for the sweep that chose them).
DEFAULT_K1 = 10.0
DEFAULT_K2 = 10.0
DEFAULT_K3 = 3e-3
#: Positive floor on the inverse depth x̂3 (1/m): Ẑ ≤ 1 km, so 1/x̂3 never divides by 0.
INV_DEPTH_MIN = 1e-3
#: Ceiling on x̂3 (1/m): Ẑ ≥ 1 mm, so the Riccati term x̂3² Vz cannot escape to inf.
INV_DEPTH_MAX = 1e3

METHODS = ("euler", "rk4")


@pytree_dataclass
class ObserverGains:
    """Gains of the depth observer (paper eq. 15), all traced and differentiable.

    Attributes:
      k1: () feature-error gain on ū, 1/s.
      k2: () feature-error gain on v̄, 1/s.
      k3: () inverse-depth gain, 1/(px² m²).
    """

    k1: jax.Array
    k2: jax.Array
    k3: jax.Array


def make_observer_gains(k1: float = DEFAULT_K1, k2: float = DEFAULT_K2, k3: float = DEFAULT_K3) -> ObserverGains:
    """Validated :class:`ObserverGains` (each > 0 and finite; raises ``ValueError`` naming the field).

    Args:
      k1: () feature-error gain on ū, 1/s (default 10).
      k2: () feature-error gain on v̄, 1/s (default 10).
      k3: () inverse-depth gain, 1/(px² m²) (default 3e-3; docs/camera_observer.md
        has the sweep that chose it).
    Returns:
      :class:`ObserverGains` (``Scenario.observer``).
    """
    k1 = check_positive("observer.k1", k1, "1/s", shape=())
    k2 = check_positive("observer.k2", k2, "1/s", shape=())
    k3 = check_positive("observer.k3", k3, "1/(px^2 m^2)", shape=())
    return ObserverGains(k1=as_float(k1), k2=as_float(k2), k3=as_float(k3))


def _safe_inv(x: jax.Array, floor: float) -> jax.Array:
    """``1/x`` with ``x`` replaced by ``floor`` where ``x < floor`` (double-where: finite gradients)."""
    ok = x > floor
    return jnp.where(ok, 1.0 / jnp.where(ok, x, 1.0), 1.0 / floor)


def _clamp_inv_depth(x_hat: jax.Array, lo: float, hi: float) -> jax.Array:
    # where (not clip) so the gradient is exactly 1 inside and 0 outside, never NaN.
    x3 = x_hat[..., 2]
    x3 = jnp.where(x3 < lo, jnp.asarray(lo, x3.dtype), jnp.where(x3 > hi, jnp.asarray(hi, x3.dtype), x3))
    return x_hat.at[..., 2].set(x3)


def observer_init(f_bar0: jax.Array, z0: jax.Array) -> jax.Array:
    """Initial observer state ``x̂(0) = (ū0, v̄0, 1/Ẑ0)``.

    Args:
      f_bar0: (…, 2) initial centred feature (ū, v̄), px (usually the first
        measurement, or the first command).
      z0: (…) initial depth guess, m (> 0; values below ``1/INV_DEPTH_MAX`` are clamped).
    Returns:
      (…, 3) state, dtype of ``f_bar0``/``z0`` (promoted).
    """
    f_bar0 = jnp.asarray(f_bar0)
    z0 = jnp.asarray(z0)
    dtype = jnp.result_type(f_bar0, z0, float)
    f_bar0 = f_bar0.astype(dtype)
    inv_z = _safe_inv(z0.astype(dtype), 1.0 / INV_DEPTH_MAX)
    inv_z = jnp.broadcast_to(inv_z, f_bar0.shape[:-1])
    return jnp.concatenate([f_bar0, inv_z[..., None]], axis=-1)


def depth_estimate(x_hat: jax.Array) -> jax.Array:
    """Estimated depth ``Ẑ = 1/x̂3`` (m), (…, 3) → (…); gradient-safe at the floor."""
    return _safe_inv(x_hat[..., 2], INV_DEPTH_MIN)


def excitation(y: jax.Array, V_c: jax.Array, mu: jax.Array) -> jax.Array:
    """``‖a‖² = (−μVx + y1Vz)² + (−μVy + y2Vz)²`` (px² m²/s²): zero ⇔ depth unobservable.

    Args:
      y: (…, 2) centred feature, px.  V_c: (…, 3) camera velocity, m/s.  mu: () px.
    """
    a1 = -mu * V_c[..., 0] + y[..., 0] * V_c[..., 2]
    a2 = -mu * V_c[..., 1] + y[..., 1] * V_c[..., 2]
    return a1 * a1 + a2 * a2


def observer_rhs(g: ObserverGains, x_hat: jax.Array, y: jax.Array, V_c: jax.Array, mu: jax.Array) -> jax.Array:
    """Observer dynamics ``x̂̇ = α(x̂, y) V_c + β(x̂, y, V_c)`` (eq. 13–15, ω = 0).

    Args:
      g: gains.
      x_hat: (…, 3) state (ū, v̄, 1/Ẑ), px, px, 1/m.
      y: (…, 2) centred feature used as the output (measured or commanded), px.
      V_c: (…, 3) equivalent camera translational velocity in the camera frame, m/s.
      mu: () focal length, px.
    Returns:
      (…, 3) time derivative, px/s, px/s, 1/(m s); dtype of ``x_hat``.
    """
    dtype = x_hat.dtype
    k1, k2, k3 = (jnp.asarray(k, dtype) for k in (g.k1, g.k2, g.k3))
    y = jnp.asarray(y, dtype)
    V = jnp.asarray(V_c, dtype)
    mu = jnp.asarray(mu, dtype)
    x3 = x_hat[..., 2]
    vx, vy, vz = V[..., 0], V[..., 1], V[..., 2]
    y1, y2 = y[..., 0], y[..., 1]
    e1 = y1 - x_hat[..., 0]
    e2 = y2 - x_hat[..., 1]
    # a = (−μVx + y1Vz, −μVy + y2Vz): the image velocity per unit inverse depth.
    a1 = -mu * vx + y1 * vz
    a2 = -mu * vy + y2 * vz
    d1 = a1 * x3 + k1 * e1
    d2 = a2 * x3 + k2 * e2
    d3 = x3 * x3 * vz + k3 * (a1 * e1 + a2 * e2)
    return jnp.stack([d1, d2, d3], axis=-1)


def observer_step(
    g: ObserverGains,
    x_hat: jax.Array,
    y: jax.Array,
    V_c: jax.Array,
    mu: jax.Array,
    dt: float,
    substeps: int = 1,
    method: str = "euler",
) -> jax.Array:
    """Advance the observer by one visual period with ``y`` and ``V_c`` held (zero-order hold).

    Args:
      g: gains.
      x_hat: (…, 3) state, px, px, 1/m.
      y: (…, 2) centred feature at the start of the step, px.
      V_c: (…, 3) camera velocity at the start of the step, m/s.
      mu: () focal length, px.
      dt: step, s (0.02 s at the visual rate; may be traced).
      substeps: number of equal sub-steps (static Python int ≥ 1).
      method: ``"euler"`` (default) or ``"rk4"`` (static).
    Returns:
      (…, 3) new state, dtype of ``x_hat``, with ``x̂3`` clamped to
      ``[INV_DEPTH_MIN, INV_DEPTH_MAX]`` after every sub-step.
    """
    check_choice("observer method", method, METHODS)
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise ValueError(f"observer substeps must be an integer >= 1; got {substeps!r}.")
    x_hat = jnp.asarray(x_hat)
    h = jnp.asarray(dt, x_hat.dtype) / substeps

    def f(x):
        return observer_rhs(g, x, y, V_c, mu)

    def one(x):
        if method == "euler":
            x_new = x + h * f(x)
        else:
            s1 = f(x)
            s2 = f(x + 0.5 * h * s1)
            s3 = f(x + 0.5 * h * s2)
            s4 = f(x + h * s3)
            x_new = x + (h / 6.0) * (s1 + 2.0 * s2 + 2.0 * s3 + s4)
        return _clamp_inv_depth(x_new, INV_DEPTH_MIN, INV_DEPTH_MAX)

    for _ in range(substeps):  # static and small: unrolled
        x_hat = one(x_hat)
    return x_hat
