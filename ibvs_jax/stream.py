"""Monte Carlo in chunks over every process's devices, per-seed metrics streamed
to disk, resumable (SPEC §7; used by :func:`ibvs_jax.monte_carlo` with ``out=``
or under ``jax.distributed``).

**Layout.** Seed ``i`` (0 ≤ i < n) always uses key
``jax.random.split(jax.random.key(seed), n)[i]``. The seeds are cut into chunks of
``chunk_size`` consecutive indices, and each chunk runs on *one* device as equal calls
of the key-vmapped program of at most :data:`SEED_BLOCK` seeds (:func:`blocks`; the last
chunk padded). The chunks go to one worker thread per local device (each compiles its
device's program, in parallel with the others), and with several processes each process
takes its share of the chunks. A seed's metrics therefore depend on the chunk
size and :data:`SEED_BLOCK` only (and on those only in a call's last partial vector of
seeds, see :data:`LANES`): bit-identical for any number of processes and devices, and a
resumed run equals an uninterrupted one. (In-memory ``monte_carlo`` in one process
shards each chunk over its devices instead, one SPMD program, which XLA
partitions differently: the same numbers to round-off, bit for bit only on one
device.) Seeds whose tip left the contour-search window are re-evaluated with
the global search per chunk, on the tip positions that chunk's program scored
(:func:`rescore_far`: no second simulation), on the chunk's device, padded to a
power of two so that a chunk's result depends on its own seeds only.

**Files** in the output directory (one run per directory):

* ``montecarlo_run.json`` — the run's identity (scenario fingerprint, n, seed,
  chunk size, dtype, metric names): a directory holding another run is refused;
* ``chunks/chunk_XXXXXXX.npz`` — finished chunks, written atomically, tagged
  with the run id: a killed run resumed computes only the missing ones;
* ``per_seed.csv`` — merged at the end by process 0, chunk by chunk: a ``seed``
  column (the global index i), then one column per metric (floats printed
  exactly: 9 significant digits in float32, 17 in float64; counts and flags as
  integers);
* ``montecarlo.json`` — the summary from the same pass over the chunks
  (mean, std, 95 % CI, min, max per metric, accumulated in float64), the
  settings, versions and the throughput of each process.

Memory is bounded by a few chunks whatever n (measured in BENCHMARKS.md).

Size (~670 lines): the chunk layout, its blocks (shared with the in-memory run,
:func:`ibvs_jax.batch.map_seeds`), the runner and the files that make a run resumable are
one contract — which seed ran in which call, and where its numbers are kept.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import queue
import sys
import threading
import time
import uuid
import zipfile

import jax
import jax.numpy as jnp
import numpy as np

from . import _io
from . import cluster as _cluster
from . import metrics as _metrics
from .metrics import Metrics

RUN_FILE = "montecarlo_run.json"
CSV_FILE = "per_seed.csv"
JSON_FILE = "montecarlo.json"
CHUNK_DIR = "chunks"
#: Files of the in-memory checkpointing (``checkpoint_dir``) and of earlier versions of the CLI.
_OTHER_RESULTS = ("montecarlo_chunks", "montecarlo_metrics.npz")
FORMAT = 1

#: The most seeds per device in one compiled call of a Monte Carlo chunk (``None``: the whole
#: chunk in one call). A chunk with more runs as several equal calls of at most this many per
#: device (:func:`blocks`), dispatched before any is read: the forward loop's cost per seed rises
#: past ~128-192 seeds per device on the 2-core test VM, in float32 and float64 alike
#: (BENCHMARKS.md, twentieth pass; the cause is not established: the VM has no hardware counters,
#: and a plain L1-capacity limit would put float64's knee at half the seeds) — and a seed's numbers do not
#: depend on the batch it ran in while the batch is a multiple of :data:`LANES` (bit for bit,
#: ``tests/test_blocks.py``). Read at every call. With blocks, a Monte Carlo call never reaches
#: ``ibvs_jax._compile.FUSION_EMITTERS_MIN_SEEDS`` (2048 seeds per device; the same bits either way).
SEED_BLOCK: int | None = 128


class OutDirError(ValueError):
    """An output directory that holds another run, or this run without ``resume``; nothing was written."""


# --------------------------------------------------------------------------- keys and chunks


def _key_rows(keys):
    """``(rows, impl)``: the keys as host uint32 rows (n, k) and the PRNG impl to re-wrap them (None: raw keys)."""
    if jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
        return np.asarray(jax.random.key_data(keys)), jax.random.key_impl(keys)
    return np.asarray(keys), None


def _wrap(rows, impl):
    return jnp.asarray(rows) if impl is None else jax.random.wrap_key_data(rows, impl=impl)


#: A call's seeds per device are a multiple of this when a chunk is split (the 512-bit seed loops'
#: 16 float32 lanes): a seed in a loop's scalar remainder rounds differently, which the quantised
#: encoders amplify (a 171-seed call changed 21 of 2048 seeds' metrics; 112, 144, 176, 200: bit
#: for bit). So a chunk whose seeds per device are a multiple of 16 (or at most SEED_BLOCK: one
#: call, as before) gives the same bits split or not; another chunk's last partial vector of seeds
#: moves at round-off when it is split, and the streamed run's identity records the split then
#: (:func:`layout`).
LANES = 16


def _cdiv(a: int, b: int) -> int:
    return -(-a // b)


def pad_rows(rows, n: int):
    """``rows`` [m, ...] padded to ``n`` rows with copies of its last (a batch's fixed shape)."""
    m = rows.shape[0]
    return rows if m >= n else np.concatenate([rows, np.repeat(rows[-1:], n - m, axis=0)])


def seed_block() -> int | None:
    """:data:`SEED_BLOCK`, checked: None or an integer >= 1."""
    b = SEED_BLOCK
    if b is not None and (isinstance(b, bool) or not isinstance(b, (int, np.integer)) or b < 1):
        raise ValueError(f"ibvs_jax.stream.SEED_BLOCK must be None (a chunk in one call) or an integer >= 1; "
                         f"got {b!r}.")
    return None if b is None else int(b)


def blocks(n: int, n_dev: int = 1, block: int | None = None) -> tuple[int, int]:
    """``(calls, seeds per call)`` for ``n`` seeds on ``n_dev`` devices. With ``cap`` = ``block``
    seeds per device rounded up to a multiple of :data:`LANES` (``block`` defaults to
    :data:`SEED_BLOCK`, whose None means always one call): one call of ``n`` (rounded up to a
    multiple of ``n_dev``) if that is at most ``cap`` per device, else the fewest calls of at most
    ``cap`` per device, each the fewest whole lanes that cover ``n`` (the last padded)."""
    block = seed_block() if block is None else block
    per = _cdiv(n, n_dev)
    cap = None if block is None else _cdiv(max(block, 1), LANES) * LANES
    if cap is None or per <= cap:
        return 1, per * n_dev
    k = _cdiv(per, cap)
    return k, _cdiv(_cdiv(per, k), LANES) * LANES * n_dev


def layout(n: int, n_dev: int = 1) -> list | None:
    """The split of an ``n``-seed chunk that its seeds' bits depend on: ``[calls, seeds per
    call]`` when :func:`blocks` splits it and its seeds per device are not a multiple of
    :data:`LANES`; None otherwise (the same bits as one call)."""
    k, size = blocks(n, n_dev)
    return None if k == 1 or _cdiv(n, n_dev) % LANES == 0 else [k, size]


def dispatch_blocks(fn, sc, rows, impl, put, n_dev: int = 1) -> tuple[list, int]:
    """``([fn(sc, keys) per block], n)``: every call of the host key ``rows`` [n, k] in
    :func:`blocks` of equal shape, dispatched and not waited for. ``put`` places a block's keys
    (a device or a sharding)."""
    n = rows.shape[0]
    k, size = blocks(n, n_dev)
    rows = pad_rows(rows, k * size)
    return [fn(sc, put(_wrap(rows[i * size:(i + 1) * size], impl))) for i in range(k)], n


def rescored(sc, out, contour_fn) -> Metrics:
    """A tip program's ``(metrics, tips)`` → host Metrics, the far seeds re-scored with
    ``contour_fn`` (:func:`rescore_far`): what a Monte Carlo keeps of a call."""
    m, f = out
    return rescore_far(sc, Metrics(*(np.asarray(x) for x in m)), f, contour_fn)


def finish_blocks(pending: tuple[list, int], finish):
    """``finish(out)`` of each call of :func:`dispatch_blocks`, concatenated on the host (n rows)."""
    outs, n = pending
    res = [finish(o) for o in outs]
    return jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs])[:n], *res)


