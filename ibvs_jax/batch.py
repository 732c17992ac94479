"""Many seeds at once: Monte Carlo, the training loss, device sharding (SPEC §4, §5).

The seed axis is embarrassingly parallel. :func:`monte_carlo` vmaps the closed
loop over PRNG keys, processes them in chunks (bounded memory) and shards each
chunk over ``jax.devices()`` with a 1-D mesh — results are identical to one
device. On a CPU, one XLA device runs a scan on about one core; to use every
core, make each one a host device *before JAX initialises its backend*::

    import jax
    jax.config.update("jax_num_cpu_devices", 2)     # or
    # XLA_FLAGS=--xla_force_host_platform_device_count=2 python ...

The ``ibvs-jax`` CLI does this for you (``--devices``, default: all cores).
"""

from __future__ import annotations

import contextlib
import os
import zipfile
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from . import _batching, _io
from ._compile import jit as _jit
from . import checks as _checks
from . import cluster as _cluster
from . import interpolator as _interp
from . import metrics as _metrics
from . import sim as _sim
from . import stream as _stream
from .metrics import Metrics
from .sim import Scenario


def seed_keys(seed: int, n: int) -> jax.Array:
    """``n`` independent PRNG keys derived from the integer ``seed``.

    Args:
      seed: integer root seed.
      n: number of keys (≥ 1).
    Returns:
      (n,) typed PRNG keys, ``jax.random.split(jax.random.key(seed), n)``: key i is
      the noise of seed i in :func:`monte_carlo`, :func:`loss` and the tuner.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an integer; got {seed!r}.")
    _check_count("n_seeds", n)
    return jax.random.split(jax.random.key(int(seed)), int(n))


def _check_count(name: str, n) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"{name} must be an integer >= 1; got {n!r}.")
    return int(n)


#: ``monte_carlo(chunk_size="auto")``: a chunk of this many seeds, or in memory in one process
#: :data:`ibvs_jax.stream.SEED_BLOCK` seeds per device if that is more. A fixed 256 sharded over
#: many devices gives each a small batch: 16 seeds per device ran 1.9-2.0x slower a seed than 128,
#: 8 seeds 4.4x (two devices, ``benchmarks/bench_montecarlo.py --devices 2 --chunks 16 32 64 256``;
#: BENCHMARKS.md, twentieth pass).
AUTO_CHUNK = 256


def _chunk_seeds(chunk_size, n: int, n_dev: int = 1) -> int:
    """The seeds per chunk that ``chunk_size`` (an integer >= 1, None: all ``n``, or ``"auto"``)
    means for ``n`` seeds sharded over ``n_dev`` devices per chunk (1: a streamed chunk)."""
    if isinstance(chunk_size, str) and chunk_size == "auto":
        return min(n, max(AUTO_CHUNK, (_stream.seed_block() or 0) * n_dev))
    if chunk_size is None:
        return n
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"chunk_size must be an integer >= 1, None or 'auto'; got {chunk_size!r}.")
    return min(n, int(chunk_size))


#: Accumulate the metrics inside the loop's scan (default) instead of storing
#: the rollout and evaluating it afterwards (``metrics.evaluate``, the
#: reference; also what ``window=None`` runs). Read when a function is traced:
#: set it before the first call (a compiled function keeps its setting).
ONLINE_METRICS = True


def _lap2_mask(sc: Scenario) -> jax.Array:
    """(T,) bool: the visual steps that are scored (lap 2, or lap 1 of a one-lap run)."""
    t = jnp.arange(sc.n_steps, dtype=sc.fixed_depth.dtype) * sc.Tv
    return _metrics.lap_mask_at(sc, t, min(2, sc.feed.laps))


def rollout_metrics(sc: Scenario, key: jax.Array, window: int | None = 10) -> Metrics:
    """Simulate and evaluate one seed (pure, not jitted: compose freely).
    ``window``: contour-search window (knots around ξ; None: global).

    Same numbers as ``metrics.evaluate(sc, sim.simulate(sc, key))`` with that
    window (up to the order of summation), but the lap-2 statistics are
    accumulated inside the closed loop's scan: nothing of length T is stored
    but the tip position, which made the batched forward ~1.4× faster on CPU
    (BENCHMARKS.md). With encoder quantisation on (the default) the rollout is
    sensitive to round-off (an encoder count can flip), so values and
    gradients agree with the stored-rollout path to round-off only with
    ``quantize_encoders=False``; otherwise to the statistical level.
    """
    if window is None or not ONLINE_METRICS:
        return _metrics._evaluate(sc, _sim._simulate(sc, key), window)
    return _rollout_online(sc, key, window)[0]


def _rollout_online(sc: Scenario, key: jax.Array, window: int) -> tuple[Metrics, jax.Array]:
    """:func:`rollout_metrics` (metrics accumulated in the scan) and the tip's image
    positions ``f`` [T, 2] px that its contour search scored."""
    loop = _sim._loop(sc, key)
    dtype = sc.fixed_depth.dtype
    T = sc.n_steps
    lap = _lap2_mask(sc)

    def step(c, xs):
        lc, acc = c
        xs_loop, f_star, in_lap, first = xs
        lc, sig = loop.step(lc, xs_loop)
        # The tip position leaves the scan as two (B,) rows (no stack: see _lean).
        return (lc, _metrics._online_step(acc, sig, f_star, in_lap, first)), (sig["f"][0], sig["f"][1])

    if _sim.CHECKPOINT_OUTER:
        step = jax.checkpoint(step)
    xs = (loop.xs, loop.cmd.f_star, lap, jnp.arange(T) == 0)
    # Tied like the loop's state (one vmap and jvp pass of the step, ibvs_jax._batching); not
    # n_lap, which counts the lap mask: the same for every seed.
    acc0 = _metrics._online_init(dtype)
    acc0 = _batching.batched_like(acc0, loop.ref)._replace(n_lap=acc0.n_lap)
    (_, acc), (fx, fy) = jax.lax.scan(step, (loop.carry0, acc0), xs)
    f = jnp.stack([fx, fy], -1)
    return _metrics._online_finalize(sc, acc, f, loop.cmd.xi, lap, window), f


_batched = _jit(jax.vmap(rollout_metrics, in_axes=(None, 0)), cache_key="batch._batched", seeds_arg=1)


def jit(fun, *, seeds_arg: int | None = None, **jit_kwargs):
    """``jax.jit(fun, **jit_kwargs)`` compiled with the XLA options of the package's own
    closed-loop programs on the CPU: LLVM at -O1, XLA:CPU's fusion emitters off up to
    2048 seeds per device (on above, when ``seeds_arg`` names the argument whose leading axis
    is the seeds) and 512-bit vectors on a CPU with AVX-512
    (:func:`ibvs_jax._compile.cpu_compiler_options`). For your own
    transformations of the package's functions, e.g.
    ``ij.jit(jax.value_and_grad(lambda smc: ij.loss(sc.replace(smc=smc), keys)))``:
    a plain ``jax.jit`` compiles them with XLA's defaults — that gradient, 16 seeds, a first
    call of 4.3–6.0 s instead of 5.2–7.1 s and 23 instead of 31–52 ms a call; unjitted,
    7.5–7.7 s and 41–51 ms (``python benchmarks/bench_user_jit.py --rounds 2``, BENCHMARKS.md
    fourteenth pass). Other backends keep XLA's defaults; under
    another transformation (``jit``, ``grad``, ``vmap``) it is the plain ``jax.jit``, since
    JAX takes compiler options only at the top level. ``IBVS_JAX_XLA_OPT_LEVEL`` and
    ``IBVS_JAX_VECTOR_WIDTH`` apply.
    A ``fun`` that is not callable or a ``seeds_arg`` that is not a non-negative integer is a
    ``TypeError`` / ``ValueError`` here, not at the first call."""
    if not callable(fun):
        raise TypeError(f"jit: fun must be callable; got {type(fun).__name__} {fun!r:.60}.")
    if seeds_arg is not None and (isinstance(seeds_arg, bool) or not isinstance(seeds_arg, (int, np.integer))
                                  or seeds_arg < 0):
        raise ValueError(f"jit: seeds_arg must be None or the index (an integer >= 0) of the seed-batched "
                         f"positional argument; got {seeds_arg!r}.")
    return _jit(fun, seeds_arg=None if seeds_arg is None else int(seeds_arg), **jit_kwargs)


def _rollout_metrics_tip(sc: Scenario, key: jax.Array) -> tuple[Metrics, jax.Array]:
    """:func:`rollout_metrics` (window 10) and the tip positions ``f`` [T, 2] px it scored:
    what :func:`monte_carlo` runs, so that a seed whose windowed search may have missed is
    re-scored from *this* trajectory (:func:`_global_contour`) without simulating it again."""
    if not ONLINE_METRICS:
        roll = _sim._simulate(sc, key)
        return _metrics._evaluate(sc, roll, 10), roll.f
    return _rollout_online(sc, key, 10)


def _global_contour(sc: Scenario, f: jax.Array) -> _metrics.ContourStats:
    """Lap-2 contour statistics of the tip positions ``f`` [T, 2] px with the global
    closest-point search (as :func:`metrics.evaluate` with ``window=None``). The command's ξ
    and the lap mask depend on the scenario only (the interpolator, not the noise)."""
    sc = sc.replace(path=jax.lax.stop_gradient(sc.path))
    xi = _interp.interpolate(sc.path, _sim.profile(sc), sc.Tv, sc.n_steps, sc.interp_method).xi
    return _metrics.ContourStats(*_metrics._contour_stats(sc, f, xi, _lap2_mask(sc), None)[:3])


_batched_tip = _jit(jax.vmap(_rollout_metrics_tip, in_axes=(None, 0)), cache_key="batch._batched_tip", seeds_arg=1)
# The search alone instead of a second closed loop: ~1.3 s of compile, not ~5 (benchmarks/bench_fallback.py).
_batched_contour = _jit(jax.vmap(_global_contour, in_axes=(None, 0)), cache_key="batch._batched_contour", seeds_arg=1)


def _rescored(sc: Scenario, out) -> Metrics:
    """:data:`_batched_tip`'s ``(metrics, tips)`` of a batch → host Metrics, the far seeds
    re-scored from their own trajectories (what :func:`monte_carlo` keeps of a call)."""
    return _stream.rescored(sc, out, _batched_contour)


def seed_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"seed"`` over ``devices`` (default: this process's, ``jax.local_devices()``;
    with several processes each shards its own share of the seeds: :mod:`ibvs_jax.cluster`)."""
    devs = jax.local_devices() if devices is None else list(devices)
    return Mesh(np.array(devs), ("seed",))


