"""Bad input, faults and silent NaN: boundary checks and a checked mode (issue 6).

Three layers, all in Python, outside the jitted loop (no callbacks):

* **Boundary checks, before tracing.** :func:`check_scenario` re-checks every
  leaf and static field of a (possibly ``.replace``-d) :class:`~ibvs_jax.sim.Scenario`
  against the rules the ``make_*`` factories apply — sign, range, shape, dtype,
  finiteness, the Tv/Tj ratio, a bounded horizon, and that the desired contour
  lies in the camera's view and in the arm's reach. :func:`check_key` /
  :func:`check_keys` check PRNG keys, :func:`check_rollout_matches` that a
  rollout belongs to a scenario. They raise ``ValueError`` (``TypeError`` for
  wrong types) naming the field, the value and what is allowed.
* **Faults keep the loop running.** Dropped frames, outliers, the tip leaving
  the field of view, torque saturation and the elbow singularity are handled
  inside the scan (hold last, DLS damping, saturation with anti-windup) and
  counted in the :class:`~ibvs_jax.sim.Rollout` (``dropped``, ``outlier``,
  ``out_of_view``, ``saturated``, ``near_singular``) and in
  :class:`~ibvs_jax.metrics.Metrics` (``n_*``). Nothing here is needed for that.
* **No silent NaN: checked mode.** :func:`check_rollout` scans the returned
  arrays and raises :class:`NonFiniteError` naming the first non-finite signal
  and the time and step where it first appears, e.g.
  ``non-finite value in rollout.qd at t = 3.420 s (step 171)``;
  :func:`check_metrics` does the same for metrics (naming the seed).
  The checked versions of the public calls, ``simulate_checked``,
  ``evaluate_checked`` and ``monte_carlo_checked``, run the loop, so they live
  with the batch runner (:mod:`ibvs_jax.batch`); the package also exposes them
  here (``checks.simulate_checked``), as documented in docs/errors.md.

Layering: the simulator (``sim``, ``metrics``, ``batch``) calls these checks,
so this module imports none of them (tests/test_imports.py). It knows the
simulator's types by name (:func:`_is_a`) and restates the four static-choice
tuples that sim.py defines (tests/test_errors.py checks that they agree).

A post-check costs one pass over the outputs on the host (a few ms for a
rollout) and nothing inside the loop, so the jitted code, its speed and its
gradients are unchanged.
"""

from __future__ import annotations

import math
from typing import Any, Iterable

import jax
import numpy as np

from ._pytree import check_choice, is_tracer

#: Upper bound on the simulated horizon, visual steps (10,000 s at 50 Hz).
#: Guards against absurd feed rates (``feed_rate=1e-6`` would allocate ~1e12 steps).
MAX_VISUAL_STEPS = 500_000

#: The scenario's choices (``sim`` re-exports them: defined here because sim imports this module).
DEPTH_MODES = ("fixed", "observer", "true")
OBSERVER_INPUTS = ("command", "measured")
#: Kinds of feature filter (``Scenario.feature_filter``; :func:`ibvs_jax.sim.filtered_error`).
FEATURE_FILTERS = ("predictive", "lowpass", "calibrating")
INTEGRATORS = ("euler", "rk4")
PROFILES = ("scurve", "trapezoid")


class NonFiniteError(FloatingPointError, ValueError):
    """A NaN or ±inf in a rollout or in metrics.

    Attributes:
      signal: name of the offending field (e.g. ``"rollout.qd"``, ``"Metrics.contour_rms"``).
      step: first visual step with a non-finite value (None for metrics).
      time: the time of that step, s (None for metrics).
      seed: index along the leading seed axis (None when unbatched).
    """

    def __init__(self, message: str, *, signal: str | None = None, step: int | None = None,
                 time: float | None = None, seed: int | None = None):
        super().__init__(message)
        self.signal, self.step, self.time, self.seed = signal, step, time, seed


# --------------------------------------------------------------------------- helpers


_is_tracer = is_tracer


def _is_a(x: Any, name: str, module: str = "ibvs_jax.sim") -> bool:
    """``isinstance(x, module.name)`` without importing ``module`` (subclasses count):
    an object of that class exists only once its module is loaded."""
    return any(c.__name__ == name and c.__module__ == module for c in type(x).__mro__)


