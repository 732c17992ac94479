"""The cache of traced programs (ibvs_jax._trace_cache, issue 12): a program loaded
from the cache is the program ``jax.jit`` builds (bitwise equal outputs), a second
"process" (a fresh wrapper) does not trace, and every input of the trace is in the key."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ibvs_jax as ij
from ibvs_jax import _compile, _trace_cache, runtime, sim
from ibvs_jax import tuning as T


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """The trace cache on, in an empty directory, for this test only."""
    monkeypatch.setattr(_trace_cache, "_dir", str(tmp_path / "traced"))
    monkeypatch.delenv("IBVS_JAX_TRACE_CACHE", raising=False)
    monkeypatch.delenv("IBVS_JAX_TRACE_CACHE_DIR", raising=False)
    return tmp_path / "traced"


def _files(d):
    return sorted(p for p in os.listdir(d) if p.endswith(".ibvs-traced")) if os.path.isdir(d) else []


def _equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


def test_a_fresh_wrapper_loads_instead_of_tracing(cache):
    """Python runs the function once: the second wrapper (what a second process
    builds) finds the stored program, equal to the first call's result."""
    traces = []

    def f(d, x):
        traces.append(1)
        return {"s": jnp.sin(d["a"]) * x, "n": (jnp.sum(x), jnp.max(x))}

    args = ({"a": jnp.arange(3.0)}, jnp.ones(3))
    first = _compile.jit(f, cache_key="test.f")(*args)
    assert len(traces) == 1 and len(_files(cache)) == 1
    second = _compile.jit(f, cache_key="test.f")(*args)
    assert len(traces) == 1, "the second wrapper traced again"
    _equal(first, second)
    # a new shape, dtype or weak type is a new program
    _compile.jit(f, cache_key="test.f")({"a": jnp.arange(4.0)}, jnp.ones(4))
    _compile.jit(f, cache_key="test.f")({"a": jnp.arange(3.0)}, jnp.ones(3, jnp.float32))
    _compile.jit(f, cache_key="test.f")({"a": jnp.arange(3.0)}, 2.0)
    assert len(traces) == 4 and len(_files(cache)) == 4
    # so is another closure (the caller's cache_key)
    _compile.jit(f, cache_key="test.f other closure")(*args)
    assert len(traces) == 5 and len(_files(cache)) == 5
    _equal(first, jax.jit(f)(*args))


def test_weak_types_and_the_jax_configuration_are_part_of_the_signature(cache):
    """A Python float and a float array of the same dtype and shape are two programs for
    jax.jit (weak types promote differently); so is the same call under another JAX
    configuration: a cached program traced under ``rank_promotion="allow"`` must not
    run under ``"raise"``, where jax.jit raises."""
    traces = []

    def f(x, y):
        traces.append(1)
        return x + y

    g = _compile.jit(f, cache_key="test.weak")
    a = jnp.ones(3)
    g(a, jnp.asarray(2.0, a.dtype))
    g(a, 2.0)  # weak
    assert len(traces) == 2 and len(_files(cache)) == 2
    m = jnp.ones((2, 3))
    g(a, m)  # rank promotion (3,) + (2, 3), allowed by default
    with jax.numpy_rank_promotion("raise"):
        with pytest.raises(ValueError, match="rank"):
            g(a, m)


def test_weak_typed_outputs_and_changed_sources_are_not_cached(cache, monkeypatch):
    n0 = len(_trace_cache.failures)
    out = _compile.jit(lambda x: (x * 2, 2.0), cache_key="test.weak-out")(jnp.ones(2))
    assert jax.tree.leaves(out)[1].weak_type and _files(cache) == []  # the plain jit's result
    assert "weak" in _trace_cache.failures[n0][1]
    monkeypatch.setattr(_trace_cache, "_IMPORTED_AT", 0.0)  # as if a source file changed after the import
    _compile.jit(lambda x: x * 3, cache_key="test.changed")(jnp.ones(2))
    assert _files(cache) == []


def test_debugging_flags_use_the_plain_jit(cache):
    with jax.debug_nans(True):
        _compile.jit(lambda x: x * 4, cache_key="test.debug")(jnp.ones(2))
    assert _files(cache) == []


