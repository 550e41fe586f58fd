"""The evaluator on policies whose answer is known, and its seeding / chunking / sharding contract."""

import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxbench import programs
from mjxbench.demos.expert import make_expert
from mjxbench.envs import make
from mjxbench.eval.evaluator import EvalConfig, Evaluator, rollout_keys
from mjxbench.policies import Policy, noop_policy, random_policy, switch_policy

N, STEPS = 8, 100
EXPERT, NOOP, RANDOM, EXPERT_IF_RIGHT = range(4)


@pytest.fixture(scope="module")
def env():
    return make("desk", perturbation="paper")


def four_behaviours(env):
    """One compiled program for four behaviours: params picks expert, noop, random, or the expert
    only in rollouts whose panel starts right of nominal (a known subset of the seeds)."""
    expert, noop, rand = make_expert(env), noop_policy(env), random_policy(env)
    x0 = float(env._piece_start[0][0])

    def init(params, obs, key):
        return {"expert": expert.init(None, obs, key), "right": obs["object"][0] > x0}

    def apply(params, obs, carry, key):
        a_exp, c_exp = expert.apply(None, obs, carry["expert"], key)
        a_noop, _ = noop.apply(None, obs, None, key)
        a_rand, _ = rand.apply(None, obs, None, key)
        conditional = jnp.where(carry["right"], a_exp, a_noop)
        action = jnp.stack([a_exp, a_noop, a_rand, conditional])[params]
        return action, {**carry, "expert": c_exp}

    # This file's source in the identity: editing the policy here never reuses a stale program.
    return Policy(init, apply, programs.fingerprint("four_behaviours", env.identity, pathlib.Path(__file__).read_text()))


@pytest.fixture(scope="module")
def evaluator(env):
    # check_every=30 does not divide STEPS: the padded last chunk is exercised too.
    return Evaluator(env, four_behaviours(env), EvalConfig(n_rollouts=N, seed=0, max_steps=STEPS, check_every=30))


def test_expert_succeeds_and_baselines_do_not(evaluator):
    expert = evaluator.evaluate(jnp.int32(EXPERT))
    assert expert["place"]["rate"] >= 0.85 and expert["align"]["rate"] >= 0.85
    assert expert["episode_length"] < STEPS
    for mode in (NOOP, RANDOM):
        r = evaluator.evaluate(jnp.int32(mode))
        assert r["place"]["rate"] == 0.0 and r["align"]["rate"] == 0.0
        assert r["place"]["ci"][0] == 0.0 and 0.0 < r["place"]["ci"][1] < 0.5


def test_params_committed_to_one_device_evaluate_alike(evaluator):
    # Params restored from a checkpoint arrive committed to a single device.
    assert jax.local_device_count() >= 2
    committed = jax.device_put(jnp.int32(EXPERT), jax.local_devices()[-1])
    np.testing.assert_array_equal(evaluator.evaluate(committed)["per_rollout"]["place"],
                                  evaluator.evaluate(jnp.int32(EXPERT))["per_rollout"]["place"])


def test_known_subset_gives_its_rate(env, evaluator):
    keys = rollout_keys(0, np.arange(N))
    # The evaluator's own key split: reset uses the first of three.
    starts = jax.jit(jax.vmap(lambda k: env.reset(jax.random.split(k, 3)[0]).obs["object"][0]))(keys)
    right = np.asarray(starts) > float(env._piece_start[0][0])
    assert 0 < right.sum() < N
    r = evaluator.evaluate(jnp.int32(EXPERT_IF_RIGHT))
    np.testing.assert_array_equal(r["per_rollout"]["place"], right & np.asarray(
        evaluator.evaluate(jnp.int32(EXPERT))["per_rollout"]["place"]))
    assert r["place"]["rate"] == pytest.approx(np.mean(r["per_rollout"]["place"]))


def test_same_seed_same_json_and_seeds_differ(env, evaluator):
    a = json.dumps(evaluator.evaluate(jnp.int32(RANDOM)), sort_keys=True)
    b = json.dumps(evaluator.evaluate(jnp.int32(RANDOM)), sort_keys=True)
    assert a == b
    keys = np.asarray(rollout_keys(0, np.arange(N)))
    assert len({tuple(k) for k in keys}) == N


def test_chunks_match_unsplit(env, evaluator):
    # One device here, so the chunk is not padded to a multiple of the (forced) two.
    chunked = Evaluator(env, evaluator.policy, EvalConfig(n_rollouts=N, seed=0, max_steps=STEPS, chunk_size=3, devices=1))
    assert chunked.chunk == 3
    whole = evaluator.outcomes(jnp.int32(EXPERT))
    split = chunked.outcomes(jnp.int32(EXPERT))
    _assert_same_outcomes(whole, split)