def _fmt(arr: np.ndarray) -> str:
    a = np.asarray(arr)
    return repr(a.item()) if a.ndim == 0 else np.array2string(a, precision=6, threshold=8)


def _is_key_array(x: Any) -> bool:
    return jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key)


def check_key(key: Any, name: str = "key") -> Any:
    """One PRNG key: ``jax.random.key(seed)`` (shape ()) or a raw ``PRNGKey`` (uint32 (2,)).

    Raises:
      TypeError: not a key (an int, a float array, ...).
      ValueError: a batch of keys (use :func:`~ibvs_jax.batch.monte_carlo` or ``jax.vmap``).
    """
    if _is_tracer(key):
        return key
    hint = f"{name} must be a single PRNG key, e.g. jax.random.key(0)"
    if _is_key_array(key):
        if key.shape != ():
            raise ValueError(f"{hint}; got a batch of keys of shape {key.shape} "
                             "(use monte_carlo(sc, keys=...) or jax.vmap for many seeds).")
        return key
    if isinstance(key, (bool, int, float, str, bytes, type(None))):
        raise TypeError(f"{hint}; got {type(key).__name__} {key!r}.")
    dt = getattr(key, "dtype", None)
    if dt is None or np.dtype(dt) != np.uint32:
        raise TypeError(f"{hint} (or a uint32 array of shape (2,) from jax.random.PRNGKey); got dtype {dt}.")
    shape = tuple(np.shape(key))
    if shape != (2,):
        tail = " — a batch of keys: use monte_carlo(sc, keys=...) or jax.vmap." if len(shape) == 2 else "."
        raise ValueError(f"{hint} (a raw uint32 key has shape (2,)); got shape {shape}{tail}")
    return key


def check_keys(keys: Any, name: str = "keys") -> int:
    """A batch of PRNG keys (``jax.random.split(key, n)``: shape (n,), or raw uint32 (n, 2)); returns n ≥ 1."""
    if _is_tracer(keys):
        return int(keys.shape[0])
    hint = f"{name} must be a batch of PRNG keys, e.g. jax.random.split(jax.random.key(0), n)"
    if _is_key_array(keys):
        if keys.ndim != 1:
            raise ValueError(f"{hint} (shape (n,)); got shape {keys.shape}"
                             + (" — a single key: wrap it as keys[None]." if keys.ndim == 0 else "."))
        n = keys.shape[0]
    else:
        dt = getattr(keys, "dtype", None)
        if dt is None or np.dtype(dt) != np.uint32:
            raise TypeError(f"{hint}; got {type(keys).__name__} with dtype {dt}.")
        if np.ndim(keys) != 2 or np.shape(keys)[1] != 2:
            raise ValueError(f"{hint} (raw uint32 keys have shape (n, 2)); got shape {tuple(np.shape(keys))}.")
        n = np.shape(keys)[0]
    if n < 1:
        raise ValueError(f"{hint}; got an empty batch (n = 0).")
    return int(n)


# --------------------------------------------------------------------------- scenario rules

