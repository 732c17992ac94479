"""A persistent cache of *traced* programs: a second process skips Python tracing.

JAX's persistent compilation cache stores the compiled executable, but every
process still traces and lowers the program first: for the tuner's forward-mode
gradient that is 2.4 s of the 2.9 s a warm process spends before its first step
(BENCHMARKS.md, issue 12). This module stores the lowered program itself with
:mod:`jax.export` (StableHLO, serialised) next to the compilation cache; a later
process with the same key deserialises it (~2 ms), lowers the call (~50 ms) and
gets the executable from the compilation cache.

The key must say everything the traced program depends on, or a stale program
would run. It is a SHA-256 of:

* the bytes of every ``.py`` file of the package (any source change is a miss);
* the JAX and jaxlib versions, the backend, the device kinds and counts, the
  process count, and the JAX configuration values that change tracing
  (:data:`_CONFIG_KEYS`);
* the package's module-level switches (upper-case names of ``bool``, ``int``,
  ``float``, ``str`` or tuples of them in any loaded ``ibvs_jax`` module, e.g.
  ``sim.LEAN_STEP``), since a test or a user may set them at run time;
* the program's label and what its function closes over (the caller's
  ``cache_key``: for the tuner the scenario's fingerprint and the objective's
  settings), and the compiler options;
* the arguments' tree structure (with static fields) and each leaf's shape,
  dtype, weak type and sharding.

The stored program is bitwise the one ``jax.jit`` builds (the same StableHLO;
``tests/test_trace_cache.py``). Loading unpickles the output tree structure:
the directory is trusted as JAX's compilation cache is (it holds machine code).
Any failure to read, deserialise or write falls back to tracing, silently.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import sys
import tempfile

import jax

#: JAX configuration values that change what a trace produces.
_CONFIG_KEYS = ("jax_enable_x64", "jax_default_prng_impl", "jax_threefry_partitionable",
                "jax_default_matmul_precision", "jax_numpy_dtype_promotion", "jax_numpy_rank_promotion",
                "jax_enable_checks", "jax_debug_nans", "jax_debug_infs", "jax_disable_jit")

_SUFFIX = ".ibvs-traced"
_dir: str | None = None
#: ``(program name, exception repr)`` of each program that fell back to plain tracing.
failures: list = []


def set_dir(path: str | None) -> None:
    """Turn the cache on (a directory, created if missing) or off (None)."""
    global _dir
    _dir = path


def get_dir() -> str | None:
    """The cache directory, or None when off: the one :func:`set_dir` gave
    (:func:`ibvs_jax.runtime.enable_compile_cache` does), else
    ``$IBVS_JAX_TRACE_CACHE_DIR``; ``IBVS_JAX_TRACE_CACHE=0`` turns it off."""
    if os.environ.get("IBVS_JAX_TRACE_CACHE", "").strip() == "0":
        return None
    return _dir or os.environ.get("IBVS_JAX_TRACE_CACHE_DIR") or None


@functools.lru_cache(maxsize=1)
def _source_hash() -> str:
    h = hashlib.sha256()
    root = os.path.dirname(os.path.abspath(__file__))
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
        for f in sorted(filenames):
            if f.endswith(".py"):
                p = os.path.join(dirpath, f)
                h.update(os.path.relpath(p, root).encode())
                with open(p, "rb") as fh:
                    h.update(fh.read())
    return h.hexdigest()


def _simple(v) -> bool:
    if isinstance(v, (bool, int, float, str, type(None))):
        return True
    return isinstance(v, tuple) and all(_simple(x) for x in v)


def _switches() -> str:
    items = []
    for name, mod in sorted(sys.modules.items()):
        if name == "ibvs_jax" or name.startswith("ibvs_jax."):
            for k, v in sorted(vars(mod).items()):
                if k.isupper() and _simple(v):
                    items.append(f"{name}.{k}={v!r}")
    return "\n".join(items)


def _environment() -> str:
    import jaxlib

    devs = jax.devices()
    parts = [jax.__version__, getattr(jaxlib, "__version__", "?"), jax.default_backend(),
             ",".join(sorted({d.device_kind for d in devs})), str(len(devs)), str(jax.process_count())]
    parts += [f"{k}={getattr(jax.config, k, None)!r}" for k in _CONFIG_KEYS]
    return "\n".join(parts)


def signature(leaves) -> tuple:
    """Hashable description of the argument leaves: shape, dtype, weak type, sharding."""
    sig = []
    for x in leaves:
        a = jax.typeof(x) if hasattr(jax, "typeof") else jax.core.get_aval(x)
        sig.append((a.shape, str(a.dtype), getattr(a, "weak_type", False),
                    x.sharding if isinstance(x, jax.Array) else None))
    return tuple(sig)


def key(label: str, cache_key: str, options: dict, in_tree, sig: tuple) -> str:
    h = hashlib.sha256()
    for part in (_source_hash(), _environment(), _switches(), label, cache_key, repr(sorted(options.items())),
                 str(in_tree), repr([(s, d, w, str(sh)) for s, d, w, sh in sig])):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


def load(k: str):
    """``(Exported, out_tree)`` stored under key ``k``, or None."""
    d = get_dir()
    if d is None:
        return None
    try:
        with open(os.path.join(d, k + _SUFFIX), "rb") as fh:
            blob, out_tree = pickle.load(fh)
        return jax.export.deserialize(bytearray(blob)), out_tree
    except Exception:  # missing, truncated, from another version: trace instead
        return None


def store(k: str, exported, out_tree) -> None:
    """Write atomically (a temporary file renamed over the target); errors are ignored."""
    d = get_dir()
    if d is None:
        return
    try:
        os.makedirs(d, exist_ok=True)
        blob = bytes(exported.serialize())
        fd, tmp = tempfile.mkstemp(dir=d, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                pickle.dump((blob, out_tree), fh, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, os.path.join(d, k + _SUFFIX))
        except BaseException:
            os.unlink(tmp)
            raise
    except Exception:  # read-only or full disk, no flatbuffers: the program still runs
        pass


def note_failure(name: str, exc: BaseException) -> None:
    failures.append((name, repr(exc)))
    if os.environ.get("IBVS_JAX_DEBUG"):
        print(f"ibvs_jax: trace cache not used for {name}: {exc!r}", file=sys.stderr)


def export_flat(fun, in_tree, leaves):
    """``(Exported, out_tree)`` of ``fun`` as a function of the flat argument leaves
    (the package's dataclasses then need no serialisation rules)."""
    box = {}

    def flat(*xs):
        out, box["out_tree"] = jax.tree_util.tree_flatten(fun(*jax.tree_util.tree_unflatten(in_tree, xs)))
        return out

    flat.__name__ = getattr(fun, "__name__", "fun")
    exported = jax.export.export(jax.jit(flat))(*leaves)
    return exported, box["out_tree"]
