"""Several processes on one machine (issue 16): ``jax.distributed`` on CPU with a
localhost coordinator, as on a cluster.

Each process pays the JAX import and its own compilations (a process other
than 0 gets no hit from the persistent compilation cache: its device has
another id), so the two-process Monte Carlo cases share one launch of two
processes, which

1. call ``monte_carlo(out=...)`` with different settings on process 1 (both must
   refuse, nothing written);
2. run ``monte_carlo`` in memory (every process gets every seed);
3. start a streamed run, in which process 1 SIGKILLs itself right after writing
   its first chunk file; the test then kills process 0 too (the job is dead).

This (pytest) process computes the references, one process with one device:
the same streamed run uninterrupted (first: in CI process 0 then loads its
compiled program from the persistent cache), and the in-memory run. Then it
*resumes* the killed two-process run (another process count: the per-seed
metrics do not depend on it): only the missing chunks are computed, the
finished ones are reused untouched, and ``per_seed.csv`` equals the
uninterrupted file byte for byte.

The two-process ``tune`` (equal to the one-process ``tune`` to 1e-6 in float64)
is marked ``long``: its two compilations per process cost ~35 s of CPU, more
than CI's budget leaves (``pytest -m long tests/test_distributed.py``).
The bad-input cases of the CLI and of ``out=`` need no second process and run
here before anything is compiled.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

import ibvs_jax as ij
from ibvs_jax import cluster, stream

from conftest import run_cli

N_SEEDS, CHUNK = 24, 2  # 12 chunks, 6 per process
SCENARIO = dict(feed_rate=240.0, laps=1, n_steps=20, depth_mode="fixed")  # 0.4 s of sim time
TUNE = dict(steps=2, n_seeds=4, val_seeds=4, val_every=2, gains=("smc.k", "smc.Ks"), progress=False)

_DRIVER = textwrap.dedent(r"""
    import json, os, signal, sys
    pid, port, stage, d = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
    import jax
    import numpy as np
    jax.config.update("jax_enable_x64", True)
    from ibvs_jax import cluster
    cluster.initialize(f"127.0.0.1:{port}", 2, pid, timeout_s=120)
    import ibvs_jax as ij
    from ibvs_jax import _io
    cfg = json.loads(sys.argv[5])
    sc = ij.default_scenario(**cfg["scenario"])
    n, chunk, res = cfg["n"], cfg["chunk"], {}
    if stage == "tune":
        t = ij.tune(sc.replace(quantize_encoders=False), **cfg["tune"])
        res = dict(loss=t.history["loss"], val=t.history["val_loss"], after=float(np.mean(t.after.contour_rms)),
                   gains={k: np.ravel(v).tolist() for k, v in t.gains_after.items()})
        if pid == 0:
            json.dump(res, open(os.path.join(d, "tune.json"), "w"))
        sys.exit(0)
    try:  # process 1 asks for one seed more
        ij.monte_carlo(sc, n_seeds=n + pid, chunk_size=chunk, out=os.path.join(d, "mm"), resume=True)
        res["mismatch"] = None
    except ValueError as exc:
        res["mismatch"] = str(exc)
    m = ij.monte_carlo(sc, n_seeds=n, chunk_size=chunk)  # in memory: gathered on every process
    one = ij.monte_carlo(sc, n_seeds=chunk, chunk_size=chunk)  # one chunk: process 1 has none to compute
    if pid == 0:
        np.savez(os.path.join(d, "in_memory.npz"), **{k: np.asarray(v) for k, v in m._asdict().items()})
        np.savez(os.path.join(d, "in_memory_one_chunk.npz"), **{k: np.asarray(v) for k, v in one._asdict().items()})
        json.dump(res, open(os.path.join(d, "result.json"), "w"))
    if pid == 1:  # die for real, right after the first chunk file of the streamed run is in place
        save = _io.savez
        def savez(path, **kw):
            save(path, **kw)
            if os.sep + "chunks" + os.sep in str(path):
                os.kill(os.getpid(), signal.SIGKILL)
        _io.savez = savez
    ij.monte_carlo(sc, n_seeds=n, chunk_size=chunk, out=os.path.join(d, "mc"))
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(tmp):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "JAX_"))}
    # A compilation cache shared by the launches (CI's, if it set one).
    env["JAX_COMPILATION_CACHE_DIR"] = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(tmp / "jax-cache")
    env["JAX_PLATFORMS"] = "cpu"
    env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    return env


