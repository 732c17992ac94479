"""Seed blocks: a Monte Carlo chunk run as several equal compiled calls (``ibvs_jax.stream.blocks``).

The split is checked against brute force (the fewest calls, lane multiples, enough seeds), and the
metrics of a chunk run in blocks against the same chunk in one call, bit for bit, in memory and
streamed, float64 and float32, encoder quantisation on (the setting under which a seed's round-off
shows most: an encoder count flips).
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ibvs_jax as ij
from ibvs_jax import batch, stream

FEED = 240.0  # a short horizon: the numbers, not the full run, are the point
KEYS = ij.seed_keys(3, 40)


@pytest.mark.parametrize("n_dev", [1, 2, 4])
def test_blocks_are_the_fewest_equal_lane_multiple_calls(n_dev):
    for per, block in itertools.product(range(1, 300), [1, 16, 40, 128]):
        n = per * n_dev
        k, size = stream.blocks(n, n_dev, block)
        assert size % n_dev == 0 and k * size >= n, (per, block, k, size)
        if per <= block:
            assert (k, size) == (1, n)  # one call: the chunk as it is
            continue
        b = size // n_dev
        assert b % stream.LANES == 0, (per, block, b)
        # brute force: the fewest calls whose equal share fits the block (a lane's worth at least)
        assert k == min(c for c in range(1, per + 1) if -(-per // c) <= max(block, stream.LANES))
        assert b - -(-per // k) < stream.LANES  # padded by less than a lane per device and call


def test_blocks_default_is_seed_block(monkeypatch):
    monkeypatch.setattr(stream, "SEED_BLOCK", 16)
    assert stream.blocks(40) == (3, 16)
    monkeypatch.setattr(stream, "SEED_BLOCK", None)
    assert stream.blocks(40) == (1, 40)


def _as_dtype(sc, dtype):
    return jax.tree_util.tree_map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, sc)


def _equal(a, b, what):
    for name in a._fields:
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)),
                                      err_msg=f"{what}: {name}")


@pytest.mark.parametrize("dtype", [pytest.param(jnp.float64, marks=pytest.mark.long), jnp.float32])  # ~9 s each
def test_blocked_chunk_equals_one_call_bit_for_bit(monkeypatch, dtype):
    sc = _as_dtype(ij.default_scenario(feed_rate=FEED), dtype)
    monkeypatch.setattr(stream, "SEED_BLOCK", None)
    whole = ij.monte_carlo(sc, keys=KEYS, chunk_size=40)  # one call of 40 seeds
    monkeypatch.setattr(stream, "SEED_BLOCK", 16)  # three calls of 16 (the last padded)
    calls = []
    real = batch._batched_tip

    def counted(s, k):
        calls.append(k.shape[0])
        return real(s, k)

    monkeypatch.setattr(batch, "_batched_tip", counted)
    blocked = ij.monte_carlo(sc, keys=KEYS, chunk_size=40)
    assert calls == [16, 16, 16]
    assert blocked.contour_rms.dtype == dtype and blocked.contour_rms.shape == (40,)
    _equal(whole, blocked, f"{jnp.dtype(dtype).name}: 3 blocks of 16 vs one call of 40")


def test_streamed_blocks_equal_the_in_memory_run(monkeypatch, tmp_path):
    sc = _as_dtype(ij.default_scenario(feed_rate=FEED), jnp.float32)  # the programs of the test above
    monkeypatch.setattr(stream, "SEED_BLOCK", 16)
    mem = ij.monte_carlo(sc, keys=KEYS, chunk_size=40)
    ij.monte_carlo(sc, keys=KEYS, chunk_size=40, out=tmp_path / "mc")
    csv = np.genfromtxt(tmp_path / "mc" / "per_seed.csv", delimiter=",", names=True)
    assert csv.shape == (40,)
    for name in ("tracking_rms", "contour_rms", "depth_err_final", "n_saturated"):
        # the CSV holds each float32 with the 9 digits that round-trip it: equal, not close
        x = np.asarray(getattr(mem, name))
        np.testing.assert_array_equal(csv[name].astype(x.dtype), x, err_msg=name)


def test_auto_chunk_gives_every_device_a_block(monkeypatch):
    assert batch._chunk_seeds("auto", 10_000, 1) == batch.AUTO_CHUNK == 256  # streamed, or one device
    assert batch._chunk_seeds("auto", 10_000, 2) == 256
    assert batch._chunk_seeds("auto", 10_000, 16) == 16 * stream.SEED_BLOCK  # not 16 seeds per device
    assert batch._chunk_seeds("auto", 100, 16) == 100
    assert batch._chunk_seeds(None, 100, 16) == 100 and batch._chunk_seeds(64, 100, 16) == 64
    monkeypatch.setattr(stream, "SEED_BLOCK", None)
    assert batch._chunk_seeds("auto", 10_000, 16) == 256
