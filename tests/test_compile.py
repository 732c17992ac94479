"""The XLA options of the simulation programs (ibvs_jax/_compile.py).

LLVM -O1 on the CPU is a compile-time choice: the same HLO, so every metric
must equal XLA's default build to round-off (float64, encoder quantisation
off: 1e-10 relative; 7e-13 observed in tau_peak, LLVM contracts or orders a few
operations differently; with quantisation on, a flipped encoder count moves
tau_peak by ~2 %, as any change of the compiled program does), and the
override switch must restore the default.
"""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ibvs_jax as ij
from ibvs_jax import _compile, batch, runtime


#: XLA's defaults of the three options (xla/debug_options_flags.cc: backend optimisation level 3, the
#: CPU fusion emitters on, 256-bit vectors), which the test process's XLA_FLAGS override (tests/conftest.py).
XLA_DEFAULTS = {"xla_backend_optimization_level": 3, "xla_cpu_use_fusion_emitters": True,
                "xla_cpu_prefer_vector_width": 256}
#: The package's vector width on this CPU (512 where it has AVX-512F; else XLA's default, not set).
WIDTH = {"xla_cpu_prefer_vector_width": 512} if _compile.host_has_avx512() else {}


@pytest.mark.long  # ~13 s (two compiles of the loop); `pytest -m long` runs it
def test_cpu_programs_get_the_options_and_equal_the_default_build():
    assert _compile.cpu_compiler_options() == {"xla_backend_optimization_level": 1, "xla_cpu_use_fusion_emitters": False,
                                               **WIDTH}
    sc = ij.make_scenario(feed_rate=240.0, laps=1, n_steps=120, quantize_encoders=False)  # a short lap, scored
    keys = ij.seed_keys(3, 4)
    ours = batch._batched.lower(sc, keys)
    # XLA's own defaults, set explicitly: the test process's XLA_FLAGS (conftest) change both
    default = jax.jit(jax.vmap(batch.rollout_metrics, in_axes=(None, 0)),
                      compiler_options=XLA_DEFAULTS).lower(sc, keys)
    assert ours.as_text() == default.as_text()  # same program; only LLVM's level and vector width differ
    a, b = ours.compile()(sc, keys), default.compile()(sc, keys)
    for f in a._fields:
        np.testing.assert_allclose(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), rtol=1e-10, atol=1e-12,
                                   err_msg=f)
    assert float(jnp.mean(a.contour_rms)) > 0


@pytest.mark.parametrize("value, expected", [("", {}), ("2", {"xla_backend_optimization_level": 2, "xla_cpu_use_fusion_emitters": False,
                                                              **WIDTH})])
def test_the_environment_switch(value, expected, monkeypatch):
    monkeypatch.setenv("IBVS_JAX_XLA_OPT_LEVEL", value)  # read when a program is first built
    assert _compile.cpu_compiler_options() == expected


def test_the_vector_width_follows_the_cpu_and_its_switch(monkeypatch):
    cpuinfo = "/proc/cpuinfo"
    if os.path.exists(cpuinfo):  # an independent reading of the same CPU flag (Linux)
        flags = next((ln.split(":", 1)[1].split() for ln in open(cpuinfo) if ln.startswith("flags")), [])
        assert _compile.host_has_avx512() == ("avx512f" in flags)
    assert _compile.vector_width() == (512 if _compile.host_has_avx512() else None)  # auto, the default
    for value, width in (("auto", 512 if _compile.host_has_avx512() else None), ("256", 256), (" 512 ", 512)):
        monkeypatch.setenv("IBVS_JAX_VECTOR_WIDTH", value)
        assert _compile.vector_width() == width
        assert _compile.cpu_compiler_options().get("xla_cpu_prefer_vector_width") == width
    monkeypatch.setenv("IBVS_JAX_VECTOR_WIDTH", "1024")
    with pytest.raises(ValueError, match="IBVS_JAX_VECTOR_WIDTH must be auto, 256 or 512; got '1024'"):
        _compile.cpu_compiler_options()
    monkeypatch.setenv("IBVS_JAX_XLA_OPT_LEVEL", "")  # XLA's defaults for the rest: still refused
    with pytest.raises(ValueError, match="IBVS_JAX_VECTOR_WIDTH"):
        _compile.cpu_compiler_options()