# Value rule and unit of every continuous leaf, by path inside the Scenario.
#   pos: finite and > 0;  nonneg: finite and >= 0;  finite;  prob: in [0, 1);
#   pos_inf: > 0, +inf allowed (e_int_limit = inf means no clamp; tau_max = inf no saturation).
_RULES: dict[str, tuple[str, str]] = {
    "robot.l": ("pos", "m"), "robot.m": ("pos", "kg"), "robot.lc": ("pos", "m"), "robot.I": ("pos", "kg·m²"),
    "robot.Jm": ("pos", "kg·m²"), "robot.G": ("pos", ""), "robot.B": ("nonneg", "N·m·s/rad"),
    "robot.Tc": ("nonneg", "N·m"), "robot.tau_max": ("pos_inf", "N·m"), "robot.Kp": ("pos", "N·m·s/rad"),
    "robot.Ki": ("nonneg", "N·m/rad"), "robot.Tt": ("pos", "s"), "robot.coulomb_eps": ("pos", "rad/s"),
    "robot.vel_filter_tau": ("nonneg", "s"),
    "camera.mu": ("pos", "px"), "camera.u0": ("finite", "px"), "camera.v0": ("finite", "px"),
    "camera.R_wc": ("finite", ""), "camera.t_wc": ("finite", "m"),
    "calib.mu_scale": ("pos", ""), "calib.cam_rot": ("finite", "rad"), "calib.cam_pos": ("finite", "m"),
    "calib.l_scale": ("pos", ""),
    "smc.k": ("pos", "1/s"), "smc.Ks": ("pos", "px/s"), "smc.Kb": ("pos", "1/px"),
    **{f"schedule.{n}": ("pos", "(multiplier exp(w))") for n in ("k", "Ks", "Kb", "Kp", "Ki", "filter", "feed")},
    "feature_filter_bw": ("pos", "1/s"),
    "schedule.kappa": ("nonneg", "1/px"), "schedule.kappa_behind": ("nonneg", "1/px"),
    "schedule.eps": ("pos", "1/px"),
    "pi.Kp": ("pos", "1/s"), "pi.Ki": ("nonneg", "1/s²"), "p_gain": ("pos", "1/s"),
    "observer.k1": ("pos", "1/s"), "observer.k2": ("pos", "1/s"), "observer.k3": ("pos", "1/(px² m²)"),
    "fixed_depth": ("pos", "m"), "observer_z0": ("pos", "m"),
    "noise.sigma_px": ("nonneg", "px"), "noise.drop_prob": ("prob", ""), "noise.outlier_prob": ("prob", ""),
    "noise.outlier_px": ("nonneg", "px"),
    "feed.v": ("pos", "px/s"), "feed.a": ("pos", "px/s²"), "feed.j": ("pos", "px/s³"),
    "init_offset_px": ("finite", "px"), "e_int_limit": ("pos_inf", "px·s"),
    "dls_w0": ("pos", "m²"), "dls_lambda": ("nonneg", "m"),
}

_SHAPES: dict[str, tuple] = {
    **{f"robot.{k}": (2,) for k in ("l", "m", "lc", "I", "Jm", "G", "B", "Tc", "tau_max", "Kp", "Ki", "Tt")},
    "camera.R_wc": (3, 3), "camera.t_wc": (3,), "calib.cam_rot": (3,), "calib.cam_pos": (3,),
    "calib.l_scale": (2,), "smc.Ks": (2,), "smc.Kb": (2,), "pi.Kp": (2,), "pi.Ki": (2,), "init_offset_px": (2,),
}


def _path_shapes(n: int) -> dict[str, tuple]:
    return {"path.knots": (n, 2), "path.z": (n, 2), "path.coef": (n, 6, 2), "path.speed_coef": (n, 5),
            "path.arc_coef": (n, 6), "path.cum_length": (n + 1,)}


def _schedule_shapes(sch) -> dict[str, tuple]:
    if sch is None or not hasattr(sch, "n_basis"):
        return {}
    nb = (sch.n_weights,)
    g = (int(np.shape(sch.kappa)[0]),)
    return {**{f"schedule.{n}": nb for n in ("k", "Ks", "Kb", "Kp", "Ki", "filter", "feed")},
            "schedule.kappa": g, "schedule.kappa_behind": g}


def _leaf_name(kp) -> str:
    parts = []
    for k in kp:
        parts.append(str(getattr(k, "name", getattr(k, "key", getattr(k, "idx", k)))))
    return ".".join(parts)


def _check_int(name: str, val: Any, lo: int, hi: int | None = None, unit: str = "") -> int:
    if isinstance(val, bool) or not isinstance(val, (int, np.integer)):
        raise TypeError(f"{name} must be an integer{' ' + unit if unit else ''}; got {val!r}.")
    if val < lo or (hi is not None and val > hi):
        rng = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{name} must be an integer {rng}{' ' + unit if unit else ''}; got {val!r}.")
    return int(val)


