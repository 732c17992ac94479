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
* the JAX, jaxlib and numpy versions, the backend, the device kinds and counts,
  the process count, and every JAX configuration value except those about
  caches, logging and time-outs (:func:`config_state`; the in-process table is
  keyed on it too, so a ``with jax.numpy_rank_promotion("raise"):`` block is a
  new program, as with ``jax.jit``);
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

Not used (plain ``jax.jit``): with ``jax_disable_jit``, ``jax_debug_nans``,
``jax_debug_infs`` or ``jax_enable_checks`` on; for a program with weak-typed
outputs (serialisation drops the weak type); once a source file of the package
is newer than its import (the running code is not the code on disk). Not in the
key: dict- or function-valued module attributes (tables such as
``tuning.GAIN_NAMES``); replacing one at run time needs ``IBVS_JAX_TRACE_CACHE=0``.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import re
import sys
import tempfile
import time

import jax
import numpy as np

from ._env import env_switch

#: JAX configuration values left out of the key: they do not change a trace.
_CONFIG_IGNORED = re.compile(r"cache|log|traceback|profil|timeout|topology|coordinat|distributed|mock|platform")
#: With one of these on, the plain jit is used (they change how programs run, not only what they are).
_CONFIG_OFF = ("jax_disable_jit", "jax_debug_nans", "jax_debug_infs", "jax_enable_checks")

_SUFFIX = ".ibvs-traced"
#: Programs kept (least recently used dropped first; ~0.2–1 MB each). A scenario sweep makes one per variant.
MAX_FILES = 256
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
    if not env_switch("IBVS_JAX_TRACE_CACHE"):
        return None
    return _dir or os.environ.get("IBVS_JAX_TRACE_CACHE_DIR") or None


_ROOT = os.path.dirname(os.path.abspath(__file__))


def _sources() -> list:
    out = []
    for dirpath, dirnames, filenames in os.walk(_ROOT):
        dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
        out += [os.path.join(dirpath, f) for f in sorted(filenames) if f.endswith(".py")]
    return out


def _hash_sources() -> str:
    h = hashlib.sha256()
    for p in _sources():
        h.update(os.path.relpath(p, _ROOT).encode())
        with open(p, "rb") as fh:
            h.update(fh.read())
    return h.hexdigest()


# At import, i.e. of the code this process runs (the package imports this module).
_IMPORTED_AT = time.time()
_SOURCE_HASH = _hash_sources()


def _sources_changed() -> bool:
    """A package file was modified after the import: the hash no longer names the running code."""
    try:
        return any(os.stat(p).st_mtime > _IMPORTED_AT for p in _sources())
    except OSError:
        return True


_config_names: tuple | None = None


def config_state() -> tuple:
    """The JAX configuration a trace depends on (every value not matched by ``_CONFIG_IGNORED``).
    Called on every call of a cached program: the names are filtered once."""
    global _config_names
    vals = jax.config.values
    if _config_names is None:
        _config_names = tuple(k for k in sorted(vals) if not _CONFIG_IGNORED.search(k))
    return tuple((k, repr(vals.get(k))) for k in _config_names)


def usable() -> bool:
    """The cache is on and nothing in the configuration asks for the plain jit."""
    return get_dir() is not None and not any(getattr(jax.config, k, False) for k in _CONFIG_OFF)


def _simple(v) -> bool:
    if isinstance(v, (bool, int, float, str, type(None))):
        return True
    return isinstance(v, tuple) and all(_simple(x) for x in v)


def _switches() -> str:
    items = []
    for name, mod in sorted(sys.modules.items()):
        if (name == "ibvs_jax" or name.startswith("ibvs_jax.")) and name != __name__:  # (not this module's clock)
            for k, v in sorted(vars(mod).items()):
                if k.isupper() and _simple(v):
                    items.append(f"{name}.{k}={v!r}")
    return "\n".join(items)


def _environment() -> str:
    import jaxlib

    devs = jax.devices()
    parts = [jax.__version__, getattr(jaxlib, "__version__", "?"), np.__version__, jax.default_backend(),
             ",".join(sorted({d.device_kind for d in devs})), str(len(devs)), str(jax.process_count())]
    return "\n".join(parts)


def signature(leaves) -> tuple:
    """Hashable description of the argument leaves: shape, dtype, weak type, sharding."""
    sig = []
    for x in leaves:
        a = jax.typeof(x) if hasattr(jax, "typeof") else jax.core.get_aval(x)
        sig.append((a.shape, str(a.dtype), getattr(a, "weak_type", False),
                    x.sharding if isinstance(x, jax.Array) else None))
    return tuple(sig)


def key(label: str, cache_key: str, options: dict, in_tree, sig: tuple, config: tuple | None = None) -> str:
    """The file name (SHA-256) of a program; ``config`` defaults to :func:`config_state` now."""
    h = hashlib.sha256()
    config = config_state() if config is None else config
    for part in (_SOURCE_HASH, _environment(), repr(config), _switches(), label, cache_key,
                 repr(sorted(options.items())), str(in_tree), repr([(s, d, w, str(sh)) for s, d, w, sh in sig])):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


def load(k: str):
    """``(Exported, out_tree)`` stored under key ``k``, or None."""
    d = get_dir()
    if d is None or _sources_changed():
        return None
    try:
        path = os.path.join(d, k + _SUFFIX)
        with open(path, "rb") as fh:
            blob, out_tree = pickle.load(fh)
        exported = jax.export.deserialize(bytearray(blob))
        os.utime(path)  # recently used: kept by _evict
        return exported, out_tree
    except Exception:  # missing, truncated, from another version: trace instead
        return None


def store(k: str, exported, out_tree) -> None:
    """Write atomically (a temporary file renamed over the target); errors are ignored."""
    d = get_dir()
    if d is None or _sources_changed():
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
        _evict(d)
    except Exception:  # read-only or full disk, no flatbuffers: the program still runs
        pass


def _evict(d: str) -> None:
    """Keep the :data:`MAX_FILES` most recently used programs."""
    files = [e for e in os.scandir(d) if e.name.endswith(_SUFFIX)]
    if len(files) <= MAX_FILES:
        return
    files.sort(key=lambda e: e.stat().st_mtime)
    for e in files[: len(files) - MAX_FILES]:
        try:
            os.unlink(e.path)
        except OSError:  # another process removed it first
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
    weak = [i for i, a in enumerate(exported.out_avals) if getattr(a, "weak_type", False)]  # (kept in memory)
    if weak:  # serialisation drops weak types: a loaded program would not be the jit's
        raise TypeError(f"weak-typed outputs {weak}: not cached")
    return exported, box["out_tree"]
