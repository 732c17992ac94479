"""What every study shares: seeds, levels (:class:`Settings`), one batch of seeds
(:class:`Trace`, :class:`Batch`), leaf-change scenario helpers, the shared
:class:`Context` and the :class:`StudyResult` a study returns.

Cost model. One compile of a static configuration (controller, depth mode,
delay, rates) costs ~10 s on a CPU, a run of 128 seeds ~1 s. So every batch
has the same shape (``Settings.chunk`` seeds; :func:`ibvs_jax.batch.map_seeds`
shards it over the devices), all noise / gain / calibration changes are leaf
changes (no recompile), and one jitted function per configuration returns both
the metrics and the per-seed time series the figures need.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import batch as _batch
from .._compile import jit as _jit
from .. import camera as _camera
from .. import controllers as _ctrl
from .. import metrics as _metrics
from .. import robot as _robot
from .. import sim as _sim
from .. import tuning as _tune
from ..metrics import Metrics
from ..sim import Scenario

EVAL_SEED = 1000
SELECT_SEED = 2000
TUNE_SEED = 0

#: The paper's Fig. 8 / Fig. 11 categories (lap-2 averages over runs).
CATEGORIES = ("tracking_mean", "tracking_max", "contour_mean", "contour_max")
LABELS = {
    "tracking_mean": "tracking error, mean", "tracking_max": "tracking error, max",
    "tracking_rms": "tracking error, RMS", "contour_mean": "contour error, mean",
    "contour_max": "contour error, max", "contour_rms": "contour error, RMS",
    "depth_err_mean": "relative depth error, mean", "chatter": "chattering index",
}
#: A robustness-sweep point is marked unstable above this multiple of the best variant's value there.
UNSTABLE_FACTOR = 10.0


# --------------------------------------------------------------------------- settings


@dataclasses.dataclass(frozen=True)
class Settings:
    """How big each study is (see :data:`LEVELS`).

    chunk: seeds per compiled batch (every batch has this shape; n_main and
      n_sweep are multiples of it). n_main: seeds of the headline comparisons.
    n_sweep: seeds per sweep point. noise_px, mu_scales, delays, outlier_probs:
      robustness sweep values (delays only for ``delay_controllers``).
    tune_steps / tune_seeds / tune_val: gradient tuner (0 steps: skipped).
    sr50_crossover_hz × sr50_gain_scale: grid for the 50 Hz single-rate loop.
    sr1k_latency_steps: 1 kHz single-rate variants (measurement latency in
      1 ms frames; empty: skipped). gif_step_s: simulated time between GIF frames.
    cmaes: run the CMA-ES comparison if ``experiments/tune_vs_cmaes.py`` provides it.
    tune_starts: starts of the multi-start tuner (the hand gains + Sobol draws;
      the loss has several basins, the report says which start ended in which).
    tune_contour_only: also tune both controllers on the contour error alone
      (the loss that rewards lag along the path).
    tune_robust: controllers also tuned with ``robust=True`` (calibration
      uncertainty + CVaR); the robustness study sweeps them.
    sched_*: the schedules study — constant feed rates of the lap-time grid (px/s),
      tuning steps / seeds per step / learning rate, starts of the constant-gain
      tuning, held-out evaluation seeds, steps of the minimum-lap-time tuning (0:
      skipped) and its learning rate (0.1 made every parameter jump at once and the
      multiplier run away: docs/schedules.md), transfer check on/off, all variants (False: hand gains, untrained, beside an
      untrained feed schedule and calibrating filter), tuning steps of the calibrating-filter
      variants 5 and 6 (0: not built; their other settings: ``schedules.FILTER_TUNE``).
    """

    level: str
    chunk: int
    n_main: int
    n_sweep: int
    noise_px: tuple
    mu_scales: tuple
    delays: tuple
    delay_controllers: tuple
    outlier_probs: tuple
    tune_steps: int
    tune_seeds: int
    tune_val: int
    tune_lr: float
    sr50_crossover_hz: tuple
    sr50_gain_scale: tuple
    sr1k_latency_steps: tuple
    gif_step_s: float
    cmaes: bool
    tune_starts: int = 1
    tune_contour_only: bool = False
    tune_robust: tuple = ()
    sched_feeds: tuple = (60.0,)
    sched_steps: int = 0
    sched_seeds: int = 4
    sched_lr: float = 0.1
    sched_starts: int = 1
    sched_eval: int = 64
    sched_min_time_steps: int = 0
    sched_min_time_lr: float = 0.02
    sched_transfer: bool = False
    sched_full: bool = False
    sched_filter_steps: int = 0


LEVELS = {
    "full": Settings(
        level="full", chunk=128, n_main=256, n_sweep=128,
        noise_px=(0.0, 0.25, 0.5, 1.0, 1.5, 2.0), mu_scales=(0.9, 0.95, 1.0, 1.05, 1.1),
        delays=(0, 1, 2, 3), delay_controllers=("pi", "smc_tanh"), outlier_probs=(0.0, 0.01, 0.02, 0.05),
        tune_steps=60, tune_seeds=8, tune_val=16, tune_lr=0.1,
        sr50_crossover_hz=(6.0, 8.0, 10.0, 12.5, 15.0, 20.0), sr50_gain_scale=(0.5, 0.75, 1.0),
        sr1k_latency_steps=(1, 20),
        gif_step_s=0.2, cmaes=True, tune_starts=8, tune_contour_only=True,
        tune_robust=("smc_tanh", "pi"),
        sched_feeds=(60.0, 90.0, 120.0), sched_steps=120, sched_seeds=8, sched_lr=0.1, sched_starts=4,
        sched_eval=128, sched_min_time_steps=60, sched_transfer=True, sched_full=True,
        sched_filter_steps=150,
    ),
    "quick": Settings(
        level="quick", chunk=32, n_main=64, n_sweep=32,
        noise_px=(0.0, 1.0, 2.0), mu_scales=(0.9, 1.0, 1.1),
        delays=(1, 3), delay_controllers=("smc_tanh",), outlier_probs=(0.0, 0.02),
        tune_steps=6, tune_seeds=4, tune_val=8, tune_lr=0.1,
        sr50_crossover_hz=(8.0, 12.5), sr50_gain_scale=(0.75, 1.0), sr1k_latency_steps=(),
        gif_step_s=1.0, cmaes=False, tune_starts=2,
        sched_feeds=(60.0,), sched_steps=0, sched_seeds=2, sched_eval=32,
    ),
    "smoke": Settings(
        level="smoke", chunk=4, n_main=4, n_sweep=4,
        noise_px=(0.0, 0.5), mu_scales=(1.0, 1.1),
        delays=(1,), delay_controllers=("smc_tanh",), outlier_probs=(0.0, 0.02),
        tune_steps=0, tune_seeds=2, tune_val=2, tune_lr=0.05,
        sr50_crossover_hz=(), sr50_gain_scale=(), sr1k_latency_steps=(),
        gif_step_s=2.0, cmaes=False,
    ),
}


# --------------------------------------------------------------------------- one batch of seeds


class Trace(NamedTuple):
    """Per-seed output of one closed-loop run (leading seed axis in a batch).

    Time series are at the 50 Hz visual rate (a 1 kHz visual loop is
    subsampled to the same instants before the metrics, so every
    configuration is scored on the same sample times). T steps; px unless noted.
    """

    metrics: Metrics
    track: jax.Array  # [T] ‖f − f*‖
    cont: jax.Array  # [T] distance to the desired contour
    z_hat: jax.Array  # [T] m
    z_true: jax.Array  # [T] m
    f: jax.Array  # [T, 2] true tip in the image
    f_star: jax.Array  # [T, 2]
    q: jax.Array  # [T, 2] rad
    xi: jax.Array  # [T] interpolator parameter (lap 2: N ≤ ξ < 2N)


def _stride(sc: Scenario) -> int:
    return max(1, int(round(0.02 / sc.Tv)))


def _seed_trace(sc: Scenario, key: jax.Array) -> Trace:
    roll = _sim._simulate(sc, key)
    k = _stride(sc)
    if k > 1:
        roll = jax.tree_util.tree_map(lambda x: x[::k], roll)
    m = _metrics._evaluate(sc, roll)
    d = roll.f - roll.f_star
    track = jnp.sqrt(jnp.sum(d * d, -1))
    cont = _metrics.contour_distance(jax.lax.stop_gradient(sc.path), roll.f, roll.xi)
    return Trace(m, track, cont, roll.z_hat, roll.z_true, roll.f, roll.f_star, roll.q, roll.xi)


_trace_batched = _jit(jax.vmap(_seed_trace, in_axes=(None, 0)), cache_key="studies.base._trace_batched", seeds_arg=1)


@dataclasses.dataclass
class Batch:
    """A configuration evaluated on ``n`` seeds (numpy). ``m``: metric → (n,);
    series (n, T[, 2]) are kept only when asked for."""

    name: str
    m: dict
    seed: int
    n: int
    Tv: float
    track: np.ndarray | None = None
    cont: np.ndarray | None = None
    z_hat: np.ndarray | None = None
    z_true: np.ndarray | None = None
    f: np.ndarray | None = None
    f_star: np.ndarray | None = None
    q: np.ndarray | None = None
    xi: np.ndarray | None = None

    @property
    def t(self) -> np.ndarray:
        T = self.xi.shape[-1]
        return np.arange(T) * 0.02 if self.Tv < 0.02 else np.arange(T) * self.Tv

    @property
    def finite(self) -> np.ndarray:
        return np.asarray(self.m["all_finite"], bool)


def lap2(b: Batch, N: int) -> np.ndarray:
    return (b.xi >= N) & (b.xi < 2 * N)


# --------------------------------------------------------------------------- scenario helpers


def like(ref, value):
    return jnp.asarray(value, dtype=jnp.asarray(ref).dtype)


def with_noise(sc: Scenario, sigma_px=None, outlier_prob=None) -> Scenario:
    """Leaf change of the image noise (no recompile)."""
    nz = sc.noise
    if sigma_px is not None:
        nz = nz.replace(sigma_px=like(nz.sigma_px, sigma_px))
    if outlier_prob is not None:
        nz = nz.replace(outlier_prob=like(nz.outlier_prob, outlier_prob))
    return sc.replace(noise=nz)


def with_mu_scale(sc: Scenario, scale: float) -> Scenario:
    """Focal-length calibration error: the controller's model uses μ̂ = scale·μ."""
    return sc.replace(calib=sc.calib.replace(mu_scale=like(sc.calib.mu_scale, scale)))


