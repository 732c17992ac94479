"""Atomic file output: results are written to a temporary file in the same
directory and renamed into place (``os.replace`` is atomic on POSIX), so an
interrupted run never leaves a half-written result that a resume would read."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from typing import Any

import jax
import numpy as np


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ""):
    """Yield a temporary path next to ``path``; on success rename it to ``path``."""
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = None
    try:  # from the file's creation on: a Ctrl-C while it is set up removes it too
        fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=suffix or os.path.splitext(path)[1])
        os.close(fd)
        mask = os.umask(0)  # mkstemp creates 0600; give the result the usual umask permissions
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.remove(tmp)


def to_jsonable(x: Any) -> Any:
    """numpy / jax scalars and arrays → plain Python (lists, floats, ints, bools)."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if hasattr(x, "_asdict"):
        return to_jsonable(x._asdict())
    if isinstance(x, (jax.Array, np.ndarray, np.generic)):
        arr = np.asarray(x)
        if arr.dtype == bool:
            return arr.tolist()
        if arr.dtype.kind in "iu":
            return arr.tolist()
        arr = arr.astype(np.float64)
        if arr.ndim == 0:
            v = float(arr)
            return v if np.isfinite(v) else None
        return [to_jsonable(v) for v in arr]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically."""
    with atomic_path(path, ".json") as tmp:
        with open(tmp, "w") as fh:
            json.dump(to_jsonable(obj), fh, indent=2)
            fh.write("\n")


def savez(path: str | os.PathLike, **arrays) -> None:
    """``np.savez`` atomically."""
    with atomic_path(path, ".npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **{k: np.asarray(v) for k, v in arrays.items()})


def savefig(fig, path: str | os.PathLike, **kw) -> None:
    """``fig.savefig`` atomically (default dpi 130, tight bbox)."""
    kw.setdefault("dpi", 130)
    kw.setdefault("bbox_inches", "tight")
    with atomic_path(path, os.path.splitext(os.fspath(path))[1]) as tmp:
        fig.savefig(tmp, format=os.path.splitext(os.fspath(path))[1].lstrip(".") or "png", **kw)


def fingerprint(*trees: Any) -> str:
    """A stable hash of pytrees (leaf bytes, dtypes, shapes and static structure)."""
    h = hashlib.sha256()
    for tree in trees:
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        h.update(str(treedef).encode())
        for leaf in leaves:
            if jax.dtypes.issubdtype(getattr(leaf, "dtype", None), jax.dtypes.prng_key):
                leaf = jax.random.key_data(leaf)
            arr = np.asarray(leaf)
            h.update(str(arr.dtype).encode())
            h.update(str(arr.shape).encode())
            h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()[:16]