def _check_static(sc) -> None:
    from . import interpolator as _interp
    from .controllers import CONTROLLERS

    check_choice("scenario.controller", sc.controller, CONTROLLERS)
    check_choice("scenario.depth_mode", sc.depth_mode, DEPTH_MODES)
    check_choice("scenario.observer_input", sc.observer_input, OBSERVER_INPUTS)
    check_choice("scenario.feature_filter", sc.feature_filter, FEATURE_FILTERS)
    check_choice("scenario.interp_method", sc.interp_method, _interp.METHODS)
    check_choice("scenario.integrator", sc.integrator, INTEGRATORS)
    check_choice("scenario.elbow", sc.elbow, ("up", "down"))
    check_choice("scenario.feed.profile", sc.feed.profile, PROFILES)
    for name in ("quantize_encoders", "compare_delayed", "p_feedforward", "truncated"):
        if not hasattr(sc, name):
            continue
        v = getattr(sc, name)
        if not isinstance(v, (bool, np.bool_)):
            raise TypeError(f"scenario.{name} must be a bool; got {v!r}.")
    for name in ("Tv", "Tj"):
        v = getattr(sc, name)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not (
                math.isfinite(v) and v > 0):
            raise ValueError(f"scenario.{name} must be a finite number > 0 s; got {v!r}.")
    ratio = sc.Tv / sc.Tj
    if sc.Tj > sc.Tv or abs(ratio - round(ratio)) > 1e-9 * ratio:
        raise ValueError(f"scenario.Tv must be an integer multiple of scenario.Tj; got Tv={sc.Tv!r} s, "
                         f"Tj={sc.Tj!r} s (ratio {ratio:.6g}).")
    n = _check_int("scenario.n_steps", sc.n_steps, 1, None, "visual steps")
    if n > MAX_VISUAL_STEPS:
        v = sc.feed.v if _is_tracer(sc.feed.v) else float(np.asarray(sc.feed.v))
        raise ValueError(
            f"scenario.n_steps = {n} visual steps ({n * sc.Tv:.3g} s) exceeds the limit of {MAX_VISUAL_STEPS} "
            f"({MAX_VISUAL_STEPS * sc.Tv:.0f} s): the horizon follows from the path length and the feed rate "
            f"(feed_rate = {v:.4g} px/s); raise the feed rate or use fewer laps.")
    _check_int("scenario.joint_substeps", sc.joint_substeps, 1, 100)
    _check_int("scenario.observer_substeps", sc.observer_substeps, 1, 100)
    _check_int("scenario.feed.laps", sc.feed.laps, 1, 20)
    _check_int("scenario.noise.delay_steps", sc.noise.delay_steps, 0, 50, "visual steps")
    _check_int("scenario.camera.width", sc.camera.width, 16, None, "px")
    _check_int("scenario.camera.height", sc.camera.height, 16, None, "px")
    _check_int("scenario.robot.encoder_ppr", sc.robot.encoder_ppr, 1, None, "pulses/rev")
    _check_int("scenario.path.n_segments", sc.path.n_segments, 4)
    for name in ("loss_w_tracking", "loss_w_chatter"):
        v = getattr(sc, name)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not (
                math.isfinite(v) and v >= 0):
            raise ValueError(f"scenario.{name} must be a finite number >= 0; got {v!r}.")


def _check_value(name: str, arr: np.ndarray, rule: str, unit: str) -> None:
    u = f" {unit}" if unit else ""
    if rule == "pos_inf":
        ok = ~np.isnan(arr) & (arr > 0)
        if not ok.all():
            raise ValueError(f"{name} must be > 0{u} (+inf allowed); got {_fmt(arr)}.")
        return
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite; got {_fmt(arr)}.")
    if rule == "pos" and not np.all(arr > 0):
        raise ValueError(f"{name} must be > 0{u}; got {_fmt(arr)}.")
    if rule == "nonneg" and not np.all(arr >= 0):
        raise ValueError(f"{name} must be >= 0{u}; got {_fmt(arr)}.")
    if rule == "prob" and not np.all((arr >= 0) & (arr < 1)):
        raise ValueError(f"{name} must be a probability in [0, 1); got {_fmt(arr)}.")


def _sample_path_np(path, per_segment: int) -> tuple[np.ndarray, np.ndarray]:
    """(s, points (M, 2) px) of the spline at ``per_segment`` points per segment, in numpy
    (power basis ``r_k(t) = Σ_j coef[k, j] t^j``: no JAX dispatch or compilation)."""
    coef = np.asarray(path.coef, dtype=np.float64)  # (N, 6, 2)
    t = np.arange(per_segment) / per_segment
    pts = np.einsum("sj,njd->nsd", t[:, None] ** np.arange(coef.shape[1]), coef).reshape(-1, 2)
    s = (np.arange(coef.shape[0])[:, None] + t[None, :]).ravel()
    return s, pts


