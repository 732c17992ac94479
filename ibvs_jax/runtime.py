"""Process-wide JAX setup shared by the command line and the studies: CPU host
devices and the persistent compilation cache.

Both must run before JAX initialises its backend (the first computation or
``jax.devices()``), so this module imports ``jax`` only inside its functions.
"""

from __future__ import annotations

import os


def setup_devices(n: int | None) -> None:
    """Make ``n`` CPU host devices (default: one per core this process may run on —
    its CPU affinity, which SLURM and ``taskset`` restrict) so the seed axis is
    split over every core; a device count already in ``XLA_FLAGS`` is kept."""
    n = n or _usable_cores()
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", n)
    except Exception:  # older JAX: the XLA flag above does it
        pass


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def enable_compile_cache() -> str | None:
    """JAX's persistent compilation cache, on by default for every subcommand (a
    second run loads the compiled programs instead of compiling them): under
    ``$IBVS_JAX_CACHE_DIR`` (``""`` turns it off), default
    ``~/.cache/ibvs_jax/xla``; a cache the user configured
    (``JAX_COMPILATION_CACHE_DIR``) is left alone. Returns the directory used
    (None: off). Library users: see README ("Speed").

    Also turns on the package's cache of traced programs
    (:mod:`ibvs_jax._trace_cache`, in the subdirectory ``traced`` of a local
    compilation cache; ``IBVS_JAX_TRACE_CACHE=0`` keeps it off), so that a second
    process skips tracing too."""
    import jax

    d = jax.config.jax_compilation_cache_dir
    if not d:
        d = os.environ.get("IBVS_JAX_CACHE_DIR")
        if d == "":
            return None
        if d is None:
            base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
            d = os.path.join(base, "ibvs_jax", "xla")
        try:
            os.makedirs(d, exist_ok=True)
            jax.config.update("jax_compilation_cache_dir", d)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
        except OSError:
            return None
    if "://" not in d:  # a local directory (JAX also takes URLs, which plain file I/O does not)
        from . import _trace_cache

        _trace_cache.set_dir(os.path.join(d, "traced"))
    return d
