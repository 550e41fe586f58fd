"""RL baselines on the real desk scene: learning on a small budget, resume, checkpoint refusal.

MJX programs are expensive to compile on CPU, so the module compiles two: one recorded rollout
whose policy switches (by a parameter) between the scripted expert, the DQN and the uniform
random policy — it records the demonstrations and evaluates both — and the trainer's online
chunk. Everything else is small MLP programs.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxbench.learn import loop
from mjxbench.learn import state as ckpt
from mjxbench.agents import dqn, hrl, mlp_bc
from mjxbench.learn.demos import DemoSteps, demo_steps
from mjxbench.demos.collect import ee_delta_labels
from mjxbench.demos.dataset import Episode
from mjxbench.demos.expert import make_expert
from mjxbench.envs import controllers as ctl
from mjxbench.envs import make
from mjxbench.eval.evaluator import make_rollout, rollout_keys
from mjxbench.policies import Policy

STEPS = 70  # the joint_delta expert has the panel lifted by ~45 steps
N_DEMOS, N_EVAL = 8, 8
CONFIG = dqn.DQNConfig(alphas=(1.0,), offline_updates=600, steps_per_chunk=100, num_envs=2, batch_size=64, buffer_size=256,
                       eps_decay=10)
ONLINE = dataclasses.replace(CONFIG, steps_per_chunk=2, online_iterations=4)


def switch_policy(expert: Policy, agent: Policy) -> Policy:
    """params = (use_agent, agent params): one compiled rollout serves demonstrations and evaluation."""

    def init(params, obs, key):
        return expert.init(None, obs, key), agent.init(params[1], obs, key)

    def apply(params, obs, carry, key):
        a_expert, c_expert = expert.apply(None, obs, carry[0], key)
        a_agent, c_agent = agent.apply(params[1], obs, carry[1], key)
        return jnp.where(params[0], a_agent, a_expert), (c_expert, c_agent)

    return Policy(init, apply)


def to_episodes(env, outcome, traj, seeds):
    """Recorded expert rollouts as dataset Episodes, plus the env's distance after each step."""
    episodes, distances = [], []
    for b, seed in enumerate(seeds):
        t = int(outcome["episode_length"][b])
        obs = {k: np.asarray(v[b]) for k, v in traj["obs"].items()}

        def nxt(x, t=t):  # observations 0..t: before each step and after the last (as the collector does)
            return np.concatenate([x[:t], x[min(t, STEPS - 1)][None]])

        arrays = {
            "obs/force": obs["force"][:t], "obs/joints": obs["joints"][:t], "obs/object": obs["object"][:t],
            "obs/ee": obs["ee"][:t], "obs/suction": obs["suction"][:t], "obs/target": obs["target"][:t],
            "action/joint_delta": np.asarray(traj["action"][b][:t]),
            "action/ee_delta": ee_delta_labels(env, nxt(obs["ee"]), nxt(obs["suction"][:, 0])),
            **{f"stage/{s}": np.asarray(traj["metrics"][s][b][:t]) > 0 for s in ("pickup", "place", "align")},
        }
        episodes.append(Episode(arrays=arrays, instruction=env.task.instruction, scene="desk", seed=int(seed),
                                success={s: bool(outcome[s][b]) for s in ("pickup", "place", "align")}, n_joints=env.n_joints))
        distances.append(np.asarray(traj["metrics"]["distance"][b][: t - 1]))
    return episodes, np.concatenate(distances)


@pytest.fixture(scope="module")
def desk():
    env = make("desk", action_space="joint_delta", perturbation="paper", episode_steps=STEPS)
    # The Q-network's input normaliser is a placeholder until demonstrations exist; the rollout
    # program only needs its shapes, and every later call passes the trained params.
    fake = DemoSteps.synthetic(env.n_joints, rows=8)
    placeholder = dqn.make_trainer(env, CONFIG, fake.select(fake.episode == 0), fake.select(fake.episode == 1))
    policy = switch_policy(make_expert(env), dqn.q_policy(env, placeholder.net, placeholder.encoder))
    run = jax.jit(make_rollout(env, policy, STEPS, record=True))
    seeds = np.arange(N_DEMOS)
    blank = placeholder.params(jax.tree_util.tree_map(lambda a: a[0], jax.vmap(placeholder.init)(*dqn.run_keys(CONFIG, [0]))))
    outcome, traj = jax.device_get(run((False, blank), rollout_keys(0, seeds, "demonstration")))
    episodes, distance = to_episodes(env, outcome, traj, seeds)
    steps = demo_steps(episodes)
    train, val = steps.split(0.34, 0)
    return {"env": env, "run": run, "episodes": episodes, "distance": distance, "steps": steps, "train": train, "val": val,
            "outcome": outcome}


