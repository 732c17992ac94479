"""Seed blocks: a Monte Carlo chunk run as several equal compiled calls (``ibvs_jax.stream.blocks``).

The split is checked against brute force (the fewest calls, lane multiples, enough seeds), and the
metrics of a chunk run in blocks against the same chunk in one call, bit for bit, in memory and
streamed and sharded over two devices (a subprocess), float64 and float32, encoder quantisation on (the setting under which a seed's round-off
shows most: an encoder count flips).
"""

from __future__ import annotations

import itertools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ibvs_jax as ij
from ibvs_jax import batch, stream

FEED = 240.0  # a short horizon: the numbers, not the full run, are the point
KEYS = ij.seed_keys(3, 56)


@pytest.mark.parametrize("n_dev", [1, 2, 4])
def test_blocks_are_the_fewest_equal_lane_multiple_calls(n_dev):
    L = stream.LANES
    for per, block in itertools.product(range(1, 300), [1, 16, 40, 128]):
        n = per * n_dev
        k, size = stream.blocks(n, n_dev, block)
        cap = next(c for c in range(L, 10**4, L) if c >= block)  # the block in whole lanes
        assert size % n_dev == 0 and k * size >= n, (per, block, k, size)
        if per <= cap:
            assert (k, size) == (1, n)  # one call: the chunk as it is
            continue
        b = size // n_dev
        # brute force: the fewest calls of at most cap seeds, then the fewest whole lanes per call
        assert k == next(c for c in range(1, per + 1) if c * cap >= per), (per, block, k)
        assert b == next(x for x in range(L, cap + 1, L) if k * x >= per), (per, block, b)
        assert (k - 1) * b < per  # no call is all padding


def test_seed_block_default_and_its_check(monkeypatch):
    monkeypatch.setattr(stream, "SEED_BLOCK", 16)
    assert stream.blocks(40) == (3, 16)
    monkeypatch.setattr(stream, "SEED_BLOCK", None)
    assert stream.blocks(40) == (1, 40) and stream.blocks(10**6) == (1, 10**6)
    for bad in (0, -3, 2.5, "128", True):
        monkeypatch.setattr(stream, "SEED_BLOCK", bad)
        with pytest.raises(ValueError, match=r"ibvs_jax\.stream\.SEED_BLOCK must be None .* or an integer >= 1; got "):
            stream.blocks(40)


def test_a_split_that_moves_bits_is_part_of_the_run_identity(monkeypatch):
    sc = ij.default_scenario(feed_rate=FEED)
    monkeypatch.setattr(stream, "SEED_BLOCK", 16)
    assert stream.layout(40) == [3, 16]  # 40 is not whole lanes: its last 8 seeds move when split
    assert stream.run_settings(sc, 100, 0, None, 40)["calls_per_chunk"] == [3, 16]
    for chunk in (16, 48):  # one call, or whole lanes: the same bits split or not
        assert stream.layout(chunk) is None and "calls_per_chunk" not in stream.run_settings(sc, 100, 0, None, chunk)
    monkeypatch.setattr(stream, "SEED_BLOCK", None)
    assert "calls_per_chunk" not in stream.run_settings(sc, 100, 0, None, 40)  # as before the blocks


def _as_dtype(sc, dtype):
    return jax.tree_util.tree_map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, sc)


def _equal(a, b, what):
    for name in a._fields:
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)),
                                      err_msg=f"{what}: {name}")


def _whole_and_blocked(monkeypatch, dtype):
    """56 seeds in chunks of 40 (the second padded): each chunk in one call, then in three of 16."""
    sc = _as_dtype(ij.default_scenario(feed_rate=FEED), dtype)
    monkeypatch.setattr(stream, "SEED_BLOCK", None)
    whole = ij.monte_carlo(sc, keys=KEYS, chunk_size=40)
    monkeypatch.setattr(stream, "SEED_BLOCK", 16)
    calls = []
    real = batch._batched_tip

    def counted(s, k):
        calls.append(k.shape[0])
        return real(s, k)

    monkeypatch.setattr(batch, "_batched_tip", counted)
    blocked = ij.monte_carlo(sc, keys=KEYS, chunk_size=40)
    monkeypatch.setattr(batch, "_batched_tip", real)
    assert calls == [16] * 6
    return sc, whole, blocked


@pytest.mark.parametrize("dtype", [pytest.param(jnp.float64, marks=pytest.mark.long), jnp.float32])  # ~9 s each
def test_blocked_chunks_equal_one_call_each_bit_for_bit(monkeypatch, tmp_path, dtype):
    sc, whole, blocked = _whole_and_blocked(monkeypatch, dtype)
    assert blocked.contour_rms.dtype == dtype and blocked.contour_rms.shape == (KEYS.shape[0],)
    _equal(whole, blocked, f"{jnp.dtype(dtype).name}: 3 calls of 16 vs one of 40, per chunk")
    # streamed (one device per chunk, the stream's own runner), blocks on, against the one-call run
    ij.monte_carlo(sc, keys=KEYS, chunk_size=40, out=tmp_path / "mc")
    csv = np.genfromtxt(tmp_path / "mc" / "per_seed.csv", delimiter=",", names=True)
    assert csv.shape == (KEYS.shape[0],)
    for name in whole._fields:
        # the CSV holds each float with the digits that round-trip it: equal, not close
        x = np.asarray(getattr(whole, name))
        np.testing.assert_array_equal(csv[name].astype(x.dtype), x, err_msg=name)


def test_auto_chunk_gives_every_device_a_block(monkeypatch):
    assert batch._chunk_seeds("auto", 10_000, 1) == batch.AUTO_CHUNK == 256  # streamed, or one device
    assert batch._chunk_seeds("auto", 10_000, 2) == 256
    assert batch._chunk_seeds("auto", 10_000, 16) == 16 * stream.SEED_BLOCK  # not 16 seeds per device
    assert batch._chunk_seeds("auto", 100, 16) == 100
    assert batch._chunk_seeds(None, 100, 16) == 100 and batch._chunk_seeds(64, 100, 16) == 64
    monkeypatch.setattr(stream, "SEED_BLOCK", None)
    assert batch._chunk_seeds("auto", 10_000, 16) == 256


_TWO_DEVICES = r"""
import jax, numpy as np
import ibvs_jax as ij
from ibvs_jax import stream
assert len(jax.devices()) == 2, jax.devices()
sc = ij.default_scenario(feed_rate=%r)
keys = ij.seed_keys(5, 80)
stream.SEED_BLOCK = None
whole = ij.monte_carlo(sc, keys=keys, chunk_size=64)   # chunks of 32 seeds per device, one call each
stream.SEED_BLOCK = 16
blocked = ij.monte_carlo(sc, keys=keys, chunk_size=64)  # two calls of 16 per device, sharded
bad = [f for f in whole._fields if not np.array_equal(np.asarray(getattr(whole, f)), np.asarray(getattr(blocked, f)), equal_nan=True)]
print("DIFFER", bad) if bad else print("EQUAL")
"""


@pytest.mark.long  # ~25 s (a 2-device process compiles its own programs)
def test_sharded_blocks_equal_one_call_on_two_devices():
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "JAX_"))}
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    p = subprocess.run([sys.executable, "-c", _TWO_DEVICES % FEED], env=env, capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip().splitlines()[-1] == "EQUAL", p.stdout[-2000:]


def test_map_seeds_refuses_a_finish_that_is_not_callable():
    with pytest.raises(TypeError, match=r"map_seeds: finish must be None or callable; got int"):
        batch.map_seeds(batch._batched_tip, ij.default_scenario(feed_rate=FEED), KEYS, finish=3)