def test_the_vector_width_changes_no_metric():
    """512- and 256-bit vectors: the closed loop's metrics bit for bit (float32, quantised
    encoders: a rounding difference anywhere would flip an encoder count and show). Per-seed
    arithmetic is elementwise, so only the lane count differs; on a CPU without AVX-512 both
    builds are the same code."""
    sc = ij.make_scenario(feed_rate=240.0, laps=1, n_steps=120)
    keys = ij.seed_keys(5, 24)  # 24: one full 16-lane vector and a remainder
    low = batch._batched.lower(sc, keys)
    base = dict(_compile.cpu_compiler_options(), xla_cpu_prefer_vector_width=256)
    a = low.compile(base)(sc, keys)
    b = low.compile(dict(base, xla_cpu_prefer_vector_width=512))(sc, keys)
    for f in a._fields:
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), err_msg=f)
    assert float(jnp.max(a.tracking_max)) > 0 and int(jnp.sum(a.n_dropped)) >= 0


def test_the_fusion_emitters_follow_the_seeds_per_device():
    # Off up to FUSION_EMITTERS_MIN_SEEDS seeds per device (compile ~40 % cheaper, run equal), on above
    # (their kernels run faster on large batches); programs without a seed argument: off.
    n = _compile.FUSION_EMITTERS_MIN_SEEDS
    sc = ij.make_scenario()
    on = lambda keys: batch._batched._options((sc, keys))["xla_cpu_use_fusion_emitters"]  # noqa: E731
    assert not on(ij.seed_keys(0, 4)) and not on(ij.seed_keys(0, n - 1)) and on(ij.seed_keys(0, n))
    assert _compile.per_device_seeds(ij.seed_keys(0, 8)) == 8 and _compile.per_device_seeds(ij.seed_keys(0, 1)[0]) == 0
    if len(jax.devices()) >= 2:  # sharded over two devices: half the batch each
        mesh = batch.seed_mesh(jax.devices()[:2])
        keys = jax.device_put(ij.seed_keys(0, 2 * n), jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("seed")))
        assert _compile.per_device_seeds(keys) == n and on(keys)
        keys = jax.device_put(ij.seed_keys(0, 2 * n - 2), keys.sharding)
        assert not on(keys)
    assert not _compile.jit(lambda x: x + 1)._options((jnp.ones(10 * n),))["xla_cpu_use_fusion_emitters"]
    # the choice reaches the compiled program: one executable per setting, both correct
    f = _compile.jit(jax.vmap(lambda k: jax.random.uniform(k)), seeds_arg=0)
    small, big = ij.seed_keys(1, 3), ij.seed_keys(1, n)
    np.testing.assert_array_equal(np.asarray(f(big))[:3], np.asarray(f(small)))
    assert set(f._top) == {False, True}


def test_ij_jit_compiles_a_users_transformation_with_the_librarys_options():
    """``ibvs_jax.jit``: the library's options on the CPU (emitters by ``seeds_arg``),
    the plain ``jax.jit`` (no options) under another transformation, the same values."""
    n = _compile.FUSION_EMITTERS_MIN_SEEDS
    g = lambda x: jnp.sum(jnp.sin(x) ** 2)  # noqa: E731
    f = ij.jit(jax.value_and_grad(g))
    x = jnp.linspace(0.0, 3.0, 7)
    assert f._options((x,)) == _compile.cpu_compiler_options(False)
    v, dv = f(x)
    v0, dv0 = jax.value_and_grad(g)(x)
    np.testing.assert_allclose(float(v), float(v0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(dv), np.asarray(dv0), rtol=1e-6, atol=1e-7)
    assert set(f._top) == {False}  # the top-level program, with compiler options
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda y: f(y)[0])(jnp.stack([x, 2 * x]))), [float(v0), float(g(2 * x))],
                               rtol=1e-6)  # nested under vmap: the plain jit, no options error
    with pytest.raises(TypeError, match="jit: fun must be callable; got int"):
        ij.jit(3)
    for bad in (-1, 1.5, True, "0"):
        with pytest.raises(ValueError, match="jit: seeds_arg must be None or the index"):
            ij.jit(g, seeds_arg=bad)
    big = ij.jit(lambda k: jax.vmap(jax.random.uniform)(k), seeds_arg=0)
    assert big._options((ij.seed_keys(0, n),))["xla_cpu_use_fusion_emitters"]
    assert not big._options((ij.seed_keys(0, 4),))["xla_cpu_use_fusion_emitters"]


