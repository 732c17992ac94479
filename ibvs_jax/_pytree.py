"""Frozen-dataclass pytrees (brax ``struct.dataclass`` / MJX ``PyTreeNode`` style).

Fields marked with :func:`static_field` are static metadata (hashed, part of the
jit cache key; changing them retraces). All other fields are leaves: traced,
vmappable and differentiable.

Validation does not live in ``__post_init__``: ``register_dataclass`` rebuilds
objects through ``__init__`` on every unflatten (jax-ml/jax#25486), where leaves
may be tracers or sentinels. Each module validates in its ``make_*`` factory,
before tracing.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

T = TypeVar("T")


def static_field(**kwargs: Any) -> Any:
    """A dataclass field that is static metadata, not a pytree leaf."""
    metadata = dict(kwargs.pop("metadata", {}) or {})
    metadata["static"] = True
    return dataclasses.field(metadata=metadata, **kwargs)


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make ``cls`` a frozen dataclass registered as a JAX pytree.

    Adds ``replace(**changes)`` (``dataclasses.replace``).
    """
    cls = dataclasses.dataclass(frozen=True)(cls)
    data, meta = [], []
    for f in dataclasses.fields(cls):
        (meta if f.metadata.get("static", False) else data).append(f.name)
    jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    cls.replace = replace  # type: ignore[attr-defined]
    return cls


def is_tracer(x: Any) -> bool:
    """``x`` is traced (inside jit/vmap/grad): its value is unknown, checks on it are skipped.
    ``jax.core.Tracer`` is one of the few names ``jax.core`` keeps public (jax 0.10)."""
    return isinstance(x, jax.core.Tracer)


def float_dtype() -> Any:
    """The default float dtype: float64 under ``jax_enable_x64``, else float32."""
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


def as_float(x: Any) -> jax.Array:
    """``jnp.asarray(x)`` in the default float dtype."""
    if isinstance(x, (bool, int, float, np.ndarray, np.generic)):
        # Host numbers are converted by numpy: jnp.asarray(x, dtype) converts on the device, one
        # small compiled program per shape (56 of them, 0.14 s, in a process's first make_scenario).
        return jnp.asarray(np.asarray(x, dtype=float_dtype()))
    return jnp.asarray(x, dtype=float_dtype())


def check_finite(name: str, value: Any) -> np.ndarray:
    """Return ``value`` as a float64 numpy array; raise if it holds NaN/inf."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be numeric; got {value!r}.") from exc
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite; got {value!r}.")
    return arr


def check_positive(name: str, value: Any, unit: str = "", shape: tuple | None = None) -> np.ndarray:
    """Finite, strictly positive, optionally of a given shape (scalars broadcast)."""
    arr = check_finite(name, value)
    if shape is not None:
        if arr.shape != shape:
            if arr.ndim == 0:
                arr = np.broadcast_to(arr, shape).copy()
            else:
                raise ValueError(f"{name} must have shape {shape}; got shape {arr.shape}.")
    if not np.all(arr > 0):
        u = f" {unit}" if unit else ""
        raise ValueError(f"{name} must be > 0{u}; got {value!r}.")
    return arr


def check_nonnegative(name: str, value: Any, unit: str = "", shape: tuple | None = None) -> np.ndarray:
    """Finite, >= 0, optionally of a given shape (scalars broadcast)."""
    arr = check_finite(name, value)
    if shape is not None and arr.shape != shape:
        if arr.ndim == 0:
            arr = np.broadcast_to(arr, shape).copy()
        else:
            raise ValueError(f"{name} must have shape {shape}; got shape {arr.shape}.")
    if not np.all(arr >= 0):
        u = f" {unit}" if unit else ""
        raise ValueError(f"{name} must be >= 0{u}; got {value!r}.")
    return arr


def check_choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(repr(c) for c in choices)}; got {value!r}.")
    return value