@pytest.fixture(scope="module")
def trained(desk):
    """A tiny DQN: offline on the demonstrations, then a few online iterations in 2 envs."""
    trainer = dqn.make_trainer(desk["env"], CONFIG, desk["train"], desk["val"])
    online_trainer = dqn.make_trainer(desk["env"], ONLINE, desk["train"], desk["val"])
    init = jax.jit(jax.vmap(online_trainer.init))
    state = init(*dqn.run_keys(CONFIG, [0]))
    offline = jax.jit(jax.vmap(trainer.offline, in_axes=(0, None, None)))
    history = []
    for _ in range(trainer.offline_chunks):
        state, metrics = offline(state, trainer.demo, trainer.val)
        history.append(jax.device_get(metrics))
    online = jax.jit(jax.vmap(online_trainer.online, in_axes=(0, None, None)))
    return {"trainer": online_trainer, "state": state, "history": history,
            "online": lambda s: online(s, online_trainer.demo, online_trainer.val)}


def test_recomputed_demo_reward_matches_env(desk):
    np.testing.assert_allclose(dqn.demo_distance(desk["env"], desk["steps"]), desk["distance"], atol=1e-5)


def test_expert_demos_pick_up(desk):
    assert desk["outcome"]["pickup"].all(), desk["outcome"]["pickup"]
    assert (desk["steps"].phase == 1).any() and (desk["steps"].phase == 0).any()


def test_q_values_move_toward_td_target(desk):
    trainer = dqn.make_trainer(desk["env"], dataclasses.replace(CONFIG, offline_updates=100), desk["train"], desk["val"])
    state = jax.vmap(trainer.init)(*dqn.run_keys(CONFIG, [0]))
    batch = {k: v for k, v in trainer.demo.items() if k != "dq"}

    def td_error(s):
        s0 = jax.tree_util.tree_map(lambda a: a[0], s)
        q = jax.vmap(lambda x, h, a: dqn.q_values(trainer.net, s0.params, x)[h][a])(batch["inputs"], batch["head"], batch["action"])
        nxt = jax.vmap(lambda x, h: dqn.q_values(trainer.net, s0.target_params, x)[h].max())(batch["next_inputs"], batch["next_head"])
        return np.abs(np.asarray(-s0.alpha * batch["distance"] + CONFIG.gamma * nxt - q)).mean()

    before = td_error(state)
    # With no target update (period > updates) and no double-Q the TD target is a fixed
    # regression target, so the error against it must fall.
    frozen = dataclasses.replace(CONFIG, steps_per_chunk=300, offline_updates=300, target_period=1000, margin_weight=0.0,
                                 double_q=False)
    trainer = dqn.make_trainer(desk["env"], frozen, desk["train"], desk["val"])
    state, _ = jax.jit(jax.vmap(trainer.offline, in_axes=(0, None, None)))(state, trainer.demo, trainer.val)
    assert td_error(state) < 0.5 * before


def test_bc_loss_falls_and_overfits(desk):
    problem = mlp_bc.make_bc(desk["train"], desk["val"], mlp_bc.BCConfig(fit=mlp_bc.FitConfig(steps=1500, steps_per_chunk=100)))
    _, curves = mlp_bc.fit_seeds(problem.fitter, problem.train, problem.val, [0, 1])
    train_loss = np.asarray(curves["train_loss"])
    assert np.all(train_loss[-1] < 0.3 * train_loss[0])
    signal = mlp_bc.overfit_signal(train_loss.mean(1), np.asarray(curves["val_loss"]).mean(1))
    assert signal["val_above_train"]  # 4 demonstrations: the MLP fits them far better than held-out ones