def run_blocks(fn, finish, sc, rows, impl, put, n_dev: int = 1):
    """``finish(fn(sc, keys))`` over the host key ``rows`` [n, k] in :func:`blocks`, concatenated:
    every call is dispatched before the first is finished (the host's share — copies, the far
    seeds' re-scoring — can then overlap the later calls)."""
    return finish_blocks(dispatch_blocks(fn, sc, rows, impl, put, n_dev), finish)


def n_chunks(n: int, chunk_size: int) -> int:
    """Number of chunks of ``chunk_size`` seeds covering ``n`` seeds."""
    return _cdiv(n, chunk_size)


def chunk_range(cid: int, n: int, chunk_size: int) -> tuple[int, int]:
    """``[a, b)``: the global seed indices of chunk ``cid``."""
    return cid * chunk_size, min(n, (cid + 1) * chunk_size)


def rescore_far(sc, m: Metrics, f, contour_fn) -> Metrics:
    """``m`` (host Metrics of a batch) with the contour errors of the seeds whose windowed
    search may have missed (``n_contour_far > 0``: the tip outside the ±window knots around ξ)
    replaced by ``contour_fn(sc, f[far])`` — the global search on *their own* tip positions
    ``f`` [B, T, 2], not a second simulation. The far seeds are padded to a power of two (few
    compiled shapes; a result depends on its own seeds only)."""
    far = np.flatnonzero(np.asarray(m.n_contour_far) > 0)
    if far.size == 0:
        return m
    k = 1 << (far.size - 1).bit_length()
    idx = np.concatenate([far, np.repeat(far[-1:], k - far.size)])
    cg = contour_fn(sc, f[jnp.asarray(idx)])
    return _metrics._with_global_contour(m, _metrics.ContourStats(*(np.asarray(x)[:far.size] for x in cg)), far)