def _back_project_np(cam, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mu, u0, v0 = (float(np.asarray(x)) for x in (cam.mu, cam.u0, cam.v0))
    R = np.asarray(cam.R_wc, dtype=np.float64)
    t = np.asarray(cam.t_wc, dtype=np.float64)
    ray = np.stack([(px[:, 0] - u0) / mu, (px[:, 1] - v0) / mu, np.ones(len(px))], axis=1) @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -t[2] / ray[:, 2]
    return (t + lam[:, None] * ray)[:, :2], lam


def check_workspace(sc, *, samples_per_segment: int = 4) -> None:
    """The desired contour must lie inside the image of the true camera and
    inside the true arm's reachable annulus ``|l1 − l2| < r < l1 + l2``.

    (The *tip* may leave the view during a run — a counted fault, e.g. from a
    large ``init_offset_px`` — but a desired contour outside the view or the
    reach is a configuration error.) Sampled at ``samples_per_segment`` points
    per spline segment.
    """
    s, px = _sample_path_np(sc.path, samples_per_segment)
    w, h = int(sc.camera.width), int(sc.camera.height)
    out = (px[:, 0] < 0) | (px[:, 0] > w - 1) | (px[:, 1] < 0) | (px[:, 1] > h - 1)
    if out.any():
        i = int(np.flatnonzero(out)[0])
        raise ValueError(
            f"the desired contour leaves the field of view: path point at s = {s[i]:.2f} is at "
            f"({px[i, 0]:.1f}, {px[i, 1]:.1f}) px, outside the {w}×{h} image (allowed: 0 <= u <= {w - 1}, "
            f"0 <= v <= {h - 1})."
        )
    world, lam = _back_project_np(sc.camera, px)
    behind = ~(lam > 0)
    if behind.any():
        i = int(np.flatnonzero(behind)[0])
        raise ValueError(f"the desired contour leaves the robot plane: the ray of path point at s = {s[i]:.2f} "
                         f"({px[i, 0]:.1f}, {px[i, 1]:.1f}) px does not hit z = 0 in front of the camera.")
    r = np.hypot(world[:, 0], world[:, 1])
    l1, l2 = (float(x) for x in np.asarray(sc.robot.l, dtype=np.float64))
    lo, hi = abs(l1 - l2), l1 + l2
    bad = ~((r > lo) & (r < hi))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"the desired contour leaves the arm's reach: path point at s = {s[i]:.2f} "
            f"({px[i, 0]:.1f}, {px[i, 1]:.1f}) px is at world ({world[i, 0]:.4f}, {world[i, 1]:.4f}) m, "
            f"r = {r[i]:.4f} m from the base; allowed {lo:.4f} m < r < {hi:.4f} m (links l = ({l1:g}, {l2:g}) m)."
        )