def test_tiny_dqn_beats_random(desk, trained):
    trainer, state = trained["trainer"], trained["state"]
    assert trained["history"][-1]["val_accuracy"][0] > trained["history"][0]["val_accuracy"][0] - 1e-6
    first = jax.tree_util.tree_map(lambda a: a[0], state)
    keys = rollout_keys(0, np.arange(N_EVAL))  # test placements: none of the demonstrations had them
    greedy = jax.device_get(desk["run"]((True, trainer.params(first, 0.0)), keys))[0]
    random = jax.device_get(desk["run"]((True, trainer.params(first, 1.0)), keys))[0]
    assert greedy["pickup"].mean() > random["pickup"].mean(), (greedy["pickup"], random["pickup"])
    assert greedy["pickup"].mean() >= 0.5


def test_online_phase_and_resume_equivalence(desk, trained, tmp_path):
    online = trained["online"]
    stages = [("online", online, 2)]
    meta = {"scene": "desk", "config": dataclasses.asdict(ONLINE)}
    straight, history = loop.run_resumable(stages, trained["state"], directory=tmp_path / "a", meta=meta, every=1)
    assert int(straight.iterations[0]) == trained["state"].iterations[0] + 4
    assert int(straight.buffer.current_index[0]) == 4 * ONLINE.num_envs  # every env step stored

    # An interrupted run: one chunk, then a fresh process restores and finishes.
    loop.run_resumable([("online", online, 1)], trained["state"], directory=tmp_path / "b", meta=meta, every=1)
    resumed, resumed_history = loop.run_resumable(stages, trained["state"], directory=tmp_path / "b", meta=meta,
                                                  every=1, resume=True)
    same = jax.tree_util.tree_map(lambda a, b: bool(np.array_equal(np.asarray(a), np.asarray(b))), straight, resumed)
    assert all(jax.tree_util.tree_leaves(same)), "resumed run diverged from the uninterrupted one"
    assert resumed_history == history


def test_checkpoint_refuses_other_scene_and_shape(desk, trained, tmp_path):
    state = jax.tree_util.tree_map(lambda a: a[0], trained["state"].params)
    ckpt.save(tmp_path, 3, state, {"scene": "desk", "network": {"hidden": [256, 256]}})
    with pytest.raises(ckpt.CheckpointError, match="scene: checkpoint has 'desk', this run has 'ground'"):
        ckpt.restore(tmp_path, like=state, expect_meta={"scene": "ground"})
    smaller = dqn.make_trainer(desk["env"], dataclasses.replace(CONFIG, hidden=(64, 64)), desk["train"], desk["val"])
    like = jax.vmap(smaller.net.init)(jax.random.split(jax.random.PRNGKey(0), 1), jnp.zeros((1, 1, smaller.encoder.size)))
    with pytest.raises(ckpt.CheckpointError, match=r"Dense_0'\]\['kernel'\]: checkpoint float32\(1, \d+, 256\), expected float32\(1, \d+, 64\)"):
        ckpt.restore(tmp_path, like=like)
    restored, meta, step = ckpt.restore(tmp_path, like=state, expect_meta={"scene": "desk"})
    assert step == 3 and meta["network"] == {"hidden": [256, 256]}
    with pytest.raises(ckpt.CheckpointError, match="no checkpoint found"):
        ckpt.restore(tmp_path / "empty", like=state)
    for f in (tmp_path / "3" / "state").rglob("*"):  # damage every array file
        if f.is_file() and "ocdbt.process" in str(f) and f.parent.name == "d":
            f.write_bytes(b"garbage")
    with pytest.raises(ckpt.CheckpointError, match="corrupt"):
        ckpt.restore(tmp_path, like=state)


def test_run_resumable_refuses_to_overwrite(tmp_path):
    state = {"x": jnp.zeros(2)}
    step = lambda s: ({"x": s["x"] + 1}, {"v": s["x"].sum()})  # noqa: E731
    loop.run_resumable([("s", step, 2)], state, directory=tmp_path, meta={"scene": "desk"}, every=1)
    with pytest.raises(ckpt.CheckpointError, match="--resume"):
        loop.run_resumable([("s", step, 2)], state, directory=tmp_path, meta={"scene": "desk"})
    with pytest.raises(ckpt.CheckpointError, match="different run"):
        loop.run_resumable([("s", step, 2)], state, directory=tmp_path, meta={"scene": "ground"}, resume=True)


