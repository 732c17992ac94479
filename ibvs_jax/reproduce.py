"""Reproduce the paper's experiments and go past them (``ibvs-jax reproduce``).

:func:`run` regenerates, on the built-in default object, every study below,
writes its figures, ``results.json`` (every number, per-study timings,
seeds and versions) and ``report.md`` (each figure with its numbers and a
verdict on each claim of the paper), all atomically (:mod:`ibvs_jax._io`).

Studies (``experiments/<name>.py`` runs one alone):

=================  ==========================================================
``pi_vs_smc``      Fig. 6/7/8: PI vs SMC-tanh, fixed depth, desired vs actual
                   contour with a zoom on the sharpest corner, mean and max
                   tracking / contour errors over many seeds with 95 % CIs,
                   and where on the contour the difference arises.
``observer``       Fig. 9/10/11: SMC-tanh with the fixed depth vs the depth
                   observer, errors against time, averages, Ẑ against Z.
``camera_view``    Fig. 12: the simulated camera view every 0.62 s (montage)
                   and an animated GIF of the second lap.
``tuning``         Gradient-tuned vs hand gains on held-out seeds, for PI and
                   SMC-tanh tuned by the same tuner on the same loss and seeds
                   (the fair version of the paper's headline); the CMA-ES
                   comparison when ``experiments/tune_vs_cmaes.py`` provides it.
``rates``          Beyond the paper: dual-rate (50 Hz visual / 1 kHz joint)
                   vs single-rate loops (both at 50 Hz; both at 1 kHz).
``robustness``     Beyond the paper: image noise, measurement delay,
                   focal-length error and outliers, for PI, SMC and the tuned
                   gains.
=================  ==========================================================

Seeds. Every configuration is evaluated on the *same* evaluation seeds
(``seed_keys(EVAL_SEED, n)``): differences between controllers are paired
(common random numbers), so the paired 95 % CIs are much tighter than the
per-configuration ones. The tuner uses ``tune(seed=TUNE_SEED)`` (its own
training / validation / test streams, disjoint from the evaluation seeds);
the single-rate gain grid is selected on ``seed_keys(SELECT_SEED, …)``.

Cost model. One compile of a static configuration (controller, depth mode,
delay, rates) costs ~10 s on a CPU, a run of 128 seeds ~1 s. So every batch
has the same shape (``Settings.chunk`` seeds; :func:`ibvs_jax.batch.map_seeds`
shards it over the devices), all noise / gain / calibration changes are leaf
changes (no recompile), and one jitted function per configuration returns both
the metrics and the per-seed time series the figures need.

Levels: ``full`` (default, ~5 min on 2 cores), ``quick`` (``--quick``,
fewer seeds and shorter studies, ~2 min; the CI test's level) and ``smoke``
(tiny batches, no gradient tuning; numbers meaningless, plumbing only, ~1 min).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import _io
from . import batch as _batch
from . import camera as _camera
from . import controllers as _ctrl
from . import metrics as _metrics
from . import robot as _robot
from . import runtime as _runtime
from . import sim as _sim
from . import tuning as _tune
from .metrics import Metrics
from .sim import Scenario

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
#: A lap-2 sample is "near a corner" when the desired contour within
#: [−CORNER_BEFORE_PX, +CORNER_AFTER_PX] of arc length around the command has a
#: radius of curvature below CORNER_RADIUS_PX (the error builds up at the corner
#: and decays after it, hence the asymmetric window).
CORNER_RADIUS_PX = 40.0
CORNER_BEFORE_PX = 5.0
CORNER_AFTER_PX = 20.0
#: The error peak of a corner: ±PEAK_HALF_PX of arc length around the lap-2 sample where the seed-mean
#: contour error, averaged over the two compared configurations, is largest in that corner's window
#: (the same window for both: it lags the curvature peak by ~10 px).
PEAK_HALF_PX = 6.0
#: A robustness-sweep point is marked unstable above this multiple of the best variant's value there.
UNSTABLE_FACTOR = 10.0

STUDIES = ("pi_vs_smc", "observer", "camera_view", "tuning", "rates", "robustness")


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
    tune_restart_steps / _lr / _div: a second tuning start for each controller,
      the hand gains ÷ ``tune_restart_div`` (0 steps: skipped). The loss is not
      convex (two basins, see the report), so the fair comparison is also made
      with the better of the two starts, chosen on validation seeds.
    tune_tracking_w: also tune both controllers (hand start; SMC also from the low
      start) on contour RMS + w × tracking RMS (0: skipped): is the low-start
      basin an artefact of a loss that ignores the lag along the path?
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
    tune_restart_steps: int = 0
    tune_restart_lr: float = 0.1
    tune_restart_div: float = 10.0
    tune_tracking_w: float = 0.0


LEVELS = {
    "full": Settings(
        level="full", chunk=128, n_main=256, n_sweep=128,
        noise_px=(0.0, 0.25, 0.5, 1.0, 1.5, 2.0), mu_scales=(0.9, 0.95, 1.0, 1.05, 1.1),
        delays=(0, 1, 2, 3), delay_controllers=("pi", "smc_tanh"), outlier_probs=(0.0, 0.01, 0.02, 0.05),
        tune_steps=30, tune_seeds=16, tune_val=16, tune_lr=0.05,
        sr50_crossover_hz=(6.0, 8.0, 10.0, 12.5, 15.0, 20.0), sr50_gain_scale=(0.5, 0.75, 1.0),
        sr1k_latency_steps=(1, 20),
        gif_step_s=0.2, cmaes=True, tune_restart_steps=60, tune_restart_lr=0.1, tune_tracking_w=1.0,
    ),
    "quick": Settings(
        level="quick", chunk=32, n_main=64, n_sweep=32,
        noise_px=(0.0, 0.5, 1.0, 2.0), mu_scales=(0.9, 1.0, 1.1),
        delays=(1, 3), delay_controllers=("smc_tanh",), outlier_probs=(0.0, 0.02),
        tune_steps=8, tune_seeds=8, tune_val=8, tune_lr=0.1,
        sr50_crossover_hz=(8.0, 12.5), sr50_gain_scale=(0.75, 1.0), sr1k_latency_steps=(),
        gif_step_s=0.25, cmaes=False, tune_restart_steps=4, tune_restart_lr=0.1,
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


_trace_batched = jax.jit(jax.vmap(_seed_trace, in_axes=(None, 0)))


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


# --------------------------------------------------------------------------- statistics


def ci95(x) -> dict:
    """Mean and Student-t 95 % confidence half-width of the finite entries of ``x``."""
    from scipy import stats

    x = np.asarray(x, dtype=np.float64).ravel()
    ok = np.isfinite(x)
    n = int(ok.sum())
    if n == 0:
        return {"mean": None, "ci95": None, "std": None, "n": 0, "n_nonfinite": int(x.size)}
    xs = x[ok]
    sd = float(xs.std(ddof=1)) if n > 1 else 0.0
    half = float(stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n)) if n > 1 else float("nan")
    return {"mean": float(xs.mean()), "ci95": half, "std": sd, "n": n, "n_nonfinite": int(x.size - n),
            "min": float(xs.min()), "max": float(xs.max())}


def paired(a, b) -> dict:
    """Paired comparison of per-seed values ``a`` vs ``b`` (same seeds).

    Returns the mean difference ``a − b`` with its Student-t 95 % CI, the same
    relative to mean(b) (%), the two-sided paired t-test p-value and the
    fraction of seeds where ``a < b``. Seeds where either is non-finite are dropped.
    """
    from scipy import stats

    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    ok = np.isfinite(a) & np.isfinite(b)
    n = int(ok.sum())
    if n < 2:
        return {"diff": None, "ci95": None, "rel_pct": None, "rel_ci95_pct": None, "p": None, "frac_a_lower": None,
                "n": n}
    d = a[ok] - b[ok]
    sd = float(d.std(ddof=1))
    half = float(stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n))
    ref = float(b[ok].mean())
    p = float(stats.ttest_rel(a[ok], b[ok]).pvalue) if sd > 0 else (0.0 if d.mean() != 0 else 1.0)
    return {"diff": float(d.mean()), "ci95": half, "rel_pct": 100 * float(d.mean()) / ref if ref else None,
            "rel_ci95_pct": 100 * half / ref if ref else None, "p": p, "frac_a_lower": float(np.mean(d < 0)),
            "n": n}


def verdict(diff: dict) -> str:
    """'better' / 'worse' / 'tie' for a paired ``a − b`` (lower is better for ``a``)."""
    if diff.get("diff") is None:
        return "n/a"
    lo, hi = diff["diff"] - diff["ci95"], diff["diff"] + diff["ci95"]
    if hi < 0:
        return "better"
    if lo > 0:
        return "worse"
    return "tie"


def claim_verdict(per_metric: dict, emphasis: Sequence[str] = ()) -> str:
    """Overall verdict on "A beats B in every category" from per-metric
    :func:`verdict` strings of ``A − B``: ``holds`` (better everywhere),
    ``partly`` (better in some, never significantly worse), ``mixed`` (better in
    some, worse in others), ``does not hold`` (better nowhere)."""
    vs = list(per_metric.values())
    if vs and all(v == "better" for v in vs):
        return "holds"
    if any(v == "better" for v in vs):
        return "mixed" if any(v == "worse" for v in vs) else "partly"
    return "does not hold"


def _fmt(st: dict, nd: int = 3) -> str:
    if not st or st.get("mean") is None:
        return "n/a"
    ci = st.get("ci95")
    return f"{st['mean']:.{nd}f} ± {ci:.{nd}f}" if ci is not None and np.isfinite(ci) else f"{st['mean']:.{nd}f}"


def _fmt_gains(g: dict) -> str:
    """``{"smc.k": 8.0, "smc.Ks": [30, 30]}`` → ``k = 8, Ks = (30, 30)``."""
    def num(v):
        return f"{v:.4g}"

    parts = []
    for k, v in g.items():
        v = np.asarray(v, dtype=np.float64)
        txt = num(float(v)) if v.ndim == 0 else "(" + ", ".join(num(x) for x in v.ravel()) + ")"
        parts.append(f"{k.split('.')[-1]} = {txt}")
    return ", ".join(parts)


def _fmt_diff(d: dict, nd: int = 3) -> str:
    if not d or d.get("diff") is None:
        return "n/a"
    return (f"{d['diff']:+.{nd}f} ± {d['ci95']:.{nd}f} px ({d['rel_pct']:+.1f} % ± {d['rel_ci95_pct']:.1f} %), "
            f"p = {d['p']:.2g}, lower on {100 * d['frac_a_lower']:.0f} % of seeds")


def summarize(b: Batch, keys: Sequence[str] = ("tracking_mean", "tracking_rms", "tracking_max", "contour_mean",
                                                "contour_rms", "contour_max", "depth_err_mean", "chatter",
                                                "tau_peak")) -> dict:
    out = {k: ci95(b.m[k]) for k in keys}
    out["n_seeds"] = b.n
    out["n_nonfinite"] = int((~b.finite).sum())
    return out


# --------------------------------------------------------------------------- scenario helpers


def _like(ref, value):
    return jnp.asarray(value, dtype=jnp.asarray(ref).dtype)


def with_noise(sc: Scenario, sigma_px=None, outlier_prob=None) -> Scenario:
    """Leaf change of the image noise (no recompile)."""
    nz = sc.noise
    if sigma_px is not None:
        nz = nz.replace(sigma_px=_like(nz.sigma_px, sigma_px))
    if outlier_prob is not None:
        nz = nz.replace(outlier_prob=_like(nz.outlier_prob, outlier_prob))
    return sc.replace(noise=nz)


def with_mu_scale(sc: Scenario, scale: float) -> Scenario:
    """Focal-length calibration error: the controller's model uses μ̂ = scale·μ."""
    return sc.replace(calib=sc.calib.replace(mu_scale=_like(sc.calib.mu_scale, scale)))


def with_gains(sc: Scenario, gains: dict) -> Scenario:
    """Write ``{dotted name: value}`` (as in :data:`ibvs_jax.tuning.GAINS`) into ``sc``."""
    for name, v in gains.items():
        sc = _tune.set_path(sc, name, _like(_tune.get_path(sc, name), v))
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
    return sc.replace(robot=r.replace(Kp=_like(r.Kp, kp), Ki=_like(r.Ki, ki)))


def _gains_jsonable(g: dict) -> dict:
    return {k: np.asarray(v, dtype=np.float64).round(6).tolist() for k, v in g.items()}


# --------------------------------------------------------------------------- the run


class _Run:
    """State of one reproduction: settings, output dir, memoised batches and results."""

    def __init__(self, out_dir, settings: Settings, progress: bool):
        self.out = Path(out_dir)
        self.fig_dir = self.out / "figures"
        self.s = settings
        self.progress = progress
        self.results: dict = {}
        self.figures: dict = {}
        self.timings: dict = {}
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
            from . import contour as _contour

            self._scen["_image"] = _contour.default_image(sc.camera)
        return self._scen["_image"]

    # -- output
    def fig_path(self, name: str) -> str:
        self.fig_dir.mkdir(parents=True, exist_ok=True)
        return str(self.fig_dir / name)

    def add_figure(self, key: str, path: str, caption: str) -> None:
        self.figures[key] = {"path": os.path.relpath(path, self.out), "caption": caption}


