r"""Curvature-scheduled gains and feed rate (issue 15: beyond the paper).

The paper runs one feed rate and one set of gains along the whole contour; its
error plots peak at the corners. Here both may depend on the path curvature at
the command point, and both are trained *through the closed loop*
(:func:`ibvs_jax.tune`): the interpolator, the controller and the arm are
differentiable.

**Curvature feature.** On a uniform arc-length grid of ``M`` points per lap,
``κ̄(s)`` is ``|κ|`` of the PH spline (analytic, :meth:`PHSpline.curvature
<ibvs_jax.ph_spline.PHSpline.curvature>`) smoothed along the arc by a periodic
Gaussian of ``smooth_px`` (so a corner is felt a few pixels before the tip gets
there), and ``u(s) = log(ε + κ̄(s))`` clipped to ``[log(ε + κ_lo), log(ε + κ_hi)]``.
The basis ``B_j(u)``, j = 1…n, is n uniform cubic B-splines over that range,
normalised to sum to 1 (``n = 1``: the constant 1). The feature is data, like
the path: no gradient flows into it.

**Gain schedule.** Each scheduled gain ``g ∈ {k, K_s, K_b}`` (SMC) or
``{K_p, K_i}`` (PI) becomes

.. math::  g(s) = g_0 \, \exp\Big(\sum_j w_j B_j(u(s))\Big),

evaluated at the command's arc length ``s`` every visual step; ``w = 0`` is
today's constant gain exactly. The leaves stored in :class:`Schedule` are the
multipliers ``exp(w_j)`` (so ``ij.tune``'s log-parametrisation makes its θ the
weights ``w`` themselves; a leaf of 1 is a weight of 0).

**Feed-rate schedule.** The command's arc-length speed becomes
``ṡ = V · r(s)`` on the cruise, with the shape

.. math::  r(s) = \frac{\rho(s)}{\bar\rho},\quad \rho(s) = \exp\Big(\sum_j c_j B_j(u(s))\Big),\quad
           \bar\rho = \Big(\frac1L \oint \frac{ds}{\rho(s)}\Big)^{-1},

normalised so that a lap at cruise takes exactly ``L / V``: ``V`` (the
scenario's ``feed.v``) keeps its meaning, the lap time, and ``c`` only moves
time from the straights to the corners. It is realised as a time warp of the
S-curve: nominal time ``τ`` runs at ``dτ/dt = r(s_nom(τ))`` (RK4 per visual
step), ``s(t) = s_nom(τ(t))``, where ``s_nom`` is the jerk-limited S-curve
with limits ``(V, A/r₀², J/r₀³)`` and ``r₀ = r(0)`` (the start and end point of
the contour), so the start and stop ramps keep the scenario's limits ``A``,
``J``. Along the path the acceleration is ``s̈ = a_nom r² + v_nom² r r'(s)``;
where ``|s̈| > (1 + ACCEL_TOL) A`` or the jerk (central difference of ``s̈`` on
the visual grid) ``> (1 + ACCEL_TOL) J``, :func:`penalty` adds
``PENALTY_WEIGHT ∫ (excess/limit)² dt`` to the tuning loss. ``c = 0`` gives
today's S-curve exactly (``r ≡ 1``); without a feed schedule the scenario's
S-curve is used as it always was.

The lap time (the command's lap-2 duration, :func:`lap_time`) is a
differentiable function of ``V`` and ``c``: objective (b) of the issue,
``ij.tune(..., max_contour_error=ε)``, minimises it subject to the lap-2 max
contour error ≤ ε (a quadratic penalty, :func:`ibvs_jax.tuning.tune`).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from . import sim as _sim
from ._pytree import as_float, check_finite, check_positive, check_nonnegative

__all__ = [
    "GAIN_NAMES",
    "KINDS",
    "ACCEL_TOL",
    "PENALTY_WEIGHT",
    "Schedule",
    "WarpedProfile",
    "make_schedule",
    "apply",
    "basis",
    "gain_multipliers",
    "feed_shape",
    "warped_profile",
    "penalty",
    "limit_ratios",
    "lap_time",
    "horizon_shortfall",
    "enforce_limits",
    "schedule_names",
    "scheduled_names",
    "with_feature_filter",
]

from ._schedule_core import (  # noqa: F401  (the traced part; re-exported)
    ACCEL_TOL, EPS, GAIN_NAMES, GRID, KAPPA_RANGE, KINDS, PENALTY_WEIGHT, SMOOTH_PX, Schedule, WarpedProfile,
    _grid_basis, _on_grid, basis, feed_shape, gain_multipliers, limit_ratios, penalty, scheduled_names,
    warped_profile, warped_reach,
)


@jax.jit
def _curvature_at(path, s):
    """κ (1/px) of ``path`` at arc lengths ``s`` (px), compiled (op by op: ~2.8 s of small compiles)."""
    return path.curvature(path.parameter_at(s))


def _smoothed_kappa(path, grid: int, smooth_px: float) -> np.ndarray:
    """|κ| on ``grid`` points uniform in arc length over one lap, Gaussian-smoothed (periodic, FFT)."""
    L = float(path.length)
    s = np.arange(grid) * (L / grid)
    dtype = path.coef.dtype
    kap = np.abs(np.asarray(_curvature_at(path, jnp.asarray(s, dtype)), dtype=np.float64))
    if smooth_px > 0:
        ds = L / grid
        lag = np.minimum(np.arange(grid), grid - np.arange(grid)) * ds
        ker = np.exp(-0.5 * (lag / smooth_px) ** 2)
        ker /= ker.sum()
        kap = np.real(np.fft.ifft(np.fft.fft(kap) * np.fft.fft(ker)))
    return np.maximum(kap, 0.0)


def _behind_kappa(kap: np.ndarray, L: float, behind_px: float) -> np.ndarray:
    """``∫₀^∞ κ̄(s − x) e^{−x/λ}/λ dx`` on the periodic grid (FFT), λ = ``behind_px``."""
    g = kap.shape[0]
    if behind_px <= 0:
        return kap.copy()
    x = np.arange(g) * (L / g)  # distance behind (periodic: the kernel wraps round the lap)
    ker = np.exp(-x / behind_px)
    ker /= ker.sum()
    return np.maximum(np.real(np.fft.ifft(np.fft.fft(kap) * np.fft.fft(ker))), 0.0)


def _check_basis(n_basis) -> int:
    if isinstance(n_basis, bool) or not isinstance(n_basis, (int, np.integer)) or not 1 <= n_basis <= 32:
        raise ValueError(f"schedule n_basis must be an integer in [1, 32]; got {n_basis!r}.")
    return int(n_basis)


def _weights(name: str, w, n_basis: int) -> np.ndarray:
    if w is None:
        return np.zeros(n_basis)
    arr = check_finite(f"schedule weights[{name!r}]", w)
    if arr.ndim == 0:
        arr = np.full(n_basis, float(arr))
    if arr.shape != (n_basis,):
        raise ValueError(f"schedule weights[{name!r}] must have shape ({n_basis},) (n_basis, twice that with "
                         f"behind_px); got shape {arr.shape}.")
    if np.any(np.abs(arr) > 30.0):
        raise ValueError(f"schedule weights[{name!r}] must lie in [-30, 30] (exp(w) scales the gain); got {w!r}.")
    return arr


def make_schedule(path, *, kind: str = "gains", n_basis: int = 6, weights: dict | None = None,
                  kappa_range=KAPPA_RANGE, eps: float = EPS, smooth_px: float = SMOOTH_PX,
                  grid: int = GRID, behind_px: float = 0.0) -> Schedule:
    """A validated :class:`Schedule` attached to ``path`` (every check runs here, before tracing).

    Args:
      path: the contour (:class:`~ibvs_jax.ph_spline.PHSpline`, px) whose curvature drives the schedule.
      kind: which schedules act, one of :data:`KINDS`.
      n_basis: number of basis functions, 1–32.
      weights: optional name → (n_basis,) finite weights ``w`` (names: ``k, Ks, Kb, Kp, Ki,
        filter, feed``); missing names are 0 (constant gain / constant feed).
      kappa_range: (κ_lo, κ_hi) curvature range spanned by the basis, 1/px, 0 ≤ κ_lo < κ_hi.
      eps: () ε > 0 of ``u = log(ε + κ̄)``, 1/px.
      smooth_px: Gaussian smoothing of |κ| along the arc, px (≥ 0; 0: none).
      grid: arc-length grid points per lap, ≥ 64.
      behind_px: > 0 adds weights on the curvature behind the command (causal exponential
        window of this length, px); then each weight vector has 2 n_basis entries.
    Returns:
      :class:`Schedule`.
    Raises:
      ValueError: a value out of range (names the field, the value and what is allowed).
    """
    from .ph_spline import PHSpline

    if not isinstance(path, PHSpline):
        raise TypeError(f"schedule path must be a PHSpline; got {type(path).__name__}.")
    if kind not in KINDS:
        raise ValueError(f"schedule kind must be one of {', '.join(map(repr, KINDS))}; got {kind!r}.")
    n_basis = _check_basis(n_basis)
    eps = float(check_positive("schedule eps", eps, "1/px"))
    rng = check_finite("schedule kappa_range", kappa_range)
    if rng.shape != (2,) or not 0.0 <= rng[0] < rng[1]:
        raise ValueError(f"schedule kappa_range must be (lo, hi) with 0 <= lo < hi, 1/px; got {kappa_range!r}.")
    smooth_px = float(check_finite("schedule smooth_px", smooth_px))
    if smooth_px < 0:
        raise ValueError(f"schedule smooth_px must be >= 0 px; got {smooth_px!r}.")
    if isinstance(grid, bool) or not isinstance(grid, (int, np.integer)) or grid < 64:
        raise ValueError(f"schedule grid must be an integer >= 64; got {grid!r}.")
    behind_px = float(check_finite("schedule behind_px", behind_px))
    if behind_px < 0:
        raise ValueError(f"schedule behind_px must be >= 0 px; got {behind_px!r}.")
    n_w = n_basis * (2 if behind_px > 0 else 1)
    weights = dict(weights or {})
    known = ("k", "Ks", "Kb", "Kp", "Ki", "filter", "feed")
    for name in weights:
        if name not in known:
            raise ValueError(f"schedule weights: unknown name {name!r}; allowed: {', '.join(known)}.")
    leaves = {n: as_float(np.exp(_weights(n, weights.get(n), n_w))) for n in known}
    kappa = _smoothed_kappa(path, int(grid), smooth_px)
    return Schedule(
        **leaves,
        kappa=as_float(kappa),
        kappa_behind=as_float(_behind_kappa(kappa, float(path.length), behind_px)),
        u_lo=as_float(math.log(eps + rng[0])),
        u_hi=as_float(math.log(eps + rng[1])),
        eps=as_float(eps),
        n_basis=n_basis,
        on_gains=kind in ("gains", "both"),
        on_feed=kind in ("feed", "both"),
        smooth_px=smooth_px,
        behind_px=behind_px,
    )


def attach(schedule: Schedule, path, grid: int | None = None) -> Schedule:
    """The same schedule (same weights, basis and ε) on another contour: recompute κ̄ for ``path``
    (the transfer check: a schedule learned on one object, run on another without retuning)."""
    g = int(schedule.kappa.shape[0]) if grid is None else grid
    kap = _smoothed_kappa(path, g, schedule.smooth_px)
    dt = schedule.kappa.dtype
    return schedule.replace(kappa=as_float(kap).astype(dt),
                            kappa_behind=as_float(_behind_kappa(kap, float(path.length), schedule.behind_px)).astype(dt))


def apply(sc, schedule: Schedule | None = None, *, kind: str = "gains", settle_s: float = 0.5,
          margin_s: float = 1.0, n_steps: int | None = None, **make_kwargs):
    """``sc`` with a schedule attached (built by :func:`make_schedule` from ``sc.path`` when
    ``schedule`` is None; re-attached to ``sc.path`` otherwise), ``n_steps`` re-derived from the
    scheduled profile's duration + ``settle_s`` + ``margin_s`` (room for the duration to change
    while the schedule is tuned), validated. An explicit ``n_steps`` keeps that horizon (a
    truncated run when shorter than the profile, as in :func:`~ibvs_jax.sim.make_scenario`).

    ``None`` as ``schedule`` with ``kind=None`` removes a schedule.
    """
    if schedule is None and kind is None:
        return _sim.validate_scenario(sc.replace(schedule=None))
    if schedule is None:
        schedule = make_schedule(sc.path, kind=kind, **make_kwargs)
    elif not isinstance(schedule, Schedule):
        raise TypeError(f"schedule must be a Schedule (ibvs_jax.schedules.make_schedule); got {type(schedule).__name__}.")
    else:
        schedule = attach(schedule, sc.path)
    if schedule.on_gains and sc.controller not in GAIN_NAMES:
        raise ValueError(f"a gain schedule needs controller in {', '.join(map(repr, GAIN_NAMES))}; got {sc.controller!r}.")
    if schedule.on_feed and sc.feed.profile != "scurve":
        raise ValueError(f"a feed schedule warps the S-curve: needs profile='scurve'; got {sc.feed.profile!r}.")
    check_nonnegative("settle_s", settle_s, "s")
    check_nonnegative("margin_s", margin_s, "s")
    sc = sc.replace(schedule=schedule)
    if n_steps is not None:
        if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
            raise ValueError(f"n_steps must be an integer >= 1 visual steps; got {n_steps!r}.")
        sc = sc.replace(n_steps=int(n_steps), truncated=True)
        if schedule.on_feed:
            _, s_end, total = warped_reach(sc)
            reached = float(s_end) >= float(total) * (1 - 1e-6)
        else:
            reached = n_steps * sc.Tv >= float(_sim.profile(sc).duration)
        return _sim.validate_scenario(sc.replace(truncated=not reached))
    if schedule.on_feed:
        # n_steps from the warped duration: integrate on a generous horizon first.
        base = sc.replace(n_steps=int(math.ceil(3.0 * float(_sim._profile(sc.feed, sc.path).duration) / sc.Tv)) + 1,
                          truncated=True)
        dur = float(warped_reach(base)[0])
        sc = sc.replace(n_steps=int(math.ceil((dur + settle_s + margin_s) / sc.Tv)) + 1, truncated=False)
    return _sim.validate_scenario(sc)


def with_feature_filter(sc, bw, kind: str = "predictive"):
    """``sc`` with the feature filter (:func:`ibvs_jax.sim.filtered_error`) of bandwidth ``bw``
    (() > 0, 1/s; the scenario's dtype) and ``kind`` (one of :data:`ibvs_jax.sim.FEATURE_FILTERS`),
    or without it for ``bw=None``; validated. With a gain schedule attached, the bandwidth is
    scheduled too (``schedule.filter``, 1 = constant)."""
    if bw is None:  # the kind back to the default too: one static configuration for "no filter"
        return _sim.validate_scenario(sc.replace(feature_filter_bw=None, feature_filter=_sim.FEATURE_FILTERS[0]))
    _sim.check_choice("feature_filter", kind, _sim.FEATURE_FILTERS)
    v = check_positive("feature_filter_bw", bw, "1/s")
    return _sim.validate_scenario(sc.replace(feature_filter_bw=as_float(v).astype(sc.fixed_depth.dtype),
                                             feature_filter=kind))


def schedule_names(sc) -> tuple[str, ...]:
    """The tunable schedule leaves of ``sc`` (dotted paths for ``ij.tune``), () without a schedule."""
    s = getattr(sc, "schedule", None)
    if s is None:
        return ()
    names = tuple(f"schedule.{g}" for g in scheduled_names(sc)) if s.on_gains and sc.controller in GAIN_NAMES else ()
    return names + (("schedule.feed",) if s.on_feed else ())


@functools.partial(jax.jit, static_argnames="lap")
def lap_time(sc, lap: int = 2) -> jax.Array:
    """Duration of lap ``lap`` of the command, s (differentiable in the feed rate and the feed schedule).

    Without a feed schedule: the S-curve's time from ``D = (lap−1) L`` to ``lap·L``.
    Compiled (``lap`` static): op by op, a scheduled scenario's warped profile cost ~2 s a call.
    """
    prof = _sim.profile(sc)
    L = jax.lax.stop_gradient(sc.path.length)
    laps = sc.feed.laps
    lap = min(lap, laps)  # the metrics' lap: 2, or 1 on a one-lap run
    if isinstance(prof, WarpedProfile):
        t = jnp.arange(prof.s.shape[0], dtype=prof.s.dtype) * prof.dt
        # s is flat after the end: search only the moving part (s strictly below the total).
        s_key = jnp.where(t <= prof.duration, prof.s, prof.total + t)
        t_at = lambda x: jnp.interp(x, s_key, t)  # noqa: E731
    else:
        tt = jnp.linspace(0.0, prof.duration, 20001, dtype=L.dtype)
        D = prof.distance(tt)
        t_at = lambda x: jnp.interp(x, D + tt * 1e-9, tt)  # noqa: E731
    start = t_at((lap - 1) * L)
    end = prof.duration if lap >= laps else t_at(lap * L)
    if isinstance(prof, WarpedProfile):
        # A run whose horizon ends before the lap does (a slow lap): the rest of the lap at the last
        # speed, so that the lap time keeps growing as the feed slows (not cut at the horizon).
        t_last = (prof.s.shape[0] - 1) * prof.dt
        rest = jax.nn.relu(lap * L - prof.s[-1]) / jnp.maximum(prof.v[-1], 1e-3 * jax.lax.stop_gradient(sc.feed.v))
        end = jnp.where(prof.s[-1] < lap * L * (1 - 1e-6), t_last + rest, end)
    return end - start


def horizon_shortfall(sc) -> jax.Array:
    """Fraction of the command's path the run's horizon does not reach, ``relu(1 − covered)``, ():
    0 when the feed-rate profile ends within ``n_steps`` visual steps. The minimum-lap-time tuner
    penalises it, so that it cannot shorten lap 2 (and its errors) by cutting it at the horizon."""
    prof = _sim.profile(sc)
    if isinstance(prof, WarpedProfile):
        return jax.nn.relu(1.0 - prof.s[-1] / prof.total)
    return jax.nn.relu(1.0 - (sc.n_steps * sc.Tv) / prof.duration)


def enforce_limits(sc, tol: float = ACCEL_TOL, *, iters: int = 24):
    """``sc`` with its feed schedule shrunk onto the S-curve's limits: the feed multipliers raised
    to a power ``λ ∈ [0, 1]`` (the weights ``c_j`` scaled by λ, the shape kept, the lap
    time kept by the normalisation of ``r``) for which ``max |s̈|/A`` and ``max |s⃛|/J``
    (:func:`limit_ratios`) are ≤ ``1 + tol``; and ``λ``.

    The tuner's limit penalty is soft (:func:`penalty`), so a trained schedule can end a few
    per cent over the tolerance, and a schedule moved to a sharper contour (:func:`attach`)
    further; this is the hard limit a feed planner applies before running. ``λ = 1`` (``sc``
    unchanged) when the limits already hold, ``λ = 0`` is the constant feed (the S-curve, within
    its limits by construction up to its central-difference jerk, 1 + 2e-5: a ``tol`` below that
    returns λ = 0 over it). Bisection on λ (``iters`` halvings) of one compiled
    :func:`limit_ratios`, then the returned scenario itself is checked (λ shrunk by 1 % until it
    holds). The worst ratio is *not* monotone in λ (``r`` is linear between the arc-grid points,
    so ``r'`` and the sampled ``s̈`` jump where a visual sample crosses one: ~1 % jumps of the
    jerk estimate), so the bisection returns a λ at a crossing of the bound, not necessarily the
    largest one. ``n_steps`` is kept unless the new profile no longer fits it (then re-derived by
    :func:`apply` and checked again). :func:`ibvs_jax.tune` applies it to its result.

    Raises:
      ValueError: ``tol`` not a finite number ≥ 0, ``iters`` not an integer ≥ 1.
    """
    tol = float(check_nonnegative("tol", tol))
    if isinstance(iters, bool) or not isinstance(iters, (int, np.integer)) or iters < 1:
        raise ValueError(f"iters must be an integer >= 1; got {iters!r}.")
    sch = getattr(sc, "schedule", None)
    if sch is None or not sch.on_feed:
        return sc, 1.0
    log_feed = jnp.log(sch.feed)

    @jax.jit
    def worst(lam):
        ra, rj = limit_ratios(sc.replace(schedule=sch.replace(feed=jnp.exp(lam * log_feed))))
        return jnp.maximum(jnp.max(ra), jnp.max(rj))

    bound = 1.0 + tol
    dtype = log_feed.dtype

    def within(x):
        ra, rj = limit_ratios(x)
        return max(float(jnp.max(ra)), float(jnp.max(rj))) <= bound

    if within(sc):  # the scenario itself, not worst(1): their programs differ in the last bits
        return sc, 1.0
    lo, hi = 0.0, 1.0  # worst(lo) <= bound < worst(hi)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if float(worst(jnp.asarray(mid, dtype))) <= bound:
            lo = mid
        else:
            hi = mid
    def shrunk(lam):
        return sc.replace(schedule=sch.replace(feed=jnp.exp(lam * log_feed).astype(dtype)))

    # The sampled jerk jumps by up to ~1 % with ulp-level changes of the multipliers (a visual sample
    # crossing an arc-grid point of r): check the very scenario returned, shrinking further if needed.
    out = shrunk(lo)
    for _ in range(50):
        if within(out):
            break
        lo *= 0.99
        out = shrunk(lo)
    else:  # not found: the constant feed
        lo, out = 0.0, shrunk(0.0)
    try:  # the lap time is kept, so the horizon almost always still fits (same program: same n_steps)
        return _sim.validate_scenario(out), lo
    except ValueError:
        pass
    out = apply(out, out.schedule)  # a new horizon: its stop ramp is checked too
    while lo > 0.0 and not within(out):
        lo = lo * 0.99 if lo > 1e-3 else 0.0
        cand = shrunk(lo)
        out = apply(cand, cand.schedule)
    return out, lo
