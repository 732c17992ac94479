"""Gradient-based gain tuning with optax (SPEC §4–§6).

The gains are optimised in log space (``g = exp θ``: always positive) with an
optax optimiser (Adam by default) behind global-norm gradient clipping, on a
named per-seed loss (:data:`LOSSES`; default lap-2 RMS contour + RMS tracking
error, optionally + the scenario's tracking / chattering weights), averaged — or
CVaR-ed — over the training seeds. Three disjoint seed streams:

* training: fresh seeds every step (``fresh_seeds=True``, default; an
  unbiased stochastic gradient of the expected loss) or one fixed set;
* validation: a fixed set, evaluated on the starting gains (step 0) and every
  ``val_every`` steps; the gains with the best validation loss are returned —
  the starting gains if nothing beat them (early stopping on it);
* test: a fixed set used only for ``TuneResult.before`` / ``.after``.

With an :class:`~ibvs_jax.sim.Uncertainty`, each training/validation/test
seed also draws its own calibration error (robust tuning).

Long runs lose nothing: a checkpoint (parameters, optimiser state, history,
best-so-far) is written atomically every ``checkpoint_every`` steps (and on
Ctrl-C, for the last finished step) and ``resume=True`` continues from it to
the same result as an uninterrupted run (training seeds are a pure function of
``(seed, step)``). A checkpoint is only ever replaced by ``os.replace`` of a
complete file, so a half-written one cannot appear by interruption; one that
is unreadable anyway (truncated or corrupted on disk) or that belongs to other
settings is never used: ``resume=True`` raises a ``ValueError`` naming it
(delete it to start over) instead of silently starting from scratch.

The jitted objective is cached (a few entries) on everything it depends on
except the starting values of the tuned gains (they are overwritten by
``exp θ``), so repeated runs on one scenario — resuming in-process, sweeps
over starting gains, the CMA-ES comparison — compile once.

Multi-start (``starts=P``): P starting gain sets optimised together in one
vmapped program (each batch element carries its own gains), one optimiser
state per start, successive halving on the validation loss
(:func:`_multistart_loop`, :func:`halving_steps`).

Size (~1,060 lines): one tuner whose objective, seed streams, checkpoint and
loops (single- and multi-start) share their state; the loss figure and the
CLI glue at the end are its only separable parts.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json
import math
import os
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from . import _io
from ._compile import jit as _jit
from . import batch as _batch
from . import cluster as _cluster
from . import metrics as _metrics
from . import schedules as _schedules
from . import sim as _sim
from ._pytree import is_tracer
from .metrics import Metrics
from .sim import Scenario, Uncertainty

#: Tunable gains (dotted paths into the Scenario) and their units.
GAINS = {
    "smc.k": "1/s", "smc.Ks": "px/s", "smc.Kb": "1/px",
    "pi.Kp": "1/s", "pi.Ki": "1/s²", "p_gain": "1/s",
    "observer.k1": "1/s", "observer.k2": "1/s", "observer.k3": "(see observer)",
    # Curvature schedules (ibvs_jax.schedules; need a scenario with a schedule attached): each
    # leaf holds exp(w_j) per basis function, so the tuner's log-parametrisation trains w itself.
    "schedule.k": "exp(w)", "schedule.Ks": "exp(w)", "schedule.Kb": "exp(w)", "schedule.Kp": "exp(w)",
    "schedule.Ki": "exp(w)", "schedule.filter": "exp(w)", "schedule.feed": "exp(c)",
    # The feature filter's bandwidth (a scenario built with feature_filter_bw=...).
    "feature_filter_bw": "1/s",
    # The feed rate: tuned only with max_contour_error (minimum lap time under an error bound).
    "feed.v": "px/s",
}

#: ``tune(max_contour_error=ε)`` — minimum lap time subject to mean lap-2 max contour error
#: ≤ ε — by the method of multipliers. Training loss per seed: ``lap_time / lap_time_start +
#: λ · (contour_max / ε − 1)`` (its seed mean is the Lagrangian of the *mean* constraint), λ ≥ 0
#: updated after every step by dual ascent on the training batch, ``λ ← max(0, λ + DUAL_LR ·
#: (mean contour_max / ε − 1))``, from ``MULTIPLIER_START``. Near a feasible optimum λ* = −(∂
#: lap ratio)/(∂ constraint) ≈ 2 when the error grows as √V (docs/schedules.md). Selection on
#: the validation seeds: ``lap_time / lap_time_start + CONSTRAINT_WEIGHT · relu(mean
#: contour_max / ε − 1)²`` (the fastest lap that keeps the bound, nearly). The first version
#: penalised every seed above ε (``relu(contour_max_i / ε − 1)²`` per seed): with a seed spread of
#: ±15 % it pushed the error down and never the lap time up (1.00× in the schedules study).
CONSTRAINT_WEIGHT = 100.0
MULTIPLIER_START = 1.0
DUAL_LR = 1.0


def dual_update(lam: float, contour_max, eps: float) -> float:
    """One dual-ascent step of ``tune(max_contour_error=eps)``: ``max(0, λ + DUAL_LR ·
    (mean(contour_max) / ε − 1))``; ``contour_max``: (n_seeds,) px of the step's batch."""
    return max(0.0, float(lam) + DUAL_LR * (float(np.mean(contour_max)) / float(eps) - 1.0))


#: The key of the multiplier λ in the tuner's parameter dict (not a gain: its gradient is
#: stopped, the dual update sets it; checkpointed with the gains).
MULTIPLIER = "_multiplier"


_USED_GAINS = {"smc_tanh": ("smc.k", "smc.Ks", "smc.Kb"), "smc_sign": ("smc.k", "smc.Ks"),
               "pi": ("pi.Kp", "pi.Ki"), "p": ("p_gain",)}


def default_gains(sc: Scenario) -> tuple[str, ...]:
    """Gains tuned by default: the visual controller's, plus the observer's
    when ``depth_mode == "observer"``, plus the feature filter's bandwidth when it is on,
    plus the weights of an attached curvature
    schedule (:func:`ibvs_jax.schedules.schedule_names`)."""
    names = _USED_GAINS[sc.controller]
    if sc.depth_mode == "observer":
        names += ("observer.k1", "observer.k2", "observer.k3")
    if sc.feature_filter_bw is not None:
        names += ("feature_filter_bw",)
    return names + _schedules.schedule_names(sc)


def get_path(tree, path: str):
    for part in path.split("."):
        tree = getattr(tree, part)
    return tree


def set_path(tree, path: str, value):
    head, _, rest = path.partition(".")
    if not rest:
        return dataclasses.replace(tree, **{head: value})
    return dataclasses.replace(tree, **{head: set_path(getattr(tree, head), rest, value)})


def gains_of(sc: Scenario, names: Sequence[str]) -> dict[str, np.ndarray]:
    return {n: np.asarray(get_path(sc, n)) for n in names}


def with_log_gains(sc: Scenario, theta: dict) -> Scenario:
    """Scenario with ``exp(theta[name])`` written at each dotted path."""
    for name, th in theta.items():
        sc = set_path(sc, name, jnp.exp(th).astype(get_path(sc, name).dtype))
    return sc


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """Outcome of :func:`tune`.

    Attributes:
      scenario: the input scenario with the best-by-validation gains.
      history: dict of per-step lists: ``step``, ``loss`` (training), ``grad_norm``,
        and per validation: ``val_step``, ``val_loss``; multi-start runs also ``start_val``
        (each start's validation loss, NaN once halving has dropped it: not evaluated) and
        ``alive`` (after that validation's halving).
      before, after: :class:`Metrics` on the test seeds (leading seed axis).
      gains_before, gains_after: name → value.
      best_step: step whose gains were returned (0: the starting gains); steps_done;
        stopped_early; wall_s.
      settings: the tuning options (names, steps, seeds, optimiser, ...), JSON-ready;
        ``feed_limit_scale``: the λ of :func:`ibvs_jax.schedules.enforce_limits` applied to the
        tuned feed weights (1: within the limits as tuned; None: not applied — no ``schedule.feed``
        among the tuned names, or best step 0, where the input is returned as given). In a
        multi-start run ``starts[i]["gains_best"]`` keeps the weights before the shrink.
      starts: multi-start runs only (``starts > 1``): one dict per start — ``gains_start``,
        ``gains_best`` (its best-by-validation gains), ``best_val``, ``last_val``,
        ``eliminated_at`` (the step successive halving dropped it, None if it survived).
    """

    scenario: Scenario
    history: dict
    before: Metrics
    after: Metrics
    gains_before: dict
    gains_after: dict
    best_step: int
    steps_done: int
    stopped_early: bool
    wall_s: float
    settings: dict = dataclasses.field(default_factory=dict)
    starts: list | None = None


class _Clock:
    """Seconds of this run so far, for ``history["val_wall_s"]`` (the wall time of
    each validation, compilation included; a resumed run continues from the last
    recorded time, so the clock counts compute, not the pause)."""

    def __init__(self, recorded: list, t_start: float):
        self.t0 = t_start - (float(recorded[-1]) if recorded else 0.0)

    def __call__(self) -> float:
        return time.perf_counter() - self.t0