def test_early_stop_matches_full_length(env, evaluator):
    """Stopping once every rollout has finished changes no outcome: the expert's rollouts end
    early, those of EXPERT_IF_RIGHT partly never (so the loop also runs to max_steps). The
    fixture's program goes through the stored (jax.export) path, this one through plain jit."""
    full = Evaluator(env, evaluator.policy._replace(identity=None),
                     EvalConfig(n_rollouts=N, seed=0, max_steps=STEPS, check_every=None))
    for mode in (EXPERT, EXPERT_IF_RIGHT):
        early = evaluator.outcomes(jnp.int32(mode))
        assert early["episode_length"].min() < STEPS
        _assert_same_outcomes(full.outcomes(jnp.int32(mode)), early, atol=0)
    if programs.store_dir() is not None:
        assert evaluator._run.last_source in ("exported", "stored")


def test_fixed_rollouts_run_in_the_same_program_as_the_unperturbed_env(env, evaluator):
    """Fixed-placement rollouts beside the perturbed ones (magnitude 0, passed as data) give what an
    evaluation of the unperturbed env gives, and leave the perturbed rollouts as they were."""
    cfg = dict(seed=0, max_steps=STEPS, check_every=30)
    both = Evaluator(env, evaluator.policy, EvalConfig(n_rollouts=N, fixed_rollouts=2, **cfg))
    fixed_env = make("desk", perturbation="none")
    alone = Evaluator(fixed_env, evaluator.policy, EvalConfig(n_rollouts=2, **cfg))
    r = both.evaluate(jnp.int32(EXPERT))
    as_arrays = lambda result: {k: np.asarray(v) for k, v in result["per_rollout"].items()}  # noqa: E731
    _assert_same_outcomes(evaluator.outcomes(jnp.int32(EXPERT)), as_arrays(r))
    _assert_same_outcomes(alone.outcomes(jnp.int32(EXPERT)), as_arrays(r["fixed"]))
    assert r["fixed"]["align"]["n"] == 2 and r["fixed"]["align"]["rate"] == 1.0
    assert r["fixed"]["perturbation"] == dataclasses.asdict(fixed_env.perturbation) != r["perturbation"]


def _assert_same_outcomes(a, b, atol=1e-2):
    """Stage outcomes and lengths exactly; floats closely (XLA may vectorise other batch sizes
    differently, so continuous values can differ in the last bits and drift over an episode)."""
    for k in a:
        if np.asarray(a[k]).dtype.kind in "bi":
            np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)
        else:
            np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[k]), rtol=1e-3, atol=atol, err_msg=k)


def test_two_host_devices_match_one(env):
    """Sharding the rollouts over 2 CPU devices (conftest forces them) gives the same per-rollout outcomes."""
    assert jax.local_device_count() == 2
    config = dict(n_rollouts=N, seed=0, max_steps=20)
    sharded = Evaluator(env, random_policy(env), EvalConfig(**config, devices=2))
    assert len(sharded.mesh.devices.flat) == 2
    single = Evaluator(env, random_policy(env), EvalConfig(**config, devices=1)).outcomes(None)
    _assert_same_outcomes(single, sharded.outcomes(None))


def test_switch_policy_acts_as_the_indexed_policy_and_keeps_the_others_carries(env):
    """quickstart.py evaluates expert, random and no-op through one program: the index is data."""
    policies = (make_expert(env), random_policy(env), noop_policy(env))
    policy = switch_policy(*policies)
    obs = jax.jit(env.reset)(jax.random.PRNGKey(0)).obs
    key = jax.random.PRNGKey(1)
    carry = policy.init((0, (None,) * 3), obs, key)
    act = jax.jit(lambda i, c: policy.apply((i, (None,) * 3), obs, c, key))
    for i, p in enumerate(policies):
        action, new = act(jnp.int32(i), carry)
        want, want_carry = p.apply(None, obs, carry[i], key)
        np.testing.assert_allclose(np.asarray(action), np.asarray(want), rtol=1e-6, atol=1e-6)
        for j, (before, after) in enumerate(zip(carry, new, strict=True)):
            expected = want_carry if j == i else before
            for a, b in zip(jax.tree_util.tree_leaves(after), jax.tree_util.tree_leaves(expected), strict=True):
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="at least one policy"):
        switch_policy()


def test_bad_config_is_named():
    with pytest.raises(ValueError, match="n_rollouts=0"):
        EvalConfig(n_rollouts=0)
    with pytest.raises(ValueError, match="chunk_size=0"):
        EvalConfig(chunk_size=0)
    with pytest.raises(ValueError, match="check_every=0"):
        EvalConfig(check_every=0)
