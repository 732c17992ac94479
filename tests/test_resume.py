"""Nothing lost: Monte Carlo chunks are written atomically and an interrupted
run resumes without recomputing finished work (issue 6).

* The CLI test interrupts ``ibvs-jax montecarlo --out`` (the streamed run,
  :mod:`ibvs_jax.stream`) with SIGINT once its first chunk file exists, checks
  exit status 130 and the finished chunks, resumes with ``--resume`` and
  compares with an uninterrupted run (``per_seed.csv`` byte for byte). The three
  processes share a JAX persistent compilation cache (the first one compiles,
  the other two load), which keeps the test to about half a minute.
* The in-process tests drive :func:`ibvs_jax.batch.map_seeds` with a cheap
  jitted function and a call counter: exactly the missing chunks are
  recomputed, and unreadable / foreign chunk files are never trusted.
"""

import os
import signal
import subprocess
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ibvs_jax import _io, batch

# ----------------------------------------------------------------------------- the CLI, interrupted for real

N_SEEDS, CHUNK = 120, 3  # 40 chunks of ~0.05 s: the SIGINT lands mid-run
CLI = [sys.executable, "-m", "ibvs_jax.cli", "montecarlo", "--x64", "--devices", "1", "--feed-rate", "240",
       "--depth", "fixed", "--json", "--seeds", str(N_SEEDS), "--chunk", str(CHUNK)]


# A shell starts background jobs with SIGINT ignored, and Python only installs
# its KeyboardInterrupt handler when SIGINT is at its default: the interrupted
# run restores it first (in the child, not with preexec_fn: no fork of JAX's threads).
SIGINT_CLI = [sys.executable, "-c", "import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
              "runpy.run_module('ibvs_jax.cli', run_name='__main__', alter_sys=True)"] + CLI[3:]


def _env(cache):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "JAX_"))}
    env["JAX_COMPILATION_CACHE_DIR"] = str(cache)
    env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    return env


def _chunks(d):
    cdir = os.path.join(d, "chunks")
    return sorted(f for f in os.listdir(cdir) if f.startswith("chunk_")) if os.path.isdir(cdir) else []


def _stat(path):
    st = os.stat(path)
    with open(path, "rb") as fh:
        return st.st_ino, st.st_mtime_ns, fh.read()