class _Runner:
    """Chunks of ``fn(sc, keys)`` (jitted, key-vmapped) on this process's devices: each
    chunk on one device, as :func:`blocks` of at most :data:`SEED_BLOCK` seeds, one worker
    thread per device."""

    def __init__(self, fn, fn_contour, sc, keys, chunk_size: int, devices=None):
        self.fn, self.fn_contour = fn, fn_contour
        self.rows, self.impl = _key_rows(keys)
        self.n, self.chunk = self.rows.shape[0], int(chunk_size)
        self.devices = list(jax.local_devices() if devices is None else devices)
        self.sc = {d: jax.device_put(sc, d) for d in self.devices}
        # Each device compiles its own program on its first chunk (and on its first
        # global-search re-scoring): one at a time, so that peak memory is one compilation's
        # (two at once took a 2-device process from 0.79 to 1.27 GB; BENCHMARKS.md).
        self._compiling = threading.Lock()
        self._warm: set = set()

    def compute(self, cid: int, dev) -> Metrics:
        """Chunk ``cid`` on ``dev`` → host Metrics of its seeds (contour errors exact: the
        seeds whose windowed search may have missed are re-scored from their own tip
        positions with the global search, :func:`rescore_far`)."""
        a, b = chunk_range(cid, self.n, self.chunk)
        rows = pad_rows(self.rows[a:b], self.chunk)  # the last chunk: the same program (batch shape) as the others

        def finish(out):
            return rescored(self.sc[dev], out, lambda sc, ff: self._call(self.fn_contour, dev, ff))

        m = run_blocks(lambda sc, x: self._call(self.fn, dev, x), finish, self.sc[dev], rows, self.impl,
                       lambda x: jax.device_put(x, dev))
        return Metrics(*(x[:b - a] for x in m))

    def _call(self, fn, dev, x):
        """``fn(sc, x)`` on ``dev`` (``x`` already there); a program's first call under the lock."""
        key = (fn, dev, x.shape[0])
        if key in self._warm:
            return fn(self.sc[dev], x)
        with self._compiling:
            res = jax.block_until_ready(fn(self.sc[dev], x))
            self._warm.add(key)
        return res

    def run(self, cids, on_result) -> None:
        """Compute the chunks ``cids`` (any order) and call ``on_result(cid, metrics)`` in this
        thread as each finishes. On an exception or Ctrl-C the workers stop after their
        current chunk, whose results are still handed to ``on_result``, then it re-raises."""
        todo: queue.SimpleQueue = queue.SimpleQueue()
        for c in cids:
            todo.put(c)
        results: queue.Queue = queue.Queue()
        stop = threading.Event()

        def work(dev):
            try:
                while not stop.is_set():
                    try:
                        cid = todo.get_nowait()
                    except queue.Empty:
                        break
                    results.put(("ok", cid, self.compute(cid, dev)))
            except BaseException as exc:  # noqa: BLE001  (handed to the main thread)
                results.put(("error", None, exc))
            finally:
                results.put(("done", None, None))

        threads = [threading.Thread(target=work, args=(d,), daemon=True, name=f"ibvs-jax-chunks-{d.id}")
                   for d in self.devices]
        for t in threads:
            t.start()
        alive, error, handing = len(threads), None, None
        try:
            while alive:
                kind, cid, val = results.get()
                if kind == "done":
                    alive -= 1
                elif kind == "error":
                    stop.set()
                    error = error or val
                else:
                    handing = (cid, val)
                    on_result(cid, val)
                    handing = None
        except BaseException:
            stop.set()
            if handing is not None:  # a Ctrl-C inside on_result (mid-write): that chunk is done, keep it
                with contextlib.suppress(Exception):
                    on_result(*handing)
            while alive:  # keep what the workers finish while they stop
                kind, cid, val = results.get()
                if kind == "done":
                    alive -= 1
                elif kind == "ok":
                    with contextlib.suppress(Exception):
                        on_result(cid, val)
            raise
        if error is not None:
            raise error