def _launch(stage, d, cfg, env):
    port = _free_port()
    return [subprocess.Popen([sys.executable, "-c", _DRIVER, str(pid), str(port), stage, str(d), json.dumps(cfg)],
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for pid in (0, 1)]


def _finish(procs, timeout=300):
    out = []
    for p in procs:
        try:
            _, err = p.communicate(timeout=timeout)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
        out.append((p.returncode, err))
    return out


def _stat(path):
    st = os.stat(path)
    return st.st_ino, st.st_mtime_ns


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The two-process launch, the one-process references computed meanwhile, and
    the resume (here, one process) of the killed two-process run."""
    tmp = tmp_path_factory.mktemp("dist")
    d = tmp / "two"
    (d / "mm").mkdir(parents=True)  # a directory the mismatched call must not touch
    (d / "mm" / stream.RUN_FILE).write_text("{}")
    mm_before = _tree(d / "mm")
    sc = ij.default_scenario(**SCENARIO)
    # First, so that process 0 of the launch finds this program in CI's persistent compilation cache.
    ref = ij.monte_carlo(sc, n_seeds=N_SEEDS, chunk_size=CHUNK, out=tmp / "one")
    procs = _launch("mc", d, dict(scenario=SCENARIO, n=N_SEEDS, chunk=CHUNK), _env(tmp))
    try:
        mem = ij.monte_carlo(sc, n_seeds=N_SEEDS, chunk_size=CHUNK)  # the same compiled program
        deadline = time.monotonic() + 300
        while procs[1].poll() is None:  # process 1 kills itself after its first chunk
            assert procs[0].poll() is None, _finish(procs, 5)
            assert time.monotonic() < deadline, "process 1 did not die within 300 s"
            time.sleep(0.01)
        procs[0].kill()  # the job is dead: the other process goes too
        killed = _finish(procs, 60)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    chunks = d / "mc" / "chunks"
    before = {f: _stat(chunks / f) for f in os.listdir(chunks) if f.startswith("chunk_")}
    resumed = ij.monte_carlo(sc, n_seeds=N_SEEDS, chunk_size=CHUNK, out=d / "mc", resume=True)
    return dict(tmp=tmp, d=d, ref=ref, mem=mem, killed=killed, before=before, resumed=resumed,
                mm_before=mm_before, res=json.loads((d / "result.json").read_text()))


def _tree(root):
    return sorted((str(p), p.stat().st_mtime_ns, p.read_bytes() if p.is_file() else b"") for p in root.rglob("*"))


def test_killed_two_process_run_resumes_to_the_uninterrupted_file(runs):
    assert runs["killed"][1][0] == -signal.SIGKILL, runs["killed"][1][1][-2000:]
    n_total = -(-N_SEEDS // CHUNK)
    before = runs["before"]
    assert 1 <= len(before) < n_total, f"{len(before)} of {n_total} chunks before the resume"
    chunks = runs["d"] / "mc" / "chunks"
    # finished chunks were reused (same inode and mtime), only the missing ones computed
    assert {f: _stat(chunks / f) for f in before} == before
    assert runs["resumed"]["chunks"] == {"total": n_total, "computed": n_total - len(before), "reused": len(before)}
    # the same bytes as one process with one device, uninterrupted
    one, two = runs["tmp"] / "one", runs["d"] / "mc"
    assert (two / "per_seed.csv").read_bytes() == (one / "per_seed.csv").read_bytes()
    assert not [f for f in os.listdir(chunks) if f.startswith(".tmp")]
    assert runs["resumed"]["metrics"] == runs["ref"]["metrics"]


def test_two_process_in_memory_run_equals_one_process(runs):
    with np.load(runs["d"] / "in_memory.npz") as z, np.load(runs["d"] / "in_memory_one_chunk.npz") as z1:
        for f in ij.Metrics._fields:
            np.testing.assert_array_equal(z[f], np.asarray(getattr(runs["mem"], f)), err_msg=f)
            np.testing.assert_array_equal(z1[f], np.asarray(getattr(runs["mem"], f))[:CHUNK], err_msg=f)


def test_per_seed_csv_holds_the_in_memory_metrics(runs):
    m = runs["mem"]
    lines = (runs["tmp"] / "one" / "per_seed.csv").read_text().splitlines()
    assert lines[0].split(",") == ["seed", *ij.Metrics._fields]
    table = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
    np.testing.assert_array_equal(table[:, 0], np.arange(N_SEEDS))
    for j, f in enumerate(ij.Metrics._fields, start=1):
        np.testing.assert_array_equal(table[:, j], np.asarray(getattr(m, f), np.float64), err_msg=f)
    s = runs["ref"]["metrics"]["contour_rms"]
    x = np.asarray(m.contour_rms, np.float64)
    assert s["mean"] == pytest.approx(x.mean(), rel=1e-12)
    assert s["std"] == pytest.approx(x.std(ddof=1), rel=1e-9)
    assert s["ci95"] == pytest.approx(1.96 * x.std(ddof=1) / np.sqrt(N_SEEDS), rel=1e-9)
    assert (s["min"], s["max"]) == (x.min(), x.max())


def test_processes_with_different_settings_refuse_and_write_nothing(runs):
    msg = runs["res"]["mismatch"]
    assert msg is not None and "different Monte Carlo settings" in msg
    assert f"n_seeds: {N_SEEDS} on process 0, {N_SEEDS + 1} on process 1" in msg
    assert _tree(runs["d"] / "mm") == runs["mm_before"]


@pytest.mark.long
def test_two_process_tune_equals_one_process_tune(tmp_path):
    procs = _launch("tune", tmp_path, dict(scenario=SCENARIO, n=N_SEEDS, chunk=CHUNK, tune=TUNE), _env(tmp_path))
    try:
        sc = ij.default_scenario(**SCENARIO)
        t1 = ij.tune(sc.replace(quantize_encoders=False), **TUNE)
    finally:
        done = _finish(procs)
    for rc, err in done:
        assert rc == 0, err[-3000:]
    t2 = json.loads((tmp_path / "tune.json").read_text())
    np.testing.assert_allclose(t2["loss"], t1.history["loss"], rtol=1e-6, atol=0)
    np.testing.assert_allclose(t2["val"], t1.history["val_loss"], rtol=1e-6, atol=0)
    for k, v in t1.gains_after.items():
        np.testing.assert_allclose(t2["gains"][k], np.ravel(v), rtol=1e-6, atol=0, err_msg=k)
    assert t2["after"] == pytest.approx(float(np.mean(t1.after.contour_rms)), rel=1e-6)
    assert t1.history["loss"][1] != t1.history["loss"][0]  # it did move


# ----------------------------------------------------------------------------- one process: bad input, stale dirs


def test_stale_output_directory_is_refused_untouched(runs):
    sc = ij.default_scenario(**SCENARIO)
    one = runs["tmp"] / "one"
    snap = lambda: sorted((str(p), p.stat().st_mtime_ns) for p in one.rglob("*"))  # noqa: E731
    before = snap()
    with pytest.raises(stream.OutDirError, match=r"already holds this run \(complete\).*resume"):
        ij.monte_carlo(sc, n_seeds=N_SEEDS, chunk_size=CHUNK, out=one)
    with pytest.raises(stream.OutDirError, match=r"other settings \(seed: 0 there, 1 here\)"):
        ij.monte_carlo(sc, n_seeds=N_SEEDS, seed=1, chunk_size=CHUNK, out=one, resume=True)
    with pytest.raises(stream.OutDirError, match=r"chunk_size: 2 there, 3 here"):
        ij.monte_carlo(sc, n_seeds=N_SEEDS, chunk_size=3, out=one, resume=True)
    assert snap() == before
    legacy = runs["tmp"] / "legacy"
    (legacy / "montecarlo_chunks").mkdir(parents=True)
    with pytest.raises(stream.OutDirError, match=r"holds Monte Carlo results \(montecarlo_chunks\) but no"):
        ij.monte_carlo(sc, n_seeds=N_SEEDS, chunk_size=CHUNK, out=legacy, resume=True)
    assert os.listdir(legacy) == ["montecarlo_chunks"]
    with pytest.raises(ValueError, match=r"resume=True needs out=DIR"):
        ij.monte_carlo(sc, n_seeds=4, resume=True)
    with pytest.raises(ValueError, match=r"out=DIR .* or checkpoint_dir, not both"):
        ij.monte_carlo(sc, n_seeds=4, out=legacy, checkpoint_dir=legacy)


CLI_CASES = [
    ("num-processes-zero", ["--num-processes", "0"], r"--num-processes must be an integer >= 1; got '0'"),
    ("process-id-too-big", ["--num-processes", "2", "--process-id", "2", "--coordinator", "127.0.0.1:5"],
     r"--process-id must be an integer in \[0, 1\] for --num-processes 2; got 2"),
    ("process-id-alone", ["--process-id", "1"],
     r"--coordinator, --num-processes and --process-id go together; missing: --coordinator, --num-processes"),
    ("coordinator-no-port", ["--coordinator", "localhost"], r"--coordinator must be HOST:PORT .*; got 'localhost'"),
    ("seeds-word", ["--seeds", "many"], r"--seeds must be an integer; got 'many'"),
    ("seeds-negative", ["--seeds", "-5"], r"--seeds must be an integer >= 1; got '-5'"),
]


@pytest.mark.parametrize("cid,argv,match", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_cli_cluster_options_are_checked_before_jax_starts(capsys, monkeypatch, cid, argv, match):
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
    rc, err = run_cli(["montecarlo", "--devices", "1", *argv], capsys)
    lines = err.splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("ibvs-jax: error: "), err
    assert __import__("re").search(match, lines[0]), lines[0]


def test_cli_refuses_a_directory_of_another_run(runs, capsys, monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
    one = runs["tmp"] / "one"
    before = _tree(one)
    rc, err = run_cli(["montecarlo", "--devices", "1", "--out", str(one), "--seeds", str(N_SEEDS), "--resume"], capsys)
    lines = err.splitlines()
    assert rc == 2 and len(lines) == 1, err
    assert "holds a Monte Carlo run with other settings" in lines[0] and "nothing was changed" in lines[0], lines[0]
    assert _tree(one) == before


def test_unreachable_coordinator_times_out_with_one_line(capsys, monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
    port = _free_port()  # nobody listens there
    t = time.monotonic()
    rc, err = run_cli(["montecarlo", "--devices", "1", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                     "--process-id", "1", "--init-timeout", "1"], capsys)
    assert time.monotonic() - t < 30
    lines = err.splitlines()
    assert rc == 2 and len(lines) == 1, err
    assert f"coordinator 127.0.0.1:{port} unreachable: nothing accepted a connection within 1 s" in lines[0]
    assert not cluster.active()  # jax.distributed was never touched


def test_coordinator_alone_times_out_naming_the_missing_process():
    with pytest.raises(cluster.ClusterError, match=r"only 1 of 3 processes reached .*missing process id\(s\) 1, 2"):
        cluster._preflight("127.0.0.1", _free_port(), 3, 0, 0.5)


@pytest.mark.parametrize("kw,match", [
    (dict(num_processes=0), r"num_processes must be an integer >= 1; got 0"),
    (dict(coordinator="h:1", num_processes=2, process_id=2), r"process_id must be an integer in \[0, 1\]; got 2"),
    (dict(coordinator="h:1", num_processes=2), r"missing: process_id"),
    (dict(coordinator="h", num_processes=2, process_id=0), r"coordinator must be HOST:PORT"),
    (dict(timeout_s=0), r"timeout_s must be a finite number of seconds > 0; got 0"),
])
def test_initialize_checks_its_arguments(kw, match):
    with pytest.raises(ValueError, match=match):
        cluster.initialize(**kw)
    assert cluster.initialize() == 1 and cluster.initialize(num_processes=1) == 1  # nothing to start
