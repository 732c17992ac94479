"""Several processes, one run: ``jax.distributed`` set-up and the host-side
collectives that :func:`ibvs_jax.monte_carlo` and :func:`ibvs_jax.tune` use
across processes and hosts (SPEC §5, §7).

Nothing in the seed loop couples two seeds, so processes exchange only finished
per-seed numbers: a Monte Carlo chunk's metrics, a tuning step's per-seed
losses and gradients. They travel through the key-value store of JAX's
coordination service (the one ``jax.distributed.initialize`` starts on process
0), not through a compiled collective. Why:

* every compiled program stays a one-device program, the same one a single
  process runs, so each seed's metrics are bit-identical whatever the number
  of processes (a program sharded across devices is partitioned differently
  and moves the last bits: docs/cluster.md);
* it needs no cross-process XLA collectives, so CPU hosts work as GPU hosts do;
* it is cheap next to a rollout: a tuning step's gather (16 seeds × 8 gains)
  takes ~1 ms (benchmarks/bench_stream.py ``--gather``).

Every process must call the collectives here in the same order (SPMD), as it
calls ``monte_carlo`` / ``tune`` with the same arguments.

A run is started with :func:`initialize` (the CLI's ``--coordinator``,
``--num-processes``, ``--process-id``; nothing under SLURM ``srun`` or Open
MPI ``mpirun``), or by the user's own ``jax.distributed.initialize()`` before
any JAX computation.
"""

from __future__ import annotations

import contextlib
import functools
import io
import itertools
import math
import os
import socket
import time

import jax
import numpy as np


class ClusterError(ConnectionError):
    """The processes of a run could not meet (unreachable coordinator, missing
    or inconsistent processes, a timeout); the message says which and what to check."""


#: How long a process waits for the others at a barrier or for their data
#: (another process may still be compiling, or computing a larger share).
WAIT_S = 24 * 3600.0
_PREFLIGHT = "ibvs-jax-preflight 1"
_SEQ = itertools.count()  # collective number: the same sequence on every process (SPMD)


def parse_address(address: str) -> tuple[str, int]:
    """``"HOST:PORT"`` (``"[::1]:PORT"`` for IPv6) → ``(host, port)``; ValueError naming the value."""
    if not isinstance(address, str) or ":" not in address:
        raise ValueError(f"coordinator must be HOST:PORT (e.g. 127.0.0.1:12355); got {address!r}.")
    host, _, port = address.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        p = int(port)
    except ValueError:
        p = -1
    if not host or not 1 <= p <= 65535:
        raise ValueError(f"coordinator must be HOST:PORT with a port in [1, 65535]; got {address!r}.")
    return host, p


def _check_int(name, v, lo, hi=None):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo or (hi is not None and v > hi):
        rng = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{name} must be an integer {rng}; got {v!r}.")
    return int(v)