@pytest.mark.parametrize("var, value, message", [
    ("IBVS_JAX_XLA_OPT_LEVEL", "fast", "IBVS_JAX_XLA_OPT_LEVEL must be 0, 1, 2, 3 or empty"),
    ("IBVS_JAX_SMALL_LOOP_BYTES", "big", "IBVS_JAX_SMALL_LOOP_BYTES must be a non-negative integer"),
    ("IBVS_JAX_MALLOC_TRIM", "maybe", "IBVS_JAX_MALLOC_TRIM must be 0 (off) or 1 (on, the default)"),
    ("IBVS_JAX_VECTOR_WIDTH", "wide", "IBVS_JAX_VECTOR_WIDTH must be auto, 256 or 512"),
])
def test_a_bad_switch_is_one_line_from_the_cli(var, value, message, tmp_path):
    env = dict(os.environ, **{var: value})
    p = subprocess.run([sys.executable, "-m", "ibvs_jax.cli", "simulate", "--json", "--out", str(tmp_path)],
                       env=env, capture_output=True, text=True)
    assert p.returncode == 2, p.stderr
    assert message in p.stderr and f"'{value}'" in p.stderr
    assert "Traceback" not in p.stderr


# --------------------------------------------------------------------------- XLA:CPU's small-loop option


FLAG = f"--xla_backend_extra_options={runtime.SMALL_LOOP_OPTION}={runtime.SMALL_LOOP_BYTES}"


def test_import_set_the_small_loop_option_and_xla_uses_it():
    # conftest imports no ibvs_jax: the flag in this process's XLA_FLAGS was added by `import ibvs_jax`
    assert FLAG in os.environ["XLA_FLAGS"].split()
    # a loop of ~8 MB accessed (1000 iterations over 1000 float32): above XLA's own threshold, below
    # ours — compiled into one function ("xla_cpu_small_call"), not run kernel by kernel
    def f(x):
        return jax.lax.fori_loop(0, 1000, lambda i, y: jnp.sin(y) * 1.0001 + x, x)

    text = jax.jit(f).lower(jnp.ones(1000, jnp.float32)).compile().as_text()
    assert "xla_cpu_small_call" in text