def check_scenario(sc, *, workspace: bool = True, batch_ndim: int = 0):
    """Check a scenario completely, before tracing; return it unchanged.

    Static fields: valid choices (the message lists them), bools, ``Tv`` an
    integer multiple of ``Tj``, ``1 <= n_steps <= MAX_VISUAL_STEPS``, integer
    sizes in range. Leaves (skipped when any leaf is a tracer, i.e. under
    jit/grad): numeric floating dtype, one float dtype for all, the expected
    shape, finite, and the sign/range rule of each field (see ``_RULES``:
    gains, rates, limits, masses, lengths, focal length > 0; friction,
    integral gains, noise >= 0; probabilities in [0, 1)); ``robot.lc <= robot.l``;
    ``camera.R_wc`` a rotation. With ``workspace``: :func:`check_workspace`.

    Args:
      sc: a :class:`~ibvs_jax.sim.Scenario`.
      workspace: also check the contour against the view and the reach.
      batch_ndim: leading batch axes every leaf carries (a per-seed broadcast scenario).
    Raises:
      TypeError: not a Scenario; wrong types/dtypes.
      ValueError: naming the field, the value and what is allowed.
    """
    if not _is_a(sc, "Scenario"):
        raise TypeError(f"expected an ibvs_jax Scenario (ibvs_jax.default_scenario / make_scenario); "
                        f"got {type(sc).__name__}.")
    _check_static(sc)
    leaves = jax.tree_util.tree_leaves_with_path(sc)
    if any(_is_tracer(x) for _, x in leaves):
        return sc
    shapes = {**_SHAPES, **_path_shapes(sc.path.n_segments), **_schedule_shapes(getattr(sc, "schedule", None))}
    float_dtype = None
    batch = None
    for kp, x in leaves:
        name = _leaf_name(kp)
        full = f"scenario.{name}"
        if isinstance(x, (bool, np.bool_)) or isinstance(x, (str, bytes)) or x is None:
            raise TypeError(f"{full} must be a floating-point number or array; got {type(x).__name__} {x!r}.")
        weak = isinstance(x, (int, float))  # Python scalars are weakly typed: fine
        try:
            arr = np.asarray(x)
        except Exception as exc:  # noqa: BLE001
            raise TypeError(f"{full} must be a floating-point array; got {type(x).__name__}.") from exc
        if not weak:
            if arr.dtype.kind != "f":
                raise TypeError(f"{full} must be a floating-point array (float32/float64, as the make_* "
                                f"factories build it); got dtype {arr.dtype}.")
            if float_dtype is None:
                float_dtype = (arr.dtype, full)
            elif arr.dtype != float_dtype[0]:
                raise TypeError(f"{full} has dtype {arr.dtype} but {float_dtype[1]} has {float_dtype[0]}: "
                                "all leaves of a scenario must share one float dtype (build it under one "
                                "jax_enable_x64 setting).")
        want = shapes.get(name, ())
        got = arr.shape
        if batch_ndim:
            b, got = got[:batch_ndim], got[batch_ndim:]
            if batch is None:
                batch = b
            elif b != batch:
                raise ValueError(f"{full} has batch shape {b}; other leaves have {batch}.")
        if got != want:
            raise ValueError(f"{full} must have shape {want}; got shape {got}.")
        if name.startswith("path."):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{full} must be finite; got non-finite entries.")
            continue
        rule, unit = _RULES.get(name, ("finite", ""))
        _check_value(full, arr.astype(np.float64), rule, unit)
    l = np.asarray(sc.robot.l, dtype=np.float64)
    lc = np.asarray(sc.robot.lc, dtype=np.float64)
    if np.any(lc > l * (1 + 1e-12)):
        raise ValueError(f"scenario.robot.lc must be in (0, l] m with l = {l.tolist()}; got {lc.tolist()}.")
    R = np.asarray(sc.camera.R_wc, dtype=np.float64)
    if not batch_ndim:
        err = float(np.max(np.abs(R.T @ R - np.eye(3))))
        tol = 1e-5 if np.asarray(sc.camera.R_wc).dtype == np.float32 else 1e-6
        if err > tol or abs(np.linalg.det(R) - 1.0) > tol:
            raise ValueError(f"scenario.camera.R_wc must be a rotation matrix (orthonormal, det = +1); "
                             f"got |RᵀR − I|max = {err:.2e}, det = {np.linalg.det(R):.6f}.")
        if workspace:
            check_workspace(sc)
    return sc


# --------------------------------------------------------------------------- rollouts and metrics


def check_rollout_matches(sc, roll) -> None:
    """``roll`` is a :class:`~ibvs_jax.sim.Rollout` of ``sc``: T = ``sc.n_steps`` on every signal."""
    if not _is_a(roll, "Rollout"):
        raise TypeError(f"roll must be an ibvs_jax Rollout (from ibvs_jax.simulate); got {type(roll).__name__}.")
    T = np.shape(roll.t)[-1] if np.ndim(roll.t) else None
    if T != sc.n_steps:
        raise ValueError(f"the rollout has T = {T} visual steps but the scenario simulates n_steps = "
                         f"{sc.n_steps}: evaluate a rollout with the scenario that produced it.")
    lead = np.shape(roll.t)
    for name in type(roll)._fields:
        shp = np.shape(getattr(roll, name))
        if shp[:len(lead)] != lead:
            raise ValueError(f"rollout.{name} has shape {shp}; its leading axes must be {lead} (seeds…, T).")