def test_off_without_a_directory_or_with_the_switch(cache, monkeypatch):
    traces = []

    def f(x):
        traces.append(1)
        return x + 1

    monkeypatch.setenv("IBVS_JAX_TRACE_CACHE", "0")
    _compile.jit(f, cache_key="test.off")(jnp.ones(2))
    assert _files(cache) == []
    monkeypatch.setenv("IBVS_JAX_TRACE_CACHE", "maybe")
    with pytest.raises(ValueError, match="IBVS_JAX_TRACE_CACHE must be 0 .* got 'maybe'"):
        _compile.jit(f, cache_key="test.off")(jnp.ones(2))
    monkeypatch.setenv("IBVS_JAX_TRACE_CACHE", "off")
    monkeypatch.delenv("IBVS_JAX_TRACE_CACHE")
    monkeypatch.setattr(_trace_cache, "_dir", None)
    _compile.jit(f, cache_key="test.off")(jnp.ones(2))
    assert _files(cache) == [] and traces  # (jax.jit shares one trace of f between the two wrappers)
    monkeypatch.setenv("IBVS_JAX_TRACE_CACHE_DIR", str(cache))  # the library's switch without the CLI
    assert _trace_cache.get_dir() == str(cache)
    _compile.jit(f, cache_key="test.off")(jnp.ones(3))
    assert len(_files(cache)) == 1


def test_a_corrupt_file_is_traced_again_and_replaced(cache):
    def f(x):
        return x * 3

    x = jnp.arange(5.0)
    _compile.jit(f, cache_key="test.corrupt")(x)
    (name,) = _files(cache)
    (cache / name).write_bytes(b"not a program")
    np.testing.assert_array_equal(np.asarray(_compile.jit(f, cache_key="test.corrupt")(x)), np.asarray(x * 3))
    assert (cache / name).stat().st_size > 100  # rewritten with the program


def test_the_directory_keeps_the_most_recently_used_programs(cache, monkeypatch):
    monkeypatch.setattr(_trace_cache, "MAX_FILES", 2)
    g = _compile.jit(lambda x: x * 5, cache_key="test.lru")
    g(jnp.ones(1))
    first = _files(cache)
    os.utime(cache / first[0], (1.0, 1.0))  # long ago
    g(jnp.ones(2))
    g(jnp.ones(3))
    left = _files(cache)
    assert len(left) == 2 and first[0] not in left


def test_a_failing_export_falls_back_to_the_plain_jit(cache, monkeypatch):
    def boom(*a):
        raise RuntimeError("cannot export")

    monkeypatch.setattr(_trace_cache, "export_flat", boom)
    n0 = len(_trace_cache.failures)
    out = _compile.jit(lambda x: x - 1, cache_key="test.fallback")(jnp.ones(2))
    np.testing.assert_array_equal(np.asarray(out), [0.0, 0.0])
    assert len(_trace_cache.failures) == n0 + 1 and _files(cache) == []


def test_a_genuine_error_in_the_function_still_raises(cache):
    def bad(x):
        raise ValueError("field x: bad value")

    g = _compile.jit(bad, cache_key="test.error")
    with pytest.raises(ValueError, match="field x"):
        g(jnp.ones(2))
    # the wrapper still uses the cache for other signatures
    ok = _compile.jit(lambda x: x / 2, cache_key="test.error-then-ok")
    ok(jnp.ones(2))
    assert len(_files(cache)) == 1


def test_the_key_holds_every_input_of_the_trace(monkeypatch):
    """A package switch flipped at run time (tests and users do: ``sim.LEAN_STEP``),
    the JAX configuration, the compiler options, the closure, the argument tree
    and each leaf's shape / dtype / sharding: each changes the key."""
    sc = ij.make_scenario(n_steps=40)
    keys = ij.seed_keys(0, 2)
    leaves, tree = jax.tree.flatten((sc, keys))
    sig = _trace_cache.signature(leaves)
    base = _trace_cache.key("p", "c", {}, tree, sig)
    assert _trace_cache.key("p", "c", {}, tree, sig) == base
    with jax.numpy_rank_promotion("raise"):
        assert _trace_cache.key("p", "c", {}, tree, sig) != base
    with monkeypatch.context() as m:
        m.setattr(sim, "LEAN_STEP", not sim.LEAN_STEP)
        assert _trace_cache.key("p", "c", {}, tree, sig) != base
    with jax.enable_x64(not jax.config.jax_enable_x64):
        assert _trace_cache.key("p", "c", {}, tree, sig) != base
    assert _trace_cache.key("p", "c", {"xla_backend_optimization_level": 1}, tree, sig) != base
    assert _trace_cache.key("p", "c2", {}, tree, sig) != base
    assert _trace_cache.key("q", "c", {}, tree, sig) != base
    sc2 = ij.make_scenario(n_steps=40, controller="pi")  # a static field: another tree
    assert _trace_cache.key("p", "c", {}, jax.tree.structure((sc2, keys)), sig) != base
    sig2 = _trace_cache.signature(jax.tree.leaves((sc, ij.seed_keys(0, 4))))
    assert _trace_cache.key("p", "c", {}, tree, sig2) != base
    sig3 = _trace_cache.signature(jax.tree.leaves((jax.tree.map(lambda x: x.astype(jnp.float32)
                                                                if x.dtype == jnp.float64 else x, sc), keys)))
    assert sig3 != sig and _trace_cache.key("p", "c", {}, tree, sig3) != base
    moved = jax.device_put(keys, jax.sharding.SingleDeviceSharding(jax.devices()[-1]))
    if len(jax.devices()) > 1:
        assert _trace_cache.signature([moved]) != _trace_cache.signature([keys])


