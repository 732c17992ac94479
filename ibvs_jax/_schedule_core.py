"""The traced part of the curvature schedules (the pytree, the basis, the gain multipliers,
the time-warped feed-rate profile, its limit penalty): what the closed loop
(:mod:`ibvs_jax.sim`) needs. The public module is :mod:`ibvs_jax.schedules` (construction,
``apply``, ``lap_time``; the equations are in its docstring), which re-exports these names.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import feedrate as _feedrate
from ._pytree import pytree_dataclass, static_field

#: Gains a schedule can scale, by controller (``Schedule`` leaf names).
GAIN_NAMES = {"smc_tanh": ("k", "Ks", "Kb"), "smc_sign": ("k", "Ks"), "pi": ("Kp", "Ki")}
#: What ``--schedule`` (and :func:`apply`'s ``kind``) switches on.
KINDS = ("gains", "feed", "both")
#: Relative tolerance on the S-curve's acceleration and jerk limits before :func:`penalty` counts.
ACCEL_TOL = 0.10
#: Weight of the limit penalty in the tuning loss, px per second of squared relative excess.
PENALTY_WEIGHT = 100.0
#: Default curvature range of the basis, 1/px (radius ∞ … 10 px) and ε, 1/px.
KAPPA_RANGE = (0.0, 0.1)
EPS = 1e-3
#: Default Gaussian smoothing of |κ| along the arc, px, and grid points per lap.
SMOOTH_PX = 8.0
GRID = 2048


@pytree_dataclass
class Schedule:
    """Curvature schedules of the gains and the feed rate (module docstring).

    Leaves:
      k, Ks, Kb, Kp, Ki: (n_basis,) multipliers ``exp(w_j)`` of each gain's schedule (1: constant gain).
      filter: (n_basis,) multipliers of the feature filter's bandwidth ``feature_filter_bw``
        (scheduled with the gains when the scenario has the filter on; 1: constant).
      feed: (n_basis,) multipliers ``exp(c_j)`` of the feed-rate shape ρ (1: constant feed).
      kappa: (grid,) smoothed |κ| of the attached path on a uniform arc grid over one lap, 1/px (data).
      kappa_behind: (grid,) |κ| of the path the command has just passed (causal exponential
        window of ``behind_px``), 1/px (data; unused when ``behind_px == 0``).
      u_lo, u_hi: () range of ``u = log(ε + κ̄)`` spanned by the basis.  eps: () ε, 1/px.

    Static: ``n_basis``, ``on_gains``, ``on_feed`` (which schedules act), ``smooth_px``,
    ``behind_px`` (> 0: a second set of ``n_basis`` weights on the curvature behind, so the
    schedule can act on the transient after a corner; each weight leaf then has ``2 n_basis``
    entries, local first).
    """

    k: jax.Array
    Ks: jax.Array
    Kb: jax.Array
    Kp: jax.Array
    Ki: jax.Array
    filter: jax.Array
    feed: jax.Array
    kappa: jax.Array
    kappa_behind: jax.Array
    u_lo: jax.Array
    u_hi: jax.Array
    eps: jax.Array
    n_basis: int = static_field(default=6)
    on_gains: bool = static_field(default=True)
    on_feed: bool = static_field(default=False)
    smooth_px: float = static_field(default=SMOOTH_PX)
    behind_px: float = static_field(default=0.0)

    @property
    def n_weights(self) -> int:
        """Entries of each weight leaf: ``n_basis`` (local curvature), twice that with ``behind_px``."""
        return self.n_basis * (2 if self.behind_px > 0 else 1)


# --------------------------------------------------------------------------- construction


# --------------------------------------------------------------------------- basis and schedules


def _cubic_bspline(x: jax.Array) -> jax.Array:
    """Cardinal cubic B-spline, support [−2, 2], peak 2/3 at 0."""
    a = jnp.abs(x)
    inner = 2.0 / 3.0 - a * a + 0.5 * a * a * a
    outer = (2.0 - a) ** 3 / 6.0
    return jnp.where(a < 1.0, inner, jnp.where(a < 2.0, outer, 0.0))


def basis(schedule: Schedule, kappa: jax.Array) -> jax.Array:
    """``B_j(u(κ))``: (…) curvature, 1/px → (…, n_basis), rows summing to 1."""
    n = schedule.n_basis
    u = jnp.clip(jnp.log(schedule.eps + jnp.abs(kappa)), schedule.u_lo, schedule.u_hi)
    if n == 1:
        return jnp.ones(u.shape + (1,), u.dtype)
    h = (schedule.u_hi - schedule.u_lo) / (n - 1)
    centres = schedule.u_lo + h * jnp.arange(n, dtype=u.dtype)
    B = _cubic_bspline((u[..., None] - centres) / h)
    return B / jnp.sum(B, axis=-1, keepdims=True)


def _grid_basis(schedule: Schedule) -> jax.Array:
    """(grid, n_weights): the basis at every grid point (local curvature, then the curvature behind)."""
    B = basis(schedule, jax.lax.stop_gradient(schedule.kappa))
    if schedule.behind_px > 0:
        B = jnp.concatenate([B, basis(schedule, jax.lax.stop_gradient(schedule.kappa_behind))], axis=-1)
    return B


def _on_grid(schedule: Schedule, log_mult: jax.Array, s: jax.Array, L: jax.Array) -> jax.Array:
    """``Σ_j w_j B_j(u(κ̄(s)))`` at arc lengths ``s`` (periodic in L), by linear interpolation on the grid."""
    g = schedule.kappa.shape[0]
    phi = _grid_basis(schedule) @ log_mult
    sg = jnp.arange(g, dtype=phi.dtype) * (L / g)
    return jnp.interp(s, sg, phi, period=L)


def scheduled_names(sc) -> tuple[str, ...]:
    """The ``Schedule`` leaves a gain schedule of ``sc`` acts on: the controller's gains, and
    ``filter`` when the feature filter is on."""
    return GAIN_NAMES[sc.controller] + (("filter",) if getattr(sc, "feature_filter_bw", None) is not None else ())


def gain_multipliers(sc, s: jax.Array) -> dict:
    """``exp(Σ_j w_j B_j(u(s)))`` for each scheduled gain of ``sc.controller`` (and the feature
    filter's bandwidth, ``"filter"``, when it is on) at the command arc lengths ``s`` (T,) px:
    name → (T,). Empty without a gain schedule."""
    sch = sc.schedule
    if sch is None or not sch.on_gains:
        return {}
    L = jax.lax.stop_gradient(sc.path.length)
    return {g: jnp.exp(_on_grid(sch, jnp.log(getattr(sch, g)), s, L)) for g in scheduled_names(sc)}


def feed_shape(sc):
    """``r(s)`` of the feed schedule as a function of arc length (module docstring), and ``r₀ = r(0)``."""
    sch = sc.schedule
    L = jax.lax.stop_gradient(sc.path.length)
    g = sch.kappa.shape[0]
    logrho = _grid_basis(sch) @ jnp.log(sch.feed)
    logrho = logrho - jnp.max(jax.lax.stop_gradient(logrho))  # exp stays ≤ 1 (scale-free: r is normalised)
    rho = jnp.exp(logrho)
    rbar = 1.0 / jnp.mean(1.0 / rho)
    r_grid = rho / rbar
    sg = jnp.arange(g, dtype=r_grid.dtype) * (L / g)

    def r(s):
        return jnp.interp(s, sg, r_grid, period=L)

    return r, r(jnp.zeros((), r_grid.dtype))


class WarpedProfile(NamedTuple):
    """A feed-rate profile sampled on the visual grid ``t_k = k·dt``, k = 0…T (duck-types
    :class:`~ibvs_jax.feedrate.Profile` for the interpolator and the lap masks; exact at the
    grid points, linear in between).

    s, v, a: (T+1,) distance px, speed px/s, acceleration px/s².  dt: () s.
    duration: () s, when the command reaches the end.  total: () px.  nominal: the S-curve warped.
    """

    s: jax.Array
    v: jax.Array
    a: jax.Array
    dt: jax.Array
    duration: jax.Array
    total: jax.Array
    nominal: Any

    def _at(self, x, t):
        tg = jnp.arange(x.shape[0], dtype=x.dtype) * self.dt
        return jnp.interp(jnp.asarray(t, x.dtype), tg, x)

    def distance(self, t):
        return self._at(self.s, t)

    def velocity(self, t):
        return self._at(self.v, t)

    def acceleration(self, t):
        return self._at(self.a, t)


def warped_profile(sc) -> WarpedProfile:
    """The scheduled feed of ``sc`` (``sc.schedule.on_feed``) on its ``n_steps`` + 1 visual grid points."""
    r, r0 = feed_shape(sc)
    f = sc.feed
    total = f.laps * jax.lax.stop_gradient(sc.path.length)
    nom = _feedrate.scurve(total, f.v, f.a / r0**2, f.j / r0**3)
    dtype = r0.dtype
    dt = jnp.asarray(sc.Tv, dtype)

    def rate(tau):
        return r(nom.distance(tau))

    def body(tau, _):
        k1 = rate(tau)
        k2 = rate(tau + 0.5 * dt * k1)
        k3 = rate(tau + 0.5 * dt * k2)
        k4 = rate(tau + dt * k3)
        nxt = tau + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return nxt, tau

    last, taus = jax.lax.scan(body, jnp.zeros((), dtype), None, length=sc.n_steps)
    tau = jnp.concatenate([taus, last[None]])
    s = nom.distance(tau)
    rs = r(s)
    dr = jax.vmap(lambda x: jax.jvp(r, (x,), (jnp.ones_like(x),))[1])(s)
    vn = nom.velocity(tau)
    v = vn * rs
    a = nom.acceleration(tau) * rs * rs + vn * vn * rs * dr
    t = jnp.arange(tau.shape[0], dtype=dtype) * dt
    duration = jnp.interp(nom.duration, tau, t)
    return WarpedProfile(s=s, v=v, a=a, dt=dt, duration=duration, total=total, nominal=nom)


@jax.jit
def warped_reach(sc) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(duration s, s at the last grid point px, total px)`` of :func:`warped_profile`: what the
    checks of a scheduled scenario need. Compiled (one program per scenario configuration): op by
    op its RK4 scan and the ~30 small operations around it were compiled one by one, ~1.3 s a call."""
    p = warped_profile(sc)
    return p.duration, p.s[-1], p.total


@jax.jit
def limit_ratios(sc) -> tuple[jax.Array, jax.Array]:
    """Per visual step ``|s̈|/A`` and ``|s⃛|/J`` of the scheduled feed (jerk by central differences),
    (T+1,) each; the constant S-curve gives ≤ 1.

    Always compiled: the jerk is a difference of accelerations, and op-by-op float32 evaluation
    was 4 % off the float64 value on a transfer plate (1.102 vs 1.059 J) where the compiled
    program is within 2e-4. The sampled ``s̈`` jumps where a visual sample crosses an arc-grid
    point (``r`` is linear between them, ``r'`` piecewise constant), so the jerk estimate is not
    continuous in the weights (~1 % jumps)."""
    p = warped_profile(sc)
    j = jnp.concatenate([p.a[1:2] - p.a[:1], (p.a[2:] - p.a[:-2]) * 0.5, p.a[-1:] - p.a[-2:-1]]) / p.dt
    return jnp.abs(p.a) / sc.feed.a, jnp.abs(j) / sc.feed.j


def penalty(sc) -> jax.Array:
    """``PENALTY_WEIGHT · Σ_k dt [relu(|s̈|/A − 1 − tol)² + relu(|s⃛|/J − 1 − tol)²]`` (px), 0 without a
    feed schedule."""
    sch = getattr(sc, "schedule", None)
    if sch is None or not sch.on_feed:
        return jnp.zeros((), sc.fixed_depth.dtype)
    ra, rj = limit_ratios(sc)
    ex = jnp.square(jax.nn.relu(ra - 1.0 - ACCEL_TOL)) + jnp.square(jax.nn.relu(rj - 1.0 - ACCEL_TOL))
    return PENALTY_WEIGHT * sc.Tv * jnp.sum(ex)