# --------------------------------------------------------------------------- in memory, several processes


def gather_in_memory(fn, fn_contour, sc, keys, chunk_size: int, devices=None, progress: bool = False) -> Metrics:
    """Per-seed Metrics of every seed, on every process: each process computes a
    contiguous block of chunks and the blocks are gathered (host-side). Same numbers
    as the streamed run with this ``chunk_size``, for any number of processes."""
    runner = _Runner(fn, fn_contour, sc, keys, chunk_size, devices)
    C = n_chunks(runner.n, runner.chunk)
    lo, hi = _cluster.share(C)
    got: dict[int, Metrics] = {}
    counter = _cluster.unique_name("mc-in-memory")
    with _bar(progress and _cluster.is_main(), runner.n, 0, "monte carlo") as bar:
        def keep(cid, m):
            got[cid] = m
            bar(_cluster.add(counter, len(m.contour_rms)))
        runner.run(range(lo, hi), keep)
        _cluster.barrier("mc-in-memory-done")
        bar(runner.n)
    mine = [got[c] for c in range(lo, hi)]
    if mine:
        local = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *mine)
    else:  # fewer chunks than processes: an empty block of the right dtypes (traced, not compiled)
        shapes = jax.eval_shape(runner.fn, sc, _wrap(runner.rows[:1], runner.impl))[0]  # (Metrics, tips)
        local = Metrics(*(np.zeros((0,), x.dtype) for x in shapes))
    full = _cluster.concat(local, name="monte_carlo")
    return Metrics(*(jnp.asarray(x) for x in full))