def with_gains(sc: Scenario, gains: dict) -> Scenario:
    """Write ``{dotted name: value}`` (as in :data:`ibvs_jax.tuning.GAINS`) into ``sc``."""
    for name, v in gains.items():
        sc = _tune.set_path(sc, name, like(_tune.get_path(sc, name), v))
    return sc


def scale_visual_gains(sc: Scenario, alpha: float) -> Scenario:
    """Time-scale the visual loop by ``alpha``: SMC ``k, K_s`` (and PI ``K_p``, ``K_i``
    by ``alpha``, ``alpha²``) — the small-signal bandwidth scales by ``alpha``; the
    tanh boundary layer ``1/K_b`` is unchanged."""
    smc = sc.smc.replace(k=sc.smc.k * alpha, Ks=sc.smc.Ks * alpha)
    pi = sc.pi.replace(Kp=sc.pi.Kp * alpha, Ki=sc.pi.Ki * alpha * alpha)
    return sc.replace(smc=smc, pi=pi)


def joint_gains_for(sc: Scenario, crossover_hz: float) -> Scenario:
    """Joint velocity PI redesigned for ``crossover_hz`` (robot.pi_gains_for_crossover)."""
    r = sc.robot
    kp, ki = _robot.pi_gains_for_crossover(r.l, r.m, r.lc, r.I, r.Jm, r.G, crossover_hz=crossover_hz)
    return sc.replace(robot=r.replace(Kp=like(r.Kp, kp), Ki=like(r.Ki, ki)))