def _detected() -> bool:
    """A launcher with more than one task in this job step: SLURM ``srun`` (not the
    batch script itself, whose step has one task) or Open MPI ``mpirun``."""
    e = os.environ
    slurm = e.get("SLURM_STEP_NUM_TASKS") or (e.get("SLURM_NTASKS") if "SLURM_STEP_ID" in e else None)
    if slurm and "SLURM_PROCID" in e and "SLURM_STEP_NODELIST" in e and int(slurm) > 1:
        return True
    return int(e.get("OMPI_COMM_WORLD_SIZE", "1") or 1) > 1


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               *, timeout_s: float = 300.0, heartbeat_timeout_s: int = 100) -> int:
    """Join a multi-process run (``jax.distributed``) before any JAX computation.

    With no arguments, a SLURM (``srun``, more than one task) or Open MPI
    (``mpirun -n`` > 1) environment is detected as ``jax.distributed`` does; otherwise
    the run is a single process and nothing is started. ``num_processes=1`` is a
    single process too (no detection).

    Before ``jax.distributed.initialize`` (which aborts the whole process, uncatchable,
    when the others do not show up), the processes meet in a plain TCP handshake on the
    coordinator's port, so that an unreachable coordinator, a missing process or
    inconsistent ``num_processes`` is a :class:`ClusterError` after ``timeout_s``
    with a message, not an abort or a hang.

    Args:
      coordinator: ``"HOST:PORT"``, process 0's address (reachable from every process)
        and a free port; the same on every process.
      num_processes: N ≥ 1, the same on every process.
      process_id: this process's index in [0, N).
      timeout_s: give up after this many seconds if the processes have not all met, s.
      heartbeat_timeout_s: a process silent this long is dead and the run stops
        (``jax.distributed``'s heartbeat), s.
    Returns:
      The number of processes (1: nothing was started).
    Raises:
      ValueError: a bad argument (names it, its value and what is allowed).
      ClusterError: the processes did not meet within ``timeout_s``.
    """
    if isinstance(timeout_s, bool) or not isinstance(timeout_s, (int, float)) or not (
            math.isfinite(timeout_s) and timeout_s > 0):
        raise ValueError(f"timeout_s must be a finite number of seconds > 0; got {timeout_s!r}.")
    _check_int("heartbeat_timeout_s", heartbeat_timeout_s, 1)
    given = [x is not None for x in (coordinator, num_processes, process_id)]
    local_ids = None
    if num_processes is not None:
        num_processes = _check_int("num_processes", num_processes, 1)
    if not any(given):
        from jax._src import distributed

        if distributed.global_state.client is not None:  # the user's own jax.distributed.initialize()
            return jax.process_count()
        if not _detected():
            return 1
        from jax._src import clusters  # the detection jax.distributed.initialize() itself runs

        try:
            coordinator, num_processes, process_id, local_ids = (
                clusters.ClusterEnv.auto_detect_unset_distributed_params(None, None, None, None, None,
                                                                         int(math.ceil(timeout_s))))
        except Exception as exc:  # noqa: BLE001  (any detection failure: say so in one line)
            raise ClusterError(f"could not detect the cluster (SLURM / Open MPI): {exc}; pass --coordinator, "
                               f"--num-processes and --process-id instead.") from None
    elif num_processes == 1:
        if process_id not in (None, 0):
            raise ValueError(f"process_id must be an integer in [0, 0] for num_processes = 1; got {process_id!r}.")
        return 1
    elif not all(given):
        missing = [n for n, g in zip(("coordinator", "num_processes", "process_id"), given) if not g]
        raise ValueError(f"a multi-process run needs coordinator, num_processes and process_id together; "
                         f"missing: {', '.join(missing)}.")
    num_processes = _check_int("num_processes", num_processes, 1)
    process_id = _check_int("process_id", process_id, 0, num_processes - 1)
    host, port = parse_address(coordinator)
    if num_processes == 1:
        return 1
    from jax._src import distributed

    if distributed.global_state.client is not None:  # already joined (by us or the user)
        if (jax.process_count(), jax.process_index()) != (num_processes, process_id):
            raise ValueError(f"jax.distributed is already initialized as process {jax.process_index()} of "
                             f"{jax.process_count()}, not {process_id} of {num_processes}.")
        return num_processes
    _preflight(host, port, num_processes, process_id, float(timeout_s))
    jax.distributed.initialize(f"{_bracket(host)}:{port}", num_processes, process_id, local_device_ids=local_ids,
                               cluster_detection_method="deactivate",
                               initialization_timeout=int(math.ceil(timeout_s)),
                               heartbeat_timeout_seconds=int(heartbeat_timeout_s))
    return num_processes