# --------------------------------------------------------------------------- figure helpers


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _style():
    plt = _plt()
    return plt.rc_context({
        "axes.spines.top": False, "axes.spines.right": False, "axes.grid": True, "grid.alpha": 0.3,
        "font.size": 9, "axes.titlesize": 9.5, "axes.labelsize": 9, "legend.fontsize": 8, "legend.frameon": False,
        "figure.dpi": 100,
    })


def _colors():
    from .plots import COLORS

    return COLORS


def _save(fig, path: str) -> str:
    _io.savefig(fig, path, dpi=130)
    _plt().close(fig)
    return path


def _lap2(b: Batch, N: int) -> np.ndarray:
    return (b.xi >= N) & (b.xi < 2 * N)


def _bar_figure(groups: list, keys: Sequence[str], path: str, title: str, ref: int | None = None,
                cmp: int | None = None, rel_to: int | None = None) -> str:
    """Bars of per-seed means with 95 % CIs; ``groups``: (label, Batch, color, hatch).
    With ``ref``/``cmp`` indices, each panel's subtitle gives the paired
    difference cmp − ref (relative, with its CI); with ``rel_to``, every other
    bar is labelled with its paired relative difference to that group."""
    plt = _plt()
    with _style():
        fig, axes = plt.subplots(1, len(keys), figsize=(2.6 * len(keys) + 0.6, 3.5), squeeze=False)
        for ax, key in zip(axes[0], keys):
            for i, (label, b, col, hatch) in enumerate(groups):
                st = ci95(b.m[key])
                if st["mean"] is None:
                    continue
                ax.bar(i, st["mean"], yerr=st["ci95"], color=col, hatch=hatch, edgecolor="0.25", lw=0.6,
                       capsize=3, error_kw=dict(lw=0.9), alpha=0.55 if hatch else 0.9, zorder=2)
                txt = f"{st['mean']:.3f}"
                if rel_to is not None and i != rel_to:
                    d = paired(b.m[key], groups[rel_to][1].m[key])
                    if d["rel_pct"] is not None:
                        txt += f"\n({d['rel_pct']:+.0f} %)"
                ax.text(i, st["mean"] + (st["ci95"] or 0), txt, ha="center", va="bottom", fontsize=7)
            ax.set_xticks(range(len(groups)), [g[0] for g in groups], rotation=25, ha="right", fontsize=7.5)
            sub = LABELS.get(key, key)
            if ref is not None and cmp is not None:
                d = paired(groups[cmp][1].m[key], groups[ref][1].m[key])
                if d["diff"] is not None:
                    a, b_ = groups[cmp][0].split(" (")[0], groups[ref][0].split(" (")[0]
                    sep = "\n" if len(a) + len(b_) > 24 else " "
                    sub += f"\n{a} vs {b_}:{sep}{d['rel_pct']:+.1f} ± {d['rel_ci95_pct']:.1f} %"
            ax.set_title(sub)
            ax.set_ylabel("px (lap 2)")
            ax.grid(axis="x", visible=False)
            ax.margins(y=0.15)
        fig.suptitle(title, fontsize=10.5)
        fig.tight_layout()
        return _save(fig, path)


def _time_band(ax, t, Y, color, label, seed0=True):
    mean = Y.mean(axis=0)
    lo, hi = np.percentile(Y, [5, 95], axis=0)
    ax.fill_between(t, lo, hi, color=color, alpha=0.18, lw=0, label="5–95 % of seeds")
    if seed0:
        ax.plot(t, Y[0], color=color, lw=0.5, alpha=0.55, label="seed 0")
    ax.plot(t, mean, color=color, lw=1.4, label=f"{label}: mean over seeds")


def _shade_lap2(ax, b: Batch, N: int):
    m = _lap2(b, N)
    if m.any():
        t = b.t
        ax.axvspan(t[m][0], t[m][-1], color="0.9", zorder=0, lw=0)


# --------------------------------------------------------------------------- corner analysis


GRID_PER_SEGMENT = 16


@jax.jit
def _path_eval(path, s):
    return path.point(s), path.curvature(s), path.arc_length(s)


class PathInfo:
    """The desired contour sampled once (one jitted call): points, |κ|, arc
    length on a grid of ``GRID_PER_SEGMENT`` samples per segment, the sharpest
    point and the "near a corner" mask (see :data:`CORNER_RADIUS_PX`)."""

    def __init__(self, path):
        n = path.n_segments
        self.n = n
        self.s = np.arange(n * GRID_PER_SEGMENT) / GRID_PER_SEGMENT
        p, k, a = _path_eval(path, jnp.asarray(self.s, dtype=path.length.dtype))
        self.point = np.asarray(p, dtype=np.float64)
        self.kappa = np.abs(np.asarray(k, dtype=np.float64))
        self.arc = np.asarray(a, dtype=np.float64)
        self.length = float(path.length)
        L = self.length
        sharp_arc = self.arc[self.kappa > 1.0 / CORNER_RADIUS_PX]
        ext = np.sort(np.concatenate([sharp_arc - L, sharp_arc, sharp_arc + L]))
        # near[i]: a sharp portion at most CORNER_AFTER_PX behind or CORNER_BEFORE_PX ahead of grid point i.
        lo = np.searchsorted(ext, self.arc - CORNER_AFTER_PX, "left")
        hi = np.searchsorted(ext, self.arc + CORNER_BEFORE_PX, "right")
        self.near = hi > lo
        i = int(np.argmax(self.kappa))
        self.sharpest = self.point[i]
        self.sharpest_radius = 1.0 / max(self.kappa[i], 1e-12)
        # Connected "near a corner" regions on the closed grid (0 = none, 1.. in arc order).
        self.region = np.zeros(len(self.near), dtype=int)
        k = 0
        for j in range(len(self.near)):
            if self.near[j]:
                if j == 0 or not self.near[j - 1]:
                    k += 1
                self.region[j] = k
        if k > 1 and self.near[0] and self.near[-1]:  # a region across the start point
            self.region[self.region == k] = 1
            k -= 1
        self.n_regions = k
        self.region_radius = [1.0 / max(float(self.kappa[self.region == r].max()), 1e-12) for r in range(1, k + 1)]
        self.region_arc = [float(self.arc[self.region == r][np.argmax(self.kappa[self.region == r])])
                           for r in range(1, k + 1)]

    def index(self, xi: np.ndarray) -> np.ndarray:
        """Nearest grid index of parameters ``xi`` (any lap)."""
        m = self.n * GRID_PER_SEGMENT
        return np.round(np.mod(np.asarray(xi, dtype=np.float64), self.n) * GRID_PER_SEGMENT).astype(int) % m

    def corner_mask(self, xi: np.ndarray) -> np.ndarray:
        return self.near[self.index(xi)]


_PATH_INFO: dict = {}


def path_info(path) -> PathInfo:
    """Memoised :class:`PathInfo` of a spline object (the scenarios share one)."""
    key = id(path)
    if key not in _PATH_INFO or _PATH_INFO[key][0] is not path:
        _PATH_INFO[key] = (path, PathInfo(path))
    return _PATH_INFO[key][1]


def corner_mask(path, xi: np.ndarray) -> np.ndarray:
    """True for samples near a high-curvature portion (see :data:`CORNER_RADIUS_PX`)."""
    return path_info(path).corner_mask(xi)