def map_seeds(
    fn: Callable[[Scenario, jax.Array], object],
    sc: Scenario,
    keys: jax.Array,
    *,
    chunk_size: int | None = None,
    devices=None,
    progress: bool = False,
    desc: str = "seeds",
    checkpoint_dir: str | os.PathLike | None = None,
    result_type: type = Metrics,
    finish: Callable | None = None,
):
    """Apply a jitted, key-vmapped ``fn(sc, keys)`` chunk by chunk, sharding
    each chunk's key axis over ``devices``; returns the concatenated pytree.
    A chunk of more than :data:`ibvs_jax.stream.SEED_BLOCK` seeds per device runs as
    equal calls of at most that many (:func:`ibvs_jax.stream.blocks`; faster past the forward
    loop's knee; the same per-seed numbers for a chunk of whole lanes,
    :data:`ibvs_jax.stream.LANES`), all dispatched before ``finish(out)`` (default: every leaf
    to a host array) reads the first.

    With ``checkpoint_dir``, every finished chunk is written atomically
    (``chunk_XXXXX.npz``, tagged with a fingerprint of the scenario, the keys
    and the chunking) and chunks already there are loaded instead of
    recomputed: an interrupted run resumes without losing finished work.
    ``result_type`` is the NamedTuple type ``fn`` returns (for reloading).
    """
    if finish is not None and not callable(finish):
        raise TypeError(f"map_seeds: finish must be None or callable; got {type(finish).__name__}.")
    mesh = seed_mesh(devices)
    n_dev = mesh.devices.size
    n = keys.shape[0]
    chunk = _chunk_seeds(chunk_size, n, n_dev)
    chunk = -(-chunk // n_dev) * n_dev
    sharding = NamedSharding(mesh, P("seed"))
    outs = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n, desc=desc, unit="seed")
    tag = None
    if checkpoint_dir is not None:
        os.makedirs(checkpoint_dir, exist_ok=True)
        # The programs (fn, finish) and a split that moves bits (stream.layout) are part of the tag.
        label = f"{_name(fn)}|{_name(finish) if finish else ''}|{_stream.layout(chunk, n_dev)}"
        tag = _io.fingerprint(sc, keys, np.asarray(chunk), np.frombuffer(label.encode(), np.uint8))
    # Host key rows: slicing them compiles nothing (an eager slice of a jax array compiles one
    # program per distinct start).
    rows, impl = _stream._key_rows(keys)
    # One device: a plain device_put, the same compiled program as the streamed run's (ibvs_jax.stream).
    target = sharding if n_dev > 1 else mesh.devices.flat[0]
    # The scenario replicated once, not by every call (its ~50 leaves each re-sharded: ~7 ms a call
    # on 2 devices, a seventh of a 256-seed chunk).
    sc = jax.device_put(sc, NamedSharding(mesh, P()) if n_dev > 1 else target)
    finish = finish or (lambda out: jax.tree_util.tree_map(np.asarray, out))
    put = lambda x: jax.device_put(x, target)  # noqa: E731

    def complete(p):  # a dispatched chunk's host result, written when checkpointing
        path, m, calls = p
        res = jax.tree_util.tree_map(lambda x: x[:m], _stream.finish_blocks(calls, finish))
        if path:
            _io.savez(path, _tag=np.asarray(tag), **res._asdict())
        return res

    def keep(res):
        outs.append(res)
        if bar is not None:
            bar.update(len(jax.tree_util.tree_leaves(res)[0]))

    # The next chunk is dispatched before the one before it is finished on the host (its copies,
    # re-scoring, checkpoint).
    pending = None
    try:
        for i, start in enumerate(range(0, n, chunk)):
            path = None if tag is None else os.path.join(checkpoint_dir, f"chunk_{i:05d}.npz")
            res = _load_chunk(path, tag, result_type) if path else None
            new = None
            if res is None:
                # The last chunk is padded to the full chunk: one compiled shape per run (a
                # smaller last batch cost a second compilation).
                part = rows[start:start + chunk]
                m = part.shape[0]
                new = (path, m, _stream.dispatch_blocks(fn, sc, _stream.pad_rows(part, chunk), impl, put, n_dev))
            if pending is not None:
                done, pending = pending, None
                keep(complete(done))
            pending = new
            if res is not None:
                keep(res)
    except BaseException:  # e.g. Ctrl-C: keep (write) the chunk already computed, then re-raise this
        if pending is not None:
            with contextlib.suppress(Exception):
                complete(pending)
        raise
    if pending is not None:
        keep(complete(pending))
    if bar is not None:
        bar.close()
    return jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.concatenate(xs, axis=0)), *outs)


