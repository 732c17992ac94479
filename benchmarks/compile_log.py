"""Where a pytest run's compile time goes: a pytest plugin and its summary (issue 12, sixth pass).

As a plugin it registers a ``jax.monitoring`` listener in every (xdist) worker and appends one JSON
line per event — XLA compilation (``backend_compile_duration``, with ``fun_name``), tracing,
lowering, persistent-cache hit/miss — tagged with the running test's id, to
``$IBVS_JAX_COMPILE_LOG/<worker>.jsonl``. Subprocesses the tests start (CLI, ``reproduce``) are not
counted. Run as a script it summarises a log directory::

    IBVS_JAX_COMPILE_LOG=/tmp/clog PYTHONPATH=benchmarks pytest -p compile_log -q -n auto \\
        --dist loadfile -m "not long"
    python benchmarks/compile_log.py /tmp/clog [--top 30]

(With an empty ``JAX_COMPILATION_CACHE_DIR``, as ``.ci/run`` sets it, to count what CI compiles.)
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import sys
import time

_test = ["<collection>"]
_out = []


def _write(event, seconds, name=""):
    if _out and ("compile" in event or "cache" in event or "jaxpr" in event):
        _out[0].write(json.dumps([_test[0], event, seconds, name]) + "\n")


def pytest_configure(config):
    d = os.environ.get("IBVS_JAX_COMPILE_LOG")
    if not d:
        return
    import jax

    os.makedirs(d, exist_ok=True)
    _out.append(open(os.path.join(d, f"{os.environ.get('PYTEST_XDIST_WORKER', 'main')}.jsonl"), "w", buffering=1))
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, seconds, **kw: _write(event, seconds, str(kw.get("fun_name", ""))))
    jax.monitoring.register_event_listener(lambda event, **kw: _write(event, 0.0))


def pytest_runtest_setup(item):
    _test[0] = item.nodeid
    if _out:  # the worker's timeline: when each test file starts and the worker ends
        _out[0].write(json.dumps([item.nodeid, "/pytest/test_start", time.time(), ""]) + "\n")


def pytest_unconfigure(config):
    if _out:
        _out[0].write(json.dumps(["<end>", "/pytest/test_start", time.time(), ""]) + "\n")


def _timeline(log_dir):
    """Per worker: wall seconds spent in each test file (from test starts), in order."""
    shown = False
    for f in sorted(glob.glob(os.path.join(log_dir, "*.jsonl"))):
        starts = [json.loads(line) for line in open(f) if '"/pytest/test_start"' in line]
        if len(starts) < 2:
            continue
        shown = True
        files = []
        for (test, _, t, _), (_, _, t_next, _) in zip(starts, starts[1:]):
            name = test.split("::")[0]
            if files and files[-1][0] == name:
                files[-1][1] += t_next - t
            else:
                files.append([name, t_next - t])
        print(f"{os.path.basename(f)}: {starts[-1][2] - starts[0][2]:.0f} s, "
              + ", ".join(f"{n.split('/')[-1]} {s:.0f}" for n, s in files))
    if shown:
        print()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="summarise a compile log directory")
    p.add_argument("log_dir")
    p.add_argument("--top", type=int, default=30, help="largest programs to list")
    a = p.parse_args(argv)
    rows = [json.loads(line) for f in sorted(glob.glob(os.path.join(a.log_dir, "*.jsonl")))
            for line in open(f) if line.strip()]
    if not rows:
        p.error(f"no *.jsonl events in {a.log_dir!r}")
    count, secs = collections.Counter(), collections.defaultdict(float)
    _timeline(a.log_dir)
    rows = [r for r in rows if r[1] != "/pytest/test_start"]
    for _, event, s, _ in rows:
        count[event] += 1
        secs[event] += s
    print("| event | count | seconds |\n|---|---|---|")
    for event in sorted(count):
        print(f"| {event} | {count[event]} | {secs[event]:.1f} |")
    comp = [r for r in rows if r[1].endswith("backend_compile_duration")]
    big = [r for r in comp if r[2] >= 1.0]
    print(f"\nXLA compilations: {len(comp)}, {sum(r[2] for r in comp):.1f} s; >= 1 s: {len(big)}, "
          f"{sum(r[2] for r in big):.1f} s; < 1 s: {len(comp) - len(big)}, {sum(r[2] for r in comp if r[2] < 1):.1f} s")
    print("\n| seconds | program | test |\n|---|---|---|")
    for test, _, s, name in sorted(big, key=lambda r: -r[2])[:a.top]:
        print(f"| {s:.1f} | {name} | {test} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
