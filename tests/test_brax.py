"""Brax's own trainers (brax 0.14.2's ppo.train / sac.train) on an mjxbench scene, tiny, on CPU."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjxbench.compat.brax as compat
from mjxbench.envs import OBS_KEYS, STATE_KEY, make

EPISODE = 6
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def env():
    return make("desk", episode_steps=EPISODE)


@pytest.fixture(scope="module")
def reset_state(env):
    return jax.jit(env.reset)(jax.random.PRNGKey(7))


def _acts_in_env(env, state, policy, flat: bool):
    """The trained policy's action on a reset observation is a valid ee_delta action the env steps with."""
    obs = state.obs[STATE_KEY] if flat else state.obs
    action, _ = jax.jit(policy)(obs, jax.random.PRNGKey(0))
    assert action.shape == (7,) and bool(jnp.all(jnp.abs(action) <= 1.0))
    nxt = jax.jit(env.step)(state, action)
    assert int(nxt.info["step"]) == 1 and bool(jnp.all(jnp.isfinite(nxt.obs[STATE_KEY])))


def test_state_is_the_named_parts_in_order(env, reset_state):
    obs = reset_state.obs
    np.testing.assert_array_equal(obs[STATE_KEY], jnp.concatenate([obs[k] for k in OBS_KEYS]))
    assert env.observation_size[STATE_KEY] == (6 + 2 * env.n_joints + 7 + 7 + 7 + 2,)
    assert env.action_size == 7


def test_shim_fills_only_what_jax_lacks():
    devices = jax.local_devices()[:1]
    tree = {"a": jnp.arange(3.0), "b": jnp.ones((2, 2), jnp.int32)}
    out = jax.device_put_replicated(tree, devices)
    assert out["a"].shape == (1, 3) and out["b"].dtype == jnp.int32
    np.testing.assert_array_equal(out["a"][0], tree["a"])
    sharded = jax.device_put_sharded([tree], devices)
    np.testing.assert_array_equal(sharded["b"][0], tree["b"])
    with pytest.raises(ValueError, match="one shard per device"):
        compat.device_put_sharded([tree, tree], devices)


def test_brax_ppo_trains_and_its_policy_acts(env, reset_state):
    from brax.training.agents.ppo import train as ppo

    reports = []
    make_inference, params, metrics = ppo.train(
        environment=env, num_timesteps=32, episode_length=EPISODE, num_envs=4, unroll_length=4, batch_size=4,
        num_minibatches=1, num_updates_per_batch=1, num_evals=3, run_evals=False, normalize_observations=True,
        seed=0, progress_fn=lambda step, m: reports.append((step, dict(m))))
    # 2 iterations of one epoch each: 4 envs x 4 minibatch rows x 4 steps = 16 env steps per epoch
    assert [step for step, _ in reports] == [16, 32]
    assert all(np.isfinite(float(m["training/total_loss"])) for _, m in reports)
    # the normaliser saw the dict observation: per-key statistics, read at obs["state"]
    assert params[0].mean[STATE_KEY].shape == env.observation_size[STATE_KEY]
    _acts_in_env(env, reset_state, make_inference(params, deterministic=True), flat=False)


def test_brax_sac_trains_on_the_flat_state_and_its_policy_acts(env, reset_state):
    from brax.training.agents.sac import train as sac

    reports = []
    flat = compat.FlatObservation(env)
    assert flat.observation_size == env.observation_size[STATE_KEY][0]
    make_inference, params, metrics = sac.train(
        environment=flat, num_timesteps=32, episode_length=EPISODE, num_envs=4, batch_size=8, min_replay_size=8,
        max_replay_size=64, num_evals=1, num_eval_envs=2, seed=0, progress_fn=lambda step, m: reports.append(step))
    assert reports and reports[-1] >= 32
    assert np.isfinite(float(metrics["training/critic_loss"]))
    _acts_in_env(env, reset_state, make_inference(params, deterministic=True), flat=True)


def test_discrete_action_space_is_refused_with_the_fix():
    env = make("desk", action_space="joint_delta")
    with pytest.raises(ValueError, match="action_space='ee_delta'"):
        compat.check_env(env)
    with pytest.raises(ValueError, match="action_space='ee_delta'"):
        compat.FlatObservation(env)
    with pytest.raises(ValueError, match="Brax's PPO/SAC"):
        jax.eval_shape(env.step, jax.eval_shape(env.reset, jax.random.PRNGKey(0)), jnp.zeros(env.action_size))