def _name(fn) -> str:
    """A program's name for the checkpoint tag (an ``ij.jit`` program: its function's)."""
    return getattr(fn, "__name__", None) or getattr(getattr(fn, "__wrapped__", None), "__name__", "fn")


def _load_chunk(path, tag, result_type):
    if not os.path.exists(path):
        return None
    try:
        with np.load(path) as z:
            if str(z["_tag"]) != tag:
                return None
            return result_type(**{f: z[f] for f in result_type._fields})
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None  # unreadable chunk (truncated, empty, foreign): recompute it


def monte_carlo(
    sc: Scenario,
    n_seeds: int = 256,
    seed: int = 0,
    *,
    keys: jax.Array | None = None,
    chunk_size: int | str | None = "auto",
    devices=None,
    progress: bool = False,
    checkpoint_dir: str | os.PathLike | None = None,
    out: str | os.PathLike | None = None,
    resume: bool = False,
) -> Metrics | dict:
    """Lap-2 :class:`~ibvs_jax.metrics.Metrics` for ``n_seeds`` noise seeds.

    Under ``jax.distributed`` (several processes, :mod:`ibvs_jax.cluster`) every
    process calls it with the same arguments: the chunks are split over all
    processes' devices and each seed's metrics are bit-identical whatever the
    number of processes or devices (:mod:`ibvs_jax.stream`); in memory, every
    process gets all of them.

    Args:
      sc: scenario (validated here, before tracing).
      n_seeds: number of seeds (ignored when ``keys`` is given).
      seed: integer root seed; seed i uses ``jax.random.split(key(seed), n)[i]``.
      chunk_size: seeds per chunk (bounds memory; the unit of checkpoints and of
        the progress bar; None: one chunk). In one process in memory, rounded up to a
        multiple of the device count and sharded over the devices; streamed (``out``) or
        with several processes, on one device. ``"auto"``: :data:`AUTO_CHUNK` (256), or
        in memory 128 seeds per device if that is more (many devices). A chunk of more than
        :data:`ibvs_jax.stream.SEED_BLOCK` (128) seeds per device runs as equal
        compiled calls of at most that many (faster past the loop's knee; the same
        numbers bit for bit for a chunk of a multiple of 16 seeds per device, see
        :data:`ibvs_jax.stream.LANES`). Results do not depend on it up to round-off
        (docs/errors.md §2).
      devices: this process's devices to use (default ``jax.local_devices()``).
      progress: show a tqdm bar over seeds (seeds/s; on process 0).
      checkpoint_dir: (in memory, one process) write each finished chunk there
        atomically and reuse chunks found there (resume after an interruption).
      out: stream the per-seed metrics to this directory instead of returning
        them: ``out/per_seed.csv`` (a ``seed`` column, one column per metric) and the
        summary ``out/montecarlo.json``, memory bounded whatever ``n_seeds``
        (:mod:`ibvs_jax.stream`). A directory holding another run, or this run
        without ``resume``, is refused (:class:`~ibvs_jax.stream.OutDirError`).
      resume: with ``out``: continue the run there, computing only its missing chunks
        (the same ``per_seed.csv`` as an uninterrupted run).
    Returns:
      Metrics whose leaves have a leading axis of length ``n_seeds``; with ``out``,
      the summary dict written to ``out/montecarlo.json`` (``"metrics"``: mean, std,
      ci95, min, max per metric). Contour errors are exact: seeds with
      ``n_contour_far > 0`` (tip outside the search window around ξ) are
      re-scored with a global search on the tip positions of their own run
      (no second simulation).
    """
    _sim.validate_scenario(sc)
    user_keys = keys is not None
    if keys is None:
        keys = seed_keys(seed, _check_count("n_seeds", n_seeds))
    else:
        _checks.check_keys(keys)
    if not isinstance(resume, (bool, np.bool_)):
        raise TypeError(f"resume must be True or False; got {resume!r}.")
    if out is not None:
        if checkpoint_dir is not None:
            raise ValueError("give out=DIR (the streamed, resumable run) or checkpoint_dir, not both.")
        if not isinstance(out, (str, os.PathLike)) or not os.fspath(out):
            raise TypeError(f"out must be a directory path; got {out!r}.")
        if os.path.exists(out) and not os.path.isdir(out):
            raise ValueError(f"out must be a directory; {os.fspath(out)!r} is an existing file.")
        chunk = _chunk_seeds(chunk_size, keys.shape[0])
        return _stream.stream(_batched_tip, _batched_contour, sc, keys, seed=None if user_keys else int(seed), out=out,
                              resume=bool(resume), chunk_size=chunk, devices=devices, progress=progress)
    if resume:
        raise ValueError("resume=True needs out=DIR (the directory of the run to continue).")
    if _cluster.active():
        if checkpoint_dir is not None:
            raise ValueError("checkpoint_dir is for one process; with several processes use out=DIR (streamed, "
                             "resumable).")
        chunk = _chunk_seeds(chunk_size, keys.shape[0])
        return _stream.gather_in_memory(_batched_tip, _batched_contour, sc, keys, chunk, devices, progress)
    return map_seeds(
        _batched_tip, sc, keys, chunk_size=chunk_size, devices=devices, progress=progress, desc="monte carlo",
        checkpoint_dir=checkpoint_dir, finish=lambda out: _rescored(sc, out),
    )