def _check_int(name, v, lo):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{name} must be an integer >= {lo}; got {v!r}.")
    return int(v)


#: Named training losses of :func:`tune` (per seed, lap 2, px): ``"contour+tracking"`` RMS contour
#: + RMS tracking error (default), ``"contour"`` the RMS contour error alone, ``"corners"`` the max
#: contour error along the path (on a contour with corners, where the error peaks). The
#: scenario's ``loss_w_tracking`` / ``loss_w_chatter`` terms are added to each.
#:
#: Why the default counts both: the contour error alone rewards lagging along the path (the
#: tip may trail the command as long as it stays on the curve). Measured on the default
#: scenario (16 starts, 120 steps, docs/tuning.md): ``"contour"`` reaches 0.115 px contour
#: RMS but raises the tracking error 0.59 -> 0.92 px (+55 %), ``"corners"`` the same
#: (0.117 / 0.91 px); ``"contour+tracking"`` lowers both, 0.41 -> 0.17 px and 0.59 -> 0.23 px.
#: ``"max+rms"``: the max plus the RMS contour error (the schedules study's objective (a)).
LOSSES = ("contour", "contour+tracking", "corners", "max+rms")


#: Default ``(lo, hi)`` factors around the given gains within which multi-start :func:`tune`
#: draws its other starts: three decades below, 3× above (see ``start_bounds``). Measured
#: (experiments/tune_vs_cmaes.py, default scenario): with hi = 10 half of 16 starts diverge
#: (validation loss 400-900 px) and are only dropped at the first halving.
START_BOUNDS = (1e-3, 3.0)

#: The calibration uncertainty of ``tune(robust=True)`` (which also sets ``risk="cvar"``):
#: per-seed relative std of the model's focal length (``sim.Uncertainty.mu_scale``). 5 % puts
#: the robustness study's sweep (μ̂/μ = 0.9 … 1.1) at ±2 σ.
ROBUST = {"mu_scale": 0.05}


def robust_uncertainty() -> Uncertainty:
    """The :class:`~ibvs_jax.sim.Uncertainty` of ``tune(robust=True)`` (:data:`ROBUST`)."""
    return _sim.make_uncertainty(**ROBUST)


def _per_seed_loss(sc: Scenario, m: Metrics, loss: str = "contour") -> jax.Array:
    if loss == "contour+tracking":
        L = m.contour_rms + m.tracking_rms
    elif loss == "corners":
        L = m.contour_max
    elif loss == "max+rms":
        L = m.contour_max + m.contour_rms
    else:
        L = m.contour_rms
    if sc.loss_w_tracking:
        L = L + sc.loss_w_tracking * m.tracking_rms
    if sc.loss_w_chatter:
        L = L + sc.loss_w_chatter * m.chatter
    return L


def _global_norm(tree) -> float:
    return float(jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree))))


def _cvar_k(n: int, cvar_alpha: float) -> int:
    """Number of worst seeds the CVaR averages."""
    return max(1, int(round(cvar_alpha * n)))


def _aggregate_weights(per_seed: np.ndarray, risk: str, cvar_alpha: float) -> np.ndarray:
    """Weights ``w`` with ``_aggregate(l) = w · l`` near ``l`` (its gradient): 1/n for the
    mean; 1/k on the k worst seeds for the CVaR (ties broken like ``lax.top_k``)."""
    n = per_seed.shape[0]
    if risk == "mean":
        return np.full(n, 1.0 / n)
    k = _cvar_k(n, cvar_alpha)
    w = np.zeros(n)
    w[np.asarray(jax.lax.top_k(jnp.asarray(per_seed), k)[1])] = 1.0 / k
    return w


def _aggregate(per_seed: jax.Array, risk: str, cvar_alpha: float) -> jax.Array:
    if risk == "mean":
        return jnp.mean(per_seed)
    k = _cvar_k(per_seed.shape[0], cvar_alpha)
    return jnp.mean(jax.lax.top_k(per_seed, k)[0])  # CVaR_α: mean of the worst α fraction


def make_objective(sc: Scenario, names: Sequence[str], unc: Uncertainty | None, risk: str, cvar_alpha: float,
                   devices=None, window: int | None = 10, grad_mode: str = "reverse", loss: str = "contour",
                   max_contour_error: float | None = None, lap_time_ref: float | None = None):
    """``(value_and_grad, evaluate)`` of the tuning objective.

    ``value_and_grad(theta, keys, ukeys) -> (loss, grad, per-seed metrics)`` and
    ``evaluate(theta, keys, ukeys) -> (loss, per-seed metrics)``; ``theta`` is a
    dict of log-gains, the loss :func:`_aggregate` of the per-seed losses.

    The jitted programs compute per-seed losses and per-seed gradients only
    (``vmap`` of ``value_and_grad`` with ``theta`` shared): nothing couples the
    seeds, so with the seed axis sharded XLA inserts no collective. The
    aggregation over seeds (a mean or a CVaR, i.e. a weighted sum of the
    per-seed gradients) is done afterwards on the host. That keeps the
    gradient of shared gains from being all-reduced inside the reverse scan
    (SPEC §5) and avoids XLA:CPU's in-program rendezvous between host devices,
    which can starve on a busy machine (see :func:`batch.sharded_value_and_grad`).
    ``evaluate`` stays traceable: called under an outer ``jit``/``vmap`` it
    aggregates in the traced program instead.

    With a feed schedule, :func:`ibvs_jax.schedules.penalty` (acceleration and jerk
    beyond the S-curve's limits) is added to every seed's loss; with
    ``max_contour_error`` ε the per-seed loss is the Lagrangian term ``lap_time /
    lap_time_ref + λ · (contour_max / ε − 1)`` (λ = ``theta[MULTIPLIER]``, gradient
    stopped) instead of ``loss``, and ``evaluate`` returns the selection score
    ``lap_time / lap_time_ref + CONSTRAINT_WEIGHT · relu(mean contour_max / ε − 1)²``
    (see :data:`CONSTRAINT_WEIGHT`).
    """

    def one_seed(theta, key, ukey):
        # The scenario is closed over: only the gains (and the calibration
        # draw) vary, the contour and the rest stay shared.
        sc_i = sc if unc is None else _sim.perturb_scenario(sc, unc, ukey)
        for name in names:
            sc_i = set_path(sc_i, name, jnp.exp(theta[name]).astype(get_path(sc_i, name).dtype))
        m = _batch.rollout_metrics(sc_i, key, window)
        if max_contour_error is None:
            L = _per_seed_loss(sc, m, loss)
        else:
            lam = jax.lax.stop_gradient(theta[MULTIPLIER])
            short = _schedules.horizon_shortfall(sc_i)  # a lap cut at the horizon is not a faster lap
            L = (_schedules.lap_time(sc_i) / lap_time_ref + lam * (m.contour_max / max_contour_error - 1.0)
                 + CONSTRAINT_WEIGHT * short * short)
        if sc.schedule is not None and sc.schedule.on_feed:
            L = L + _schedules.penalty(sc_i)
        return L, m

    if grad_mode == "forward":
        vg_one = functools.partial(_forward_value_and_grad, one_seed)
    else:
        vg_one = jax.value_and_grad(one_seed, has_aux=True)
    # What the programs close over, for the trace cache (ibvs_jax._trace_cache): the scenario and
    # the uncertainty by value, the objective's settings; the package's source and switches are in its key.
    closure = (f"tuning.make_objective sc={_io.fingerprint(sc)} unc={None if unc is None else _io.fingerprint(unc)} "
               f"names={tuple(names)!r} window={window!r} grad_mode={grad_mode!r} loss={loss!r} "
               f"eps={max_contour_error!r} lap_ref={lap_time_ref!r}")
    per_seed_vg = _jit(jax.vmap(vg_one, in_axes=(None, 0, 0)), cache_key=closure + " vg per-seed", seeds_arg=1)
    per_seed_ev = _jit(jax.vmap(one_seed, in_axes=(None, 0, 0)), cache_key=closure + " ev per-seed", seeds_arg=1)
    # Several processes (jax.distributed): each computes its block of the seeds and the
    # per-seed results are gathered host-side, once per call (ibvs_jax.cluster); the
    # aggregation below then runs on identical inputs everywhere. One process: unchanged.
    vg_all = _cluster.across_processes(per_seed_vg, (None, 0, 0))
    ev_all = _cluster.across_processes(per_seed_ev, (None, 0, 0))

    def value_and_grad(theta, keys, ukeys):
        theta = _placed_like(theta, keys)
        (l, m), g = vg_all(theta, keys, ukeys)
        l = np.asarray(l)  # gathers the shards by copy
        w = _aggregate_weights(l, risk, cvar_alpha)
        val = jnp.asarray(np.dot(w, l.astype(np.float64)), dtype=l.dtype)
        grad = {k: jnp.asarray(np.tensordot(w, np.asarray(x, np.float64), axes=1), dtype=x.dtype) for k, x in g.items()}
        return val, grad, m

    per_element_vg = _cluster.across_processes(
        _jit(jax.vmap(vg_one, in_axes=(0, 0, 0)), cache_key=closure + " vg per-element", seeds_arg=1), (0, 0, 0))
    per_element_ev = _cluster.across_processes(
        _jit(jax.vmap(one_seed, in_axes=(0, 0, 0)), cache_key=closure + " ev per-element", seeds_arg=1), (0, 0, 0))

    def evaluate(theta, keys, ukeys):
        if max_contour_error is not None:  # λ = 0: the per-seed loss is the lap-time ratio alone
            theta = {**theta, MULTIPLIER: jnp.zeros_like(theta[MULTIPLIER])}
        if _traced(theta, keys):  # under a user's jit/vmap: the per-seed program, aggregated in the trace
            l, m = ev_all(theta, keys, ukeys)
        else:
            # Concrete calls: the gains broadcast to every seed, through the one per-element program
            # that the multi-start validation calls too (one held-out compile per tune, not two).
            n = int(keys.shape[0])
            l, m = per_element_ev(_placed_like(_broadcast(theta, n), keys, along=True), keys, ukeys)
        if not is_tracer(l):
            l = jnp.asarray(np.asarray(l))  # aggregate on one device, not across the shards
        if max_contour_error is not None:
            over = jax.nn.relu(jnp.mean(m.contour_max) / max_contour_error - 1.0)
            return jnp.mean(l) + CONSTRAINT_WEIGHT * over * over, m
        return _aggregate(l, risk, cvar_alpha), m

    value_and_grad.per_seed = per_seed_vg  # the jitted programs (tests check they hold no collective)
    evaluate.per_seed = per_seed_ev
    # Each batch element with its own gains (theta with a leading element axis): the
    # multi-start tuner's one program for all starts (compiled only if used), its gains
    # placed like the keys (a jitted program compiles once per input placement).
    value_and_grad.per_element = lambda th, k, u: per_element_vg(_placed_like(th, k, along=True), k, u)  # noqa: E731
    evaluate.per_element = lambda th, k, u: per_element_ev(_placed_like(th, k, along=True), k, u)  # noqa: E731
    return value_and_grad, evaluate


