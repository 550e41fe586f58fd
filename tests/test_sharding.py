"""Splitting a batch across host devices gives what a plain vmap gives (conftest forces 2)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxbench.envs import make
from mjxbench.sharding import batch_sharding, devices_for


def test_devices_for_divides_the_batch():
    n = jax.local_device_count()
    assert n == 2
    assert devices_for(4) == 2 and devices_for(3) == 1 and devices_for(1) == 1 and devices_for(4, devices=1) == 1


def test_split_env_step_matches_one_device():
    env = make("desk", perturbation="paper")
    batch = 2
    keys = jax.random.split(jax.random.PRNGKey(3), batch)
    action = jnp.zeros((batch, 7)).at[:, 2].set(-0.5).at[:, 0].set(0.3)

    def run(**shardings):
        return jax.jit(lambda k: jax.vmap(env.step)(jax.vmap(env.reset)(k), action), **shardings)(keys)

    sharding = batch_sharding(2)
    split = run(in_shardings=sharding, out_shardings=sharding)
    plain = run()
    assert len(split.data.qpos.sharding.device_set) == 2
    # XLA vectorises a per-device batch of 1 differently from a batch of 2, so floats agree to
    # rounding (solver internals further from it); the state an agent sees must agree closely.
    seen = lambda s: (s.data.qpos, s.data.qvel, s.obs, s.metrics, s.info, s.reward, s.done)  # noqa: E731
    for a, b in zip(jax.tree_util.tree_leaves(seen(split)), jax.tree_util.tree_leaves(seen(plain)), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)


def test_bad_host_device_count_is_named(monkeypatch):
    from mjxbench import _xla

    monkeypatch.setenv("MJXBENCH_HOST_DEVICES", "two")
    with pytest.raises(ValueError, match="MJXBENCH_HOST_DEVICES='two'"):
        _xla.host_devices()


def test_batches_that_hang_xla_cpu_are_refused_or_chunked():
    from mjxbench.eval.evaluator import EvalConfig, Evaluator
    from mjxbench.policies import noop_policy
    from mjxbench.sharding import MAX_CPU_BATCH_PER_DEVICE, check_cpu_batch

    limit = 2 * MAX_CPU_BATCH_PER_DEVICE
    check_cpu_batch(limit, 2, "batch")
    with pytest.raises(ValueError, match=f"batch={limit + 2} puts {MAX_CPU_BATCH_PER_DEVICE + 1} envs"):
        check_cpu_batch(limit + 2, 2, "batch")
    env = make("desk", perturbation="paper")
    # An unchunked evaluation is split into programs of at most the limit; an explicit one is refused.
    assert Evaluator(env, noop_policy(env), EvalConfig(n_rollouts=1000)).chunk == limit
    with pytest.raises(ValueError, match="EvalConfig.chunk_size=1000"):
        Evaluator(env, noop_policy(env), EvalConfig(n_rollouts=1000, chunk_size=1000))