@contextlib.contextmanager
def _bar(show: bool, total: int, initial: int, desc: str):
    """``update(done_total)`` for a tqdm bar over seeds (shows seeds/s), or a no-op."""
    if not show:
        yield lambda done: None
        return
    from tqdm.auto import tqdm

    bar = tqdm(total=total, initial=initial, desc=desc, unit="seed", smoothing=0.1)

    def update(done):
        bar.update(max(0, min(total, int(done)) - bar.n))

    try:
        yield update
    finally:
        bar.close()


# --------------------------------------------------------------------------- the streamed run


def run_settings(sc, n: int, seed, keys, chunk_size: int) -> dict:
    """The run's identity: what its per-seed metrics depend on (JSON-ready). Two runs
    with equal settings give the same ``per_seed.csv``; the process and device counts
    are not part of it."""
    return {"format": FORMAT, "n_seeds": int(n), "seed": None if seed is None else int(seed),
            "keys": None if seed is not None else _io.fingerprint(keys), "chunk_size": int(chunk_size),
            "scenario": _io.fingerprint(sc), "x64": bool(jax.config.jax_enable_x64),
            "metrics": list(Metrics._fields), "controller": sc.controller, "depth_mode": sc.depth_mode,
            "n_steps": int(sc.n_steps), **_layout_setting(chunk_size)}


def _layout_setting(chunk_size: int) -> dict:
    # Only a split that moves bits is part of the identity (runs of earlier versions, whose chunks were
    # one call, stay resumable wherever the split changes nothing).
    lay = layout(int(chunk_size))
    return {} if lay is None else {"calls_per_chunk": lay}


def _diff(a: dict, b: dict, label_a: str, label_b: str) -> str:
    keys = [k for k in dict.fromkeys([*a, *b]) if a.get(k) != b.get(k)]
    return "; ".join(f"{k}: {a.get(k)!r} {label_a}, {b.get(k)!r} {label_b}" for k in keys)