def check_rollout(roll, *, names: Iterable[str] | None = None) -> None:
    """Raise :class:`NonFiniteError` at the first non-finite value of a rollout.

    Scans every floating signal (or only ``names``) along the time axis, and
    the ``finite`` flag (state after the step), and reports the earliest step;
    for a batched rollout (leading seed axes) also the first seed that shows it.

    Args:
      roll: a :class:`~ibvs_jax.sim.Rollout`, signals (T, ...) or batched (B, T, ...).
      names: check only these signals (default: all).

    Raises:
      NonFiniteError: "non-finite value in rollout.qd at t = 3.420 s (step 171)".
      ValueError: an unknown name in ``names``.
    """
    fields = type(roll)._fields if hasattr(type(roll), "_fields") else tuple(vars(roll))
    if names is None:
        sel = list(fields)
    else:
        sel = list(names)
        unknown = [n for n in sel if n not in fields]
        if unknown:
            raise ValueError(f"unknown rollout signal(s) {unknown}; valid: {', '.join(fields)}.")
    t = np.asarray(roll.t, dtype=np.float64)
    lead = t.shape[:-1]
    T = t.shape[-1]
    best = None  # (step, order, name, seed)
    also: dict[int, list[str]] = {}
    for order, name in enumerate(sel):
        x = np.asarray(getattr(roll, name))
        if name == "finite" and x.dtype == np.bool_:
            bad = ~x
            label = "finite"  # the state flag: False from the step whose update went non-finite
        elif x.dtype.kind in "fc":
            bad = ~np.isfinite(x)
            label = name
        else:
            continue
        bad = bad.reshape(lead + (T, -1)).any(axis=-1) if bad.ndim > len(lead) + 1 else bad.reshape(lead + (T,))
        per_step = bad.reshape((-1, T)).any(axis=0)
        if not per_step.any():
            continue
        k = int(np.argmax(per_step))
        also.setdefault(k, []).append(label)
        if best is None or k < best[0]:
            seed = None
            if lead:
                flat = bad.reshape((-1, T))[:, k]
                seed = int(np.argmax(flat))
            best = (k, order, label, seed)
    if best is None:
        return
    k, _, label, seed = best
    tk = float(t.reshape((-1, T))[0 if seed is None else seed, k])
    where = f" (seed {seed})" if seed is not None else ""
    if label == "finite":
        msg = (f"non-finite simulator state (rollout.finite is False) after t = {tk:.3f} s (step {k}){where}; "
               "the signals become non-finite from the next step.")
    else:
        msg = f"non-finite value in rollout.{label} at t = {tk:.3f} s (step {k}){where}"
        others = [n if n != "finite" else "finite (state flag)" for n in also.get(k, []) if n != label]
        if others:
            msg += f"; also non-finite at that step: {', '.join(others)}"
        msg += "."
    raise NonFiniteError(msg, signal=f"rollout.{label}", step=k, time=tk, seed=seed)


def check_metrics(m, *, require_all_finite: bool = True) -> None:
    """Raise :class:`NonFiniteError` if any metric is NaN/inf (naming the first
    metric and, with a seed axis, the first seed), or if ``all_finite`` is False.

    Args:
      m: :class:`~ibvs_jax.metrics.Metrics`, scalars or with a leading seed axis (n,).
      require_all_finite: also fail when the loop flagged a non-finite state
        (``m.all_finite`` False) even if every metric is finite.
    """
    fields = type(m)._fields
    for name in fields:
        x = np.asarray(getattr(m, name))
        if x.dtype.kind not in "fc":
            continue
        bad = ~np.isfinite(x)
        if bad.any():
            seed = int(np.flatnonzero(bad.ravel())[0]) if x.ndim else None
            val = x.ravel()[seed] if x.ndim else x
            where = f" for seed {seed}" if seed is not None else ""
            raise NonFiniteError(
                f"non-finite metric Metrics.{name} = {float(val)!r}{where}; locate the first non-finite "
                "signal with ibvs_jax.checks.simulate_checked(sc, key).",
                signal=f"Metrics.{name}", seed=seed)
    if require_all_finite and "all_finite" in fields:
        ok = np.asarray(m.all_finite)
        if not ok.all():
            seed = int(np.flatnonzero(~ok.ravel())[0]) if ok.ndim else None
            where = f" of seed {seed}" if seed is not None else ""
            raise NonFiniteError(
                f"the rollout{where} had a non-finite state (Metrics.all_finite is False); locate it with "
                "ibvs_jax.checks.simulate_checked(sc, key).",
                signal="Metrics.all_finite", seed=seed)