# --------------------------------------------------------------------------- checked mode


def simulate_checked(sc: Scenario, key: jax.Array, *, names=None):
    """:func:`ibvs_jax.simulate` with every check: :func:`~ibvs_jax.checks.check_scenario`,
    :func:`~ibvs_jax.checks.check_key`, then :func:`~ibvs_jax.checks.check_rollout` on the result.

    Args:
      sc: the scenario.  key: one PRNG key.
      names: check only these Rollout signals (default: all).
    Returns:
      the :class:`~ibvs_jax.sim.Rollout` (time axis T = ``sc.n_steps``).
    Raises:
      NonFiniteError: naming the first non-finite signal, its time and step.
    """
    _checks.check_scenario(sc)
    _checks.check_key(key)
    roll = _sim.simulate(sc, key)
    _checks.check_rollout(roll, names=names)
    return roll


def evaluate_checked(sc: Scenario, roll):
    """:func:`ibvs_jax.evaluate` with :func:`~ibvs_jax.checks.check_rollout_matches`,
    :func:`~ibvs_jax.checks.check_rollout` (names the first non-finite signal and time) and
    :func:`~ibvs_jax.checks.check_metrics`.

    Args:
      sc: the scenario.  roll: a :class:`~ibvs_jax.sim.Rollout` of ``sc``.
    Returns:
      the lap-2 :class:`~ibvs_jax.metrics.Metrics` (scalars, px unless stated).
    """
    _checks.check_scenario(sc, workspace=False)
    _checks.check_rollout_matches(sc, roll)
    _checks.check_rollout(roll)
    m = _metrics.evaluate(sc, roll)
    _checks.check_metrics(m)
    return m