def _versions() -> dict:
    import importlib.metadata as md

    v = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("ibvs_jax", "jax", "jaxlib", "numpy"):
        try:
            v[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            v[pkg] = getattr(sys.modules.get(pkg), "__version__", None)
    return v


def _chunk_path(out: str, cid: int) -> str:
    return os.path.join(out, CHUNK_DIR, f"chunk_{cid:07d}.npz")


def _done_chunks(out: str) -> set[int]:
    d = os.path.join(out, CHUNK_DIR)
    if not os.path.isdir(d):
        return set()
    return {int(f[6:13]) for f in os.listdir(d)
            if f.startswith("chunk_") and f.endswith(".npz") and len(f) == 17 and f[6:13].isdigit()}


def _load(path: str, run_id: str, a: int, b: int) -> Metrics | None:
    """A finished chunk of this run holding seeds [a, b), or None (missing, unreadable, foreign)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["_tag"]) != run_id or not np.array_equal(z["seed"], np.arange(a, b)):
                return None
            return Metrics(**{f: z[f] for f in Metrics._fields})
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None


def _claim(out: str, ident: dict, resume: bool, launch: str) -> dict:
    """On process 0, before anything is written: check that ``out`` is free for this run
    (or holds it, with ``resume``) and write the manifest; raise :class:`OutDirError` otherwise."""
    path = os.path.join(out, RUN_FILE)
    if os.path.exists(path):
        try:
            with open(path) as fh:
                old = json.load(fh)
            old_ident = old["settings"]
            old["run_id"]  # noqa: B018  (KeyError below if missing)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise OutDirError(f"out directory {out!r}: {RUN_FILE} is unreadable ({type(exc).__name__}); nothing was "
                              f"changed: delete the directory to start over, or choose another.") from None
        diff = _diff(old_ident, ident, "there", "here")
        if diff:
            raise OutDirError(f"out directory {out!r} holds a Monte Carlo run with other settings ({diff}); nothing "
                              f"was changed: choose another directory, or delete it to start over.")
        if not resume:
            C = n_chunks(ident["n_seeds"], ident["chunk_size"])
            k = len(_done_chunks(out) & set(range(C)))
            state = "complete" if os.path.exists(os.path.join(out, CSV_FILE)) else f"{k} of {C} chunks done"
            raise OutDirError(f"out directory {out!r} already holds this run ({state}); nothing was changed: resume "
                              f"it (resume=True, CLI --resume) or delete the directory to start over.")
        manifest = dict(old, launch=launch, launches=int(old.get("launches", 1)) + 1)
    else:
        found = [f for f in (CSV_FILE, JSON_FILE, CHUNK_DIR, *_OTHER_RESULTS) if os.path.exists(os.path.join(out, f))]
        if found:
            raise OutDirError(f"out directory {out!r} holds Monte Carlo results ({', '.join(found)}) but no "
                              f"{RUN_FILE} to say which run they belong to; nothing was changed: choose another "
                              f"directory, or delete them.")
        manifest = {"run_id": _io.fingerprint(np.frombuffer(json.dumps(ident, sort_keys=True).encode(), np.uint8)),
                    "settings": ident, "versions": _versions(), "launch": launch, "launches": 1}
    os.makedirs(os.path.join(out, CHUNK_DIR), exist_ok=True)
    _io.write_json(path, manifest)
    return manifest


def _agree(ident: dict, extra: dict) -> None:
    """Every process was given the same run: else a ValueError (on all of them) naming the differences."""
    mine = json.dumps(dict(ident, **extra), sort_keys=True).encode()
    all_ = [json.loads(b) for b in _cluster.allgather_bytes(mine, "mc-settings")]
    bad = [(q, _diff(all_[0], s, "on process 0", f"on process {q}")) for q, s in enumerate(all_) if s != all_[0]]
    if bad:
        raise ValueError("the processes were given different Monte Carlo settings: "
                         + " | ".join(f"process {q}: {d}" for q, d in bad) + "; nothing was written.")


_ERRORS = {"OutDirError": OutDirError, "ValueError": ValueError, "OSError": OSError}


def _on_all(fn, name: str):
    """Run ``fn()`` on process 0 and hand its result (JSON) to every process; if it
    raises, every process raises (the others a copy: no one is left waiting)."""
    if not _cluster.active():
        return fn()
    payload, error = None, None
    if _cluster.is_main():
        try:
            payload = json.dumps({"ok": fn()})
        except Exception as exc:  # noqa: BLE001  (re-raised below, here and on the others)
            error = exc
            kind = next((k for k, t in _ERRORS.items() if type(exc) is t), None) or (
                "OSError" if isinstance(exc, OSError) else "ValueError" if isinstance(exc, ValueError) else None)
            payload = json.dumps({"error": f"on process 0: {exc}" if kind is None else str(exc), "type": kind})
    got = json.loads(_cluster.broadcast_bytes(payload.encode() if payload else None, name).decode())
    if error is not None:
        raise error
    if "error" in got:
        raise _ERRORS.get(got["type"], RuntimeError)(got["error"])
    return got["ok"]


def stream(fn, fn_contour, sc, keys, *, seed, out, resume: bool = False, chunk_size: int = 256, devices=None,
           progress: bool = False) -> dict:
    """The streamed Monte Carlo run of :func:`ibvs_jax.monte_carlo` with ``out`` (see the module docstring).

    Args:
      fn: jitted key-vmapped ``(sc, keys) -> (Metrics, f [B, T, 2])`` (windowed contour search, and
        the tip positions it scored); fn_contour: jitted ``(sc, f [k, T, 2]) -> ContourStats`` (the
        global search, for the seeds whose windowed search may have missed).
      sc: the scenario (validated by the caller).
      keys: (n,) PRNG keys, seed i = keys[i]; ``seed``: the root seed they came from (None: user keys).
      out: the output directory (the same, shared, on every process).
      resume: continue the run found in ``out`` (its settings must match).
      chunk_size: seeds per chunk and per compiled call (≥ 1).
      devices: this process's devices (default ``jax.local_devices()``).
      progress: a tqdm bar (seeds/s) on process 0.
    Returns:
      The summary written to ``out/montecarlo.json`` (on every process).
    Raises:
      OutDirError: ``out`` holds another run, or this one without ``resume``.
      ValueError: the processes were given different settings.
    """
    t0 = time.perf_counter()
    out = os.fspath(out)
    n = int(keys.shape[0])
    ident = run_settings(sc, n, seed, keys, chunk_size)
    if _cluster.active():
        _agree(ident, {"resume": bool(resume), "out": out})
    launch = _on_all(lambda: uuid.uuid4().hex, "mc-launch")
    manifest = _on_all(lambda: _claim(out, ident, resume, launch), "mc-claim")
    if _cluster.active():  # every process sees process 0's manifest, or all of them stop
        errs = [json.loads(b) for b in _cluster.allgather_bytes(
            json.dumps(None if _cluster.is_main() else _shared_error(out, launch)).encode(), "mc-shared")]
        bad = [f"process {q}" for q, e in enumerate(errs) if e]
        if bad:
            raise ValueError(f"out directory {out!r} is not the one process 0 writes to ({', '.join(bad)} cannot "
                             f"see its {RUN_FILE} of this launch): give every process the same directory on a "
                             f"shared filesystem.")
    run_id = manifest["run_id"]
    C = n_chunks(n, chunk_size)
    # Every process sees the same list (process 0's listing), taken before anyone writes.
    missing = _on_all(lambda: sorted(set(range(C)) - _done_chunks(out)), "mc-missing")
    mine = missing[_cluster.process_index()::_cluster.process_count()]
    runner = _Runner(fn, fn_contour, sc, keys, chunk_size, devices)
    seeds_done = n - sum(b - a for a, b in (chunk_range(c, n, chunk_size) for c in missing))
    t_work = time.perf_counter()
    computed = [0, 0]  # chunks, seeds (this process)
    counter = f"{run_id}/{launch}/seeds"
    with _bar(progress and _cluster.is_main(), n, seeds_done, "monte carlo") as bar:
        def save(cid, m):
            a, b = chunk_range(cid, n, chunk_size)
            _io.savez(_chunk_path(out, cid), _tag=np.asarray(run_id), seed=np.arange(a, b), **m._asdict())
            computed[0] += 1
            computed[1] += b - a
            bar(seeds_done + _cluster.add(counter, b - a))
        runner.run(mine, save)
        t_mine = time.perf_counter() - t_work
        per_process = [json.loads(b) for b in _cluster.allgather_bytes(json.dumps(
            {"process": _cluster.process_index(), "devices": len(runner.devices), "chunks": computed[0],
             "seeds": computed[1], "wall_s": t_mine,
             "seeds_per_s": computed[1] / t_mine if computed[1] and t_mine > 0 else None}).encode(), "mc-done")]
        bar(n)  # every process has finished

    def merge():
        return _merge(out, manifest, runner, per_process, t0, len(missing))

    return _on_all(merge, "mc-summary")


def _shared_error(out: str, launch: str, wait_s: float = 30.0) -> str | None:
    """None if this process sees process 0's manifest of this launch (``out`` is one shared
    directory), else what it saw."""
    path = os.path.join(out, RUN_FILE)
    deadline = time.monotonic() + wait_s
    seen = "no file"
    while True:  # a network filesystem may show the new file a little later
        try:
            with open(path) as fh:
                if json.load(fh).get("launch") == launch:
                    return None
            seen = "another launch's manifest"
        except (OSError, ValueError) as exc:
            seen = type(exc).__name__
        if time.monotonic() > deadline:
            return seen
        time.sleep(0.2)


class _Moments:
    """Mean, M2, min, max of a stream of chunks, in float64 (Chan et al.'s pairwise update)."""

    def __init__(self):
        self.n, self.mean, self.m2, self.lo, self.hi = 0, 0.0, 0.0, math.inf, -math.inf

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64)
        k = x.size
        if not k:
            return
        mu = float(np.mean(x))
        m2 = float(np.sum((x - mu) ** 2))
        d = mu - self.mean
        tot = self.n + k
        self.mean += d * k / tot
        self.m2 += m2 + d * d * self.n * k / tot
        self.n = tot
        lo, hi = float(np.min(x)), float(np.max(x))
        self.lo = lo if math.isnan(lo) else min(self.lo, lo)
        self.hi = hi if math.isnan(hi) else max(self.hi, hi)

    def summary(self) -> dict:
        n = self.n
        std = math.sqrt(self.m2 / (n - 1)) if n > 1 else 0.0
        return {"mean": self.mean, "std": std, "ci95": 1.96 * std / math.sqrt(n) if n > 1 else 0.0,
                "min": self.lo, "max": self.hi}