@pytest.mark.long  # ~32 s; CI: tests/test_distributed.py kills a streamed run and resumes it to the same file
def test_cli_sigint_then_resume_loses_nothing(tmp_path):
    out, ref, cache = tmp_path / "mc", tmp_path / "ref", tmp_path / "jax-cache"
    first = out / "chunks" / "chunk_0000000.npz"
    p1 = subprocess.Popen(SIGINT_CLI + ["--out", str(out)], env=_env(cache), stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 400
        while not first.exists():
            assert p1.poll() is None, f"montecarlo exited early (rc {p1.returncode}): {p1.stderr.read()[-2000:]}"
            assert time.monotonic() < deadline, "no chunk written within 400 s"
            time.sleep(0.005)
        p1.send_signal(signal.SIGINT)
        _, err1 = p1.communicate(timeout=120)
    finally:
        if p1.poll() is None:
            p1.kill()
            p1.wait()
    assert p1.returncode == 130, err1[-2000:]
    lines = err1.strip().splitlines()
    assert lines[-1].startswith("ibvs-jax: interrupted") and "Traceback" not in err1

    n_total = -(-N_SEEDS // CHUNK)
    done = _chunks(out)
    assert 1 <= len(done) < n_total, f"{len(done)} of {n_total} chunks: the interrupt came too late"
    assert done == [f"chunk_{i:07d}.npz" for i in range(len(done))]
    cdir = out / "chunks"
    assert not [f for f in os.listdir(cdir) if f.startswith(".tmp")], "a temporary file was left behind"
    assert not (out / "montecarlo.json").exists() and not (out / "per_seed.csv").exists()
    before = {}
    for f in done:  # every finished chunk is complete and readable
        with np.load(cdir / f) as z:
            assert z["contour_rms"].shape == (CHUNK,) and np.all(np.isfinite(z["contour_rms"]))
        before[f] = _stat(cdir / f)

    # Resume, and (at the same time) an uninterrupted run into another directory.
    p2 = subprocess.Popen(CLI + ["--out", str(out), "--resume"], env=_env(cache), stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True)
    p3 = subprocess.Popen(CLI + ["--out", str(ref)], env=_env(cache), stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True)
    _, err2 = p2.communicate(timeout=400)
    _, err3 = p3.communicate(timeout=400)
    assert p2.returncode == 0, err2[-2000:]
    assert p3.returncode == 0, err3[-2000:]

    # (a) finished chunks were reused, not rewritten (same inode, mtime and bytes).
    for f, st in before.items():
        assert _stat(cdir / f) == st, f"{f} was rewritten on resume"
    assert len(_chunks(out)) == n_total
    # (b) the result equals the uninterrupted run, chunk by chunk and in total.
    for i in range(n_total):
        name = f"chunk_{i:07d}.npz"
        with np.load(cdir / name) as a, np.load(ref / "chunks" / name) as b:
            for k in b.files:
                np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name}: {k}")
    csv = (out / "per_seed.csv").read_text()
    assert csv == (ref / "per_seed.csv").read_text()
    assert len(csv.splitlines()) == N_SEEDS + 1 and csv.startswith("seed,tracking_mean,")
    assert (out / "montecarlo.json").exists()


# ----------------------------------------------------------------------------- map_seeds with a counter


class Toy(NamedTuple):
    a: jax.Array
    b: jax.Array


@jax.jit
def _toy(sc, keys):
    u = jax.vmap(lambda k: jax.random.uniform(k, (2,)))(keys)
    return Toy(a=sc * u[:, 0], b=u[:, 1])


class Counter:
    """``fn(sc, keys)`` for map_seeds that counts computed chunks (optionally
    raising KeyboardInterrupt at a given call, as Ctrl-C would)."""

    __name__ = "toy"

    def __init__(self, interrupt_at=None):
        self.calls, self.interrupt_at = 0, interrupt_at

    def __call__(self, sc, keys):
        self.calls += 1
        if self.calls == self.interrupt_at:
            raise KeyboardInterrupt
        return _toy(sc, keys)


SC = jnp.asarray(2.0)
KEYS = jax.random.split(jax.random.key(7), 10)  # chunk 3 → 4 chunks (3, 3, 3, 1)


def _map(ckpt, fn, keys=KEYS):
    return batch.map_seeds(fn, SC, keys, chunk_size=3, checkpoint_dir=ckpt, result_type=Toy)


@pytest.fixture(scope="module")
def reference():
    return _map(None, Counter())


def _same(a, b):
    for k in Toy._fields:
        np.testing.assert_array_equal(np.asarray(getattr(a, k)), np.asarray(getattr(b, k)), err_msg=k)


def test_interrupted_map_resumes_only_missing_chunks(tmp_path, reference):
    ckpt = tmp_path / "chunks"
    with pytest.raises(KeyboardInterrupt):
        _map(ckpt, Counter(interrupt_at=3))  # chunks 0 and 1 finished, chunk 2 interrupted
    assert sorted(os.listdir(ckpt)) == ["chunk_00000.npz", "chunk_00001.npz"]
    stats = {f: _stat(ckpt / f) for f in os.listdir(ckpt)}
    c = Counter()
    res = _map(ckpt, c)
    assert c.calls == 2  # chunks 2 and 3 only
    _same(res, reference)
    assert {f: _stat(ckpt / f) for f in stats} == stats
    c = Counter()
    _same(_map(ckpt, c), reference)
    assert c.calls == 0  # everything reused


def _write_garbage(path):
    path.write_bytes(b"this is not an npz file" * 10)


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _empty(path):
    path.write_bytes(b"")


def _foreign_tag(path):
    with np.load(path) as z:
        d = dict(z)
    d["_tag"] = np.asarray("0123456789abcdef")
    np.savez(path, **d)


def _missing_field(path):
    with np.load(path) as z:
        d = {k: z[k] for k in z.files if k != "b"}
    np.savez(path, **d)


CORRUPTIONS = [
    pytest.param(_write_garbage, id="garbage"),
    pytest.param(_truncate, id="truncated"),
    pytest.param(_empty, id="empty"),
    pytest.param(_foreign_tag, id="foreign-run"),
    pytest.param(_missing_field, id="missing-field"),
]


@pytest.mark.parametrize("corrupt", CORRUPTIONS)
def test_bad_chunk_file_is_never_read(tmp_path, reference, corrupt):
    ckpt = tmp_path / "chunks"
    _map(ckpt, Counter())
    corrupt(ckpt / "chunk_00001.npz")
    c = Counter()
    res = _map(ckpt, c)
    assert c.calls == 1  # only the bad chunk is recomputed
    _same(res, reference)
    c = Counter()
    _map(ckpt, c)
    assert c.calls == 0  # and it was rewritten in good order


def test_other_seeds_do_not_reuse_chunks(tmp_path, reference):
    ckpt = tmp_path / "chunks"
    _map(ckpt, Counter())
    other = jax.random.split(jax.random.key(8), 10)
    c = Counter()
    res = _map(ckpt, c, keys=other)
    assert c.calls == 4
    _same(res, _map(None, Counter(), keys=other))


def test_stale_temporary_file_is_ignored(tmp_path, reference):
    ckpt = tmp_path / "chunks"
    ckpt.mkdir()
    (ckpt / ".tmp-crashed.npz").write_bytes(b"half a file")
    _same(_map(ckpt, Counter()), reference)


def test_atomic_write_keeps_the_old_file_on_interrupt(tmp_path, monkeypatch):
    path = tmp_path / "metrics.npz"
    _io.savez(path, x=np.arange(3))
    old = path.read_bytes()

    def boom(fh, **arrays):
        fh.write(b"PK\x03\x04 half written")
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(KeyboardInterrupt):
        _io.savez(path, x=np.arange(5))
    assert path.read_bytes() == old
    assert os.listdir(tmp_path) == ["metrics.npz"]
    monkeypatch.undo()
    with pytest.raises(KeyboardInterrupt):
        with _io.atomic_path(tmp_path / "r.json") as tmp:
            open(tmp, "w").write("{")
            raise KeyboardInterrupt
    assert os.listdir(tmp_path) == ["metrics.npz"]


def test_a_ctrl_c_while_a_chunk_is_handed_over_keeps_that_chunk():
    """stream._Runner.run: a KeyboardInterrupt inside ``on_result`` (a Ctrl-C while the main thread
    writes chunk 1) still hands chunk 1 over, then re-raises: the chunk was computed, so it is kept
    (the long SIGINT test above once lost exactly this chunk: 0 and 2 on disk, 1 recomputed)."""
    from ibvs_jax import stream

    class Dev:
        id = 0

    runner = object.__new__(stream._Runner)  # only run()'s own state: one device, a toy compute
    runner.devices = [Dev()]
    runner.compute = lambda cid, dev: 10 * cid
    kept, calls = {}, []

    def on_result(cid, val):
        calls.append(cid)
        if cid == 1 and calls.count(1) == 1:
            raise KeyboardInterrupt  # mid-write, before anything is kept
        kept[cid] = val

    with pytest.raises(KeyboardInterrupt):
        runner.run(range(6), on_result)
    assert calls.count(1) == 2 and kept[1] == 10  # handed over again after the interrupt
    assert kept[0] == 0 and all(kept[c] == 10 * c for c in kept)