def _bracket(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def _preflight(host: str, port: int, n: int, pid: int, timeout_s: float) -> None:
    """Meet on ``host:port`` before ``jax.distributed`` takes the port: process 0
    listens until the N − 1 others have said hello (each with its id and N), then
    tells them to go; any of them times out with a :class:`ClusterError`."""
    deadline = time.monotonic() + timeout_s
    addr = f"{_bracket(host)}:{port}"
    if pid == 0:
        _preflight_coordinator(port, n, addr, timeout_s, deadline)
    else:
        _preflight_peer(host, port, n, pid, addr, timeout_s, deadline)


def _server(port: int) -> socket.socket:
    """Listen on every interface, as jax.distributed's service will (``[::]:port``)."""
    if socket.has_dualstack_ipv6():
        with contextlib.suppress(OSError):  # IPv6 off in the kernel: IPv4 only, below
            return socket.create_server(("::", port), family=socket.AF_INET6, dualstack_ipv6=True)
    try:
        return socket.create_server(("", port))
    except OSError as exc:
        raise ClusterError(f"process 0 cannot listen on port {port} ({exc.strerror or exc}): pick a free port "
                           f"for --coordinator.") from None


def _readline(conn: socket.socket, deadline: float) -> str:
    buf = b""
    while not buf.endswith(b"\n") and len(buf) < 4096:
        conn.settimeout(max(0.01, deadline - time.monotonic()))
        part = conn.recv(4096)
        if not part:
            break
        buf += part
    return buf.decode(errors="replace").strip()


def _preflight_coordinator(port, n, addr, timeout_s, deadline):
    srv = _server(port)
    peers: dict[int, socket.socket] = {}
    error = None
    try:
        while len(peers) < n - 1 and error is None:
            left = deadline - time.monotonic()
            if left <= 0:
                missing = sorted(set(range(1, n)) - set(peers))
                error = (f"only {len(peers) + 1} of {n} processes reached the coordinator {addr} within "
                         f"{timeout_s:g} s (missing process id(s) {', '.join(map(str, missing))}): start every "
                         f"process with the same coordinator and num_processes.")
                break
            srv.settimeout(left)
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            try:
                words = _readline(conn, time.monotonic() + 5.0).split()
            except OSError:
                conn.close()
                continue
            if len(words) != 4 or " ".join(words[:2]) != _PREFLIGHT or not all(w.isdigit() for w in words[2:]):
                conn.close()  # not one of ours (a port scanner, a stale client): ignore it
                continue
            q, nq = int(words[2]), int(words[3])
            if nq != n:
                error = f"process {q} was started with num_processes = {nq}, process 0 with {n}: use the same on all."
            elif q in peers or not 1 <= q < n:
                error = (f"process id {q} was given twice (or is outside [1, {n - 1}]): give each process its own "
                         f"process_id.")
            if error is None:
                peers[q] = conn
            else:
                with contextlib.suppress(OSError):
                    conn.sendall(f"error {error}\n".encode())
                conn.close()
        reply = b"go\n" if error is None else f"error {error}\n".encode()
        for conn in peers.values():
            try:
                conn.sendall(reply)
                # Wait for the peer to hang up first, so that the port has no connection of ours left
                # in TIME_WAIT when jax.distributed binds it.
                conn.settimeout(5.0)
                conn.recv(1)
            except OSError:
                pass
    finally:
        for conn in peers.values():
            conn.close()
        srv.close()
    if error is not None:
        raise ClusterError(error)


def _preflight_peer(host, port, n, pid, addr, timeout_s, deadline):
    conn = None
    last = None
    while conn is None:
        left = deadline - time.monotonic()
        if left <= 0:
            raise ClusterError(f"coordinator {addr} unreachable: nothing accepted a connection within {timeout_s:g} s"
                               f" ({last or 'no answer'}); is process 0 running there, and is the address right?")
        try:
            conn = socket.create_connection((host, port), timeout=min(2.0, left))
        except OSError as exc:
            last = exc.strerror or type(exc).__name__
            time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))
    try:
        conn.sendall(f"{_PREFLIGHT} {pid} {n}\n".encode())
        try:
            reply = _readline(conn, deadline + 5.0)
        except OSError:
            reply = ""
    finally:
        conn.close()
    if reply.startswith("error "):
        raise ClusterError(reply[len("error "):])
    if reply != "go":
        raise ClusterError(f"the coordinator {addr} accepted the connection but did not start the run within "
                           f"{timeout_s:g} s (another process missing, or the port belongs to another program).")


# --------------------------------------------------------------------------- who am I


def process_count() -> int:
    """Number of processes of the run (1 without ``jax.distributed``)."""
    return jax.process_count()


def process_index() -> int:
    """This process's index in [0, :func:`process_count`)."""
    return jax.process_index()


def is_main() -> bool:
    """True on process 0, the one that writes merged results and shows progress."""
    return jax.process_index() == 0


def active() -> bool:
    """More than one process, with the coordination service's key-value store at hand."""
    if jax.process_count() <= 1:
        return False
    from jax._src import distributed

    return distributed.global_state.client is not None


def share(n: int, p: int | None = None, count: int | None = None) -> tuple[int, int]:
    """``[lo, hi)``: process ``p``'s contiguous block of ``n`` items (sizes differ by ≤ 1)."""
    p = process_index() if p is None else p
    count = process_count() if count is None else count
    return p * n // count, (p + 1) * n // count


# --------------------------------------------------------------------------- host-side collectives


def _client():
    from jax._src import distributed

    return distributed.global_state.client


def _ms(timeout_s: float) -> int:
    return int(timeout_s * 1000)


#: Values larger than this go to the key-value store in pieces.
_PIECE = 8 << 20