def _fmt(dtype) -> str:
    dt = np.dtype(dtype)
    if dt.kind in "biu":
        return "%d"
    return "%.17g" if dt.itemsize > 4 else "%.9g"


def _merge(out, manifest, runner, per_process, t0, n_computed_chunks) -> dict:
    """Process 0, after every process finished: one pass over the chunks in order →
    ``per_seed.csv`` (atomic) and the summary ``montecarlo.json``. A chunk that is
    missing or unreadable here (a stale or damaged file) is computed now."""
    t_merge = time.perf_counter()
    ident, run_id = manifest["settings"], manifest["run_id"]
    n, chunk = ident["n_seeds"], ident["chunk_size"]
    moments = {f: _Moments() for f in Metrics._fields}
    first_bad = None
    redone = 0
    with _io.atomic_path(os.path.join(out, CSV_FILE), ".csv") as tmp, open(tmp, "w") as fh:
        fh.write(",".join(("seed",) + Metrics._fields) + "\n")
        for cid in range(n_chunks(n, chunk)):
            a, b = chunk_range(cid, n, chunk)
            m = _load(_chunk_path(out, cid), run_id, a, b)
            if m is None:
                m = runner.compute(cid, runner.devices[0])
                _io.savez(_chunk_path(out, cid), _tag=np.asarray(run_id), seed=np.arange(a, b), **m._asdict())
                redone += 1
            cols = [np.arange(a, b)] + [np.asarray(getattr(m, f)) for f in Metrics._fields]
            # float64 holds every column exactly (float32 values, counts < 2^53, flags as 0/1).
            np.savetxt(fh, np.column_stack([c.astype(np.float64) for c in cols]),
                       fmt=",".join(_fmt(c.dtype) for c in cols))
            for f in Metrics._fields:
                moments[f].add(getattr(m, f))
            if first_bad is None:
                bad = ~np.asarray(m.all_finite, bool)
                for f in Metrics._fields:
                    x = np.asarray(getattr(m, f))
                    if x.dtype.kind in "fc":
                        bad |= ~np.isfinite(x)
                if bad.any():
                    first_bad = a + int(np.flatnonzero(bad)[0])
    d = os.path.join(out, CHUNK_DIR)
    for f in os.listdir(d):  # temporary files of killed writers (nobody writes any more)
        if f.startswith(".tmp-"):
            with contextlib.suppress(OSError):
                os.remove(os.path.join(d, f))
    wall = time.perf_counter() - t0
    summary = {
        "seeds": n, "seed": ident["seed"], "chunk_size": chunk, "controller": ident["controller"],
        "depth": ident["depth_mode"], "processes": _cluster.process_count(),
        "devices": sum(p["devices"] for p in per_process),
        "metrics": {f: moments[f].summary() for f in Metrics._fields},
        "nonfinite": {"first_seed": first_bad},
        "chunks": {"total": n_chunks(n, chunk), "computed": n_computed_chunks + redone,
                   "reused": n_chunks(n, chunk) - n_computed_chunks - redone},
        "per_process": per_process, "wall_s": wall, "merge_s": time.perf_counter() - t_merge,
        "run_id": run_id, "settings": ident, "versions": _versions(),
        "files": {"per_seed": CSV_FILE, "chunks": CHUNK_DIR + "/", "manifest": RUN_FILE},
    }
    _io.write_json(os.path.join(out, JSON_FILE), summary)
    return json.loads(json.dumps(_io.to_jsonable(summary)))