def monte_carlo_checked(sc: Scenario, n_seeds: int = 256, seed: int = 0, **kwargs) -> Metrics | dict:
    """:func:`monte_carlo` with :func:`~ibvs_jax.checks.check_scenario` before and
    :func:`~ibvs_jax.checks.check_metrics` after (the error names the first bad seed index ``i``;
    ``simulate_checked(sc, keys[i])`` then gives the signal and time).

    Args:
      sc: the scenario.  n_seeds, seed: as in :func:`monte_carlo`.
      **kwargs: the other options of :func:`monte_carlo`.
    Returns:
      Metrics with a leading seed axis of length ``n_seeds`` (with ``out``: the summary, after
      checking that no seed had a non-finite metric or state).
    """
    _checks.check_scenario(sc)
    if kwargs.get("keys") is not None:
        _checks.check_keys(kwargs["keys"])
    m = monte_carlo(sc, n_seeds=n_seeds, seed=seed, **kwargs)
    if isinstance(m, dict):  # streamed (out=DIR): the summary names the first bad seed
        bad = m["nonfinite"]["first_seed"]
        if bad is not None:
            raise _checks.NonFiniteError(
                f"seed {bad} has a non-finite metric or state (row seed={bad} of {m['files']['per_seed']}); locate "
                "it with ibvs_jax.checks.simulate_checked(sc, key).", seed=bad)
        return m
    _checks.check_metrics(m)
    return m