def _traced(theta, keys) -> bool:
    return is_tracer(keys) or any(is_tracer(x) for x in jax.tree_util.tree_leaves(theta))


def _broadcast(theta, n: int):
    """Each leaf of ``theta`` repeated along a new leading axis of length ``n``."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), theta)


def _placed_like(theta, keys, along: bool = False):
    """``theta`` on the devices of ``keys``: replicated, or with ``along`` (a leading axis that
    is the keys' axis: the per-element programs) sharded like ``keys``. The gains reach the
    programs from the scenario, the optimiser, a multi-start pick or a checkpoint, each placed
    its own way (uncommitted, committed, replicated on the seed mesh); a jitted program is
    compiled once per input placement, so without this the held-out evaluation compiled twice
    (found by counting compilations in the tuning study: one 3-4 s compile per tune)."""
    if _traced(theta, keys) or not isinstance(keys, jax.Array):
        return theta
    if along and jax.process_count() > 1:
        return theta  # ibvs_jax.cluster hands each process its block of the elements
    sh = keys.sharding
    if isinstance(sh, jax.sharding.NamedSharding):
        to = sh if along else jax.sharding.NamedSharding(sh.mesh, jax.sharding.PartitionSpec())
    elif sh.is_fully_replicated:  # one device
        to = sh
    else:  # another kind of multi-device sharding: leave the placement to the caller
        return theta
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, to), theta)


#: Gradient modes of :func:`tune` (``grad_mode``).
GRAD_MODES = ("auto", "reverse", "forward")
#: ``grad_mode="auto"`` uses forward mode when (scalar parameters) × (training
#: seeds) is at most this. Forward mode runs one tangent per parameter and seed
#: (vectorised: nearly free while P × B lanes are few), reverse mode one
#: checkpointed backward pass per seed (~2-3× the forward pass). Measured with the
#: loops compiled into one function (``runtime.set_small_loop_option``;
#: ``python benchmarks/bench_gradmode.py``, float32, default scenario, one device):
#: 8 gains, B = 1: forward 5.5 ms vs reverse 8.7 ms; 8 gains, B = 16: forward 53.7 ms
#: vs reverse 27.3 ms; 1 gain, B = 16: 19.7 vs 34.1 ms; close at P × B = 32 (8 gains,
#: B = 4: 16.8 vs 19.8 ms, auto's worst pick; 17.7 vs 26.6 ms before the joint step's
#: closed-form derivative) and reverse ahead at 64 (32.0 vs 23.3 ms; BENCHMARKS.md fourteenth
#: pass). On the thunk runtime, before, reverse mode cost 10.9× the forward pass at B = 16
#: and this was 512.
FORWARD_MAX_WORK = 16


def n_scalar_params(sc: Scenario, names: Sequence[str]) -> int:
    """Number of scalars behind the gain ``names`` (K_s and K_b are (2,) each)."""
    return int(sum(np.size(get_path(sc, n)) for n in names))


def resolve_grad_mode(grad_mode: str, n_params: int, n_seeds: int = 16) -> str:
    """``"auto"`` → ``"forward"`` when ``n_params × n_seeds ≤`` :data:`FORWARD_MAX_WORK`
    (e.g. 8 gains × 2 seeds, or one gain × 16 seeds), else ``"reverse"`` (the tuner's default
    8 gains × 16 seeds)."""
    if grad_mode not in GRAD_MODES:
        raise ValueError(f"grad_mode must be one of {GRAD_MODES}; got {grad_mode!r}.")
    if grad_mode == "auto":
        return "forward" if n_params * n_seeds <= FORWARD_MAX_WORK else "reverse"
    return grad_mode


def _forward_value_and_grad(one_seed, theta, key, ukey):
    """``((loss, aux), grad)`` of ``one_seed`` by forward mode: one ``jax.jvp``
    per scalar parameter, vmapped over the basis directions. No residuals are
    stored, so memory does not grow with the horizon (DiffTune's sensitivity
    propagation); equal to reverse mode to round-off (tests/test_tune.py)."""
    flat, unravel = ravel_pytree(theta)
    f = lambda x: one_seed(unravel(x), key, ukey)  # noqa: E731

    def along(v):
        (l, m), (dl, _) = jax.jvp(f, (flat,), (v,))
        return l, m, dl

    l, m, dl = jax.vmap(along, out_axes=(None, None, 0))(jnp.eye(flat.size, dtype=flat.dtype))
    return (l, m), unravel(dl)


_OBJECTIVES: collections.OrderedDict = collections.OrderedDict()
_OBJECTIVE_CACHE_SIZE = 4


def _unit_gains(sc: Scenario, names: Sequence[str]) -> Scenario:
    """``sc`` with the tuned gains set to 1: the objective overwrites them, so
    their starting values must not split the cache (or be baked into it)."""
    for n in names:
        g = get_path(sc, n)
        sc = set_path(sc, n, jnp.ones(jnp.shape(g), jnp.asarray(g).dtype))
    return sc


def cached_objective(sc: Scenario, names: Sequence[str], unc: Uncertainty | None = None, risk: str = "mean",
                     cvar_alpha: float = 0.25, devices=None, window: int | None = 10, grad_mode: str = "reverse",
                     loss: str = "contour", max_contour_error: float | None = None, lap_time_ref: float | None = None):
    """:func:`make_objective`, memoised (LRU, a few entries) on the scenario
    with its tuned gains normalised, the gain names, the uncertainty, the risk
    measure and the devices: calls that differ only in the starting gains
    share one compiled objective."""
    names = tuple(names)
    devs = tuple(d.id for d in (jax.devices() if devices is None else devices))
    key = (_io.fingerprint(_unit_gains(sc, names)), names, None if unc is None else _io.fingerprint(unc), risk,
           float(cvar_alpha), devs, bool(jax.config.jax_enable_x64), window, grad_mode, loss, max_contour_error,
           lap_time_ref)
    if key in _OBJECTIVES:
        _OBJECTIVES.move_to_end(key)
    else:
        _OBJECTIVES[key] = make_objective(_unit_gains(sc, names), names, unc, risk, cvar_alpha, devices, window,
                                          grad_mode, loss, max_contour_error, lap_time_ref)
        while len(_OBJECTIVES) > _OBJECTIVE_CACHE_SIZE:
            _OBJECTIVES.popitem(last=False)
    return _OBJECTIVES[key]


def _roots(seed: int):
    return jax.random.split(jax.random.key(seed), 4)  # train, validation, test, calibration draws


def training_seeds(seed: int, step: int, n_seeds: int, fresh_seeds: bool = True, devices=None):
    """``(keys, calibration keys)`` of the training seeds :func:`tune` uses at ``step``
    (with ``fresh_seeds=False`` every step uses the step-0 set); disjoint from
    :func:`heldout_seeds`."""
    k_train, _, _, k_unc = _roots(seed)
    s = step if fresh_seeds else 0
    kk = jax.random.fold_in(k_train, s)
    ku = jax.random.fold_in(k_unc, 1000 + s)
    return _shard(jax.random.split(kk, n_seeds), devices), jax.random.split(ku, n_seeds)


def heldout_seeds(seed: int, val_seeds: int, test_seeds: int | None = None, devices=None) -> dict:
    """The held-out seed sets of :func:`tune` for root ``seed``: ``{"val": (keys,
    calibration keys), "test": (...)}`` (validation picks the gains, test reports them)."""
    test_seeds = val_seeds if test_seeds is None else test_seeds
    _, k_val, k_test, k_unc = _roots(seed)
    return {
        "val": (_shard(jax.random.split(k_val, val_seeds), devices),
                jax.random.split(jax.random.fold_in(k_unc, 1), val_seeds)),
        "test": (_shard(jax.random.split(k_test, test_seeds), devices),
                 jax.random.split(jax.random.fold_in(k_unc, 2), test_seeds)),
    }


def _shard(x, devices):
    mesh = _batch.seed_mesh(devices)
    n_dev = mesh.devices.size
    if n_dev == 1 or x.shape[0] % n_dev:
        return x
    return jax.device_put(x, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("seed")))


def _save_checkpoint(path, step, theta, opt_state, best_theta, best_val, best_step, history, bad_evals, meta):
    if not _cluster.is_main():  # several processes: the same state everywhere, process 0 writes it
        return
    leaves = jax.tree_util.tree_leaves(opt_state)
    arrays = {f"opt_{i}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays.update({f"theta/{k}": np.asarray(v) for k, v in theta.items()})
    arrays.update({f"best/{k}": np.asarray(v) for k, v in best_theta.items()})
    state = dict(step=step, best_val=best_val, best_step=best_step, history=history, bad_evals=bad_evals, meta=meta)
    arrays["state_json"] = np.frombuffer(json.dumps(_io.to_jsonable(state)).encode(), dtype=np.uint8)
    _io.savez(path, **arrays)


class CheckpointError(ValueError):
    """A tuning checkpoint that cannot be used (unreadable, or from other settings)."""


def _load_checkpoint(path, opt_state_template, theta_template, meta):
    """Read a checkpoint written by :func:`_save_checkpoint`; raise
    :class:`CheckpointError` (never return partial data) if it is unreadable,
    incomplete or was written with other settings."""
    p = os.fspath(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            state = json.loads(bytes(z["state_json"]).decode())
            if state.get("meta") != _io.to_jsonable(meta):
                raise CheckpointError(f"checkpoint {p!r} belongs to a different tuning run (settings differ); "
                                      f"delete it or choose another path.")
            treedef = jax.tree_util.tree_structure(opt_state_template)
            leaves = []
            for i, tmpl in enumerate(jax.tree_util.tree_leaves(opt_state_template)):
                x = np.asarray(z[f"opt_{i}"])
                if x.shape != np.shape(tmpl):
                    raise CheckpointError(f"checkpoint {p!r}: optimiser state leaf {i} has shape {x.shape}, "
                                          f"expected {np.shape(tmpl)} (another optimiser?); delete it to start over.")
                leaves.append(jnp.asarray(x, dtype=jnp.asarray(tmpl).dtype))
            opt_state = jax.tree_util.tree_unflatten(treedef, leaves)
            theta = {k: jnp.asarray(z[f"theta/{k}"], dtype=v.dtype) for k, v in theta_template.items()}
            best = {k: jnp.asarray(z[f"best/{k}"], dtype=v.dtype) for k, v in theta_template.items()}
            for k in ("step", "best_val", "best_step", "history", "bad_evals"):
                state[k]  # noqa: B018  (KeyError below if missing)
    except CheckpointError:
        raise
    except Exception as exc:  # noqa: BLE001  (zipfile.BadZipFile, EOFError, KeyError, ValueError, JSON errors...)
        raise CheckpointError(f"checkpoint {p!r} is unreadable (truncated or corrupt: {type(exc).__name__}: "
                              f"{' '.join(str(exc).split())}); delete it to start over.") from None
    return state, theta, opt_state, best


def tune(
    sc: Scenario,
    steps: int = 100,
    n_seeds: int = 16,
    *,
    gains: Sequence[str] | None = None,
    optimizer: optax.GradientTransformation | None = None,
    lr: float = 0.05,
    clip_norm: float = 1.0,
    val_seeds: int = 32,
    test_seeds: int | None = None,
    val_every: int = 5,
    patience: int | None = None,
    fresh_seeds: bool = True,
    uncertainty: Uncertainty | None = None,
    risk: str | None = None,
    cvar_alpha: float = 0.25,
    seed: int = 0,
    checkpoint_path: str | os.PathLike | None = None,
    checkpoint_every: int = 10,
    resume: bool = False,
    progress: bool = True,
    devices=None,
    stop_after: int | None = None,
    grad_mode: str = "auto",
    starts: int = 1,
    start_bounds: tuple = START_BOUNDS,
    loss: str = "contour+tracking",
    robust: bool = False,
    max_contour_error: float | None = None,
) -> TuneResult:
    """Tune gains by gradient descent on the closed-loop loss.

    Args:
      sc: starting scenario (its gains are the starting point).
      steps: optimiser steps (≥ 1).
      n_seeds: training seeds per step (≥ 1).
      gains: dotted names from :data:`GAINS` (default :func:`default_gains`).
      optimizer: any ``optax.GradientTransformation`` (default Adam(lr)); it is
        chained after ``clip_by_global_norm(clip_norm)``.
      lr: learning rate of the default Adam, in log-gain units per step.
      val_seeds / test_seeds: sizes of the held-out validation / test sets
        (test defaults to val_seeds).
      val_every: validate every this many steps (and at the last step).
      patience: stop after this many validations without improvement (None: never).
      fresh_seeds: new training seeds every step (True) or one fixed set.
      uncertainty: per-seed calibration randomisation (robust tuning).
      risk: "mean" or "cvar" (mean of the worst ``cvar_alpha`` fraction of seeds);
        default "mean", or "cvar" with ``robust=True``.
      seed: root seed of the training, validation and test streams
        (:func:`training_seeds`, :func:`heldout_seeds`).
      checkpoint_path: ``.npz`` written atomically every ``checkpoint_every`` steps,
        at the end, and on Ctrl-C (the last finished step).
      resume: continue from ``checkpoint_path`` if it exists (else start fresh).
      progress: a tqdm bar per step (the training loss, the latest and the best
        validation loss; with ``starts > 1`` the best live start's and the number alive).
      devices: devices to shard the seed axis over (default ``jax.devices()``).
      stop_after: stop (as if interrupted) after this many steps — for tests.
      grad_mode: "reverse" (``jax.value_and_grad``, checkpointed), "forward" (one
        ``jax.jvp`` per scalar parameter: no residuals, memory constant in the
        horizon) or "auto" (forward when scalars × ``n_seeds`` ≤ :data:`FORWARD_MAX_WORK`).
        Same gradient to round-off.
      starts: optimise this many starting gain sets together (multi-start; 1: the
        given start only, exactly the single-start tuner). Start 0 is the given
        gains; the others are drawn log-uniformly, per scalar gain, in
        ``[g·lo, g·hi]`` (``start_bounds``) by a scrambled Sobol sequence seeded with
        ``seed``. All starts run in one vmapped program of ``starts × n_seeds``
        rollouts, each with its own optimiser state (clipping and Adam per start);
        successive halving on the validation loss keeps the better half of the live
        starts at ⌈log₂ starts⌉ validations spread evenly over the run
        (:func:`halving_steps`), and the freed rollouts go to the survivors (each
        live start gets ``starts × n_seeds / live`` training seeds). The result is the
        best start's best-by-validation gains; ``TuneResult.starts`` lists every start.
      start_bounds: ``(lo, hi)`` factors around the given gains, ``0 < lo ≤ 1 ≤ hi``;
        the default (:data:`START_BOUNDS`) reaches 3 decades below the given gains and
        3× above: the good basins of this loop lie far below (the SMC switching term
        off: K_s → 1e-3 of the hand value), and gains far above the hand ones go unstable.
      loss: the per-seed training loss, one of :data:`LOSSES` (``"contour+tracking"``,
        the default: RMS contour + RMS tracking error; ``"contour"``: the RMS contour
        error alone, which rewards lag; ``"corners"``: the max contour error along the path).
      robust: train (and validate, and test) under the calibration uncertainty of
        :data:`ROBUST` (the model's focal length off by a per-seed N(0, 5 %) factor,
        the spread of the robustness study's ±10 % sweep) with CVaR risk, so the
        gains do not overfit the nominal camera model: the same as
        ``uncertainty=robust_uncertainty(), risk="cvar"``. Measured (fixed-depth SMC,
        64 seeds, docs/tuning.md): the mean over that uncertainty is not enough (the
        tuned gains still lose to the hand gains at μ̂/μ = 1.1); CVaR_0.25 is.
      max_contour_error: ε, px: minimise the lap time subject to the mean (over seeds) lap-2
        max contour error ≤ ε instead of ``loss``, by the method of multipliers (per seed
        ``lap_time / lap_time_start + λ · (contour_max / ε − 1)``, λ by dual ascent after every
        step, recorded in ``history["multiplier"]``; selection on the validation seeds by
        ``lap_time / lap_time_start + CONSTRAINT_WEIGHT · relu(mean contour_max / ε − 1)²``;
        :data:`CONSTRAINT_WEIGHT`). One start only. ``feed.v`` is tuned too (added to the default ``gains``); the
        scenario's horizon must leave room for a slower lap (the run only gets faster when
        the bound allows). With a curvature schedule attached
        (:func:`ibvs_jax.schedules.apply`), its weights are tuned by default, and with a feed
        schedule the S-curve limit penalty (:func:`ibvs_jax.schedules.penalty`) is added to
        every loss, and the tuned schedule is shrunk onto the limits
        (:func:`ibvs_jax.schedules.enforce_limits`; λ in ``settings["feed_limit_scale"]``). Multi-start draws only the gains; schedule weights and ``feed.v`` start
        where they are.
    Returns:
      :class:`TuneResult`.
    Raises:
      ValueError: bad settings (``controller="smc_sign"``, whose gradient is wrong;
        0 steps or seeds, unknown or unused gain names,
        a learning rate ≤ 0, ...), before anything is compiled;
        :class:`CheckpointError` (a ``ValueError``) on ``resume=True`` with an
        unreadable checkpoint or one written with other settings.
      TypeError: wrong types (``optimizer`` not an optax transformation, ...).
    """
    _sim.validate_scenario(sc)
    if sc.controller == "smc_sign":
        # d sign(S)/dS = 0 almost everywhere: jax.grad would keep only the terms
        # that bypass the switching law, a wrong descent direction.
        raise ValueError("controller='smc_sign' cannot be tuned by gradient (sign(S) has zero derivative, so the "
                         "gradient misses the switching term); tune controller='smc_tanh' (eq. 27; a large K_b "
                         "approaches sign) instead.")
    steps = _check_int("steps", steps, 1)
    n_seeds = _check_int("n_seeds", n_seeds, 1)
    val_seeds = _check_int("val_seeds", val_seeds, 1)
    test_seeds = val_seeds if test_seeds is None else _check_int("test_seeds", test_seeds, 1)
    val_every = _check_int("val_every", val_every, 1)
    checkpoint_every = _check_int("checkpoint_every", checkpoint_every, 1)
    if patience is not None:
        patience = _check_int("patience", patience, 1)
    if not isinstance(robust, (bool, np.bool_)):
        raise TypeError(f"robust must be True or False; got {robust!r}.")
    if risk is None:
        risk = "cvar" if robust else "mean"
    if risk not in ("mean", "cvar"):
        raise ValueError(f"risk must be 'mean' or 'cvar'; got {risk!r}.")
    if not 0.0 < float(cvar_alpha) <= 1.0:
        raise ValueError(f"cvar_alpha must be in (0, 1]; got {cvar_alpha!r}.")
    for name, v in (("lr (learning rate)", lr), ("clip_norm", clip_norm)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not (
                np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0; got {v!r}.")
    if stop_after is not None:
        stop_after = _check_int("stop_after", stop_after, 0)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an integer; got {seed!r}.")
    if isinstance(gains, str):
        gains = (gains,)
    if gains is not None and (not isinstance(gains, Sequence) or not all(isinstance(n, str) for n in gains)):
        raise TypeError(f"gains must be a sequence of gain names (str); got {gains!r}.")
    if max_contour_error is not None:
        if isinstance(max_contour_error, bool) or not isinstance(max_contour_error, (int, float, np.integer,
                                                                                     np.floating)) or not (
                np.isfinite(max_contour_error) and max_contour_error > 0):
            raise ValueError(f"max_contour_error must be a finite number > 0 px; got {max_contour_error!r}.")
        max_contour_error = float(max_contour_error)
    names = tuple(default_gains(sc) + (("feed.v",) if max_contour_error is not None else ())
                  if gains is None else gains)
    if not names:
        raise ValueError("gains must name at least one gain.")
    unknown = [n for n in names if n not in GAINS]
    if unknown:
        raise ValueError(f"unknown gain name(s) {unknown}; valid: {', '.join(GAINS)}.")
    if len(set(names)) != len(names):
        raise ValueError(f"gains must not repeat names; got {list(names)}.")
    if "feed.v" in names and max_contour_error is None:
        raise ValueError("gain 'feed.v' is tuned only with max_contour_error=... (minimum lap time under an error "
                         "bound); any contour loss alone would just slow the feed down.")
    unused = [n for n in names if n not in _USED_GAINS[sc.controller] and not (
        n.startswith("observer.") and sc.depth_mode == "observer") and n not in _schedules.schedule_names(sc)
        and n != "feed.v" and not (n == "feature_filter_bw" and sc.feature_filter_bw is not None)]
    if unused:
        raise ValueError(f"gain(s) {unused} have no effect with controller={sc.controller!r}, "
                         f"depth_mode={sc.depth_mode!r} (their gradient is zero); tunable here: "
                         f"{', '.join(default_gains(sc))}.")
    for n in names:
        if np.any(np.asarray(get_path(sc, n)) <= 0):
            raise ValueError(f"gain {n} must be > 0 to be tuned in log space; got {np.asarray(get_path(sc, n))}.")
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {', '.join(LOSSES)}; got {loss!r}.")
    if robust:
        if uncertainty is not None:
            raise ValueError("give robust=True or uncertainty=..., not both (robust=True means "
                             "uncertainty=tuning.robust_uncertainty()).")
        uncertainty = robust_uncertainty()
    starts = _check_int("starts", starts, 1)
    if starts > 1 and max_contour_error is not None:
        raise ValueError(f"max_contour_error runs one start (its multiplier is updated per run); got starts={starts}.")
    try:
        lo, hi = (float(b) for b in start_bounds)
    except (TypeError, ValueError):
        raise ValueError(f"start_bounds must be two numbers (lo, hi); got {start_bounds!r}.") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= 1.0 <= hi and lo < hi):
        raise ValueError(f"start_bounds must be factors (lo, hi) with 0 < lo <= 1 <= hi and lo < hi, so that the "
                         f"given start lies inside; got {start_bounds!r}.")
    if resume and checkpoint_path is None:
        raise ValueError("resume=True needs checkpoint_path.")
    if optimizer is not None and not isinstance(optimizer, optax.GradientTransformation):
        raise TypeError(f"optimizer must be an optax.GradientTransformation; got {type(optimizer).__name__}.")

    t_start = time.perf_counter()
    progress = progress and _cluster.is_main()
    opt = optax.chain(optax.clip_by_global_norm(clip_norm), optimizer or optax.adam(lr))
    theta0 = {n: jnp.log(get_path(sc, n)) for n in names}
    if max_contour_error is not None:
        theta0[MULTIPLIER] = jnp.asarray(MULTIPLIER_START, theta0[names[0]].dtype)
    mode = resolve_grad_mode(grad_mode, n_scalar_params(sc, names), n_seeds * starts)
    lap_ref = None if max_contour_error is None else float(_schedules.lap_time(sc))
    vg, ev = cached_objective(sc, names, uncertainty, risk, cvar_alpha, devices, grad_mode=mode, loss=loss,
                              max_contour_error=max_contour_error, lap_time_ref=lap_ref)

    held = heldout_seeds(seed, val_seeds, test_seeds, devices)
    val_keys, u_val = held["val"]
    test_keys, u_test = held["test"]

    # Everything the result depends on; a checkpoint written under other
    # settings is refused on resume. (checkpoint_every and progress do not matter.)
    meta = dict(names=list(names), steps=steps, n_seeds=n_seeds, seed=seed, fresh_seeds=fresh_seeds, risk=risk,
                cvar_alpha=float(cvar_alpha) if risk == "cvar" else None,
                optimizer="adam" if optimizer is None else "custom", lr=float(lr) if optimizer is None else None,
                clip_norm=float(clip_norm), val_seeds=val_seeds, test_seeds=test_seeds, val_every=val_every,
                patience=patience, uncertainty=None if uncertainty is None else _io.fingerprint(uncertainty),
                x64=bool(jax.config.jax_enable_x64), scenario=_io.fingerprint(sc), grad_mode=mode)
    if loss != "contour":  # (contour adds nothing: checkpoints of earlier versions stay valid)
        meta.update(loss=loss)
    if max_contour_error is not None:
        meta.update(max_contour_error=max_contour_error, lap_time_ref=lap_ref)
    if starts > 1:
        meta.update(starts=starts, start_bounds=[lo, hi])
        ms = _multistart_loop(
            _draw_starts(theta0, starts, (lo, hi), seed, fixed=_schedules.schedule_names(sc) + ("feed.v",)), opt, vg, ev, seed, steps, n_seeds, fresh_seeds, devices,
            risk, cvar_alpha, (val_keys, u_val), val_every, patience, checkpoint_path, checkpoint_every, resume,
            stop_after, progress, meta, t_start)
        return _result(sc, names, theta0, ms["best_theta"], ms["best_step"], ms["history"], ms["steps_done"],
                       ms["stopped_early"], t_start, meta, checkpoint_every, devices, uncertainty, ev,
                       (test_keys, u_test), risk, cvar_alpha, starts=ms["starts"])
    theta = theta0
    opt_state = opt.init(theta)
    history = {"step": [], "loss": [], "grad_norm": [], "val_step": [], "val_loss": [], "val_wall_s": []}
    best_theta, best_val, best_step, bad_evals, start = theta0, float("inf"), 0, 0, 0
    resumed = False
    if resume and os.path.exists(checkpoint_path):
        state, theta, opt_state, best_theta = _load_checkpoint(checkpoint_path, opt_state, theta0, meta)
        start, best_val, best_step = int(state["step"]), state["best_val"], int(state["best_step"])
        best_val = float("inf") if best_val is None else float(best_val)
        history, bad_evals = state["history"], int(state["bad_evals"])
        history = {k: [float("nan") if v is None else v for v in vs] for k, vs in history.items()}
        history.setdefault("val_wall_s", [])
        resumed = True
    clock = _Clock(history["val_wall_s"], t_start)
    if not resumed:
        # Step 0 is validated too, so the starting gains are returned when no step beats them.
        v0 = float(ev(theta0, val_keys, u_val)[0])
        history["val_step"].append(0)
        history["val_loss"].append(v0)
        history["val_wall_s"].append(clock())
        if np.isfinite(v0):
            best_val = v0

    def snapshot(done):
        # History lists only grow: their lengths are enough to restore them (no copies per step).
        return (done, theta, opt_state, best_theta, best_val, best_step, bad_evals,
                {k: len(v) for k, v in history.items()})

    def save(snap):
        done_, th, os_, bt, bv, bs, be, lens = snap
        hist = {k: history[k][:n] for k, n in lens.items()}
        _save_checkpoint(checkpoint_path, done_, th, os_, bt, bv, bs, hist, be, meta)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, initial=start, desc="tune", unit="step")
    stopped_early = False
    step = start
    last_good = snapshot(start)
    saved_at = start if resumed else -1
    try:
        for step in range(start, steps):
            if stop_after is not None and step >= stop_after:
                break
            keys, ukeys = training_seeds(seed, step, n_seeds, fresh_seeds, devices)
            val, g, m_train = vg(theta, keys, ukeys)
            val = float(val)
            gnorm = _global_norm(g)
            # Only finite steps touch the parameters *and* the optimiser state:
            # one bad batch must not poison Adam's moments for the rest of the run.
            if np.isfinite(val) and np.isfinite(gnorm):
                updates, opt_state = opt.update(g, opt_state, theta)
                theta = optax.apply_updates(theta, updates)
                if max_contour_error is not None:  # dual ascent on the mean constraint
                    lam = dual_update(float(theta[MULTIPLIER]), np.asarray(m_train.contour_max), max_contour_error)
                    theta = {**theta, MULTIPLIER: jnp.asarray(lam, theta[MULTIPLIER].dtype)}
            if max_contour_error is not None:
                history.setdefault("multiplier", []).append(float(theta[MULTIPLIER]))
            history["step"].append(step)
            history["loss"].append(val)
            history["grad_norm"].append(gnorm)
            done = step + 1
            if done % val_every == 0 or done == steps:
                v = float(ev(theta, val_keys, u_val)[0])
                history["val_step"].append(done)
                history["val_loss"].append(v)
                history["val_wall_s"].append(clock())
                if np.isfinite(v) and v < best_val:
                    best_val, best_theta, best_step, bad_evals = v, theta, done, 0
                else:
                    bad_evals += 1
            last_good = snapshot(done)
            if bar is not None:
                bar.set_postfix(loss=f"{val:.4g}", val=f"{history['val_loss'][-1]:.4g}", best=f"{best_val:.4g}")
                bar.update(1)
            if checkpoint_path is not None and (done % checkpoint_every == 0 or done == steps):
                save(last_good)
                saved_at = done
            if patience is not None and bad_evals >= patience:
                stopped_early = True
                step = done
                break
            step = done
    except KeyboardInterrupt:
        # Keep the last finished step (a step interrupted half-way is redone on resume).
        if checkpoint_path is not None and last_good[0] != saved_at:
            save(last_good)
        raise
    finally:
        if bar is not None:
            bar.close()
    steps_done = step
    if not np.isfinite(best_val):  # the start and every validation were non-finite
        v1 = float(ev(theta, val_keys, u_val)[0])
        best_theta, best_step = (theta, steps_done) if np.isfinite(v1) else (theta0, 0)
    return _result(sc, names, theta0, best_theta, best_step, history, steps_done, stopped_early, t_start, meta,
                   checkpoint_every, devices, uncertainty, ev, (test_keys, u_test), risk, cvar_alpha)


def _result(sc, names, theta0, best_theta, best_step, history, steps_done, stopped_early, t_start, meta,
            checkpoint_every, devices, uncertainty, ev, test, risk, cvar_alpha, starts=None) -> TuneResult:
    """The :class:`TuneResult` of a finished run: held-out test metrics before and after."""
    test_keys, u_test = test
    # best_step 0: hand back the input gains exactly (not exp(log g), an ulp off).
    tuned = sc if best_step == 0 else with_log_gains(sc, {n: best_theta[n] for n in names})
    limit_scale = None
    if "schedule.feed" in names and best_step != 0:
        # The limit penalty is soft: the result is shrunk onto the S-curve's limits (hard).
        tuned, limit_scale = _schedules.enforce_limits(tuned)
        if limit_scale < 1.0:
            best_theta = dict(best_theta, **{"schedule.feed": jnp.log(tuned.schedule.feed)})

    def heldout(theta):
        """Test-seed metrics with exact contour errors: seeds whose windowed
        closest-point search may have missed (tip far from the command) are
        re-evaluated with the global search, as monte_carlo does."""
        m = jax.tree_util.tree_map(np.asarray, ev(theta, test_keys, u_test)[1])
        far = np.flatnonzero(m.n_contour_far > 0)
        if far.size:
            _, ev_global = cached_objective(sc, names, uncertainty, risk, cvar_alpha, devices, window=None)
            idx = jnp.asarray(far)
            m = _metrics._with_global_contour(m, ev_global(theta, test_keys[idx], u_test[idx])[1], far)
        return m

    before, after = heldout(theta0), heldout(best_theta)
    settings = dict(meta, checkpoint_every=checkpoint_every, devices=len(_batch.seed_mesh(devices).devices.flat),
                    uncertainty=None if uncertainty is None else _io.to_jsonable(dataclasses.asdict(uncertainty)),
                    feed_limit_scale=limit_scale)
    return TuneResult(
        scenario=tuned, history=history, before=before, after=after,
        gains_before=gains_of(sc, names), gains_after=gains_of(tuned, names), best_step=best_step,
        steps_done=steps_done, stopped_early=stopped_early, wall_s=time.perf_counter() - t_start,
        settings=settings, starts=starts,
    )


# --------------------------------------------------------------------------- multi-start


def _draw_starts(theta0: dict, n: int, bounds: tuple, seed: int, fixed: Sequence[str] = ()) -> dict:
    """``theta0`` (log-gains) and ``n − 1`` starts drawn log-uniformly in
    ``[log lo, log hi]`` around it, per scalar, by a scrambled Sobol sequence
    (``scipy.stats.qmc``, seeded with ``seed``): a dict of (n, …) arrays. Names in
    ``fixed`` (schedule weights, the feed rate) keep their value in every start."""
    import warnings

    from scipy.stats import qmc

    keep = {k: v for k, v in theta0.items() if k in fixed}
    if keep:
        drawn = _draw_starts({k: v for k, v in theta0.items() if k not in fixed}, n, bounds, seed) if len(keep) < len(
            theta0) else {}
        tiled = {k: jnp.broadcast_to(v, (n,) + jnp.shape(v)) for k, v in keep.items()}
        return {k: (drawn[k] if k in drawn else tiled[k]) for k in theta0}
    flat, unravel = ravel_pytree(theta0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "balance properties" warning when n − 1 is not a power of 2
        u = qmc.Sobol(int(flat.size), scramble=True, seed=seed).random(n - 1)
    lo, hi = np.log(bounds[0]), np.log(bounds[1])
    base = np.asarray(flat, np.float64)
    rows = np.vstack([base[None], base[None] + lo + (hi - lo) * u])
    return jax.vmap(unravel)(jnp.asarray(rows, flat.dtype))


def halving_steps(steps: int, val_every: int, n_starts: int) -> list:
    """Steps at which multi-start :func:`tune` keeps the better half of the live
    starts: ⌈log₂ n_starts⌉ rounds at the validation steps nearest (at or after)
    ``steps · r / (rounds + 1)``, r = 1 … rounds (fewer if there are fewer
    validations), so the survivors get the last part of the run to themselves."""
    rounds = math.ceil(math.log2(n_starts)) if n_starts > 1 else 0
    vals = sorted(set(range(val_every, steps + 1, val_every)) | {steps})
    out = []
    for r in range(1, rounds + 1):
        later = [v for v in vals if v >= steps * r / (rounds + 1) and v not in out and v < steps]
        if later:
            out.append(later[0])
    return sorted(out)


def _multistart_loop(theta, opt, vg, ev, seed, steps, n_seeds, fresh_seeds, devices, risk, cvar_alpha, val,
                     val_every, patience, checkpoint_path, checkpoint_every, resume, stop_after, progress, meta,
                     t_start):
    """The training loop of :func:`tune` for P > 1 starts (``theta``: dict of (P, …) log-gains)."""
    P = int(jax.tree_util.tree_leaves(theta)[0].shape[0])
    N = P * n_seeds
    val_keys, u_val = val
    V = int(val_keys.shape[0])
    update = jax.jit(jax.vmap(opt.update))
    pick = lambda tree, idx: jax.tree_util.tree_map(lambda x: x[idx], tree)  # noqa: E731

    def per_start(l, owner, used, live):
        w = {}
        for j in live:
            idx = np.flatnonzero(used & (owner == j))
            w[j] = (idx, _aggregate_weights(l[idx], risk, cvar_alpha))
        return w

    def validate(th):
        # One start at a time, on the validation seeds: the same per-element program (and shapes)
        # as the held-out evaluation of the result, so one compile serves both. Only the live
        # starts: a start that halving dropped is never read again (NaN in "start_val").
        out = np.full(P, np.nan)
        for j in np.flatnonzero(st["alive"]):
            l = np.asarray(ev.per_element(pick(th, np.full(V, j)), val_keys, u_val)[0], np.float64)
            out[j] = _aggregate_weights(l, risk, cvar_alpha) @ l
        return out

    theta0 = theta
    opt_state = jax.vmap(opt.init)(theta)
    halve = set(halving_steps(steps, val_every, P))
    st = dict(alive=[True] * P, start_best=[float("inf")] * P, start_last=[float("nan")] * P,
              eliminated=[None] * P, best_start=0, start_best_theta={k: np.asarray(v).tolist() for k, v in theta.items()})
    history = {"step": [], "loss": [], "grad_norm": [], "val_step": [], "val_loss": [], "val_wall_s": [],
               "start_val": [], "alive": []}
    best_theta, best_val, best_step, bad_evals, start = pick(theta, 0), float("inf"), 0, 0, 0
    resumed = False
    if resume and os.path.exists(checkpoint_path):
        state, theta, opt_state, best_theta = _load_checkpoint(checkpoint_path, opt_state, theta, meta)
        state_best = pick(theta0, 0)
        best_theta = {k: jnp.asarray(v, state_best[k].dtype).reshape(np.shape(state_best[k]))
                      for k, v in best_theta.items()}
        start, best_step, bad_evals = int(state["step"]), int(state["best_step"]), int(state["bad_evals"])
        best_val = float("inf") if state["best_val"] is None else float(state["best_val"])
        nan = lambda v: float("nan") if v is None else v  # noqa: E731  (JSON wrote NaN as null)
        history = {k: vs if k == "alive" else [[nan(x) for x in v] for v in vs] if k == "start_val" else
                   [nan(v) for v in vs] for k, vs in state["history"].items() if k != "multistart"}
        st = state["history"]["multistart"]
        st["start_best"] = [float("inf") if v is None else v for v in st["start_best"]]
        st["start_last"] = [float("nan") if v is None else v for v in st["start_last"]]
        history.setdefault("val_wall_s", [])
        resumed = True
    clock = _Clock(history["val_wall_s"], t_start)

    def record_validation(done, v):
        nonlocal best_theta, best_val, best_step, bad_evals
        alive = np.asarray(st["alive"])
        history["val_step"].append(done)
        history["val_wall_s"].append(clock())
        history["start_val"].append([float(x) for x in v])
        vl = np.where(alive & np.isfinite(v), v, np.inf)
        j = int(np.argmin(vl))
        history["val_loss"].append(float(v[j]) if np.isfinite(vl[j]) else float("nan"))
        for i in np.flatnonzero(alive):
            st["start_last"][i] = float(v[i])
            if np.isfinite(v[i]) and v[i] < st["start_best"][i]:
                st["start_best"][i] = float(v[i])
                for k in theta:
                    st["start_best_theta"][k][i] = np.asarray(theta[k][i]).tolist()
        if np.isfinite(vl[j]) and vl[j] < best_val:
            best_val, best_theta, best_step, bad_evals, st["best_start"] = float(vl[j]), pick(theta, j), done, 0, j
        else:
            bad_evals += 1
        live = np.flatnonzero(alive)
        if done in halve and live.size > 1:
            order = live[np.argsort(vl[live], kind="stable")]
            for i in order[math.ceil(live.size / 2):]:
                st["alive"][int(i)], st["eliminated"][int(i)] = False, done
        history["alive"].append(list(st["alive"]))

    if not resumed:
        record_validation(0, validate(theta))

    def snapshot(done):
        # Everything a resume needs after `done` finished steps (history lists only grow).
        return (done, theta, opt_state, best_theta, best_val, best_step, bad_evals,
                {k: len(v) for k, v in history.items()}, json.loads(json.dumps(_io.to_jsonable(st))))

    def save(snap):
        done, th, os_, bt, bv, bs, be, lens, st_ = snap
        hist = dict({k: history[k][:n] for k, n in lens.items()}, multistart=st_)
        _save_checkpoint(checkpoint_path, done, th, os_, bt, bv, bs, hist, be, meta)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, initial=start, desc=f"tune ({P} starts)", unit="step")
    stopped_early, step, saved_at = False, start, start if resumed else -1
    last_good = snapshot(start)
    try:
        for step in range(start, steps):
            if stop_after is not None and step >= stop_after:
                break
            live = np.flatnonzero(st["alive"])
            m = N // live.size
            owner = np.concatenate([np.repeat(live, m), np.full(N - m * live.size, live[0])])
            used = np.arange(N) < m * live.size  # the remainder's rollouts carry no weight
            keys, ukeys = training_seeds(seed, step, N, fresh_seeds, devices)
            (l, _), g = vg.per_element(pick(theta, owner), keys, ukeys)
            l, g = np.asarray(l, np.float64), {k: np.asarray(x, np.float64) for k, x in g.items()}
            G = {k: np.zeros(np.shape(theta[k])) for k in theta}
            vals, gn = np.full(P, np.nan), np.full(P, np.nan)
            for j, (idx, w) in per_start(l, owner, used, live).items():
                vals[j] = float(w @ l[idx])
                for k in G:
                    G[k][j] = np.tensordot(w, g[k][idx], axes=1)
                gn[j] = math.sqrt(sum(float(np.sum(G[k][j] ** 2)) for k in G))
            # Only live starts with a finite step move (their parameters and optimiser state).
            ok = np.asarray(st["alive"]) & np.isfinite(vals) & np.isfinite(gn)
            upd, new_state = update({k: jnp.asarray(G[k], theta[k].dtype) for k in G}, opt_state, theta)
            new_theta = optax.apply_updates(theta, upd)
            sel = lambda a, b: jnp.where(jnp.asarray(ok).reshape((P,) + (1,) * (jnp.ndim(a) - 1)), a, b)  # noqa: E731
            theta = jax.tree_util.tree_map(sel, new_theta, theta)
            opt_state = jax.tree_util.tree_map(sel, new_state, opt_state)
            jb = int(live[np.argmin(np.where(np.isfinite(vals[live]), vals[live], np.inf))])
            history["step"].append(step)
            history["loss"].append(float(vals[jb]))
            history["grad_norm"].append(float(gn[jb]))
            done = step + 1
            if done % val_every == 0 or done == steps:
                record_validation(done, validate(theta))
            if bar is not None:
                bar.set_postfix(best_val=f"{best_val:.4g}", live=int(np.sum(st["alive"])))
                bar.update(1)
            last_good = snapshot(done)
            if checkpoint_path is not None and (done % checkpoint_every == 0 or done == steps):
                save(last_good)
                saved_at = done
            step = done
            if patience is not None and bad_evals >= patience:
                stopped_early = True
                break
    except KeyboardInterrupt:
        # Keep the last finished step (a step interrupted half-way is redone on resume).
        if checkpoint_path is not None and last_good[0] != saved_at:
            save(last_good)
        raise
    finally:
        if bar is not None:
            bar.close()
    names = list(theta)
    starts = []
    for i in range(P):
        starts.append(dict(
            gains_start={k: np.exp(np.asarray(theta0[k][i])) for k in names},
            gains_best={k: np.exp(np.asarray(st["start_best_theta"][k][i])) for k in names},
            best_val=st["start_best"][i], last_val=st["start_last"][i], eliminated_at=st["eliminated"][i]))
    if best_step == 0:
        best_theta = pick(theta0, 0)
    return dict(best_theta=best_theta, best_step=best_step, history=history, steps_done=step,
                stopped_early=stopped_early, starts=starts)


def loss_curve_figure(res: TuneResult, path: str, title: str = "") -> str:
    """Training loss per step and validation loss, written to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker as mticker

    h = res.history
    st = res.settings or {}
    fig, ax = plt.subplots(figsize=(7.5, 4))
    seeds = "fresh" if st.get("fresh_seeds", True) else "fixed"
    n = f"{st['n_seeds']} " if "n_seeds" in st else ""
    multi = bool(res.starts)
    if multi:  # every start's validation loss while it was alive (log scale: starts differ by decades)
        sv, alive = np.asarray(h["start_val"], float), np.asarray(h["alive"], bool)
        was_alive = np.vstack([np.ones((1, sv.shape[1]), bool), alive[:-1]])  # alive when validated
        for j in range(sv.shape[1]):
            ax.plot(h["val_step"], np.where(was_alive[:, j], sv[:, j], np.nan), color="#7570b3", lw=0.8, alpha=0.6,
                    label=f"each of {sv.shape[1]} starts (validation, until halving drops it)" if j == 0 else None)
    ax.plot(np.asarray(h["step"]) + 1, h["loss"], color="0.6", lw=1,
            label=("training loss of the best live start" if multi else f"training loss ({n}{seeds} seeds per step)"))
    nv = f"{st['val_seeds']} " if "val_seeds" in st else ""
    ax.plot(h["val_step"], h["val_loss"], "o-", color="#1b9e77", ms=3.5, lw=1.5,
            label=f"validation loss ({nv}held-out seeds{', best live start' if multi else ''})")
    if h["val_step"] and h["val_step"][0] == 0:
        ax.axhline(h["val_loss"][0], color="0.5", ls=":", lw=1,
                   label="best start at step 0 (validation)" if multi else "start gains (validation)")
    if res.best_step:
        ax.axvline(res.best_step, color="#1b9e77", ls=":", lw=1, label=f"returned gains (step {res.best_step})")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("lap-2 RMS contour error (px)")
    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(mticker.FormatStrFormatter("%g"))
    if multi:  # several decades: label the decades only
        ax.yaxis.set_minor_formatter(mticker.NullFormatter())
        ax.tick_params(axis="y", which="major", labelsize=9)
    else:
        ax.yaxis.set_minor_formatter(mticker.FormatStrFormatter("%g"))
        ax.tick_params(axis="y", which="minor", labelsize=7)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="upper right" if multi else "best")
    ax.set_title(title or "gradient-based gain tuning")
    _io.savefig(fig, path)
    plt.close(fig)
    return path


def result_dict(res: TuneResult, sc: Scenario, summary) -> dict:
    """JSON-ready dict of a tuning run."""
    return {
        "gains_before": res.gains_before, "gains_after": res.gains_after,
        "before": summary(res.before), "after": summary(res.after),
        "improvement_contour_rms": float(1 - np.mean(res.after.contour_rms) / np.mean(res.before.contour_rms)),
        "history": res.history, "best_step": res.best_step, "steps_done": res.steps_done,
        "stopped_early": res.stopped_early, "wall_s": res.wall_s,
        "lap_time_s": {"before": float(_schedules.lap_time(sc)), "after": float(_schedules.lap_time(res.scenario))},
        "settings": scenario_settings(sc),
        "tune_settings": res.settings,
        # multi-start: every start's gains, best and final validation loss, and when halving dropped it
        "starts": res.starts,
    }


def scenario_settings(sc: Scenario) -> dict:
    """The scenario's settings that a tuning result depends on (JSON-ready)."""
    return {"controller": sc.controller, "depth_mode": sc.depth_mode, "laps": sc.feed.laps,
            "feed_rate": float(sc.feed.v), "feed_acc": float(sc.feed.a), "feed_jerk": float(sc.feed.j),
            "profile": sc.feed.profile, "sigma_px": float(sc.noise.sigma_px),
            "delay_steps": int(sc.noise.delay_steps), "n_steps": sc.n_steps, "Tv": sc.Tv, "Tj": sc.Tj,
            "quantize_encoders": bool(sc.quantize_encoders), "loss_w_tracking": sc.loss_w_tracking,
            "loss_w_chatter": sc.loss_w_chatter, "fingerprint": _io.fingerprint(sc)}


def cli(args, scenario_fn, summary) -> int:
    """``ibvs-jax tune`` (see ``ibvs-jax tune --help``)."""
    import sys

    extra = {}
    if args.laps is not None:
        extra["laps"] = args.laps
    sc = scenario_fn(args, **extra)
    if getattr(args, "schedule", None):
        sc = _schedules.apply(sc, kind=args.schedule)
    scale = float(getattr(args, "scale_gains", 1.0))
    if scale != 1.0:  # start elsewhere: every gain that will be tuned, times F
        for n in default_gains(sc):
            if not n.startswith("schedule."):  # the schedules' multipliers stay 1 (constant)
                sc = set_path(sc, n, get_path(sc, n) * scale)
    out = args.out
    ckpt = os.path.join(out, "tune_checkpoint.npz") if out else None
    if args.resume and not out:
        raise ValueError("--resume needs --out DIR (where the checkpoint is)")
    if ckpt and not args.resume and os.path.exists(ckpt):
        os.remove(ckpt)
    res = tune(sc, steps=args.steps, n_seeds=args.seeds, lr=args.lr, val_seeds=args.val_seeds, seed=args.seed,
               checkpoint_path=ckpt, resume=args.resume, progress=not args.json,
               grad_mode=getattr(args, "grad_mode", "auto"), starts=getattr(args, "starts", 1),
               loss=getattr(args, "loss", "contour+tracking"), robust=bool(getattr(args, "robust", False)),
               max_contour_error=getattr(args, "max_contour_error", None))
    d = result_dict(res, sc, summary)
    if out:
        d["figure"] = loss_curve_figure(res, os.path.join(out, "tune_loss.png"))
        _io.write_json(os.path.join(out, "tune.json"), d)
    if args.json:
        print(json.dumps(_io.to_jsonable(d)))
    else:
        b, a = d["before"]["contour_rms"]["mean"], d["after"]["contour_rms"]["mean"]
        print(f"tune: {res.steps_done} steps, best at step {res.best_step}, {res.wall_s:.0f} s", file=sys.stderr)
        print(f"  held-out lap-2 RMS contour error: {b:.4f} -> {a:.4f} px ({100 * (1 - a / b):.1f} % lower)",
              file=sys.stderr)
        tb, ta = d["before"]["tracking_rms"]["mean"], d["after"]["tracking_rms"]["mean"]
        print(f"  held-out lap-2 RMS tracking error: {tb:.4f} -> {ta:.4f} px ({100 * (ta / tb - 1):+.1f} %)",
              file=sys.stderr)
        mb, ma = d["before"]["contour_max"]["mean"], d["after"]["contour_max"]["mean"]
        print(f"  held-out lap-2 max contour error:  {mb:.4f} -> {ma:.4f} px; lap time {d['lap_time_s']['before']:.2f} "
              f"-> {d['lap_time_s']['after']:.2f} s", file=sys.stderr)
        for k, v in res.gains_after.items():
            print(f"  {k:12s} {np.asarray(res.gains_before[k]).round(5).tolist()} -> {np.asarray(v).round(5).tolist()}",
                  file=sys.stderr)
    warn = tradeoff_warning(d["before"], d["after"], getattr(args, "loss", "contour+tracking"))
    if warn:
        print(warn, file=sys.stderr)
    return 0


def tradeoff_warning(before: dict, after: dict, loss: str, limit: float = 0.25) -> str | None:
    """One warning line when tuning lowered the loss's error but raised an error the
    loss does not contain (or, for ``"contour+tracking"``, either of its two) by more
    than ``limit`` (held-out means; ``before``/``after``: summaries of :func:`result_dict`)."""
    m = lambda d, k: float(d[k]["mean"])  # noqa: E731
    rel = {k: m(after, k) / m(before, k) - 1.0 for k in ("contour_rms", "tracking_rms", "contour_max")}
    parts = {"contour": ("contour_rms",), "corners": ("contour_max",), "contour+tracking": ("contour_rms", "tracking_rms")}
    loss_rel = sum(m(after, k) for k in parts[loss]) / sum(m(before, k) for k in parts[loss]) - 1.0
    others = ("tracking_rms",) if loss != "contour+tracking" else ("tracking_rms", "contour_rms")
    if loss_rel >= 0:
        return None
    for k in others:
        if rel[k] > limit:
            hint = "; consider --loss contour+tracking" if loss != "contour+tracking" else ""
            return (f"warning: tuning lowered the loss ({loss}) by {-100 * loss_rel:.0f} % but raised the "
                    f"{k.replace('_', ' ')} by {100 * rel[k]:.0f} % (held-out){hint}")
    return None
