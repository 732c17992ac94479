"""Sharded gradients (ibvs_jax.batch.sharded_value_and_grad, the tuner's objective).

Both sum per-device (or per-seed) gradients outside the compiled program, so
that XLA:CPU host devices never meet at an in-program rendezvous (an
all-reduce between host devices that share two cores can starve and abort the
process). Checked in a 2-device subprocess (the device count is fixed when JAX
starts): the gradients equal the single-device ``jax.value_and_grad`` of the
same loss, and the compiled programs contain no collective.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ibvs_jax import tuning as T

_SCRIPT = textwrap.dedent(r"""
    import json, re, sys
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    from jax.sharding import NamedSharding, PartitionSpec as P
    import ibvs_jax as ij
    from ibvs_jax import batch, tuning as T
    assert len(jax.devices()) == 2, jax.devices()
    COLL = r"\b(all-reduce|all-gather|collective-permute|all-to-all|reduce-scatter)"
    out = {}
    sc = ij.default_scenario(feed_rate=240.0, laps=1, quantize_encoders=False, n_steps=40)
    keys = ij.seed_keys(3, 4)

    def rel(a, b):
        la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
        return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y)) / (np.abs(np.asarray(y)) + 1e-12)))
                   for x, y in zip(la, lb) if np.size(y))

    # batch.sharded_value_and_grad vs jax.value_and_grad(batch.loss) on one device
    d0 = jax.devices()[0]
    v1, g1 = jax.jit(jax.value_and_grad(batch._loss))(jax.device_put(sc, d0), jax.device_put(keys, d0))
    v2, g2 = batch.sharded_value_and_grad(sc, keys)
    mesh = batch.seed_mesh()
    txt = batch._vg_partial_sums(mesh).lower(jax.device_put(sc, NamedSharding(mesh, P())),
                                             jax.device_put(keys, NamedSharding(mesh, P("seed")))).compile().as_text()
    out["batch"] = dict(v1=float(v1), v2=float(v2), grad_rel=rel(g2, g1), gk=float(g1.smc.k),
                        coll=sorted(set(re.findall(COLL, txt))))

    # the tuner's objective (mean risk) vs the traced, in-program aggregation
    names = T.default_gains(sc)
    vg, ev = T.make_objective(T._unit_gains(sc, names), names, None, "mean", 0.25)
    k2, u2 = T.training_seeds(0, 0, 4)
    theta = {n: jnp.log(T.get_path(sc, n)) for n in names}
    v, g, _ = vg(theta, k2, u2)
    k1, u1 = jax.device_put((k2, u2), d0)
    vr, gr = jax.jit(jax.value_and_grad(lambda th: ev(th, k1, u1)[0]))(jax.device_put(theta, d0))
    txt = vg.per_seed.lower(theta, k2, u2).compile().as_text()
    out["tune"] = dict(v=float(v), vr=float(vr), grad_rel=rel(g, gr), sharded=str(k2.sharding),
                       coll=sorted(set(re.findall(COLL, txt))))
    json.dump(out, open(sys.argv[1], "w"))
""")


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
    out = tmp_path_factory.mktemp("sharding") / "out.json"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "JAX_"))}
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    p = subprocess.run([sys.executable, "-c", _SCRIPT, str(out)], env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(out.read_text())


@pytest.mark.long  # the 2-device subprocess, ~75 s; CI shards Monte Carlo over 2 devices in the reproduce quick run and over 2 processes in test_distributed.py
def test_sharded_value_and_grad_equals_single_device(two_devices):
    r = two_devices["batch"]
    assert r["v1"] > 0.05  # a real loss (lap-1 errors of a short horizon), not an empty mask
    assert r["v2"] == pytest.approx(r["v1"], rel=1e-12)
    assert abs(r["gk"]) > 1e-4 and r["grad_rel"] < 1e-9
    assert r["coll"] == [], r["coll"]


@pytest.mark.long  # shares the 2-device subprocess above; pytest -m long
def test_tuner_objective_sharded_without_collectives(two_devices):
    r = two_devices["tune"]
    assert "seed" in r["sharded"]  # the training seeds really are split over the 2 devices
    assert r["v"] == pytest.approx(r["vr"], rel=1e-12) and r["v"] > 0.05
    assert r["grad_rel"] < 1e-9
    assert r["coll"] == [], r["coll"]


@pytest.mark.parametrize("risk,alpha", [("mean", 0.25), ("cvar", 0.25), ("cvar", 0.5)])
def test_aggregate_weights_are_the_gradient_of_the_aggregate(risk, alpha):
    # The host-side weights must reproduce _aggregate's value and its jax.grad.
    l = np.asarray(np.random.default_rng(4).uniform(0.2, 0.6, 12))
    w = T._aggregate_weights(l, risk, alpha)
    assert float(np.dot(w, l)) == pytest.approx(float(T._aggregate(jnp.asarray(l), risk, alpha)), rel=1e-12)
    np.testing.assert_allclose(w, np.asarray(jax.grad(lambda x: T._aggregate(x, risk, alpha))(jnp.asarray(l))),
                               rtol=0, atol=1e-15)
    assert w.sum() == pytest.approx(1.0) and (w >= 0).all()
