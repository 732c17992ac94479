"""``jit`` for the simulation programs: ``jax.jit`` with XLA options chosen by measurement.

On the CPU backend the closed-loop programs are compiled with LLVM at ``-O1``
(``xla_backend_optimization_level=1``) instead of XLA's default (level 3):
on the 2-core test machine (BENCHMARKS.md, "Compile options") the compile of the
B = 256 forward drops 3.45 → 2.94 s, B = 16 3.22 → 2.85 s, the tuner's
forward-mode gradient 4.0 → 3.5 s, the reverse gradient 5.2 → 4.8 s; run times are
equal within noise. The HLO (the fusion, the arithmetic) is the same, only LLVM's
machine-code optimisation differs: the metrics equal the default build to round-off
(float64, quantisation off: 7e-13 relative at most, ``tests/test_compile.py``).
``-O0`` compiles faster still but runs 3.8-5.7× slower. Other backends (GPU) keep
XLA's defaults: nothing was measured there.

XLA:CPU's MLIR *fusion emitters* are off for a program of up to
:data:`FUSION_EMITTERS_MIN_SEEDS` seeds per device (the loop of such a program
is compiled into one function by XLA's legacy IR emitter anyway, see
:mod:`ibvs_jax.runtime`; the emitters build every fusion outside it as a kernel of
its own): the B = 256 forward compiles in ~40 % less XLA time (2.0-2.4 vs
3.4-5.0 s), the tuner's reverse gradient 4.6-4.8 vs 5.4-6.3 s, with run times
equal within noise (BENCHMARKS.md, tenth pass). From 4096 seeds per device the
emitters' kernels run 7-9 % faster, so larger batches keep them on.

On a CPU with AVX-512 the programs prefer **512-bit vectors**
(``xla_cpu_prefer_vector_width=512``; XLA's default is 256, chosen for CPUs whose
clock drops under 512-bit code): the seed loops run 16 float32 lanes per
instruction instead of 8. On the 2-core AMD EPYC test VM (BENCHMARKS.md, eighteenth
pass, both builds timed interleaved in one process) the B = 256 forward ran 1.44x
faster (float64 1.54x), B = 16 1.17x, B = 1 the same, the gradients 1.03-1.49x,
compile times equal within noise; the forward's metrics and the tuner's gradient are
bit for bit the same (per-seed arithmetic does not depend on the vector width; a
reduction across seeds may round differently, 2e-6 of the peak in float32).
``IBVS_JAX_VECTOR_WIDTH`` sets it (``256``, ``512``; ``auto``, the default: 512 where
the CPU has AVX-512F, else XLA's default).

``IBVS_JAX_XLA_OPT_LEVEL`` overrides the level on the CPU; ``""``
keeps XLA's defaults (all three options). The options take part in the persistent cache's key.

While a program made with ``seeds_arg`` is traced, :func:`trace_seeds` gives its seeds per
device, for choices of the traced program that depend on the batch (the hold's staging,
``ibvs_jax._hold.STAGE_CONSTANT_MIN_SEEDS``).

A program made with a ``cache_key`` also uses :mod:`ibvs_jax._trace_cache` when
that is on (:func:`ibvs_jax.runtime.enable_compile_cache`): a second process
loads the traced program instead of tracing it again.
"""

from __future__ import annotations

import contextlib
import contextvars
import os

import jax

from . import _trace_cache


#: Seeds per device from which a program made with ``jit(..., seeds_arg=i)`` keeps XLA:CPU's
#: fusion emitters on (measured: equal run times at 256 and 1024 seeds, the emitters 7-9 % faster
#: at 4096; their compile costs ~1.5 s more at every size).
FUSION_EMITTERS_MIN_SEEDS = 2048