# --------------------------------------------------------------------------- training loss


def loss_from_metrics(sc: Scenario, m: Metrics) -> jax.Array:
    """Scalar loss from per-seed metrics: mean lap-2 RMS contour error (px)
    + ``sc.loss_w_tracking`` × mean RMS tracking error (px)
    + ``sc.loss_w_chatter`` × mean chattering index (N·m per joint step)."""
    L = jnp.mean(m.contour_rms)
    if sc.loss_w_tracking:
        L = L + sc.loss_w_tracking * jnp.mean(m.tracking_rms)
    if sc.loss_w_chatter:
        L = L + sc.loss_w_chatter * jnp.mean(m.chatter)
    return L


def _loss(sc: Scenario, keys: jax.Array) -> jax.Array:
    return loss_from_metrics(sc, jax.vmap(rollout_metrics, in_axes=(None, 0))(sc, keys))


_loss_jit = _jit(_loss, cache_key="batch._loss", seeds_arg=1)


def loss(sc: Scenario, keys: jax.Array) -> jax.Array:
    """Training loss: mean over ``keys`` of the lap-2 RMS contour error, px
    (plus the optional weighted terms of :func:`loss_from_metrics`).

    Differentiable: ``jax.grad(loss)(sc, keys)`` is a Scenario-shaped gradient
    (reverse mode through the whole horizon; each *visual* step is
    rematerialised with ``jax.checkpoint`` — ``sim.CHECKPOINT_OUTER`` — so the
    forward pass stores one loop carry per visual step and none per joint step).
    The contour error uses the windowed closest-point search (an upper bound
    where the tip is far from the command; ``Metrics.n_contour_far`` counts
    those steps). With ``controller="smc_sign"`` the value is right but the
    gradient is not (``d sign/dS = 0``): tune ``"smc_tanh"`` instead.

    Args:
      sc: the scenario (its leaves are what ``jax.grad`` differentiates).
      keys: (n,) PRNG keys, one rollout each (:func:`seed_keys`).
    Returns:
      () loss, px.
    """
    _sim.validate_scenario(sc)
    _checks.check_keys(keys)
    return _loss_jit(sc, keys)