def _masked_mean(Y: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return Y[:, mask].mean(axis=1) if mask.any() else np.full(Y.shape[0], np.nan)


def corner_breakdown(sc: Scenario, b: Batch) -> dict:
    """Per-seed lap-2 mean contour / tracking error near corners and elsewhere."""
    N = sc.path.n_segments
    lap = _lap2(b, N)
    near = path_info(sc.path).corner_mask(b.xi)
    return {
        "contour_corner": _masked_mean(b.cont, lap & near), "contour_straight": _masked_mean(b.cont, lap & ~near),
        "tracking_corner": _masked_mean(b.track, lap & near), "tracking_straight": _masked_mean(b.track, lap & ~near),
        "fraction_near_corner": float((lap & near).sum() / max(lap.sum(), 1)),
    }


def _per_corner(sc: Scenario, ba: Batch, bb: Batch) -> list:
    """Paired lap-2 mean contour error ``ba − bb`` near each corner region, over the
    whole region and over its error peak (see :data:`PEAK_HALF_PX`)."""
    info = path_info(sc.path)
    N = sc.path.n_segments
    lap = _lap2(ba, N)
    idx = info.index(ba.xi)
    region, arc = info.region[idx], info.arc[idx]
    curve = 0.5 * (ba.cont.mean(axis=0) + bb.cont.mean(axis=0))
    L = info.length
    out = []
    for r in range(1, info.n_regions + 1):
        m = lap & (region == r)
        if not m.any():
            continue
        j = np.flatnonzero(m)[int(np.argmax(curve[m]))]
        pk = lap & (np.abs((arc - arc[j] + L / 2) % L - L / 2) <= PEAK_HALF_PX)
        a_r, b_r = _masked_mean(ba.cont, m), _masked_mean(bb.cont, m)
        a_p, b_p = _masked_mean(ba.cont, pk), _masked_mean(bb.cont, pk)
        out.append({"corner": r, "radius_px": info.region_radius[r - 1], "arc_px": info.region_arc[r - 1],
                    "peak_arc_px": float(arc[j]), "a": ci95(a_r), "b": ci95(b_r), "a_minus_b": paired(a_r, b_r),
                    "peak_a": ci95(a_p), "peak_b": ci95(b_p), "peak_a_minus_b": paired(a_p, b_p)})
    return out


# --------------------------------------------------------------------------- study: PI vs SMC (Fig. 6-8)


def _contour_figure(run: _Run, sc: Scenario, b: Batch, label: str, color: str, path: str, zoom_px: float = 9.0) -> str:
    plt = _plt()
    N = sc.path.n_segments
    lap = _lap2(b, N)
    info = path_info(sc.path)
    des = np.concatenate([info.point, info.point[:1]])
    c = info.sharpest
    img = run.image(sc)
    st_c, st_t = ci95(b.m["contour_max"]), ci95(b.m["contour_mean"])
    n_extra = min(8, b.n) - 1
    with _style():
        fig, (ax, axz) = plt.subplots(1, 2, figsize=(12, 4.9), gridspec_kw=dict(width_ratios=[1.5, 1]))
        ax.imshow(img, cmap="gray", vmin=-60, vmax=330, extent=(-0.5, img.shape[1] - 0.5, img.shape[0] - 0.5, -0.5))
        for a in (ax, axz):
            a.plot(des[:, 0], des[:, 1], color="k", lw=1.0, ls="--", label="desired contour", zorder=3)
        f0 = b.f[0][lap]
        ax.plot(f0[:, 0], f0[:, 1], color=color, lw=1.3, label=f"actual, {label} (seed 0, lap 2)", zorder=4)
        for i in range(1, n_extra + 1):
            fi = b.f[i][lap]
            axz.plot(fi[:, 0], fi[:, 1], color=color, lw=0.6, alpha=0.35, zorder=2,
                     label=f"seeds 1–{n_extra}" if i == 1 else None)
        axz.plot(f0[:, 0], f0[:, 1], ".-", color=color, lw=1.4, ms=3, label="seed 0 (dots: 20 ms samples)", zorder=4)
        ax.add_patch(plt.Rectangle((c[0] - zoom_px, c[1] - zoom_px), 2 * zoom_px, 2 * zoom_px, fill=False, ec="k",
                                   lw=1.0, zorder=5))
        ax.annotate("zoom", (c[0] + zoom_px, c[1] - zoom_px), xytext=(8, 8), textcoords="offset points", fontsize=8)
        lo, hi = info.point.min(axis=0) - 40, info.point.max(axis=0) + 40
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(hi[1], lo[1])
        ax.set_aspect("equal")
        ax.grid(False)
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
        ax.set_title(f"{label}, fixed depth: desired vs actual contour in the image (lap 2)\n"
                     f"contour error over {b.n} seeds: mean {_fmt(st_t)} px, max {_fmt(st_c)} px (95 % CI)")
        ax.legend(loc="lower right")
        axz.set_xlim(c[0] - zoom_px, c[0] + zoom_px)
        axz.set_ylim(c[1] + zoom_px, c[1] - zoom_px)
        axz.set_aspect("equal")
        axz.set_xlabel("u (px)")
        axz.set_title(f"zoom on the sharpest corner (radius of curvature {info.sharpest_radius:.0f} px)")
        axz.legend(loc="best", fontsize=7)
        fig.tight_layout()
        return _save(fig, path)


def _smooth(y: np.ndarray, k: int) -> np.ndarray:
    """Centred running mean over ``k`` samples along the last axis (k odd; edges shrink)."""
    if k <= 1:
        return y
    w = np.ones(k) / k
    num = np.apply_along_axis(lambda r: np.convolve(r, w, mode="same"), -1, y)
    den = np.convolve(np.ones(y.shape[-1]), w, mode="same")
    return num / den


def _along_path_figure(run: _Run, sc: Scenario, items: list, path: str, title: str, smooth: int = 5) -> str:
    """Lap-2 contour error against arc length (mean over seeds), corners shaded,
    and the paired difference of the last item minus the first."""
    plt = _plt()
    N = sc.path.n_segments
    info = path_info(sc.path)
    b0 = items[0][1]
    lap = np.flatnonzero(_lap2(b0, N))
    idx = info.index(b0.xi[lap])
    order = np.argsort(info.arc[idx], kind="stable")  # the last samples of lap 2 may round onto arc 0
    lap, idx = lap[order], idx[order]
    arc, kap, near = info.arc[idx], info.kappa[idx], info.near[idx]
    with _style():
        fig, (ax, axd) = plt.subplots(2, 1, figsize=(11, 5.6), sharex=True, gridspec_kw=dict(height_ratios=[1.5, 1]))
        edges = np.flatnonzero(np.diff(np.concatenate([[0], near.astype(int), [0]])))
        for a in (ax, axd):
            for j, (i0, i1) in enumerate(zip(edges[::2], edges[1::2])):
                a.axvspan(arc[i0], arc[min(i1, len(arc) - 1)], color="0.88", lw=0, zorder=0,
                          label=f"near a corner (radius < {CORNER_RADIUS_PX:.0f} px)" if j == 0 and a is ax else None)
        for label, b, col, ls in items:
            Y = _smooth(b.cont[:, lap], smooth)
            m = Y.mean(axis=0)
            half = 1.96 * Y.std(axis=0, ddof=1) / math.sqrt(Y.shape[0]) if Y.shape[0] > 1 else 0 * m
            ax.fill_between(arc, m - half, m + half, color=col, alpha=0.2, lw=0)
            ax.plot(arc, m, color=col, lw=1.2, ls=ls, label=f"{label} (mean over {b.n} seeds, 95 % CI band)")
        ax2 = ax.twinx()
        ax2.plot(arc, kap, color="0.45", lw=0.8, ls=":")
        ax2.set_ylabel("|curvature| (1/px, dotted)", color="0.4")
        ax2.grid(False)
        ax2.spines["right"].set_visible(True)
        ax.set_ylabel("contour error (px)")
        ax.set_title(title + f" (running mean over {smooth} samples = {smooth * 1.2:.0f} px of path)")
        ax.legend(loc="upper left", ncol=3)
        (la, ba, _, _), (lb, bb, _, _) = items[0], items[-1]
        D = _smooth(bb.cont[:, lap] - ba.cont[:, lap], smooth)
        m = D.mean(axis=0)
        half = 1.96 * D.std(axis=0, ddof=1) / math.sqrt(D.shape[0]) if D.shape[0] > 1 else 0 * m
        axd.fill_between(arc, m - half, m + half, color="0.4", alpha=0.25, lw=0, label="95 % CI (paired)")
        axd.plot(arc, m, color="k", lw=1.0, label=f"{lb} − {la}")
        axd.axhline(0, color="k", lw=0.6)
        axd.set_ylabel("difference (px)")
        axd.set_xlim(0, info.length)
        axd.set_xlabel("arc length along the desired contour from the start point (px), lap 2")
        axd.legend(loc="lower left", ncol=2)
        fig.tight_layout()
        return _save(fig, path)


def study_pi_vs_smc(run: _Run) -> dict:
    C = _colors()
    sc = run.scenario("smc_tanh/fixed")
    smc, pi = run.base("smc_tanh"), run.base("pi")
    res = {"setup": "fixed depth (0.85 × nominal: a 15 % error), σ = 0.5 px, delay 1 frame; PI gains = small-signal "
                    "linearisation of the hand SMC-tanh (K_p = k + K_s K_b, K_i = k K_s K_b)",
           "gains": {"smc": _gains_jsonable({"smc.k": sc.smc.k, "smc.Ks": sc.smc.Ks, "smc.Kb": sc.smc.Kb}),
                     "pi": _gains_jsonable({"pi.Kp": sc.pi.Kp, "pi.Ki": sc.pi.Ki})},
           "pi": summarize(pi), "smc": summarize(smc),
           "smc_minus_pi": {k: paired(smc.m[k], pi.m[k]) for k in CATEGORIES + ("tracking_rms", "contour_rms")}}
    res["verdicts"] = {k: verdict(res["smc_minus_pi"][k]) for k in CATEGORIES}
    cb_s, cb_p = corner_breakdown(sc, smc), corner_breakdown(sc, pi)
    res["corners"] = {
        "definition": f"lap-2 samples within −{CORNER_BEFORE_PX:.0f}/+{CORNER_AFTER_PX:.0f} px of arc length of a "
                      f"portion with radius of curvature < {CORNER_RADIUS_PX:.0f} px",
        "fraction_near_corner": cb_s["fraction_near_corner"],
        "pi": {k: ci95(v) for k, v in cb_p.items() if k not in ("fraction_near_corner", "per_corner")},
        "smc": {k: ci95(v) for k, v in cb_s.items() if k not in ("fraction_near_corner", "per_corner")},
        "smc_minus_pi": {k: paired(cb_s[k], cb_p[k]) for k in ("contour_corner", "contour_straight",
                                                                "tracking_corner", "tracking_straight")},
        "per_corner_smc_minus_pi": _per_corner(sc, smc, pi),
    }
    run.status("figures 6-8")
    p6 = _contour_figure(run, sc, pi, "PI", C["pi"], run.fig_path("fig6_pi_contour.png"))
    run.add_figure("fig6", p6, "Fig. 6 analogue: PI, fixed depth — desired vs actual contour (lap 2), zoom on the "
                               "sharpest corner.")
    p7 = _contour_figure(run, sc, smc, "SMC-tanh", C["smc_tanh"], run.fig_path("fig7_smc_contour.png"))
    run.add_figure("fig7", p7, "Fig. 7 analogue: SMC-tanh, fixed depth — desired vs actual contour (lap 2), zoom on "
                               "the sharpest corner.")
    p8 = _bar_figure([("PI", pi, C["pi"], None), ("SMC-tanh", smc, C["smc_tanh"], None)], CATEGORIES,
                     run.fig_path("fig8_pi_vs_smc.png"),
                     f"Fig. 8 analogue: PI vs SMC-tanh, fixed depth, lap 2, {smc.n} seeds (bars: mean, whiskers: "
                     f"95 % CI; subtitles: paired difference)", ref=0, cmp=1)
    run.add_figure("fig8", p8, f"Fig. 8 analogue: average tracking and contour errors (mean and max over lap 2) of "
                               f"PI and SMC-tanh over {smc.n} seeds with 95 % CIs.")
    pa = _along_path_figure(run, sc, [("PI", pi, C["pi"], "-"), ("SMC-tanh", smc, C["smc_tanh"], "-")],
                            run.fig_path("contour_error_along_path.png"),
                            "Where the contour error arises: PI vs SMC-tanh (fixed depth) along the contour")
    run.add_figure("along_path", pa, "Contour error against position on the contour (lap 2, mean over seeds, "
                                     "corners shaded) and the paired difference SMC-tanh − PI.")
    return res


# --------------------------------------------------------------------------- study: observer (Fig. 9-11)


def study_observer(run: _Run) -> dict:
    C = _colors()
    plt = _plt()
    sc = run.scenario("smc_tanh/fixed")
    fixed, obs = run.base("smc_tanh"), run.base("smc_tanh", "observer")
    res = {"setup": "SMC-tanh (hand gains), σ = 0.5 px; fixed depth = 0.85 × nominal; observer (eq. 12-16, commanded "
                    "feature as input, eq. 16) started from the same value",
           "fixed": summarize(fixed), "observer": summarize(obs),
           "observer_minus_fixed": {k: paired(obs.m[k], fixed.m[k]) for k in CATEGORIES + ("tracking_rms",
                                                                                            "contour_rms")}}
    res["verdicts"] = {k: verdict(res["observer_minus_fixed"][k]) for k in CATEGORIES}
    # Noise-free: isolates the depth effect from noise amplification (a leaf change, same compiles).
    f0 = run.evaluate(with_noise(run.scenario("smc_tanh/fixed"), sigma_px=0.0), "fixed, σ = 0", n=run.s.chunk,
                      series=False)
    o0 = run.evaluate(with_noise(run.scenario("smc_tanh/observer"), sigma_px=0.0), "observer, σ = 0",
                      n=run.s.chunk, series=False)
    res["noise_free"] = {"fixed": summarize(f0), "observer": summarize(o0),
                         "observer_minus_fixed": {k: paired(o0.m[k], f0.m[k]) for k in CATEGORIES},
                         "note": "σ = 0 and no faults: every seed is the same deterministic run (CI 0)"}
    # Controls (leaf changes): the 15 %-short fixed depth also scales the whole command by ≈ 0.85
    # (a lower loop gain that amplifies noise less). (i) a calibrated fixed depth (the true depth at the
    # image centre); (ii) the observer with the feedback gains k, K_s scaled by 0.85 (≈ the same
    # effective feedback gain as the short fixed depth, exact feed-forward).
    nominal = float(sc.fixed_depth) / _sim.DEFAULTS["fixed_depth_factor"]
    fcal = run.evaluate(sc.replace(fixed_depth=_like(sc.fixed_depth, nominal)), "fixed depth, calibrated",
                        series=False)
    og = run.evaluate(scale_visual_gains(run.scenario("smc_tanh/observer"), _sim.DEFAULTS["fixed_depth_factor"]),
                      "observer, feedback gains × 0.85", series=False)
    res["controls"] = {
        "fixed_calibrated": {"fixed_depth_m": nominal, **summarize(fcal),
                             "minus_fixed": {k: paired(fcal.m[k], fixed.m[k]) for k in CATEGORIES}},
        "observer_gain085": {"note": "observer, k and K_s × 0.85", **summarize(og),
                             "minus_fixed": {k: paired(og.m[k], fixed.m[k]) for k in CATEGORIES},
                             "minus_observer": {k: paired(og.m[k], obs.m[k]) for k in CATEGORIES}},
    }
    N = sc.path.n_segments
    lap_o = _lap2(obs, N)
    res["depth"] = {
        "fixed_depth_m": float(sc.fixed_depth),
        "true_depth_lap2_m": {"min": float(obs.z_true[:, lap_o].min()), "max": float(obs.z_true[:, lap_o].max())},
        "observer_rel_err_lap2": ci95(obs.m["depth_err_mean"]),
        "fixed_rel_err_lap2": ci95(fixed.m["depth_err_mean"]),
        "observer_rel_err_end_lap2": ci95(obs.m["depth_err_final"]),
    }
    run.status("figures 9-11")
    for key, field, fname, what in (("fig9", "track", "fig9_tracking_error_time.png", "tracking error"),
                                    ("fig10", "cont", "fig10_contour_error_time.png", "contour error")):
        with _style():
            fig, axes = plt.subplots(2, 1, figsize=(11, 5.4), sharex=True, sharey=True)
            for ax, (lab, b, col) in zip(axes, (("(a) fixed depth", fixed, C["fixed"]),
                                                ("(b) depth observer", obs, C["observer"]))):
                _shade_lap2(ax, b, N)
                _time_band(ax, b.t, getattr(b, field), col, lab)
                mk = "tracking" if field == "track" else "contour"
                ax.set_title(f"{lab}: lap-2 {what} mean {_fmt(ci95(b.m[mk + '_mean']))} px, "
                             f"max {_fmt(ci95(b.m[mk + '_max']))} px ({b.n} seeds, 95 % CI)", loc="left")
                ax.set_ylabel(f"{what} (px)")
                ax.legend(loc="upper right", ncol=3)
            top = np.percentile(np.concatenate([getattr(fixed, field)[:, 25:], getattr(obs, field)[:, 25:]]), 99.9)
            axes[0].set_ylim(0, top * 1.15)
            axes[1].set_xlabel("time (s); shaded: lap 2, where the metrics are taken")
            fig.suptitle(f"Fig. {key[3:]} analogue: {what} against time, SMC-tanh, fixed depth vs depth observer")
            fig.tight_layout()
            p = _save(fig, run.fig_path(fname))
        run.add_figure(key, p, f"Fig. {key[3:]} analogue: {what} against time for (a) the fixed depth and (b) the "
                               f"depth observer (SMC-tanh).")
    p11 = _bar_figure([("fixed depth (0.85 Z)", fixed, C["fixed"], None),
                       ("depth observer", obs, C["observer"], None),
                       ("control: fixed depth, calibrated", fcal, C["fixed"], "//"),
                       ("control: observer, gains × 0.85", og, C["observer"], "//")],
                      CATEGORIES, run.fig_path("fig11_observer_vs_fixed.png"),
                      f"Fig. 11 analogue: SMC-tanh with fixed depth vs depth observer, lap 2, {obs.n} seeds "
                      f"(subtitles: paired difference; hatched: controls)", ref=0, cmp=1)
    run.add_figure("fig11", p11, "Fig. 11 analogue: average tracking and contour errors with a fixed depth and with "
                                 "the depth observer, 95 % CIs; hatched: a calibrated fixed depth, and the observer "
                                 "with the feedback gains scaled like the short fixed depth scales them.")
    with _style():
        fig, (ax, axe) = plt.subplots(2, 1, figsize=(11, 5.0), sharex=True, gridspec_kw=dict(height_ratios=[1.6, 1]))
        t = obs.t
        _shade_lap2(ax, obs, N)
        ax.plot(t, obs.z_true[0], color="k", lw=1.4, label="true tip depth Z (seed 0)")
        lo, hi = np.percentile(obs.z_hat, [5, 95], axis=0)
        ax.fill_between(t, lo, hi, color=C["observer"], alpha=0.2, lw=0, label="observer Ẑ, 5–95 % of seeds")
        ax.plot(t, obs.z_hat[0], color=C["observer"], lw=1.1, label="observer Ẑ (seed 0)")
        ax.axhline(float(sc.fixed_depth), color=C["fixed"], lw=1.2, ls="--", label="fixed depth (0.85 × nominal)")
        ax.set_ylabel("depth (m)")
        ax.legend(loc="center right", ncol=2, bbox_to_anchor=(1.0, 0.35))
        ax.set_title(f"depth used in the interaction matrix vs true depth (camera tilted 15°); lap-2 relative error: "
                     f"observer {100 * res['depth']['observer_rel_err_lap2']['mean']:.2f} %, "
                     f"fixed {100 * res['depth']['fixed_rel_err_lap2']['mean']:.1f} %", loc="left")
        rel = (obs.z_hat - obs.z_true) / obs.z_true * 100
        _time_band(axe, t, rel, C["observer"], "observer", seed0=True)
        axe.plot(t, (float(sc.fixed_depth) - fixed.z_true[0]) / fixed.z_true[0] * 100, color=C["fixed"], lw=1.0,
                 ls="--", label="fixed depth")
        axe.axhline(0, color="k", lw=0.6)
        axe.set_ylabel("(Ẑ − Z)/Z (%)")
        axe.set_xlabel("time (s); shaded: lap 2")
        axe.set_ylim(-17, 5)
        axe.legend(loc="center right", ncol=4, bbox_to_anchor=(1.0, 0.45))
        fig.tight_layout()
        p = _save(fig, run.fig_path("depth_estimate.png"))
    run.add_figure("depth", p, "Depth estimate of the observer against the true tip depth (and the fixed value).")
    return res


# --------------------------------------------------------------------------- study: camera view (Fig. 12)


def study_camera_view(run: _Run) -> dict:
    from . import camera_view as _cv

    sc = run.scenario("smc_tanh/observer")
    b = run.base("smc_tanh", "observer")
    N = sc.path.n_segments
    lap = _lap2(b, N)
    t = b.t
    t0, t1 = float(t[lap][0]), float(t[lap][-1]) + 0.02
    run.status("camera view")
    view = _cv.ViewData(sc, t, b.q[0], b.f_star[0], image=run.image(sc), desired=path_info(sc.path).point[::4])
    mont = _cv.montage(view, run.fig_path("fig12_camera_view_montage.png"), start=t0, stop=t1, period=0.62, cols=7,
                       title=f"Simulated camera view every 0.62 s, lap 2 ({t0:.2f}-{t1:.2f} s): SMC-tanh + depth "
                             f"observer, seed 0. Blue: arm; orange: tip; magenta ring: command f*; green: last 3 s")
    run.add_figure("fig12", mont["path"], "Fig. 12 analogue: snapshots of the simulated camera view every 0.62 s "
                                          "over lap 2 (arm, tip, command and desired contour).")
    gif = _cv.animate(view, str(run.fig_dir / "camera_view_lap2.gif"), start=t0, stop=t1, step_s=run.s.gif_step_s)
    run.figures["gif"] = {"path": os.path.relpath(gif["path"], run.out),
                          "caption": f"Animated camera view of lap 2 ({gif['n_frames']} frames, one per "
                                     f"{run.s.gif_step_s:g} s, played at {gif['frame_ms']} ms per frame)."}
    return {"montage_frames": mont["n_frames"], "montage_times_s": mont["times"], "gif_frames": gif["n_frames"],
            "gif_frame_ms": gif["frame_ms"], "gif_bytes": os.path.getsize(gif["path"])}


# --------------------------------------------------------------------------- study: tuning


def _tuned(run: _Run) -> dict:
    """Gradient-tune PI and SMC-tanh (fixed depth) with the same tuner, loss and seeds (memoised)."""
    if "_tuned" not in run._batches:
        s = run.s
        ctrls = ("smc_tanh", "pi") if s.tune_steps > 0 else ()
        run._batches["_tuned"] = {ctrl: _tune_from(run, ctrl, "hand") for ctrl in ctrls}
        run._batches["_tuned_restart"] = {ctrl: _tune_from(run, ctrl, "low")
                                          for ctrl in (ctrls if s.tune_restart_steps > 0 else ())}
    return run._batches["_tuned"]


def _tune_from(run: _Run, ctrl: str, start: str, loss_w_tracking: float = 0.0):
    """``tune()`` of ``ctrl``/fixed from the hand gains (``start="hand"``: ``tune_steps``
    at ``tune_lr``) or from hand ÷ ``tune_restart_div`` (``"low"``: ``tune_restart_steps``
    at ``tune_restart_lr``); same seeds for every call."""
    s = run.s
    base = run.scenario(f"{ctrl}/fixed")
    names = _tune.default_gains(base)
    sc = base.replace(loss_w_tracking=float(loss_w_tracking)) if loss_w_tracking else base
    if start == "low":
        sc = with_gains(sc, {n: np.asarray(_tune.get_path(base, n)) / s.tune_restart_div for n in names})
    steps, lr = (s.tune_steps, s.tune_lr) if start == "hand" else (s.tune_restart_steps, s.tune_restart_lr)
    loss = " on contour + tracking" if loss_w_tracking else ""
    run.status(f"tuning {ctrl}{loss} ({start} start, {steps} steps × {s.tune_seeds} seeds)")
    return _tune.tune(_replicate_gains(sc, names), steps=steps, n_seeds=s.tune_seeds, val_seeds=s.tune_val, lr=lr,
                      test_seeds=s.tune_val, val_every=max(1, steps // 6), seed=TUNE_SEED, progress=run.progress)


def _tracking_weighted(run: _Run) -> dict | None:
    """Both controllers tuned on contour RMS + w × tracking RMS from the hand gains, and
    the SMC also from the low start; evaluated on the evaluation seeds."""
    s = run.s
    if s.tune_tracking_w <= 0 or s.tune_steps <= 0:
        return None
    out = {"setup": f"loss = contour RMS + {s.tune_tracking_w:g} × tracking RMS (lap 2), otherwise as above; "
                    f"hand start {s.tune_steps} steps (lr {s.tune_lr:g}), low start (hand ÷ {s.tune_restart_div:g}) "
                    f"{s.tune_restart_steps} steps (lr {s.tune_restart_lr:g})", "runs": {}}
    batches = {}
    runs = [("pi", "hand"), ("smc_tanh", "hand")] + ([("smc_tanh", "low")] if s.tune_restart_steps > 0 else [])
    for ctrl, start in runs:
        r = _tune_from(run, ctrl, start, loss_w_tracking=s.tune_tracking_w)
        b = run.batch(f"tuned (contour+tracking, {start} start) {ctrl}/fixed",
                      lambda r=r, ctrl=ctrl: (_tuned_scenario(run, ctrl, r.gains_after), f"{ctrl}/fixed"))
        batches[(ctrl, start)] = b
        w = s.tune_tracking_w
        out["runs"][f"{ctrl}/{start}"] = {"gains_tuned": _gains_jsonable(r.gains_after), "best_step": r.best_step,
                                          "val_best": _best_val(r), "wall_s": r.wall_s, "tuned": summarize(b),
                                          "loss": ci95(np.asarray(b.m["contour_rms"]) + w * np.asarray(b.m["tracking_rms"]))}
    smc = batches[("smc_tanh", "hand")]
    if ("smc_tanh", "low") in batches and out["runs"]["smc_tanh/low"]["val_best"] < out["runs"]["smc_tanh/hand"]["val_best"]:
        smc = batches[("smc_tanh", "low")]
        out["smc_kept"] = "low"
    else:
        out["smc_kept"] = "hand"
    out["smc_minus_pi"] = {k: paired(smc.m[k], batches[("pi", "hand")].m[k]) for k in CATEGORIES + ("contour_rms",
                                                                                                     "tracking_rms")}
    out["verdicts"] = {k: verdict(out["smc_minus_pi"][k]) for k in CATEGORIES}
    return out


def _best_val(r) -> float:
    v = np.asarray(r.history["val_loss"], dtype=np.float64)
    return float(np.nanmin(v)) if v.size and np.isfinite(v).any() else float("inf")


def _multistart(run: _Run, tuned: dict, tb: dict) -> dict | None:
    """The fair comparison again with the better of two tuning starts per controller
    (hand gains, hand ÷ div; chosen on the tuner's validation seeds, evaluated on the
    held-out evaluation seeds), and the PI that is the linearisation of the tuned SMC."""
    restart = run._batches.get("_tuned_restart") or {}
    if not restart:
        return None
    s = run.s
    out = {"setup": f"second start: hand gains ÷ {s.tune_restart_div:g}, {s.tune_restart_steps} steps, lr "
                    f"{s.tune_restart_lr:g}, same seeds; the start with the lower best validation loss is kept "
                    f"(selection on validation seeds, numbers on the {run.s.n_main} evaluation seeds)"}
    best = {}
    for ctrl, r in restart.items():
        b = run.batch(f"tuned (low start) {ctrl}/fixed",
                      lambda r=r, ctrl=ctrl: (_tuned_scenario(run, ctrl, r.gains_after), f"{ctrl}/fixed"))
        vh, vl = _best_val(tuned[ctrl]), _best_val(r)
        sel = "low" if vl < vh else "hand"
        best[ctrl] = b if sel == "low" else tb[ctrl]
        out[ctrl] = {"gains_start": _gains_jsonable(r.gains_before), "gains_tuned": _gains_jsonable(r.gains_after),
                     "best_step": r.best_step, "wall_s": r.wall_s, "val_best_hand_start": vh,
                     "val_best_low_start": vl, "selected": sel, "tuned": summarize(b),
                     "low_minus_hand_start": {k: paired(b.m[k], tb[ctrl].m[k]) for k in CATEGORIES + ("contour_rms",)}}
    out["smc_minus_pi"] = {k: paired(best["smc_tanh"].m[k], best["pi"].m[k]) for k in CATEGORIES + ("contour_rms",
                                                                                                     "tracking_rms")}
    out["verdicts"] = {k: verdict(out["smc_minus_pi"][k]) for k in CATEGORIES}
    # PI = linearisation of the selected tuned SMC (K_p = k + K_s K_b, K_i = k K_s K_b), as for the hand gains.
    g = restart["smc_tanh"].gains_after if out["smc_tanh"]["selected"] == "low" else tuned["smc_tanh"].gains_after
    k, Ks, Kb = (np.asarray(g[n], np.float64) for n in ("smc.k", "smc.Ks", "smc.Kb"))
    lin = {"pi.Kp": k + Ks * Kb, "pi.Ki": k * Ks * Kb}
    bl = run.batch("PI = linearised tuned SMC", lambda: (with_gains(run.scenario("pi/fixed"), lin), "pi/fixed"))
    out["pi_linearised"] = {"gains": _gains_jsonable(lin), **summarize(bl),
                            "switching_vanished": bool(np.max(Ks * Kb) < 0.05 * float(np.min(k))),
                            "smc_minus_pi_lin": {kk: paired(best["smc_tanh"].m[kk], bl.m[kk])
                                                 for kk in CATEGORIES + ("contour_rms",)}}
    return out


def _replicate_gains(sc: Scenario, names: Sequence[str]) -> Scenario:
    """Gains committed to the seed mesh, replicated. tune() derives its parameters
    from them; after the first optimiser update they carry this sharding anyway,
    so starting with it avoids a second compilation of the tuner's gradient and
    evaluation functions (measured: 2 × ~20 s saved per tuning run)."""
    rep = jax.sharding.NamedSharding(_batch.seed_mesh(), jax.sharding.PartitionSpec())
    for n in names:
        sc = _tune.set_path(sc, n, jax.device_put(_tune.get_path(sc, n), rep))
    return sc


def _tuned_scenario(run: _Run, ctrl: str, gains: dict, config: str | None = None) -> Scenario:
    """``config`` (default ``ctrl/fixed``) with the tuned gains as plain (uncommitted)
    arrays, so the forward configuration compiled for the hand gains is reused."""
    return with_gains(run.scenario(config or f"{ctrl}/fixed"), {k: np.asarray(v) for k, v in gains.items()})


def _cmaes(run: _Run) -> dict:
    """The CMA-ES comparison of ``experiments/tune_vs_cmaes.py`` (its ``run(out_dir,
    quick, progress, argv)``), in its quick form on the fixed-depth SMC-tanh of the
    tuning study; a note when it is not run or not available."""
    if not run.s.cmaes:
        return {"status": "skipped", "note": f"not run at level {run.s.level!r} (full level only; or run "
                                             f"`python experiments/tune_vs_cmaes.py`)"}
    script = Path(__file__).resolve().parents[1] / "experiments" / "tune_vs_cmaes.py"
    if not script.exists():
        return {"status": "unavailable", "note": f"{script.name} not found next to the package"}
    try:
        import cma  # noqa: F401  (the optional 'experiments' extra)
    except ImportError:
        return {"status": "unavailable", "note": "the `cma` package is not installed (pip install -e '.[experiments]')"}
    try:
        spec = importlib.util.spec_from_file_location("_ibvs_tune_vs_cmaes", script)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        fn = getattr(mod, "run", None)
        if fn is None:
            return {"status": "unavailable", "note": f"{script.name} has no run(out_dir, quick, progress, argv)"}
        run.status("CMA-ES comparison")
        out = run.out / "cmaes"
        t0 = time.perf_counter()
        res = fn(str(out), quick=True, progress=run.progress, argv=("--depth", "fixed"))
        for f in res.get("figures", []):
            if f.endswith("tune_vs_cmaes.png"):
                run.add_figure("cmaes", f, "Gradient tuner vs CMA-ES on the same loss (fixed-depth SMC-tanh): "
                                           "held-out loss against training rollouts and compute time "
                                           "(experiments/tune_vs_cmaes.py, quick form).")
        keep = {k: res[k] for k in ("gradient", "timing", "comparison", "dim", "gains", "wall_s") if k in res}
        return {"status": "ok", "wall_s": time.perf_counter() - t0, "markdown": res.get("markdown", ""),
                "result": keep, "out": os.path.relpath(out, run.out)}
    except Exception as exc:
        # Not swallowed: a failed comparison fails the tuning study (and reproduce's exit status).
        raise RuntimeError(f"CMA-ES comparison (experiments/{script.name}): {type(exc).__name__}: "
                           f"{' '.join(str(exc).split())[:300]}") from exc


def study_tuning(run: _Run) -> dict:
    C = _colors()
    plt = _plt()
    tuned = _tuned(run)
    hand = {"smc_tanh": run.base("smc_tanh"), "pi": run.base("pi")}
    if not tuned:
        return {"status": "skipped", "note": f"gradient tuning is not run at level {run.s.level!r}",
                "cmaes": _cmaes(run)}
    res = {"setup": f"tune(): Adam on log-gains, lr {run.s.tune_lr:g}, clip 1, {run.s.tune_steps} steps × {run.s.tune_seeds} fresh "
                    f"training seeds per step, validation on {run.s.tune_val} seeds every "
                    f"{max(1, run.s.tune_steps // 6)} steps (best kept), loss = mean lap-2 RMS contour error, fixed "
                    f"depth, σ = 0.5 px, both controllers started from the hand gains (PI = linearised SMC) and given "
                    f"the same seeds (tune seed {TUNE_SEED}); evaluated on {run.s.n_main} held-out seeds "
                    f"(root {EVAL_SEED})"}
    tb = {}
    for ctrl, r in tuned.items():
        b = run.batch(f"tuned {ctrl}/fixed", lambda r=r, ctrl=ctrl: (_tuned_scenario(run, ctrl, r.gains_after),
                                                                      f"{ctrl}/fixed"))
        tb[ctrl] = b
        res[ctrl] = {"gains_hand": _gains_jsonable(r.gains_before), "gains_tuned": _gains_jsonable(r.gains_after),
                     "best_step": r.best_step, "steps_done": r.steps_done, "wall_s": r.wall_s,
                     "tuner_test_before": ci95(r.before.contour_rms), "tuner_test_after": ci95(r.after.contour_rms),
                     "hand": summarize(hand[ctrl]), "tuned": summarize(b),
                     "tuned_minus_hand": {k: paired(b.m[k], hand[ctrl].m[k]) for k in CATEGORIES + ("contour_rms",
                                                                                                    "tracking_rms")}}
    res["fair"] = {"smc_minus_pi_tuned": {k: paired(tb["smc_tanh"].m[k], tb["pi"].m[k])
                                          for k in CATEGORIES + ("contour_rms", "tracking_rms")}}
    res["fair"]["verdicts"] = {k: verdict(res["fair"]["smc_minus_pi_tuned"][k]) for k in CATEGORIES}
    sc = run.scenario("smc_tanh/fixed")
    cs, cp = corner_breakdown(sc, tb["smc_tanh"]), corner_breakdown(sc, tb["pi"])
    res["fair"]["corners_smc_minus_pi"] = {k: paired(cs[k], cp[k]) for k in ("contour_corner", "contour_straight")}
    res["fair"]["per_corner_smc_minus_pi"] = _per_corner(sc, tb["smc_tanh"], tb["pi"])
    ms = _multistart(run, tuned, tb)
    if ms:
        res["multistart"] = ms
    tw = _tracking_weighted(run)
    if tw:
        res["tracking_weighted"] = tw
    run.status("tuning figures")
    with _style():
        fig, ax = plt.subplots(figsize=(8, 3.8))
        for ctrl, r in tuned.items():
            col = C[ctrl]
            h = r.history
            ax.plot(np.asarray(h["step"]) + 1, h["loss"], color=col, lw=0.8, alpha=0.5,
                    label=f"{'PI' if ctrl == 'pi' else 'SMC-tanh'}: training loss (fresh seeds)")
            ax.plot(h["val_step"], h["val_loss"], "o-", color=col, ms=4, lw=1.6,
                    label=f"{'PI' if ctrl == 'pi' else 'SMC-tanh'}: validation loss (best at step {r.best_step})")
        for ctrl, r in (run._batches.get("_tuned_restart") or {}).items():
            h = r.history
            ax.plot(h["val_step"], h["val_loss"], "s--", color=C[ctrl], ms=3.5, lw=1.3,
                    label=f"{'PI' if ctrl == 'pi' else 'SMC-tanh'}: validation, start hand ÷ {run.s.tune_restart_div:g}")
        if run._batches.get("_tuned_restart"):
            import matplotlib.ticker as mticker

            ax.set_yscale("log")
            ax.yaxis.set_major_locator(mticker.FixedLocator([0.1, 0.15, 0.2, 0.3, 0.5, 1, 2, 3, 5, 10]))
            ax.yaxis.set_major_formatter(mticker.FormatStrFormatter("%g"))
            ax.yaxis.set_minor_formatter(mticker.NullFormatter())
        ax.set_xlabel("optimiser step")
        ax.set_ylabel("mean lap-2 RMS contour error (px)")
        ax.set_title("Gradient tuning of PI and SMC-tanh: same tuner, loss and seeds (fixed depth, σ = 0.5 px)")
        ax.legend()
        fig.tight_layout()
        p = _save(fig, run.fig_path("tuning_loss.png"))
    run.add_figure("tuning_loss", p, "Loss curves of the gradient tuner for PI and SMC-tanh (same loss and seeds).")
    groups = [("PI (hand)", hand["pi"], C["pi"], "//"), ("SMC-tanh (hand)", hand["smc_tanh"], C["smc_tanh"], "//"),
              ("PI (tuned)", tb["pi"], C["pi"], None), ("SMC-tanh (tuned)", tb["smc_tanh"], C["smc_tanh"], None)]
    p = _bar_figure(groups, CATEGORIES + ("contour_rms",), run.fig_path("tuned_vs_hand.png"),
                    f"Hand vs gradient-tuned gains on {tb['pi'].n} held-out seeds (fixed depth); subtitles: tuned SMC "
                    f"vs tuned PI, paired", ref=2, cmp=3)
    run.add_figure("tuned_vs_hand", p, "Hand and gradient-tuned gains of PI and SMC-tanh on held-out seeds: the fair "
                                       "version of the paper's comparison is the pair of solid bars.")
    pa = _along_path_figure(run, sc, [("PI (tuned)", tb["pi"], C["pi"], "-"),
                                      ("SMC-tanh (tuned)", tb["smc_tanh"], C["smc_tanh"], "-")],
                            run.fig_path("contour_error_along_path_tuned.png"),
                            "Where the contour error arises after fair tuning: tuned PI vs tuned SMC-tanh")
    run.add_figure("along_path_tuned", pa, "Contour error along the contour for the tuned PI and tuned SMC-tanh, "
                                           "and their paired difference.")
    res["cmaes"] = _cmaes(run)
    return res


# --------------------------------------------------------------------------- study: rates


def study_rates(run: _Run) -> dict:
    C = _colors()
    plt = _plt()
    s = run.s
    dual = run.base("smc_tanh")
    res = {"setup": "SMC-tanh (hand gains), fixed depth, σ = 0.5 px per frame. Dual rate (the paper's): camera and "
                    "visual loop 50 Hz, joint velocity PI 1 kHz (designed for a 30 Hz crossover). Single rate 50 Hz: "
                    "the joint PI also runs every 20 ms (torque held 20 ms, dynamics still integrated at 1 ms); its "
                    "gains are redesigned by the same rule for a lower crossover and the visual-loop bandwidth is "
                    "scaled, both chosen on separate selection seeds (a fair, re-tuned single-rate loop). Single "
                    "rate 1 kHz: a 1 kHz camera and visual loop (per-frame noise unchanged, so 20× more frames to "
                    "average), with 1 frame (1 ms) or 20 frames (20 ms, the dual-rate latency) of latency.",
           "dual": summarize(dual)}
    # 50 Hz single rate: grid over the joint crossover × visual gain scale (leaf changes: one compile).
    out = {"dual rate (50 Hz / 1 kHz)": dual}
    grid = []
    if s.sr50_crossover_hz and s.sr50_gain_scale:
        base = run.scenario("smc_tanh/fixed/rate=50")
        naive = run.evaluate(base, "50 Hz, dual-rate joint gains", n=s.chunk, seed=SELECT_SEED, series=False,
                             config="smc_tanh/fixed/rate=50")
        res["single50_naive"] = {"note": "joint PI gains of the 1 kHz design run at 50 Hz", **summarize(naive)}
        for fc in s.sr50_crossover_hz:
            for a in s.sr50_gain_scale:
                sc = scale_visual_gains(joint_gains_for(base, fc), a)
                b = run.evaluate(sc, f"50 Hz grid {fc} Hz × {a}", n=s.chunk, seed=SELECT_SEED, series=False)
                st = ci95(b.m["contour_rms"])
                grid.append({"crossover_hz": fc, "gain_scale": a, "contour_rms": st, "n_nonfinite": st["n_nonfinite"]})
        res["single50_grid"] = grid
        ok = [g for g in grid if g["contour_rms"]["mean"] is not None and g["n_nonfinite"] == 0]
        if ok:
            best = min(ok, key=lambda g: g["contour_rms"]["mean"])
            sc = scale_visual_gains(joint_gains_for(base, best["crossover_hz"]), best["gain_scale"])
            b50 = run.evaluate(sc, "single-rate 50 Hz (re-tuned)")
            res["single50"] = {"crossover_hz": best["crossover_hz"], "gain_scale": best["gain_scale"],
                               **summarize(b50),
                               "minus_dual": {k: paired(b50.m[k], dual.m[k]) for k in CATEGORIES + ("contour_rms",
                                                                                                     "tracking_rms")}}
            out["single 50 Hz (re-tuned)"] = b50
    else:
        res["note"] = f"single-rate loops not run at level {s.level!r}"
    def add(key, label, b):
        res[key] = {"label": label, **summarize(b),
                    "minus_dual": {k: paired(b.m[k], dual.m[k]) for k in CATEGORIES + ("contour_rms", "tracking_rms")}}
        out[label] = b

    if "single50" in res:
        res["single50"]["label"] = "single 50 Hz (re-tuned)"
    sigma = _sim.DEFAULTS["sigma_px"]
    for lat in s.sr1k_latency_steps:
        name = f"smc_tanh/fixed/rate=1k/lat={lat}"
        b = run.evaluate(run.scenario(name), f"single-rate 1 kHz, latency {lat} ms", config=name)
        add(f"single1k_lat{lat}", f"single 1 kHz, {lat} ms latency", b)
    if s.sr1k_latency_steps:
        # Control: the same noise power per second as the 50 Hz camera (σ·√20 per 1 kHz frame), so the
        # 1 kHz camera's advantage is not just averaging 20× more frames.
        lat = max(s.sr1k_latency_steps)
        sig = sigma * math.sqrt(0.02 / 0.001)
        b = run.evaluate(with_noise(run.scenario(f"smc_tanh/fixed/rate=1k/lat={lat}"), sigma_px=sig),
                         "single-rate 1 kHz, noise-equivalent")
        add(f"single1k_lat{lat}_noise_equiv", f"single 1 kHz, {lat} ms, σ = {sig:.2f} px", b)
        res[f"single1k_lat{lat}_noise_equiv"]["note"] = (
            f"σ = {sig:.2f} px per 1 kHz frame: the same noise power per second as σ = {sigma:g} px at 50 Hz")
    run.status("rates figure")
    cols = ["#1b9e77", "#7570b3", "#e7298a", "#66a61e", "#e6ab02"]
    groups = [(k, b, cols[i % len(cols)], None) for i, (k, b) in enumerate(out.items())]
    p = _bar_figure(groups, CATEGORIES, run.fig_path("rates_dual_vs_single.png"),
                    f"Dual-rate vs single-rate loops (SMC-tanh, fixed depth, {dual.n} seeds; in brackets: paired "
                    f"difference to the dual-rate loop)", rel_to=0)
    run.add_figure("rates", p, "Dual-rate (50 Hz visual / 1 kHz joint) vs single-rate loops.")
    if len(grid) > 1:
        with _style():
            fig, ax = plt.subplots(figsize=(5.2, 3.4))
            fcs, als = list(s.sr50_crossover_hz), list(s.sr50_gain_scale)
            Z = np.full((len(als), len(fcs)), np.nan)
            for g in grid:
                if g["n_nonfinite"] == 0 and g["contour_rms"]["mean"] is not None:
                    Z[als.index(g["gain_scale"]), fcs.index(g["crossover_hz"])] = g["contour_rms"]["mean"]
            from matplotlib.colors import LogNorm

            zmin = np.nanmin(Z) if np.isfinite(Z).any() else 1.0
            im = ax.imshow(Z, cmap="viridis_r", aspect="auto", origin="lower", norm=LogNorm())
            for i in range(len(als)):
                for j in range(len(fcs)):
                    z = Z[i, j]
                    bad = not np.isfinite(z) or z > UNSTABLE_FACTOR * zmin
                    ax.text(j, i, (f"unstable\n({z:.0f})" if np.isfinite(z) else "non-finite") if bad else f"{z:.2f}",
                            ha="center", va="center", fontsize=7.5,
                            color="w" if np.isfinite(z) and z > np.sqrt(zmin * np.nanmax(Z)) else "k")
            ax.set_xticks(range(len(fcs)), [f"{f:g}" for f in fcs])
            ax.set_yticks(range(len(als)), [f"{a:g}" for a in als])
            ax.set_xlabel("joint PI crossover at 50 Hz (Hz)")
            ax.set_ylabel("visual gain scale α")
            ax.grid(False)
            fig.colorbar(im, ax=ax, label="lap-2 RMS contour error (px, log)")
            ax.set_title(f"Single-rate 50 Hz: selection grid ({s.chunk} selection seeds)")
            fig.tight_layout()
            pg = _save(fig, run.fig_path("rates_single50_grid.png"))
        run.add_figure("rates_grid", pg, "Selection of the single-rate 50 Hz joint and visual gains (selection seeds).")
    return res


# --------------------------------------------------------------------------- study: robustness


def study_robustness(run: _Run) -> dict:
    C = _colors()
    plt = _plt()
    s = run.s
    tuned = _tuned(run)
    variants = {"PI (hand)": ("pi", None)}
    if "pi" in tuned:
        variants["PI (tuned)"] = ("pi", tuned["pi"].gains_after)
    variants["SMC-tanh (hand)"] = ("smc_tanh", None)
    if "smc_tanh" in tuned:
        variants["SMC-tanh (tuned)"] = ("smc_tanh", tuned["smc_tanh"].gains_after)

    def scen(ctrl, gains, config):
        return _tuned_scenario(run, ctrl, gains, config) if gains else run.scenario(config)

    sweeps = {"noise": ("image noise σ (px)", list(s.noise_px)), "delay": ("measurement delay (visual steps of 20 ms)",
                                                                         list(s.delays)),
              "focal": ("model focal length / true (μ̂/μ)", list(s.mu_scales)),
              "outliers": ("outlier probability per frame (20 px)", list(s.outlier_probs))}
    res = {"setup": f"fixed depth, {s.n_sweep} seeds per point (same seeds everywhere); defaults σ = 0.5 px, delay 1, "
                    f"μ̂/μ = 1, no outliers; tuned gains from the tuning study (tuned at the defaults)",
           "variants": {k: {"controller": c, "gains": _gains_jsonable(g) if g else "hand"} for k, (c, g) in
                        variants.items()}}
    data = {}
    for sw, (_, values) in sweeps.items():
        data[sw] = {}
        for vname, (ctrl, gains) in variants.items():
            rows = []
            for v in values:
                if sw == "delay":
                    if ctrl not in s.delay_controllers and v != _sim.DEFAULTS["delay_steps"]:
                        continue
                    config = f"{ctrl}/fixed" if v == _sim.DEFAULTS["delay_steps"] else f"{ctrl}/fixed/delay={v}"
                    sc = scen(ctrl, gains, config)
                else:
                    config = f"{ctrl}/fixed"
                    sc = scen(ctrl, gains, config)
                    sc = {"noise": lambda: with_noise(sc, sigma_px=v), "focal": lambda: with_mu_scale(sc, v),
                          "outliers": lambda: with_noise(sc, outlier_prob=v)}[sw]()
                b = run.evaluate(sc, f"{sw} {v} {vname}", n=s.n_sweep, series=False, config=config)
                rows.append({"value": v, "contour_rms": ci95(b.m["contour_rms"]), "tracking_rms":
                             ci95(b.m["tracking_rms"]), "contour_max": ci95(b.m["contour_max"]),
                             "tracking_max": ci95(b.m["tracking_max"]), "n_nonfinite": int((~b.finite).sum()),
                             "_contour_rms": b.m["contour_rms"], "_tracking_max": b.m["tracking_max"]})
            data[sw][vname] = rows
    # A point is "unstable" when its mean is over UNSTABLE_FACTOR × the best variant's at the same value
    # (e.g. the hand PI at 3 frames of delay); the figure draws it as an arrow at the top.
    for sw, d in data.items():
        for metric in ("contour_rms", "tracking_max"):
            best = {}
            for rows in d.values():
                for r in rows:
                    if r[metric]["mean"] is not None:
                        best[r["value"]] = min(best.get(r["value"], np.inf), r[metric]["mean"])
            for rows in d.values():
                for r in rows:
                    m = r[metric]["mean"]
                    r.setdefault("unstable", False)
                    if m is None or r["n_nonfinite"] or m > UNSTABLE_FACTOR * best[r["value"]]:
                        r["unstable"] = True
    res["unstable_rule"] = (f"mean over {UNSTABLE_FACTOR:g}× the best variant's at the same value, or a "
                            f"non-finite run")
    # Paired SMC − PI at each sweep point (hand and tuned pairs).
    pairs = {"hand": ("SMC-tanh (hand)", "PI (hand)"), "tuned": ("SMC-tanh (tuned)", "PI (tuned)")}
    res["smc_minus_pi"] = {}
    for sw in sweeps:
        res["smc_minus_pi"][sw] = {}
        for pname, (a, b) in pairs.items():
            if a not in data[sw] or b not in data[sw]:
                continue
            rb = {r["value"]: r for r in data[sw][b]}
            res["smc_minus_pi"][sw][pname] = [
                {"value": r["value"], "contour_rms": paired(r["_contour_rms"], rb[r["value"]]["_contour_rms"]),
                 "tracking_max": paired(r["_tracking_max"], rb[r["value"]]["_tracking_max"]),
                 "unstable": [n for n, x in ((a, r), (b, rb[r["value"]])) if x["unstable"]]}
                for r in data[sw][a] if r["value"] in rb]
    res["sweeps"] = {sw: {vn: [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
                          for vn, rows in d.items()} for sw, d in data.items()}
    run.status("robustness figure")
    style = {"PI (hand)": (C["pi"], "--", "o", "none"), "SMC-tanh (hand)": (C["smc_tanh"], "--", "s", "none"),
             "PI (tuned)": (C["pi"], "-", "o", None), "SMC-tanh (tuned)": (C["smc_tanh"], "-", "s", None)}
    with _style():
        fig, axes = plt.subplots(2, 4, figsize=(15, 6.4), squeeze=False)
        for j, (sw, (xlabel, _)) in enumerate(sweeps.items()):
            for i, metric in enumerate(("contour_rms", "tracking_max")):
                ax = axes[i, j]
                top = max([r[metric]["mean"] for rows in data[sw].values() for r in rows
                           if r[metric]["mean"] is not None and not r["unstable"]] or [1.0])
                for vname, rows in data[sw].items():
                    col, ls, mk, mfc = style[vname]
                    ok = [r for r in rows if r[metric]["mean"] is not None and not r["unstable"]]
                    if ok:
                        ax.errorbar([r["value"] for r in ok], [r[metric]["mean"] for r in ok],
                                    yerr=[r[metric]["ci95"] or 0 for r in ok], color=col, ls=ls, marker=mk,
                                    mfc=mfc or col, ms=4.5, lw=1.3, capsize=2.5, label=vname)
                    for r in rows:
                        if r["unstable"]:
                            val = r[metric]["mean"]
                            ax.annotate(f"{vname}: unstable\n({val:.0f} px)" if val is not None else
                                        f"{vname}: non-finite", xy=(r["value"], top * 1.12),
                                        xytext=(r["value"], top * 0.9), ha="right", fontsize=7, color=col,
                                        arrowprops=dict(arrowstyle="->", color=col, lw=1))
                ax.set_xlabel(xlabel)
                ax.set_ylabel(f"{LABELS[metric]} (px)")
                if metric == "tracking_max" and sw == "outliers":
                    import matplotlib.ticker as mticker

                    ax.set_yscale("log")
                    # A 1-2-5 ladder: matplotlib's default minor labels overlap near each decade.
                    ax.yaxis.set_major_locator(mticker.FixedLocator([0.5, 1, 2, 5, 10, 20, 50, 100, 200]))
                    ax.yaxis.set_major_formatter(mticker.FormatStrFormatter("%g"))
                    ax.yaxis.set_minor_formatter(mticker.NullFormatter())
                    ax.set_ylim(top=top * 1.4)
                else:
                    ax.set_ylim(top=top * 1.15)
        axes[0, 0].legend(loc="upper left")
        fig.suptitle(f"Robustness, fixed depth, {s.n_sweep} seeds per point (mean ± 95 % CI); top: lap-2 RMS contour "
                     f"error, bottom: lap-2 max tracking error", fontsize=10.5)
        fig.tight_layout()
        p = _save(fig, run.fig_path("robustness.png"))
    run.add_figure("robustness", p, "Robustness sweeps over image noise, measurement delay, focal-length error and "
                                    "outliers for hand and tuned PI and SMC-tanh.")
    return res


_STUDY_FNS = {"pi_vs_smc": study_pi_vs_smc, "observer": study_observer, "camera_view": study_camera_view,
              "tuning": study_tuning, "rates": study_rates, "robustness": study_robustness}


# --------------------------------------------------------------------------- claims and report


def claims(results: dict) -> list:
    """Verdicts on the paper's claims from the studies that ran."""
    out = []
    st = results.get("pi_vs_smc")
    if st:
        v = st["verdicts"]
        out.append({"id": "smc_beats_pi", "claim": "SMC outperforms the PI visual-loop controller in all categories "
                                                   "(Fig. 8: tracking and contour error, mean and max), fixed depth",
                    "condition": "hand gains, PI = linearised SMC", "verdict": claim_verdict(v), "per_category": v,
                    "numbers": {k: st["smc_minus_pi"][k] for k in CATEGORIES}})
        cd = st["corners"]["smc_minus_pi"]
        rc, rs = cd["contour_corner"].get("rel_pct"), cd["contour_straight"].get("rel_pct")
        pc = st["corners"].get("per_corner_smc_minus_pi", [])
        per = {}
        for c in pc:
            per[f"corner {c['corner']} (r = {c['radius_px']:.0f} px)"] = verdict(c["a_minus_b"])
            per[f"corner {c['corner']} error peak"] = verdict(c["peak_a_minus_b"])
        out.append({"id": "smc_better_at_corners", "claim": "SMC yields a significantly smaller contour error around "
                                                            "the portion of the contour with large curvature "
                                                            "(Fig. 6/7)",
                    "condition": "hand gains; every corner (radius < 40 px) separately",
                    "verdict": claim_verdict(per) if per else {"better": "holds", "tie": "does not hold",
                                                               "worse": "does not hold", "n/a": "n/a"}[
                        verdict(cd["contour_corner"])],
                    "per_category": per, "per_corner": pc,
                    "advantage_larger_at_corners": bool(rc is not None and rs is not None and rc < rs),
                    "numbers": cd})
    tu = results.get("tuning") or {}
    for key, diff, cid, claim, cond in (
            ("fair", "smc_minus_pi_tuned", "smc_beats_pi_fair",
             "SMC outperforms PI in all categories — when both are tuned by the same gradient tuner on the same "
             "loss and seeds", "tuned gains, held-out seeds"),
            ("multistart", "smc_minus_pi", "smc_beats_pi_fair_multistart",
             "(the same, each controller tuned from two starts, the better kept on validation seeds)",
             "tuned gains, best of 2 starts, held-out seeds"),
            ("tracking_weighted", "smc_minus_pi", "smc_beats_pi_fair_tracking_loss",
             "(the same, both tuned on contour + tracking error)",
             "tuned gains (loss with a tracking term), held-out seeds")):
        if key in tu:
            v = tu[key]["verdicts"]
            out.append({"id": cid, "claim": claim, "condition": cond, "verdict": claim_verdict(v), "per_category": v,
                        "numbers": {k: tu[key][diff][k] for k in CATEGORIES}})
    ob = results.get("observer")
    if ob:
        v = ob["verdicts"]
        d = ob["observer_minus_fixed"]
        rel = {k: d[k]["rel_pct"] for k in CATEGORIES if d[k]["rel_pct"] is not None}
        track_gain = -np.mean([rel.get("tracking_mean", np.nan), rel.get("tracking_max", np.nan)])
        cont_gain = -np.mean([rel.get("contour_mean", np.nan), rel.get("contour_max", np.nan)])
        overall = claim_verdict(v)
        mainly_tracking = bool(np.isfinite(track_gain) and np.isfinite(cont_gain) and track_gain > cont_gain)
        out.append({"id": "observer_beats_fixed", "claim": "the depth observer slightly outperforms the fixed depth, "
                                                           "especially in the tracking error (Fig. 11)",
                    "condition": "SMC-tanh hand gains, σ = 0.5 px", "verdict": overall, "per_category": v,
                    "mainly_tracking": mainly_tracking,
                    "mean_improvement_pct": {"tracking": float(track_gain), "contour": float(cont_gain)},
                    "noise_free_per_category": {k: verdict(ob["noise_free"]["observer_minus_fixed"][k])
                                                for k in CATEGORIES},
                    "numbers": {k: d[k] for k in CATEGORIES}})
        cg = ob.get("controls", {}).get("observer_gain085")
        if cg:
            dg = cg["minus_fixed"]
            vg = {k: verdict(dg[k]) for k in CATEGORIES}
            out.append({"id": "observer_beats_fixed_equal_gain",
                        "claim": "(the same, at equal effective feedback gain: observer with k, K_s × 0.85)",
                        "condition": "SMC-tanh, σ = 0.5 px", "verdict": claim_verdict(vg), "per_category": vg,
                        "numbers": {k: dg[k] for k in CATEGORIES}})
        d0 = ob["noise_free"]["observer_minus_fixed"]
        v0 = {k: verdict(d0[k]) for k in CATEGORIES}
        out.append({"id": "observer_beats_fixed_noise_free", "claim": "(the same, without image noise)",
                    "condition": "SMC-tanh hand gains, σ = 0", "verdict": claim_verdict(v0), "per_category": v0,
                    "numbers": {k: d0[k] for k in CATEGORIES}})
    return out


def _versions() -> dict:
    import importlib.metadata as md

    from . import __version__

    v = {"ibvs_jax": __version__, "python": platform.python_version(), "platform": platform.platform(),
         "cpu_count": os.cpu_count(), "devices": [str(d) for d in jax.devices()],
         "x64": bool(jax.config.jax_enable_x64)}
    for pkg in ("jax", "jaxlib", "numpy", "scipy", "optax", "matplotlib", "opencv-python-headless", "pillow"):
        try:
            v[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            v[pkg] = None
    try:
        v["git_commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).parent,
                                         capture_output=True, text=True, timeout=5).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        v["git_commit"] = None
    return v


def _strip(x):
    """Drop per-seed arrays (keys starting with '_') from nested results."""
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def _img(figs, key):
    f = figs.get(key)
    return f"![{f['caption']}]({f['path']})\n\n*{f['caption']}*\n" if f else ""


def _per_corner_table(rows: list, b_label: str, a_label: str) -> str:
    out = []
    for r in rows:
        for part, (ka, kb, kd) in (("whole corner", ("a", "b", "a_minus_b")),
                                   (f"error peak (at {r['peak_arc_px']:.0f} px)",
                                    ("peak_a", "peak_b", "peak_a_minus_b"))):
            out.append([f"{r['corner']}", f"{r['arc_px']:.0f}", f"{r['radius_px']:.0f}", part, _fmt(r[kb]),
                        _fmt(r[ka]), _fmt_diff(r[kd]), verdict(r[kd])])
    return (_table(out, ["corner", "sharpest at arc (px)", "min radius (px)", "window", b_label, a_label,
                         f"{a_label} − {b_label}", f"{a_label} is"])
            + f"\nWindows: whole corner = {CORNER_BEFORE_PX:.0f} px before to {CORNER_AFTER_PX:.0f} px after the "
              f"portion with radius < {CORNER_RADIUS_PX:.0f} px; error peak = ±{PEAK_HALF_PX:.0f} px around the "
              f"largest seed-mean contour error in the corner (both configurations averaged: the same window for "
              f"both).\n")


def _table(rows: list, header: Sequence[str]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def render_report(doc: dict) -> str:
    """report.md from the results document (pure: also used by tests)."""
    R = doc["studies"]
    figs = doc["figures"]
    meta = doc["meta"]
    L = []
    L.append(f"# ibvs_jax: reproduction of *Dynamic performance improvement of direct image-based visual servoing in "
             f"contour following* — and beyond\n")
    L.append(f"Level **{meta['level']}**, {meta['runtime_s']:.0f} s on {meta['versions']['cpu_count']} CPU cores "
             f"({len(meta['versions']['devices'])} XLA devices), float{'64' if meta['versions']['x64'] else '32'}. "
             f"Built-in default object (1040 px lap, 60 px/s, 2 laps, metrics on lap 2). "
             f"All numbers: mean ± 95 % CI (Student t) over seeds; comparisons are *paired* (same noise seeds for "
             f"every configuration).\n")
    if meta.get("failed"):
        L.append("> **Failed studies** (their sections are missing; `reproduce` exited with status 1): "
                 + "; ".join(f"`{k}`: {v}" for k, v in meta["failed"].items()) + "\n")
    if meta["level"] != "full":
        L.append(f"> **Note:** this is the `{meta['level']}` level (fewer seeds, shorter studies); run "
                 f"`ibvs-jax reproduce --out DIR` for the full numbers.\n")
    L.append("## Verdicts on the paper's claims\n")
    rows = []
    for c in doc["claims"]:
        nums = c.get("numbers", {})
        if c["id"] == "smc_better_at_corners":
            detail = "; ".join(f"corner at {p['arc_px']:.0f} px (radius {p['radius_px']:.0f} px): "
                               f"{p['a_minus_b']['rel_pct']:+.1f} % ± {p['a_minus_b']['rel_ci95_pct']:.1f} % "
                               f"(error peak {p['peak_a_minus_b']['rel_pct']:+.1f} % ± "
                               f"{p['peak_a_minus_b']['rel_ci95_pct']:.1f} %)"
                               for p in c.get("per_corner", []) if p["a_minus_b"]["rel_pct"] is not None)
            detail += (f"; all corners together {nums['contour_corner']['rel_pct']:+.1f} %, elsewhere "
                       f"{nums['contour_straight']['rel_pct']:+.1f} %")
        elif c["id"] == "observer_beats_fixed":
            detail = "; ".join(f"{LABELS[k]}: {nums[k]['rel_pct']:+.1f} % ± {nums[k]['rel_ci95_pct']:.1f} %"
                               for k in CATEGORIES if nums.get(k) and nums[k]["rel_pct"] is not None)
            detail += (f"; mean improvement: tracking {c['mean_improvement_pct']['tracking']:+.1f} %, contour "
                       f"{c['mean_improvement_pct']['contour']:+.1f} % (mainly in tracking: "
                       f"{'yes' if c['mainly_tracking'] else 'no'})")
        else:
            detail = "; ".join(f"{LABELS[k]}: {nums[k]['rel_pct']:+.1f} % ± {nums[k]['rel_ci95_pct']:.1f} %"
                               for k in CATEGORIES if nums.get(k) and nums[k]["rel_pct"] is not None)
        rows.append([c["claim"], c["condition"], f"**{c['verdict']}**", detail])
    L.append(_table(rows, ["claim", "condition", "verdict here", "paired difference (negative = SMC / observer "
                                                                  "better)"]))
    L.append("Verdict rules: per category, *better* when the paired 95 % CI of the difference lies below 0, *worse* "
             "above, *tie* otherwise; a claim **holds** when better in every category, **partly** when better in some "
             "and never worse, **mixed** when better in some and worse in others, **does not hold** when better in "
             "none.\n")

    def metric_rows(groups: dict, keys=CATEGORIES + ("tracking_rms", "contour_rms")):
        return [[LABELS[k]] + [_fmt(g[k]) for g in groups.values()] for k in keys]

    if "pi_vs_smc" in R:
        st = R["pi_vs_smc"]
        L.append("## PI vs SMC-tanh, fixed depth (Fig. 6, 7, 8)\n")
        L.append(f"Setup: {st['setup']}. Gains: SMC {_fmt_gains(st['gains']['smc'])}; PI "
                 f"{_fmt_gains(st['gains']['pi'])}. "
                 f"{st['smc']['n_seeds']} seeds (the paper: 10 runs).\n")
        L.append(_img(figs, "fig6") + "\n" + _img(figs, "fig7"))
        L.append(_img(figs, "fig8"))
        L.append(_table(metric_rows({"PI": st["pi"], "SMC-tanh": st["smc"]}) ,
                        ["lap 2 (px)", "PI", "SMC-tanh"]))
        L.append("Paired difference SMC − PI:\n")
        L.append(_table([[LABELS[k], _fmt_diff(st["smc_minus_pi"][k]), st["verdicts"].get(k, "")]
                         for k in CATEGORIES], ["", "SMC − PI", "SMC is"]))
        co = st["corners"]
        L.append(f"Where: {co['definition']} ({100 * co['fraction_near_corner']:.0f} % of lap 2).\n")
        L.append(_table([[k.replace("_", " "), _fmt(co["pi"][k]), _fmt(co["smc"][k]), _fmt_diff(co["smc_minus_pi"][k])]
                         for k in ("contour_corner", "contour_straight", "tracking_corner", "tracking_straight")],
                        ["mean error (px)", "PI", "SMC-tanh", "SMC − PI"]))
        if co.get("per_corner_smc_minus_pi"):
            L.append("Per corner (lap-2 mean contour error near each corner region):\n")
            L.append(_per_corner_table(co["per_corner_smc_minus_pi"], "PI", "SMC-tanh"))
        L.append(_img(figs, "along_path"))
    if "observer" in R:
        ob = R["observer"]
        L.append("## Fixed depth vs depth observer, SMC-tanh (Fig. 9, 10, 11)\n")
        L.append(f"Setup: {ob['setup']}.\n")
        L.append(_img(figs, "fig9") + "\n" + _img(figs, "fig10") + "\n" + _img(figs, "fig11"))
        L.append(_table(metric_rows({"fixed depth": ob["fixed"], "observer": ob["observer"]}),
                        ["lap 2 (px)", "fixed depth", "observer"]))
        L.append(_table([[LABELS[k], _fmt_diff(ob["observer_minus_fixed"][k]), ob["verdicts"][k],
                          _fmt_diff(ob["noise_free"]["observer_minus_fixed"][k])] for k in CATEGORIES],
                        ["", "observer − fixed (σ = 0.5 px)", "observer is", "observer − fixed, noise-free"]))
        co = ob.get("controls")
        if co:
            L.append("Controls (same seeds): a fixed depth that is short by 15 % also scales the command by ≈ 0.85, "
                     "i.e. lowers the loop gain, which amplifies the image noise less.\n")
            L.append(_table([[LABELS[k], _fmt(ob["fixed"][k]), _fmt(ob["observer"][k]),
                              _fmt(co["fixed_calibrated"][k]), _fmt(co["observer_gain085"][k]),
                              _fmt_diff(co["observer_gain085"]["minus_fixed"][k])] for k in CATEGORIES],
                            ["lap 2 (px)", "fixed 0.85 Z", "observer", "fixed, calibrated",
                             "observer, k & K_s × 0.85", "observer ×0.85 − fixed 0.85 Z"]))
        L.append(f"Noise-free runs: {ob['noise_free']['note']}.\n")
        d = ob["depth"]
        L.append(f"Depth: true tip depth on lap 2 {d['true_depth_lap2_m']['min']:.3f}–{d['true_depth_lap2_m']['max']:.3f}"
                 f" m; fixed value {d['fixed_depth_m']:.3f} m (relative error {100 * d['fixed_rel_err_lap2']['mean']:.1f}"
                 f" % on lap 2); observer relative error on lap 2 {100 * d['observer_rel_err_lap2']['mean']:.2f} ± "
                 f"{100 * d['observer_rel_err_lap2']['ci95']:.2f} %, at the end of lap 2 "
                 f"{100 * d['observer_rel_err_end_lap2']['mean']:.2f} %.\n")
        L.append(_img(figs, "depth"))
    if "camera_view" in R:
        cv = R["camera_view"]
        L.append("## Camera view (Fig. 12)\n")
        L.append(_img(figs, "fig12"))
        if "gif" in figs:
            L.append(f"Animation: [{figs['gif']['path']}]({figs['gif']['path']}) — {figs['gif']['caption']} "
                     f"({cv['gif_bytes'] / 1e6:.1f} MB).\n")
    if "tuning" in R:
        tu = R["tuning"]
        L.append("## Tuned vs hand gains; the fair PI vs SMC comparison\n")
        if tu.get("status") == "skipped":
            L.append(f"{tu['note']}.\n")
        else:
            L.append(f"Setup: {tu['setup']}.\n")
            L.append(_img(figs, "tuning_loss") + "\n" + _img(figs, "tuned_vs_hand"))
            rows = []
            for ctrl, lab in (("pi", "PI"), ("smc_tanh", "SMC-tanh")):
                t = tu[ctrl]
                rows.append([lab, _fmt_gains(t["gains_hand"]), _fmt_gains(t["gains_tuned"]), t["best_step"],
                             _fmt(t["hand"]["contour_rms"]), _fmt(t["tuned"]["contour_rms"]),
                             _fmt_diff(t["tuned_minus_hand"]["contour_rms"])])
            L.append(_table(rows, ["", "hand gains", "tuned gains", "best step", "contour RMS, hand",
                                   "contour RMS, tuned", "tuned − hand (held-out, paired)"]))
            fair = tu["fair"]
            L.append("Tuned SMC-tanh − tuned PI (held-out seeds):\n")
            L.append(_table([[LABELS[k], _fmt_diff(fair["smc_minus_pi_tuned"][k]), fair["verdicts"].get(k, "")]
                             for k in CATEGORIES + ("contour_rms", "tracking_rms")], ["", "SMC − PI (tuned)",
                                                                                       "SMC is"]))
            L.append(f"Near corners: {_fmt_diff(fair['corners_smc_minus_pi']['contour_corner'])}; elsewhere: "
                     f"{_fmt_diff(fair['corners_smc_minus_pi']['contour_straight'])}.\n")
            if fair.get("per_corner_smc_minus_pi"):
                L.append(_per_corner_table(fair["per_corner_smc_minus_pi"], "PI (tuned)", "SMC-tanh (tuned)"))
            L.append(_img(figs, "along_path_tuned"))
            ms = tu.get("multistart")
            if ms:
                L.append("#### A second tuning start (is the hand-start optimum the best one?)\n")
                L.append(f"Setup: {ms['setup']}.\n")
                rows = []
                for ctrl, lab in (("pi", "PI"), ("smc_tanh", "SMC-tanh")):
                    t = ms[ctrl]
                    rows.append([lab, _fmt_gains(t["gains_start"]), _fmt_gains(t["gains_tuned"]),
                                 f"{t['val_best_hand_start']:.4f} / {t['val_best_low_start']:.4f}", t["selected"],
                                 _fmt(t["tuned"]["contour_rms"]), _fmt(t["tuned"]["tracking_max"]),
                                 _fmt_diff(t["low_minus_hand_start"]["contour_rms"])])
                L.append(_table(rows, ["", "low start", "tuned from it", "best val loss: hand / low start",
                                       "kept", "contour RMS (low start)", "tracking max (low start)",
                                       "low − hand start, contour RMS"]))
                L.append("Best of the two starts, SMC-tanh − PI (held-out seeds):\n")
                L.append(_table([[LABELS[k], _fmt_diff(ms["smc_minus_pi"][k]), ms["verdicts"].get(k, "")]
                                 for k in CATEGORIES + ("contour_rms", "tracking_rms")], ["", "SMC − PI", "SMC is"]))
                pl = ms["pi_linearised"]
                L.append(f"The PI that is the linearisation of the kept SMC ({_fmt_gains(pl['gains'])}): contour RMS "
                         f"{_fmt(pl['contour_rms'])}, tracking max {_fmt(pl['tracking_max'])}; SMC − this PI, contour "
                         f"RMS: {_fmt_diff(pl['smc_minus_pi_lin']['contour_rms'])}."
                         + (" The kept SMC's switching term has (nearly) vanished (max K_s K_b < 5 % of k): its "
                            "linearised PI is the same controller, so the SMC − PI verdict above measures which "
                            "parametrisation the gradient tuner takes to the better basin, not sliding mode vs PI."
                            if pl.get("switching_vanished") else "") + "\n")
            tw = tu.get("tracking_weighted")
            if tw:
                L.append("#### Tuned on contour + tracking error\n")
                L.append(f"Setup: {tw['setup']}.\n")
                rows = []
                for key, t in tw["runs"].items():
                    ctrl, start = key.split("/")
                    rows.append([f"{'PI' if ctrl == 'pi' else 'SMC-tanh'}, {start} start", _fmt_gains(t["gains_tuned"]),
                                 f"{t['val_best']:.4f}", _fmt(t["loss"]), _fmt(t["tuned"]["contour_rms"]),
                                 _fmt(t["tuned"]["tracking_rms"]), _fmt(t["tuned"]["tracking_max"])])
                L.append(_table(rows, ["", "tuned gains", "best val loss", "loss (held-out)", "contour RMS",
                                       "tracking RMS", "tracking max"]))
                L.append(f"SMC-tanh ({tw['smc_kept']} start, chosen on validation) − PI, both tuned on this loss:\n")
                L.append(_table([[LABELS[k], _fmt_diff(tw["smc_minus_pi"][k]), tw["verdicts"].get(k, "")]
                                 for k in CATEGORIES + ("contour_rms", "tracking_rms")], ["", "SMC − PI", "SMC is"]))
        cm = tu.get("cmaes", {})
        L.append("### Gradient tuner vs CMA-ES\n")
        L.append(f"Status: **{cm.get('status', 'n/a')}**" + (f" — {cm['note']}" if cm.get("note") else "") + ".\n")
        if cm.get("status") == "ok":
            L.append(_img(figs, "cmaes"))
            md = cm.get("markdown", "")
            md = "\n".join(("###" + ln) if ln.startswith("# ") else ln for ln in md.splitlines())
            L.append(md + f"\n\n(Full output in `{cm['out']}/`; {cm['wall_s']:.0f} s.)\n")
    if "rates" in R:
        ra = R["rates"]
        L.append("## Beyond the paper: dual-rate vs single-rate loops\n")
        L.append(f"{ra['setup']}\n")
        L.append(_img(figs, "rates") + "\n" + _img(figs, "rates_grid"))
        groups = {"dual-rate": ra["dual"]}
        variants = [k for k, v in ra.items() if isinstance(v, dict) and "label" in v and "minus_dual" in v]
        for k in variants:
            lab = ra[k]["label"]
            if k == "single50":
                lab += f": joint {ra[k]['crossover_hz']:g} Hz, α = {ra[k]['gain_scale']:g}"
            groups[lab] = ra[k]
        L.append(_table(metric_rows(groups), ["lap 2 (px)"] + list(groups)))
        nv = ra.get("single50_naive")
        if nv:
            L.append(f"Single rate at 50 Hz with the 1 kHz joint gains unchanged: {nv['n_nonfinite']} of "
                     f"{nv['n_seeds']} runs non-finite; contour RMS {_fmt(nv['contour_rms'])} px.\n")
        if ra.get("note"):
            L.append(f"{ra['note']}.\n")
        for k in variants:
            L.append(f"* {ra[k]['label']} − dual-rate: contour RMS {_fmt_diff(ra[k]['minus_dual']['contour_rms'])}; "
                     f"tracking max {_fmt_diff(ra[k]['minus_dual']['tracking_max'])}"
                     + (f" ({ra[k]['note']})" if ra[k].get("note") else "") + "\n")
        L.append("\n")
    if "robustness" in R:
        rb = R["robustness"]
        L.append("## Beyond the paper: robustness (noise, delay, focal length, outliers)\n")
        L.append(f"Setup: {rb['setup']}.\n")
        L.append(_img(figs, "robustness"))
        for sw, d in rb["sweeps"].items():
            vals = sorted({r["value"] for rows in d.values() for r in rows})
            rows = [[vn] + [next((_fmt(r["contour_rms"]) + (" (unstable)" if r.get("unstable") else "")
                                  for r in rows_ if r["value"] == v), "—") for v in vals]
                    for vn, rows_ in d.items()]
            L.append(f"**{sw}** — lap-2 RMS contour error (px):\n")
            L.append(_table(rows, ["", *[f"{v:g}" for v in vals]]))
            for pname, lst in rb["smc_minus_pi"].get(sw, {}).items():
                L.append(f"SMC − PI ({pname}), contour RMS: " + "; ".join(
                    f"{r['value']:g}: {r['contour_rms']['rel_pct']:+.1f} % ({verdict(r['contour_rms'])}"
                    + (f"; unstable: {', '.join(r['unstable'])}" if r.get("unstable") else "") + ")"
                    for r in lst if r["contour_rms"]["rel_pct"] is not None) + "\n")
            L.append("\n")
    L.append("## Seeds, versions, runtime\n")
    L.append(f"* Evaluation seeds: `ibvs_jax.seed_keys({EVAL_SEED}, n)` for every configuration (paired); selection "
             f"seeds `seed_keys({SELECT_SEED}, n)`; tuner `tune(seed={TUNE_SEED})` (its training / validation / test "
             f"streams).\n")
    L.append(f"* Settings: `{json.dumps(meta['settings'])}`\n")
    L.append(f"* Versions: `{json.dumps(meta['versions'])}`\n")
    L.append(f"* Static configurations compiled for the forward runs: {len(meta['configs'])} "
             f"(`{', '.join(sorted(meta['configs']))}`).\n")
    L.append("* Runtime per study (s): " + ", ".join(f"{k} {v:.0f}" for k, v in meta["timings"].items())
             + f"; total {meta['runtime_s']:.0f} s.\n")
    for n in meta.get("notes", []):
        L.append(f"* {n}\n")
    return "\n".join(L)


# --------------------------------------------------------------------------- entry points


def run(out_dir, quick: bool = False, progress: bool = True, *, level: str | None = None,
        studies: Sequence[str] | None = None) -> dict:
    """Run the studies, write ``figures/*.png``, ``results.json`` and ``report.md`` into ``out_dir``.

    Args:
      out_dir: output directory (created).
      quick: the ``quick`` level (fewer seeds, shorter studies).
      progress: tqdm progress bar over the studies (to stderr).
      level: ``"full"``, ``"quick"`` or ``"smoke"`` (overrides ``quick``).
      studies: subset of :data:`STUDIES` (default: all), run in that order.
    Returns:
      The results document (also written to ``results.json``): ``meta``,
      ``studies``, ``claims``, ``figures``.
    """
    level = level or ("quick" if quick else "full")
    if level not in LEVELS:
        raise ValueError(f"level must be one of {sorted(LEVELS)}; got {level!r}.")
    names = list(STUDIES if studies is None else studies)
    unknown = [s for s in names if s not in _STUDY_FNS]
    if unknown:
        raise ValueError(f"unknown study name(s) {unknown}; valid: {', '.join(STUDIES)}.")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir must be a directory; {os.fspath(out)!r} is a file.")
    out.mkdir(parents=True, exist_ok=True)
    r = _Run(out, LEVELS[level], progress)
    t_start = time.perf_counter()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(names), desc=f"reproduce ({level})", unit="study", file=sys.stderr)
        r._bar = bar
    failed = {}
    try:
        for name in names:
            if bar is not None:
                bar.set_description(f"reproduce ({level}): {name}")
            t0 = time.perf_counter()
            try:
                r.results[name] = _STUDY_FNS[name](r)
            except Exception as exc:  # noqa: BLE001  (recorded, the other studies still run; re-raised below)
                if os.environ.get("IBVS_JAX_DEBUG"):
                    raise
                failed[name] = f"{type(exc).__name__}: {' '.join(str(exc).split())[:400]}"
                r.results.pop(name, None)
            r.timings[name] = time.perf_counter() - t0
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    doc = {
        "meta": {"level": level, "settings": dataclasses.asdict(r.s), "runtime_s": time.perf_counter() - t_start,
                 "timings": r.timings, "versions": _versions(), "configs": sorted(r.configs),
                 "seeds": {"eval": EVAL_SEED, "select": SELECT_SEED, "tune": TUNE_SEED}, "notes": r.notes,
                 "studies": names, "failed": failed},
        "studies": _strip(r.results),
        "figures": r.figures,
    }
    doc["claims"] = claims(doc["studies"])
    doc = _io.to_jsonable(doc)
    _io.write_json(out / "results.json", doc)
    text = render_report(doc)
    with _io.atomic_path(out / "report.md", ".md") as tmp:
        Path(tmp).write_text(text)
    if failed:
        raise StudyError(failed, out)
    return doc


class StudyError(RuntimeError):
    """One or more studies failed; the others' results, ``results.json`` and
    ``report.md`` are on disk (``meta.failed`` names the failures)."""

    def __init__(self, failed: dict, out):
        self.failed = dict(failed)
        first, msg = next(iter(self.failed.items()))
        more = f" (and {len(self.failed) - 1} more: {', '.join(list(self.failed)[1:])})" if len(self.failed) > 1 else ""
        super().__init__(f"study {first!r} failed: {msg}{more}; the other studies' results are in "
                         f"{os.fspath(Path(out) / 'results.json')}")


def _summary_line(doc: dict) -> str:
    parts = [f"{c['id']}: {c['verdict']}" for c in doc["claims"]]
    return "; ".join(parts)


def cli(args) -> int:
    """``ibvs-jax reproduce`` (devices already set up by :func:`ibvs_jax.cli.main`)."""
    level = getattr(args, "level", None) or ("quick" if args.quick else "full")
    _runtime.enable_compile_cache()
    try:
        doc = run(args.out, level=level, progress=not args.json, studies=getattr(args, "studies", None))
    except StudyError as exc:
        sys.stderr.write(f"ibvs-jax reproduce: error: {' '.join(str(exc).split())}\n")
        return 1
    if args.json:
        print(json.dumps({"claims": doc["claims"], "meta": doc["meta"], "report": str(Path(args.out) / "report.md")}))
    else:
        print(f"reproduce ({level}): {doc['meta']['runtime_s']:.0f} s; report: {Path(args.out) / 'report.md'}",
              file=sys.stderr)
        print(f"  {_summary_line(doc)}", file=sys.stderr)
    return 0


def main(argv=None, study: str | None = None, name: str | None = None) -> int:
    """Stand-alone entry point: ``python -m ibvs_jax.reproduce`` (all studies, or
    ``--studies``; ``--level smoke`` checks the plumbing in ~1 min) and
    ``experiments/<name>.py`` (one ``study``). Bad arguments: one line, exit 2."""
    name = name or study
    p = argparse.ArgumentParser(prog="python -m ibvs_jax.reproduce" if study is None else f"experiments/{name}.py",
                                description=(__doc__.split("\n")[0] if study is None
                                             else f"Run the {study!r} study of ibvs-jax reproduce."))
    p.add_argument("--out", default="results" if study is None else os.path.join("results", name), metavar="DIR",
                   help="output directory (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="fewer seeds, shorter studies")
    p.add_argument("--level", choices=sorted(LEVELS), default=None, help="full / quick / smoke (overrides --quick)")
    p.add_argument("--devices", type=int, default=None, help="CPU host devices (default: all cores)")
    p.add_argument("--json", action="store_true", help="print the claims and metadata as JSON")
    if study is None:
        p.add_argument("--studies", nargs="+", choices=STUDIES, default=None, help="subset of the studies")
    args = p.parse_args(argv)
    if study is not None:
        args.studies = [study]
    if args.devices is not None and args.devices < 1:
        p.error(f"--devices must be >= 1; got {args.devices}")
    _runtime.setup_devices(args.devices)
    try:
        return cli(args)
    except (ValueError, TypeError, OSError) as exc:
        if os.environ.get("IBVS_JAX_DEBUG"):
            raise
        sys.stderr.write(f"{p.prog}: error: {' '.join(str(exc).split())}\n")
        return 2


if __name__ == "__main__":
    sys.exit(main())