def gains_jsonable(g: dict) -> dict:
    """``{name: value}`` as JSON numbers, 7 significant digits (not 6 decimals: a tuned gain of
    4e-7 was written as 0, which the scenario checks then refuse when the file is read back)."""
    sig = np.vectorize(lambda x: float(f"{x:.7g}"), otypes=[np.float64])
    return {k: sig(np.asarray(v, dtype=np.float64)).tolist() for k, v in g.items()}


# --------------------------------------------------------------------------- the shared context and a study's result


class Context:
    """What the studies of one reproduction share: the settings, the output folder, the
    memoised scenarios and batches (hand-gain baselines, tuned gains: a study that needs one
    another study made reuses it), the compiled configurations and the progress bar."""

    def __init__(self, out_dir, settings: Settings, progress: bool):
        self.out = Path(out_dir)
        self.fig_dir = self.out / "figures"
        self.s = settings
        self.progress = progress
        self.configs: set = set()
        self._scen: dict = {}
        self._batches: dict = {}
        self._bar = None
        self.notes: list = []

    # -- progress
    def status(self, text: str) -> None:
        if self._bar is not None:
            self._bar.set_postfix_str(text[:60], refresh=True)

    # -- scenarios (one static configuration each)
    def scenario(self, name: str) -> Scenario:
        if name not in self._scen:
            self._scen[name] = self._build(name)
        return self._scen[name]

    def _build(self, name: str) -> Scenario:
        parts = name.split("/")
        ctrl, depth = parts[0], parts[1]
        opts = dict(p.split("=") for p in parts[2:])
        kw = dict(controller=ctrl, depth_mode=depth)
        if "delay" in opts:
            kw["noise"] = _camera.make_noise(sigma_px=_sim.DEFAULTS["sigma_px"], delay_steps=int(opts["delay"]))
        if opts.get("rate") == "50":  # single rate at 50 Hz: joint PI every 20 ms, dynamics at 1 ms
            kw.update(Tv=0.02, Tj=0.02, joint_substeps=20)
        elif opts.get("rate") == "1k":  # single rate at 1 kHz: a 1 kHz camera
            kw.update(Tv=0.001, Tj=0.001)
            kw["noise"] = _camera.make_noise(sigma_px=_sim.DEFAULTS["sigma_px"], delay_steps=int(opts.get("lat", 1)))
        sc = _sim.make_scenario(**kw)
        # PI = the small-signal linearisation of the SMC-tanh (controllers.matched_pi_gains).
        return sc.replace(pi=_ctrl.matched_pi_gains(sc.smc))

    # -- evaluation
    def evaluate(self, sc: Scenario, label: str, *, n: int | None = None, seed: int = EVAL_SEED,
                 series: bool = True, config: str = "") -> Batch:
        n = self.s.n_main if n is None else n
        n = -(-n // self.s.chunk) * self.s.chunk
        self.status(f"{label} ({n} seeds)")
        if config:
            self.configs.add(config)
        keys = _batch.seed_keys(seed, n)
        tr = _batch.map_seeds(_trace_batched, sc, keys, chunk_size=self.s.chunk, result_type=Trace)
        m = {k: np.asarray(v) for k, v in tr.metrics._asdict().items()}
        b = Batch(name=label, m=m, seed=seed, n=n, Tv=sc.Tv)
        b.xi = np.asarray(tr.xi[0], dtype=np.float64)
        if series:
            for f in ("track", "cont", "z_hat", "z_true", "f", "f_star", "q"):
                setattr(b, f, np.asarray(getattr(tr, f), dtype=np.float64))
        return b

    def batch(self, key: str, build: Callable[[], tuple], **kw) -> Batch:
        """Memoised :meth:`evaluate` of ``build() -> (scenario, config name)``."""
        if key not in self._batches:
            sc, config = build()
            self._batches[key] = self.evaluate(sc, key, config=config, **kw)
        return self._batches[key]

    def base(self, ctrl: str, depth: str = "fixed") -> Batch:
        name = f"{ctrl}/{depth}"
        return self.batch(f"hand {name}", lambda: (self.scenario(name), name))

    def image(self, sc: Scenario) -> np.ndarray:
        """The built-in object image through ``sc.camera`` (rendered once)."""
        if "_image" not in self._scen:
            from .. import contour as _contour

            self._scen["_image"] = _contour.default_image(sc.camera)
        return self._scen["_image"]

    # -- output
    def fig_path(self, name: str) -> str:
        self.fig_dir.mkdir(parents=True, exist_ok=True)
        return str(self.fig_dir / name)

    def figure(self, path: str, caption: str) -> dict:
        """A figure entry of ``results.json`` (``path`` relative to the output folder)."""
        return {"path": os.path.relpath(path, self.out), "caption": caption}


@dataclasses.dataclass
class StudyResult:
    """What a study's ``run(ctx)`` returns. ``numbers``: its ``results.json`` entry
    (keys starting with ``_`` hold per-seed arrays for other code and are not written);
    ``figures``: figure key → :meth:`Context.figure` entry. Its claim rows are not
    stored here: the study module's ``claims(numbers)`` derives them from the numbers
    alone, so the report can be re-rendered from a ``results.json``."""

    numbers: dict
    figures: dict = dataclasses.field(default_factory=dict)