def test_hrl_heads_train_separately_and_high_level_learns_phase(desk):
    agent = hrl.make_hrl(desk["env"], hrl.HRLConfig(subgoal_fit=mlp_bc.FitConfig(steps=600, steps_per_chunk=100)),
                         dataclasses.replace(CONFIG, offline_updates=100), desk["train"], desk["val"])
    assert agent.subgoal_history["val_phase_accuracy"][-1] > 0.9
    trainer = agent.trainer
    assert trainer.encoder.heads == 2 and set(np.unique(np.asarray(trainer.demo["head"]))) == {0, 1}
    pickup_only = {k: v[np.asarray(trainer.demo["head"]) == hrl.PICKUP] for k, v in trainer.demo.items()}
    state = jax.vmap(trainer.init)(*dqn.run_keys(CONFIG, [0]))
    after, _ = jax.jit(jax.vmap(trainer.offline, in_axes=(0, None, None)))(state, pickup_only, trainer.val)
    moved = jax.tree_util.tree_map(lambda a, b: np.abs(np.asarray(a) - np.asarray(b)).reshape(2, -1).max(1),
                                   state.params, after.params)
    moved = np.max(np.stack(jax.tree_util.tree_leaves(moved)), axis=0)
    assert moved[hrl.PICKUP] > 0 and moved[hrl.INSTALL] == 0, moved


def test_config_errors_name_the_value():
    with pytest.raises(ValueError, match="alphas"):
        dqn.DQNConfig(alphas=(0.0,))
    with pytest.raises(ValueError, match="offline_updates=150 must be >= 0 and a multiple of steps_per_chunk=100"):
        dqn.DQNConfig(offline_updates=150)
    with pytest.raises(ValueError, match="steps=150 must be a multiple of steps_per_chunk=100"):
        mlp_bc.FitConfig(steps=150)


def test_single_program_training_matches_chunks(desk):
    """make_train (init + every chunk in one jitted scan, seeds vmapped) == the CLI's chunk loop."""
    config = dataclasses.replace(CONFIG, offline_updates=200)
    trainer = dqn.make_trainer(desk["env"], config, desk["train"], desk["val"])
    keys, alphas = dqn.run_keys(config, [0, 1])
    whole, (offline_curves, online_curves) = jax.jit(dqn.make_train(trainer))(keys, alphas)
    assert online_curves is None and np.asarray(offline_curves["td"]).shape == (2, 2)  # (chunks, runs)
    state = jax.vmap(trainer.init)(keys, alphas)
    chunk = jax.jit(jax.vmap(trainer.offline, in_axes=(0, None, None)))
    for _ in range(trainer.offline_chunks):
        state, _ = chunk(state, trainer.demo, trainer.val)
    for a, b in zip(jax.tree_util.tree_leaves(whole.params), jax.tree_util.tree_leaves(state.params), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    assert not np.allclose(np.asarray(whole.params["params"]["MLP_0"]["Dense_2"]["kernel"][0]),
                           np.asarray(whole.params["params"]["MLP_0"]["Dense_2"]["kernel"][1]))  # seeds differ


def test_lattice_action_pays_accumulated_motion_out_in_steps_and_switches_suction_first():
    step, band, n = 0.1, 0.5, 3

    def run(dqs, on=False, cmd=False):
        r, actions = jnp.zeros(n), []
        for dq in dqs:
            a, r = mlp_bc.lattice_action(r, jnp.asarray(dq), jnp.asarray(on), jnp.asarray(cmd), step, band)
            actions.append(int(a))
        return actions, np.asarray(r)

    # 0.03 rad/step on joint 1 and -0.02 on joint 2: over 10 steps three +steps and two -steps.
    actions, r = run([[0.0, 0.03, -0.02]] * 10)
    assert actions.count(ctl.joint_action_index(1, +1)) == 3 and actions.count(ctl.joint_action_index(2, -1)) == 2
    assert actions.count(0) == 5 and np.all(np.abs(r) < band * step)
    assert run([[0.01, 0.0, 0.0]] * 4)[0] == [0, 0, 0, 0]  # below half a step so far: no-op
    assert run([[0.0, 0.09, 0.0]], on=True)[0] == [ctl.suction_on_action(n)]  # suction change before motion
    assert run([[0.0, 0.09, 0.0]], on=True, cmd=True)[0] == [ctl.joint_action_index(1, +1)]
    assert run([[0.0, 0.0, 0.0]], on=False, cmd=True)[0] == [ctl.suction_off_action(n)]