def sharded_value_and_grad(sc: Scenario, keys: jax.Array, devices=None):
    """``(loss, grad)`` of :func:`loss` with the seed axis sharded over ``devices``.

    The loss is a mean over seeds, so each device computes the value and the
    gradient of its *own* seeds' sum (``shard_map``: no communication inside
    the program), and the ``n_dev`` partial sums are added on the host. Two
    reasons: a gradient of gains shared by all seeds would otherwise be
    all-reduced inside the reverse scan, which serialises the devices (SPEC
    §5); and XLA:CPU host devices share the machine's thread pool, where an
    in-program all-reduce can wait on a device that never gets a thread and
    abort the process after 40 s (seen with ``jax.checkpoint`` on 2 cores).
    Same numbers as ``jax.value_and_grad(loss)`` up to summation order.

    Args:
      sc: scenario (validated here).
      keys: (n,) PRNG keys, ``n`` a multiple of the device count.
      devices: devices to shard over (default ``jax.devices()``).
    Returns:
      ``(loss, grad)``: the () loss in px and a Scenario-shaped gradient (each leaf
      in px per unit of that leaf).
    """
    _sim.validate_scenario(sc)
    n = _checks.check_keys(keys)
    mesh = seed_mesh(devices)
    n_dev = mesh.devices.size
    if n % n_dev:
        raise ValueError(f"the number of seeds ({n}) must be a multiple of the device count ({n_dev}) for sharded gradients.")
    keys = jax.device_put(keys, NamedSharding(mesh, P("seed")))
    sc_r = jax.device_put(sc, NamedSharding(mesh, P()))
    val, g = _vg_partial_sums(mesh)(sc_r, keys)
    # np.asarray gathers each device's partial sum by copy: no collective.
    val = jnp.asarray(np.sum(np.asarray(val), dtype=np.float64) / n, dtype=np.asarray(val).dtype)
    g = jax.tree_util.tree_map(
        lambda x: jnp.asarray(np.sum(np.asarray(x), axis=0, dtype=np.float64) / n, dtype=x.dtype), g)
    return val, g


def _vg_local(sc: Scenario, keys: jax.Array):
    """Value and gradient of the *sum* over ``keys`` of the per-seed loss, with
    a leading device axis of length 1 (the body of the shard_map)."""

    def f(sc):
        m = jax.vmap(rollout_metrics, in_axes=(None, 0))(sc, keys)
        return loss_from_metrics(sc, m) * keys.shape[0]

    val, g = jax.value_and_grad(f)(sc)
    return val[None], jax.tree_util.tree_map(lambda x: x[None], g)


_VG_CACHE: dict = {}


def _vg_partial_sums(mesh: Mesh):
    """Jitted ``(sc replicated, keys sharded) -> per-device (loss sum, grad sum)``
    for ``mesh`` (memoised per device set)."""
    key = tuple(d.id for d in mesh.devices.flat)
    if key not in _VG_CACHE:
        _VG_CACHE[key] = _jit(jax.shard_map(_vg_local, mesh=mesh, in_specs=(P(), P("seed")),
                                               out_specs=(P("seed"), P("seed")), check_vma=False),
                              cache_key=f"batch._vg_local mesh={mesh.devices.shape}", seeds_arg=1)
    return _VG_CACHE[key]