def test_the_tuner_program_from_the_cache_is_the_jit_program(cache):
    """The real closed loop (the tuner's per-seed evaluation, a short horizon, quantised
    encoders on, so any other compilation would show): exported and stored, bitwise
    equal to ``jax.jit`` with the same compiler options. (Loading without tracing is
    the first test's; a real program would compile once more here.)"""
    names = ("smc.k",)
    theta = {"smc.k": jnp.log(jnp.asarray(0.6))}
    keys, ukeys = ij.seed_keys(2, 2), jax.random.split(jax.random.key(0), 2)
    _, ev = T.make_objective(ij.make_scenario(n_steps=40, feed_rate=240.0, laps=1), names, None, "mean", 0.25)
    first = ev.per_seed(theta, keys, ukeys)
    assert len(_files(cache)) == 1
    _equal(first, ev.per_seed._get()(theta, keys, ukeys))


def test_the_tuner_programs_name_the_scenario_they_close_over():
    """The tuner's programs close over the scenario (XLA folds it into constants): two
    scenarios that differ only in a value (same shapes, same tree) must not share a
    stored program, which would return the first one's numbers. So every program's
    closure key names the scenario's fingerprint and the objective's settings."""
    names = ("smc.k",)
    sc_a, sc_b = (ij.make_scenario(n_steps=40, feed_rate=f, laps=1) for f in (240.0, 200.0))

    def closure_keys(*a, **k):
        vg, ev = T.make_objective(*a, **k)
        return [f._cache_key for f in (vg.per_seed, ev.per_seed)]

    base = closure_keys(sc_a, names, None, "mean", 0.25)
    assert len(set(base)) == 2  # gradient and evaluation: two programs
    assert closure_keys(sc_a, names, None, "mean", 0.25) == base
    for other in (closure_keys(sc_b, names, None, "mean", 0.25),
                  closure_keys(sc_a, names, None, "mean", 0.25, loss="contour+tracking"),
                  closure_keys(sc_a, names, None, "mean", 0.25, window=None),
                  closure_keys(sc_a, names, None, "mean", 0.25, grad_mode="forward"),
                  closure_keys(sc_a, names, sim.make_uncertainty(mu_scale=0.05), "mean", 0.25),
                  closure_keys(sc_a, names, sim.make_uncertainty(mu_scale=0.06), "mean", 0.25),
                  closure_keys(sc_a, names, None, "mean", 0.25, max_contour_error=0.4, lap_time_ref=10.0)):
        assert other[0] != base[0]
    assert closure_keys(sc_a, names, sim.make_uncertainty(mu_scale=0.05), "mean", 0.25) != \
        closure_keys(sc_a, names, sim.make_uncertainty(mu_scale=0.06), "mean", 0.25)


def test_enable_compile_cache_turns_it_on_beside_a_local_compilation_cache(tmp_path, monkeypatch):
    monkeypatch.setattr(_trace_cache, "_dir", None)
    monkeypatch.delenv("IBVS_JAX_TRACE_CACHE", raising=False)
    monkeypatch.delenv("IBVS_JAX_TRACE_CACHE_DIR", raising=False)
    prev = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "xla"))
    try:
        assert runtime.enable_compile_cache() == str(tmp_path / "xla")
        assert _trace_cache.get_dir() == str(tmp_path / "xla" / "traced")
        monkeypatch.setenv("IBVS_JAX_TRACE_CACHE", "0")
        assert _trace_cache.get_dir() is None
    finally:
        jax.config.update("jax_compilation_cache_dir", prev)


_KEY_SCRIPT = """
import jax, jax.numpy as jnp, ibvs_jax as ij
from ibvs_jax import _trace_cache as C
leaves, tree = jax.tree.flatten((ij.make_scenario(n_steps=5), jnp.ones(3)))
print("KEY", C.key("p", "c", {}, tree, C.signature(leaves)))
"""


def test_two_processes_compute_the_same_key():
    """What the cache is for: a second process finds the first one's program. (A
    per-process value in the key — the module's own import time was one — turns the
    cache into a write-only store without any test of a single process noticing.)"""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if not k.startswith("IBVS_JAX_")}
    procs = [subprocess.Popen([sys.executable, "-c", _KEY_SCRIPT], stdout=subprocess.PIPE, text=True, env=env)
             for _ in range(2)]
    keys = [[ln for ln in p.communicate(timeout=120)[0].splitlines() if ln.startswith("KEY ")] for p in procs]
    assert all(len(k) == 1 for k in keys), keys
    assert keys[0] == keys[1]
