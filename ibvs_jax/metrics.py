"""Lap-2 performance metrics of a rollout (SPEC §2.8; the paper's Fig. 8 and 11).

All errors are measured on the true, noise-free projected tip ``f(t)``:

* tracking error ``‖f(t) − f*(t)‖`` (px) — how far the tip is from where it
  should be *now*;
* contour error ``min_s ‖f(t) − r(s)‖`` (px) — how far it is from the desired
  closed curve anywhere (the CNC contour error), computed by a coarse search
  around the interpolator's ξ followed by Newton projection on the spline.

Only the second lap (``N ≤ ξ < 2N``, N knots per lap) counts, as in the paper.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import ph_spline as _ph
from .ph_spline import PHSpline


class Metrics(NamedTuple):
    """Lap-2 metrics (scalars; a leading seed axis under ``monte_carlo``).

    tracking_mean/rms/max, contour_mean/rms/max: px.
    depth_err_mean/max: relative |Ẑ − Z|/Z (fraction) over lap 2; depth_err_final: at the end of lap 2.
    tau_peak: N·m, max |τ| over both joints and the whole run.
    chatter: N·m, mean |Δτ| per joint step (summed over joints), lap 2.
    n_dropped, n_outliers, n_out_of_view, n_near_singular: visual steps in the whole run;
    n_saturated: joint steps with a saturated torque; all_finite: bool; lap2_steps: visual steps in lap 2.
    """

    tracking_mean: jax.Array
    tracking_rms: jax.Array
    tracking_max: jax.Array
    contour_mean: jax.Array
    contour_rms: jax.Array
    contour_max: jax.Array
    depth_err_mean: jax.Array
    depth_err_max: jax.Array
    depth_err_final: jax.Array
    tau_peak: jax.Array
    chatter: jax.Array
    n_dropped: jax.Array
    n_outliers: jax.Array
    n_out_of_view: jax.Array
    n_near_singular: jax.Array
    n_saturated: jax.Array
    all_finite: jax.Array
    lap2_steps: jax.Array


def _point_d1_d2(spline: PHSpline, s: jax.Array):
    """r, r', r'' at ``s`` from one coefficient gather (vs three separate calls)."""
    k, t, _ = spline._locate(s)
    c0 = spline.coef[k]  # (…, 6, 2)
    c1 = _ph._deriv_coef(c0, axis=-2)
    c2 = _ph._deriv_coef(c1, axis=-2)
    return _ph._horner_vec(c0, t), _ph._horner_vec(c1, t), _ph._horner_vec(c2, t)


def closest_parameter(spline: PHSpline, f: jax.Array, s0: jax.Array, window: int = 10, newton_iters: int = 5) -> jax.Array:
    """Parameter of the point of ``spline`` closest to ``f`` within ``window``
    segments of ``s0``.

    The nearest knot among ``floor(s0) − window … floor(s0) + window`` picks the
    basin (knots are ~1 px apart on the default contour, the tip lags the
    command by a few segments at most); Newton on ``g(s) = (r(s) − f)·r'(s) = 0``
    with ``g' = |r'|² + (r − f)·r''`` refines it (steps clipped to ±0.5
    segment; 5 iterations converge to ~1e-10 px). A tip farther than
    ``window`` segments from the command gets the closest point inside the
    window (an upper bound of the true distance).

    Args:
      f: (…, 2) px.  s0: (…) initial parameter (e.g. the interpolator's ξ).
    Returns:
      (…) parameter s* (unwrapped near s0), no gradient (use :func:`contour_distance`).
    """
    f = jax.lax.stop_gradient(f)
    s0 = jax.lax.stop_gradient(s0)
    n = spline.n_segments
    offs = jnp.arange(-window, window + 1, dtype=s0.dtype)
    cand = jnp.floor(s0)[..., None] + offs  # (…, 2W+1) integer parameters = knots
    idx = (cand - n * jnp.floor(cand / n)).astype(jnp.int32) % n
    d2 = jnp.sum((spline.knots[idx] - f[..., None, :]) ** 2, axis=-1)
    s = jnp.take_along_axis(cand, jnp.argmin(d2, axis=-1)[..., None], axis=-1)[..., 0]

    def newton(s, _):
        r, d1, d2_ = _point_d1_d2(spline, s)
        diff = r - f
        g = jnp.sum(diff * d1, -1)
        gp = jnp.sum(d1 * d1, -1) + jnp.sum(diff * d2_, -1)
        gp = jnp.where(gp > 0, gp, jnp.sum(d1 * d1, -1))  # keep descending when curvature makes g' ≤ 0
        return s - jnp.clip(g / gp, -0.5, 0.5), None

    s, _ = jax.lax.scan(newton, s, None, length=newton_iters)
    return s