def host_has_avx512() -> bool:
    """Whether this CPU has AVX-512F (numpy's runtime CPU dispatch table; False where it
    cannot tell)."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__
    except ImportError:  # numpy < 2
        try:
            from numpy.core._multiarray_umath import __cpu_features__
        except ImportError:
            return False
    return bool(__cpu_features__.get("AVX512F", False))


def vector_width() -> int | None:
    """The ``xla_cpu_prefer_vector_width`` of the package's CPU programs, from
    ``IBVS_JAX_VECTOR_WIDTH``: ``auto`` (default) is 512 on a CPU with AVX-512F and None
    (XLA's default, 256) elsewhere; ``256`` / ``512`` force it."""
    value = os.environ.get("IBVS_JAX_VECTOR_WIDTH", "auto").strip().lower()
    if value not in ("auto", "256", "512"):
        raise ValueError(f"IBVS_JAX_VECTOR_WIDTH must be auto, 256 or 512; got {value!r}.")
    if value == "auto":
        return 512 if host_has_avx512() else None
    return int(value)


def cpu_compiler_options(fusion_emitters: bool = False) -> dict:
    """``compiler_options`` of a program made by :func:`jit` on the CPU backend: LLVM's
    level from ``IBVS_JAX_XLA_OPT_LEVEL`` (default 1; read when the first program is built,
    so that a bad value is a ``ValueError`` there, which the CLI reports in one line),
    the fusion emitters on or off (``fusion_emitters``) and the preferred vector width
    (:func:`vector_width`; absent where it is XLA's default). A bad
    ``IBVS_JAX_SMALL_LOOP_BYTES`` or ``IBVS_JAX_MALLOC_TRIM``, found at import
    (:mod:`ibvs_jax.runtime`), is raised here for the same reason."""
    from . import runtime

    for err in (runtime.small_loop_error, runtime.malloc_trim_error):
        if err is not None:
            raise err
    width = vector_width()  # a bad value: a ValueError here too, before any work
    level = os.environ.get("IBVS_JAX_XLA_OPT_LEVEL", "1").strip()
    if level == "":
        return {}
    if level not in ("0", "1", "2", "3"):
        raise ValueError(f"IBVS_JAX_XLA_OPT_LEVEL must be 0, 1, 2, 3 or empty (XLA's default); got {level!r}.")
    # Always set, whatever XLA_FLAGS say (the tests turn the emitters off globally for their small
    # eager programs, tests/conftest.py): the library's programs are built the way users get them.
    opts = {"xla_backend_optimization_level": int(level), "xla_cpu_use_fusion_emitters": bool(fusion_emitters)}
    if width is not None:
        opts["xla_cpu_prefer_vector_width"] = width
    return opts


#: The seeds per device of the program being traced by a :func:`jit` made with ``seeds_arg``
#: (None outside one, or where the batch is not known): what a trace-time choice that depends
#: on the batch reads (:func:`trace_seeds`).
_TRACE_SEEDS: contextvars.ContextVar = contextvars.ContextVar("ibvs_jax_trace_seeds", default=None)


def trace_seeds() -> int | None:
    """Seeds per device of the :func:`jit` program being traced now (its ``seeds_arg``), or None."""
    return _TRACE_SEEDS.get()


@contextlib.contextmanager
def _tracing_seeds(n):
    if n is None:  # a program without seeds_arg leaves an enclosing program's count as it is
        yield
        return
    token = _TRACE_SEEDS.set(n)
    try:
        yield
    finally:
        _TRACE_SEEDS.reset(token)


def per_device_seeds(x) -> int:
    """Leading length of the first array leaf of ``x`` over the number of devices it is
    sharded on (0 for no array or a scalar): the seeds each device's program runs."""
    leaves = jax.tree_util.tree_leaves(x)
    shape = getattr(leaves[0], "shape", ()) if leaves else ()
    if not shape:
        return 0
    try:
        sharding = getattr(leaves[0], "sharding", None)
    except Exception:  # a tracer without one
        sharding = None
    n_dev = len(getattr(sharding, "device_set", ())) or 1
    return int(shape[0]) // n_dev


class _Jit:
    """A ``jax.jit`` made on first use, when the backend is known (building it at
    import would initialise the backend before ``runtime.setup_devices``).

    JAX takes ``compiler_options`` only on a top-level jit: called inside another
    transformation (a user's ``jit``, ``grad``, ``vmap``) the plain ``jax.jit`` is
    used, and the enclosing program is compiled with whatever options it has.

    With ``cache_key`` (a string naming everything ``fun`` closes over besides
    the package's source and switches), no static or donated arguments and the
    trace cache on, a top-level call without keyword arguments runs the
    :mod:`jax.export`-ed program: loaded from the cache, or traced once and
    stored. Outputs equal the plain jit's bitwise. ``lower``/``trace`` (via
    attribute access) are the plain jit's: the same StableHLO.

    With ``seeds_arg`` (the index of the seed-batched argument, e.g. the keys), a call
    whose batch has at least :data:`FUSION_EMITTERS_MIN_SEEDS` seeds per device is
    compiled with the fusion emitters on, a smaller one (and any program without
    ``seeds_arg``) with them off."""

    def __init__(self, fun, kwargs, cache_key=None, seeds_arg=None):
        self._fun, self._kwargs, self._cache_key, self._seeds_arg = fun, kwargs, cache_key, seeds_arg
        self._top, self._nested = {}, None  # top: fusion emitters on/off -> jax.jit
        self._exported = {}  # (tree, leaf signature, config) -> (jitted exported call, out_tree), or False
        # static or donated arguments would need their own handling in the exported call: plain jit
        self._cacheable = cache_key is not None and not any(
            k.startswith(("static_", "donate_")) for k in kwargs)
        self.__wrapped__ = fun
        self.__doc__ = getattr(fun, "__doc__", None)

    def _seeds(self, args) -> int | None:
        i = self._seeds_arg
        return per_device_seeds(args[i]) if i is not None and len(args) > i else None

    def _emitters(self, args) -> bool:
        n = self._seeds(args)
        return n is not None and n >= FUSION_EMITTERS_MIN_SEEDS

    def _options(self, args=()):
        return cpu_compiler_options(self._emitters(args)) if jax.default_backend() == "cpu" else {}

    def _get(self, nested: bool = False, args=()):
        if nested:
            if self._nested is None:
                self._nested = jax.jit(self._fun, **self._kwargs)
            return self._nested
        on = self._emitters(args)
        if on not in self._top:
            opts = self._options(args)
            self._top[on] = jax.jit(self._fun, compiler_options=opts or None, **self._kwargs) if opts else self._get(True)
        return self._top[on]

    def _exported_for(self, args):
        """``(jitted call of the exported program, out_tree, leaves)`` for ``args``, or None
        when this signature cannot use the trace cache. Only loading and exporting are
        guarded: an error of the program itself is raised by the plain jit it falls back to."""
        leaves, in_tree = jax.tree_util.tree_flatten(args)
        config = _trace_cache.config_state()
        sig = (in_tree, _trace_cache.signature(leaves), config)
        hit = self._exported.get(sig)
        if hit is None:
            opts = self._options(args)
            name = getattr(self._fun, "__name__", "fun")
            try:
                k = _trace_cache.key(name, self._cache_key, opts, in_tree, sig[1], config)
                loaded = _trace_cache.load(k)
                if loaded is None:
                    with _tracing_seeds(self._seeds(args)):
                        loaded = _trace_cache.export_flat(self._fun, in_tree, leaves)
                    _trace_cache.store(k, *loaded)
            except Exception as e:  # not exportable (or the trace itself failed): the plain jit for this signature
                _trace_cache.note_failure(name, e)
                self._exported[sig] = False
                return None
            exported, out_tree = loaded

            def call(*xs):
                return exported.call(*xs)

            call.__name__ = name  # the compile events keep the program's name
            hit = self._exported[sig] = (jax.jit(call, compiler_options=opts or None), out_tree)
        return None if hit is False else (*hit, leaves)

    def __call__(self, *args, **kwargs):
        with _tracing_seeds(self._seeds(args)):
            return self._call(*args, **kwargs)

    def _call(self, *args, **kwargs):
        nested = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kwargs)))
        if not nested:
            if self._cacheable and not kwargs and _trace_cache.usable():
                hit = self._exported_for(args)
                if hit is not None:
                    fn, out_tree, leaves = hit
                    return jax.tree_util.tree_unflatten(out_tree, fn(*leaves))
            try:
                return self._get(args=args)(*args, **kwargs)
            except ValueError as e:  # under a trace that closes over concrete arguments
                if "compiler_options" not in str(e):
                    raise
        return self._get(True)(*args, **kwargs)

    def __getattr__(self, name):  # lower, trace, eval_shape, ...: the jit the call's arguments pick
        if name.startswith("__"):
            raise AttributeError(name)
        attr = getattr(self._get(), name)
        if not callable(attr):
            return attr

        def method(*args, **kwargs):
            with _tracing_seeds(self._seeds(args)):
                return getattr(self._get(args=args), name)(*args, **kwargs)

        return method


def jit(fun, cache_key: str | None = None, seeds_arg: int | None = None, **kwargs):
    """``jax.jit(fun, **kwargs)`` with :func:`cpu_compiler_options` on the CPU backend;
    ``cache_key`` opts the program into the trace cache, ``seeds_arg`` names the
    seed-batched argument that decides the fusion emitters (see :class:`_Jit`)."""
    return _Jit(fun, kwargs, cache_key, seeds_arg)
