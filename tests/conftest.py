"""Test configuration: float64 everywhere (checks against references need it).

float32 behaviour is tested explicitly in subprocesses / with explicit dtypes.

Helpers for the tests (``from conftest import require, count_compiles``):

* :func:`require` imports an external *oracle* (roboticstoolbox, ruckig, ...):
  a missing oracle skips the test on a developer's machine but FAILS it when
  ``CI=true`` (``.ci/run`` sets it), so a reference check can never silently
  stop running in CI.
* :func:`count_compiles` counts XLA compilations through the public
  ``jax.monitoring`` events (no private ``_cache_size()``).
"""

from __future__ import annotations

import contextlib
import importlib
import os
import threading

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

#: XLA:CPU flags of the test processes (and the CLI subprocesses they start, which inherit the
#: environment), before JAX builds its backend. The fusion emitters off: the suite compiles ~2300
#: small eager programs, each ~40 % faster this way (BENCHMARKS.md, seventh pass); the library's
#: own programs set the emitters themselves (``ibvs_jax._compile.cpu_compiler_options``: off up to
#: 2048 seeds per device, on above), so they are built as users get them. LLVM at -O1 for the plain ``jax.jit`` / eager programs of the tests too: the level
#: the library compiles its own programs at (the tests' closed loops built with a plain ``jax.jit`` were
#: at XLA's -O2); the suite 312 vs 369 s, same machine, back to back (BENCHMARKS.md, ninth pass).
#: (-O0 is not used: the lean and readable SMC-sign steps then differ at 1e-9, above the 1e-10 pin.)
#: ``IBVS_JAX_TEST_XLA_FLAGS=""`` runs the tests with XLA's defaults.
TEST_XLA_FLAGS = os.environ.get("IBVS_JAX_TEST_XLA_FLAGS",
                                "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=1")
if TEST_XLA_FLAGS and TEST_XLA_FLAGS not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)


# --------------------------------------------------------------------------- oracles


def in_ci() -> bool:
    """``CI=true`` (or ``1`` / ``yes``) in the environment."""
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def require(module: str):
    """Import and return the oracle ``module``.

    If it cannot be imported the calling test is skipped — unless ``CI=true``,
    where it fails: in CI every reference must actually run. Works inside a test
    and at module level (then the whole module is skipped / errors).
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        msg = f"oracle {module!r} is not importable ({type(exc).__name__}: {exc})"
        if in_ci():
            pytest.fail(f"{msg}; CI=true: oracles must run, install the test extra (pip install -e '.[test]')",
                        pytrace=False)
        pytest.skip(f"{msg}; install the test extra to run this check", allow_module_level=True)


# --------------------------------------------------------------------------- compilations

#: Emitted by jax (``jax._src.dispatch.BACKEND_COMPILE_EVENT``, jax 0.4.31 .. 0.10) once per
#: XLA executable built — around ``compile_or_get_cached``, so a persistent-cache hit
#: counts too — with the kwarg ``fun_name`` (e.g. ``"jit(f)"``). Checked by experiment
#: on jax 0.10.2: a first call of a new jit emits it once for the function (plus once per
#: small eager op compiled on the way), a second call with the same shapes none.
BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


class CompileLog:
    """Compilations seen inside :func:`count_compiles`: ``names`` (``fun_name`` of each,
    in order), ``count`` (all of them) and ``of(substring)`` (those whose name contains it)."""

    def __init__(self):
        self.names: list[str] = []
        self._lock = threading.Lock()

    def _add(self, name: str) -> None:
        with self._lock:
            self.names.append(name)

    @property
    def count(self) -> int:
        return len(self.names)

    def of(self, substring: str) -> int:
        return sum(substring in n for n in self.names)

    def __repr__(self) -> str:
        return f"CompileLog(count={self.count}, names={self.names!r})"


def under_switch(module, name: str, fn, values=(True, False)):
    """``f(*args) -> tuple``: ``fn(*args)`` once per value of the switch ``module.name`` (a switch
    the package reads while tracing), so that ``jax.jit(f)`` builds every variant into one program:
    one compile, and the setup they share (command, noise draws) built once."""

    def f(*args):
        out = []
        for v in values:
            with pytest.MonkeyPatch.context() as mp:
                mp.setattr(module, name, v)
                out.append(fn(*args))
        return tuple(out)

    return f


@contextlib.contextmanager
def count_compiles():
    """Context manager counting XLA compilations (public ``jax.monitoring`` API)::

        with count_compiles() as log:
            f(x)
        assert log.of("jit(f)") == 0, log

    Only compilations by *this* process while the block runs are counted; jit's
    in-memory cache hits are not compilations and do not count.
    """
    log = CompileLog()
    active = [True]

    def listener(event, duration_secs, **kwargs):
        if active[0] and event == BACKEND_COMPILE_EVENT:
            log._add(str(kwargs.get("fun_name", "")))

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield log
    finally:
        active[0] = False
        unregister = getattr(jax.monitoring, "unregister_event_duration_listener", None)
        if unregister is not None:
            with contextlib.suppress(Exception):
                unregister(listener)


# --------------------------------------------------------------------------- the command line


def run_cli(argv, capsys):
    """``ibvs_jax.cli.main(argv)`` in this process: ``(exit status, stderr)`` (argparse's
    ``SystemExit`` becomes its status)."""
    from ibvs_jax import cli

    try:
        rc = cli.main(argv)
    except SystemExit as e:  # argparse
        rc = e.code
    return rc, capsys.readouterr().err


# --------------------------------------------------------------------------- scheduling

#: Files that hold the longest tests start first (longest-processing-time-first),
#: so that with ``pytest -n auto --dist loadfile`` (the README test command) the
#: long ones do not run alone on one core at the end while the other core idles.
#: Order only; nothing skipped. Ranked by each file's summed durations in a CI run
#: (``--durations=0``, 2026-12-15: 155 s, 75 s, 58 s, ... of 702 s in all).
_SLOW_FIRST = ("test_reproduce.py", "test_tune.py", "test_docs.py", "test_readme.py", "test_review_fixes.py",
               "test_distributed.py", "test_faults.py", "test_schedules.py", "test_sim.py", "test_fused.py",
               "test_observer.py", "test_ph_spline.py", "test_trace_cache.py", "test_robot.py", "test_metrics.py", "test_camera.py",
               "test_errors.py", "test_feedrate.py", "test_online_metrics.py", "test_interpolator.py")


def pytest_configure(config):
    # pytest-xdist (>= 3.6) reorders --dist loadfile's files by their number of tests
    # unless told not to; the order above is by time, which is what balances two cores.
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_SLOW_FIRST)}
    items.sort(key=lambda it: rank.get(it.path.name, len(rank)))