def allgather_bytes(data: bytes, name: str = "gather", timeout_s: float = WAIT_S) -> list[bytes]:
    """Every process's ``data``, in process order (one process: ``[data]``)."""
    if not active():
        return [data]
    c, me, P = _client(), process_index(), process_count()
    base = f"ibvs_jax/{next(_SEQ)}/{name}"
    pieces = [data[i:i + _PIECE] for i in range(0, len(data), _PIECE)] or [b""]
    for k, piece in enumerate(pieces):
        c.key_value_set_bytes(f"{base}/{me}/{k}", piece)
    c.key_value_set(f"{base}/{me}/n", str(len(pieces)))
    out = []
    for q in range(P):
        if q == me:
            out.append(data)
            continue
        k = int(c.blocking_key_value_get(f"{base}/{q}/n", _ms(timeout_s)))
        out.append(b"".join(c.blocking_key_value_get_bytes(f"{base}/{q}/{i}", _ms(timeout_s)) for i in range(k)))
    # Everyone has read everything: drop this process's entries (the store lives in process 0's memory).
    c.wait_at_barrier(f"{base}/read", _ms(timeout_s))
    for k in range(len(pieces)):
        c.key_value_delete(f"{base}/{me}/{k}")
    c.key_value_delete(f"{base}/{me}/n")
    return out


def barrier(name: str, timeout_s: float = WAIT_S) -> None:
    """Wait until every process has reached this barrier (no-op for one process)."""
    if active():
        _client().wait_at_barrier(f"ibvs_jax/{next(_SEQ)}/{name}", _ms(timeout_s))


def _pack(leaves) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, *[np.asarray(x) for x in leaves])
    return buf.getvalue()


def _unpack(data: bytes) -> list[np.ndarray]:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return [z[f"arr_{i}"] for i in range(len(z.files))]


def allgather(tree, name: str = "gather", timeout_s: float = WAIT_S) -> list:
    """Every process's pytree of arrays (same structure everywhere), as numpy, in process order."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return [jax.tree_util.tree_unflatten(treedef, _unpack(b))
            for b in allgather_bytes(_pack(leaves), name, timeout_s)]


def concat(tree, name: str = "concat", timeout_s: float = WAIT_S):
    """The processes' pytrees of arrays concatenated along axis 0 in process order (numpy)."""
    parts = allgather(tree, name, timeout_s)
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=0), *parts)


def broadcast_bytes(data: bytes | None, name: str = "bcast", timeout_s: float = WAIT_S) -> bytes:
    """Process 0's ``data`` on every process (the others pass anything, e.g. None)."""
    if not active():
        return data
    c = _client()
    key = f"ibvs_jax/{next(_SEQ)}/{name}"
    if is_main():
        pieces = [data[i:i + _PIECE] for i in range(0, len(data), _PIECE)] or [b""]
        for k, piece in enumerate(pieces):
            c.key_value_set_bytes(f"{key}/{k}", piece)
        c.key_value_set(f"{key}/n", str(len(pieces)))
        c.wait_at_barrier(f"{key}/read", _ms(timeout_s))
        for k in range(len(pieces)):
            c.key_value_delete(f"{key}/{k}")
        c.key_value_delete(f"{key}/n")
        return data
    k = int(c.blocking_key_value_get(f"{key}/n", _ms(timeout_s)))
    out = b"".join(c.blocking_key_value_get_bytes(f"{key}/{i}", _ms(timeout_s)) for i in range(k))
    c.wait_at_barrier(f"{key}/read", _ms(timeout_s))
    return out


_COUNTERS: dict = {}


def unique_name(prefix: str) -> str:
    """A name that is the same on every process and new at each call (SPMD order)."""
    return f"{prefix}/{next(_SEQ)}"


def add(key: str, value: int) -> int:
    """Add ``value`` to the run-wide counter ``key`` and return its new total over all processes."""
    if not active():
        _COUNTERS[key] = _COUNTERS.get(key, 0) + int(value)
        return _COUNTERS[key]
    return int(_client().key_value_increment(f"ibvs_jax/counter/{key}", int(value)))


def across_processes(fn, in_axes):
    """``fn(*args)``, a function batched along axis 0 of the arguments whose ``in_axes``
    entry is 0, computed with the batch split over the processes and gathered back.

    Each process runs ``fn`` on its contiguous block of the batch (:func:`share`)
    and the per-item outputs are concatenated on every process (numpy arrays), so
    the caller sees the full batch as in one process. One process, a batch smaller
    than the process count, or traced arguments (under an outer ``jit``): ``fn(*args)``
    unchanged.
    """

    @functools.wraps(fn)
    def wrapped(*args):
        if not active() or any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(args)):
            return fn(*args)
        n = next(jax.tree_util.tree_leaves(a)[0].shape[0] for a, ax in zip(args, in_axes) if ax == 0)
        if n < process_count():
            return fn(*args)
        lo, hi = share(n)
        local = [jax.tree_util.tree_map(lambda x: x[lo:hi], a) if ax == 0 else a for a, ax in zip(args, in_axes)]
        out = jax.tree_util.tree_map(np.asarray, fn(*local))
        return concat(out, name=getattr(fn, "__name__", "fn"))

    return wrapped