@pytest.mark.parametrize("env, flags, started, expect", [
    ({}, "", False, FLAG),                                                           # the default
    ({}, "--xla_force_host_platform_device_count=2", False, FLAG),                   # added to other flags
    ({"IBVS_JAX_SMALL_LOOP_BYTES": "4096"}, "", False,
     f"--xla_backend_extra_options={runtime.SMALL_LOOP_OPTION}=4096"),
    ({"IBVS_JAX_SMALL_LOOP_BYTES": ""}, "", False, None),                            # off
    ({}, "--xla_backend_extra_options=xla_cpu_disable_slp_vectorizer", False, None),  # the user's options win
    ({"JAX_PLATFORMS": "cuda"}, "", False, None),                                     # an accelerator may be used
    ({}, "", True, None),                                                            # too late: a warning
])
def test_the_small_loop_option_rules(env, flags, started, expect, monkeypatch):
    monkeypatch.delenv("IBVS_JAX_SMALL_LOOP_BYTES", raising=False)
    monkeypatch.delenv("JAX_PLATFORMS", raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv("XLA_FLAGS", flags)
    monkeypatch.setattr(runtime, "_backend_started", lambda: started)
    monkeypatch.setattr(runtime, "_gpu_plugin_installed", lambda: runtime.os.environ.get("JAX_PLATFORMS") == "cuda")
    if started:
        with pytest.warns(RuntimeWarning, match="import ibvs_jax first"):
            assert runtime.set_small_loop_option() is None
    else:
        assert runtime.set_small_loop_option() == expect
    assert os.environ["XLA_FLAGS"] == (f"{flags} {expect}".strip() if expect else flags)


@pytest.mark.parametrize("env, flags, expect_flags, expect", [
    # a child of a process that imported ibvs_jax inherits its flag: an explicit value replaces it ...
    ({"IBVS_JAX_SMALL_LOOP_BYTES": "4096"}, f"{FLAG} --xla_force_host_platform_device_count=2",
     f"--xla_force_host_platform_device_count=2 --xla_backend_extra_options={runtime.SMALL_LOOP_OPTION}=4096",
     f"--xla_backend_extra_options={runtime.SMALL_LOOP_OPTION}=4096"),
    # ... "" removes it (XLA's default) ...
    ({"IBVS_JAX_SMALL_LOOP_BYTES": ""}, f"--xla_force_host_platform_device_count=2 {FLAG}",
     "--xla_force_host_platform_device_count=2", None),
    # ... and without one it stays as inherited
    ({}, f"--xla_backend_extra_options={runtime.SMALL_LOOP_OPTION}=4096",
     f"--xla_backend_extra_options={runtime.SMALL_LOOP_OPTION}=4096", None),
    # anything else in xla_backend_extra_options is the user's: left alone whatever the variable says
    ({"IBVS_JAX_SMALL_LOOP_BYTES": ""}, f"--xla_backend_extra_options={runtime.SMALL_LOOP_OPTION}=7,x=1",
     f"--xla_backend_extra_options={runtime.SMALL_LOOP_OPTION}=7,x=1", None),
])
def test_an_inherited_small_loop_flag_gives_way_to_the_variable(env, flags, expect_flags, expect, monkeypatch):
    monkeypatch.delenv("IBVS_JAX_SMALL_LOOP_BYTES", raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv("XLA_FLAGS", flags)
    monkeypatch.setattr(runtime, "_backend_started", lambda: False)
    monkeypatch.setattr(runtime, "_gpu_plugin_installed", lambda: False)
    assert runtime.set_small_loop_option() == expect
    assert os.environ["XLA_FLAGS"] == expect_flags


def test_a_child_process_takes_its_own_small_loop_value():
    """End to end: this process's XLA_FLAGS (with the flag ``import ibvs_jax`` added) passed to a
    child that sets ``IBVS_JAX_SMALL_LOOP_BYTES``: the child's backend gets the child's value."""
    code = ("import os, ibvs_jax\n"
            "print(os.environ['XLA_FLAGS'])\n")
    assert FLAG in os.environ["XLA_FLAGS"].split()
    for value, want in (("4096", f"--xla_backend_extra_options={runtime.SMALL_LOOP_OPTION}=4096"), ("", None)):
        env = dict(os.environ, IBVS_JAX_SMALL_LOOP_BYTES=value)
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                             check=True).stdout.split()
        assert FLAG not in out
        assert (want in out) if want else not any("small_while_loop" in t for t in out), out


@pytest.mark.parametrize("value", ["lots", "-1", "1e9"])
def test_a_bad_small_loop_value_is_refused_by_name(value, monkeypatch):
    monkeypatch.setenv("IBVS_JAX_SMALL_LOOP_BYTES", value)
    monkeypatch.setattr(runtime, "small_loop_error", None)
    assert runtime.set_small_loop_option() is None
    with pytest.raises(ValueError, match=f"IBVS_JAX_SMALL_LOOP_BYTES must be a non-negative integer.*'{value}'"):
        _compile.cpu_compiler_options()  # raised when the first program is built


@pytest.mark.long  # ~20 s (a subprocess and two compiles of the loop); `pytest -m long` runs it
def test_one_function_loops_equal_the_thunk_runtime():
    """The same closed loop compiled into one function (this process) and run kernel by kernel on
    XLA's thunk runtime (a subprocess with ``IBVS_JAX_SMALL_LOOP_BYTES=""``): every metric to
    1e-10 relative (float64, encoder quantisation off; 2e-10 observed over the full default horizon,
    where a flipped count would move them by ~1e-3)."""
    code = (
        "import sys, json, jax; jax.config.update('jax_enable_x64', True)\n"
        "import ibvs_jax as ij\n"
        "sc = ij.make_scenario(feed_rate=240.0, laps=1, n_steps=120, quantize_encoders=False)\n"
        "m = ij.batch._batched(sc, ij.seed_keys(3, 2))\n"
        "json.dump({f: [float(v) for v in getattr(m, f)] for f in m._fields}, sys.stdout)\n")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["IBVS_JAX_SMALL_LOOP_BYTES"] = ""
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    import json

    thunks = json.loads(p.stdout)
    sc = ij.make_scenario(feed_rate=240.0, laps=1, n_steps=120, quantize_encoders=False)
    ours = batch._batched(sc, ij.seed_keys(3, 2))
    for f in ours._fields:
        np.testing.assert_allclose(np.asarray(getattr(ours, f), np.float64), thunks[f], rtol=1e-10, atol=1e-12,
                                   err_msg=f)
    assert float(jnp.mean(ours.contour_rms)) > 0


# --------------------------------------------------------------------------- malloc_trim after long compiles


def test_malloc_trim_is_installed_and_runs_only_after_long_compiles(monkeypatch):
    monkeypatch.delenv("IBVS_JAX_MALLOC_TRIM", raising=False)  # installed at import unless switched off
    if not sys.platform.startswith("linux"):  # no glibc: never installed
        assert runtime.install_malloc_trim() is False
        return
    assert runtime.install_malloc_trim() is True  # glibc Linux (the CI machine)
    assert runtime._trim is not None
    calls = []
    monkeypatch.setattr(runtime, "_trim", lambda pad: calls.append(pad) or 1)
    runtime._trim_listener(runtime.COMPILE_EVENT, runtime.TRIM_AFTER_COMPILE_S + 0.1, fun_name="jit(f)")
    runtime._trim_listener(runtime.COMPILE_EVENT, runtime.TRIM_AFTER_COMPILE_S / 10)  # a small eager program
    runtime._trim_listener("/jax/some/other/event", 10.0)
    assert calls == [0]
    # and jax really calls the listener with this event: a compile counts once it is long enough
    monkeypatch.setattr(runtime, "TRIM_AFTER_COMPILE_S", 0.0)
    jax.jit(lambda x: jnp.sin(x) * 3.25 + 0.125)(jnp.ones(7)).block_until_ready()
    assert len(calls) >= 2


def test_malloc_trim_switch_off(monkeypatch):
    monkeypatch.setattr(runtime, "_trim", None)
    monkeypatch.setenv("IBVS_JAX_MALLOC_TRIM", "0")
    assert runtime.install_malloc_trim() is False and runtime._trim is None


def test_a_bad_malloc_trim_switch_is_refused_at_the_first_program(monkeypatch):
    monkeypatch.setattr(runtime, "_trim", None)
    monkeypatch.setattr(runtime, "malloc_trim_error", None)
    monkeypatch.setenv("IBVS_JAX_MALLOC_TRIM", "maybe")
    assert runtime.install_malloc_trim() is False and runtime._trim is None
    with pytest.raises(ValueError, match="IBVS_JAX_MALLOC_TRIM must be 0 .* got 'maybe'"):
        _compile.cpu_compiler_options()


def test_trace_seeds_is_the_traced_programs_seeds_per_device():
    """``_compile.trace_seeds``: the seeds per device of the ``ij.jit(..., seeds_arg=i)`` program
    being traced (what ``_hold.STAGE_CONSTANT_MIN_SEEDS`` reads), None outside one; a program
    without ``seeds_arg`` nested in it leaves the count alone."""
    seen = []

    def inner(x):
        seen.append(("inner", _compile.trace_seeds()))
        return x * 2.0

    inner_j = ij.jit(inner)

    def f(x, keys):
        seen.append(("outer", _compile.trace_seeds()))
        return inner_j(x) + keys.shape[0]

    keys = ij.seed_keys(0, 12)
    ij.jit(f, seeds_arg=1)(jnp.ones(3), keys)
    ij.jit(f, seeds_arg=1).lower(jnp.ones(4), ij.seed_keys(0, 5))  # another x: inner traced again
    assert seen == [("outer", 12), ("inner", 12), ("outer", 5), ("inner", 5)], seen
    assert _compile.trace_seeds() is None