def contour_distance(spline: PHSpline, f: jax.Array, s0: jax.Array) -> jax.Array:
    """Distance (px) from ``f`` (…, 2) to the closed curve, searched near ``s0``.

    Differentiable in ``f``: at the optimum ∂d/∂f = (f − r(s*))/d (envelope
    theorem), so s* carries no gradient.
    """
    s = closest_parameter(spline, f, s0)
    diff = f - spline.point(s)
    d2 = jnp.sum(diff * diff, -1)
    safe = d2 > 0
    # NaN stays NaN (a diverged run must not score 0 px); the inner where keeps the gradient finite at 0.
    return jnp.where(safe, jnp.sqrt(jnp.where(safe, d2, 1.0)), jnp.where(jnp.isnan(d2), d2, 0.0))


def _masked_stats(x, mask):
    n = jnp.maximum(mask.sum(), 1)
    mean = jnp.sum(jnp.where(mask, x, 0.0)) / n
    ms = jnp.sum(jnp.where(mask, x * x, 0.0)) / n
    rms = jnp.where(ms > 0, jnp.sqrt(jnp.where(ms > 0, ms, 1.0)), jnp.where(jnp.isnan(ms), ms, 0.0))
    mx = jnp.max(jnp.where(mask, x, -jnp.inf))
    return mean, rms, jnp.where(mask.any(), mx, 0.0)


def lap_mask(sc, roll, lap: int = 2) -> jax.Array:
    """Visual steps on lap ``lap`` (1-based): ``(lap−1) N ≤ ξ < lap N``."""
    N = sc.path.n_segments
    return (roll.xi >= (lap - 1) * N) & (roll.xi < lap * N)


def _norm(v):
    n2 = jnp.sum(v * v, -1)
    ok = n2 > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, n2, 1.0)), jnp.where(jnp.isnan(n2), n2, 0.0))


def _evaluate(sc, roll) -> Metrics:
    lap = min(2, sc.feed.laps)
    mask = lap_mask(sc, roll, lap)
    track = _norm(roll.f - roll.f_star)
    cont = contour_distance(jax.lax.stop_gradient(sc.path), roll.f, roll.xi)  # the contour is data
    t_mean, t_rms, t_max = _masked_stats(track, mask)
    c_mean, c_rms, c_max = _masked_stats(cont, mask)
    derr = jnp.abs(roll.z_hat - roll.z_true) / roll.z_true
    d_mean, _, d_max = _masked_stats(derr, mask)
    last = jnp.max(jnp.where(mask, jnp.arange(mask.shape[-1]), 0))
    n_lap = mask.sum()
    chatter = jnp.sum(jnp.where(mask, roll.dtau, 0.0)) / jnp.maximum(n_lap * sc.joint_steps_per_visual, 1)
    return Metrics(
        tracking_mean=t_mean, tracking_rms=t_rms, tracking_max=t_max,
        contour_mean=c_mean, contour_rms=c_rms, contour_max=c_max,
        depth_err_mean=d_mean, depth_err_max=d_max, depth_err_final=derr[last],
        tau_peak=jnp.max(roll.tau_peak), chatter=chatter,
        n_dropped=roll.dropped.sum(), n_outliers=roll.outlier.sum(), n_out_of_view=roll.out_of_view.sum(),
        n_near_singular=roll.near_singular.sum(), n_saturated=roll.saturated.sum(),
        all_finite=jnp.all(roll.finite) & jnp.isfinite(c_rms) & jnp.isfinite(t_rms),
        lap2_steps=n_lap,
    )


evaluate_jit = jax.jit(_evaluate)


def evaluate(sc, roll) -> Metrics:
    """Lap-2 :class:`Metrics` of one rollout (jitted).

    Raises:
      TypeError / ValueError: ``roll`` is not a Rollout of ``sc`` (wrong length).
    """
    from . import checks as _checks  # late import: checks imports sim

    _checks.check_rollout_matches(sc, roll)
    return evaluate_jit(sc, roll)
