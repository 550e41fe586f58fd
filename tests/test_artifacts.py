"""Policy artifacts (save / load / export, refusals), placement streams, interrupt-safe training.

Networks are trained for a few updates on synthetic demonstration rows of the real desk scene's
shapes: what is tested here is that what a trainer writes is what a loader rebuilds, not
learning (tests/test_agents.py and tests/test_cli_smoke.py cover that).
"""

import json
import os
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxbench.learn import loop
from mjxbench.learn import state as ckpt
from mjxbench.agents import dqn, hrl, mlp_bc
from mjxbench.learn.demos import DemoSteps
from mjxbench.envs import make
from mjxbench.envs.placements import MAX_SEED, PURPOSES, placement_keys, training_keys
from mjxbench.eval.evaluator import EvalConfig
from mjxbench.policies import ArtifactError, artifact, load, read_spec, save
from mjxbench.policies.export import export_run, recipe

CONFIG = dqn.DQNConfig(alphas=(1.0, 10.0), offline_updates=20, steps_per_chunk=10, batch_size=32, hidden=(32, 32))


@pytest.fixture(scope="module")
def joint_env():
    return make("desk", action_space="joint_delta")


@pytest.fixture(scope="module")
def steps(joint_env):
    rows = DemoSteps.synthetic(joint_env.n_joints, rows=64, episodes=4)
    return rows.split(0.25, 0)


def _obs(env, seed=0):
    """A concrete observation of the env's spec with random contents (the policies only read it)."""
    rng = np.random.default_rng(seed)
    spec = artifact.observation_spec(env)
    return {k: jnp.asarray(rng.normal(size=v["shape"]).astype(v["dtype"])) for k, v in spec.items()}


def _same_leaves(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _trained_dqn(env, train, val, tmp_path, seeds=(0,)):
    """A DQN trained through run_resumable as train_dqn.py does: (trainer, final state, checkpoint dir)."""
    trainer = dqn.make_trainer(env, CONFIG, train, val)
    keys, alphas = dqn.run_keys(CONFIG, list(seeds))
    state = jax.vmap(trainer.init)(keys, alphas)
    offline = jax.jit(jax.vmap(trainer.offline, in_axes=(0, None, None)))
    cfg = dqn.artifact_config(trainer, CONFIG)
    meta = {"scene": "desk", "artifact": recipe("dqn", cfg, "desk", {"metric": "val_accuracy", "groups": len(CONFIG.alphas)})}
    constants = {"consts": trainer.consts, "epsilon": jnp.zeros((), jnp.float32)}
    state, history = loop.run_resumable([("offline", lambda s: offline(s, trainer.demo, trainer.val), trainer.offline_chunks)],
                                        state, directory=tmp_path / "checkpoints", meta=meta, constants=constants)
    return trainer, state, history, cfg


def test_dqn_artifact_round_trip_and_export(joint_env, steps, tmp_path):
    train, val = steps
    trainer, state, history, cfg = _trained_dqn(joint_env, train, val, tmp_path, seeds=(0, 1))
    run = dqn.select_alpha(CONFIG, history[-1]["val_accuracy"], 2)["runs"][0]
    params = trainer.params(jax.tree_util.tree_map(lambda a: a[run], state))
    path = save(tmp_path / "artifact", family="dqn", params=params, config=cfg, env=joint_env, seed=0, command="python x")
    spec = read_spec(tmp_path)  # a run directory means its artifact/
    assert spec.path == path and spec.family == "dqn" and spec.scene == "desk" and spec.action_space == "joint_delta"
    assert spec.obs_spec["force"] == {"shape": [6], "dtype": "float32"} and spec.command == "python x"
    assert spec.provenance["seed"] == 0 and spec.provenance["git_rev"] and "jax" in spec.provenance["versions"]
    norm = spec.normalizers[".consts"]
    np.testing.assert_allclose(norm["center"], np.asarray(trainer.consts.center), atol=1e-6)
    # Inference parameters only: no optimizer state, target network or replay buffer.
    assert {leaf[0].split("[")[0].split(".")[1] for leaf in spec.params["leaves"]} == {"net", "consts", "epsilon"}

    policy, loaded = load(path, joint_env)
    _same_leaves(loaded, params)
    obs, key = _obs(joint_env), jax.random.PRNGKey(3)
    original = dqn.q_policy(joint_env, trainer.net, trainer.encoder)
    act = jax.jit(lambda p, o: policy.apply(p, o, policy.init(p, o, key), key)[0])
    act_original = jax.jit(lambda p, o: original.apply(p, o, original.init(p, o, key), key)[0])
    assert int(act(loaded, obs)) == int(act_original(params, obs))

    # A training checkpoint exports to the same artifact (the same run picked, the same arrays).
    exported = export_run(tmp_path, tmp_path / "exported")
    assert read_spec(exported).extra["run"] == run
    _same_leaves(load(exported, joint_env)[1], params)


def test_load_refuses_other_scene_space_observations_and_damage(joint_env, steps, tmp_path):
    train, val = steps
    trainer = dqn.make_trainer(joint_env, CONFIG, train, val)
    state = trainer.init(jax.random.PRNGKey(0), 1.0)
    path = save(tmp_path / "a", family="dqn", params=trainer.params(state), config=dqn.artifact_config(trainer, CONFIG),
                env=joint_env)
    with pytest.raises(ArtifactError, match=r"(?s)for scene 'desk' acting in 'joint_delta'; the env is scene 'ground'.*--scene desk"):
        load(path, make("ground", action_space="joint_delta"))
    with pytest.raises(ArtifactError, match=r"acting in 'joint_delta'; the env is scene 'desk' acting in 'ee_delta'"):
        load(path, make("desk", action_space="ee_delta"))
    with pytest.raises(ArtifactError, match="acts in 'joint_delta', but the env given to save"):
        save(tmp_path / "b", family="dqn", params=trainer.params(state), config={}, env=make("desk"))
    with pytest.raises(ArtifactError, match="no policy artifact at .*does not exist.*mjxbench.policies.export"):
        load(tmp_path / "missing", joint_env)

    meta = json.loads((path / "artifact.json").read_text())
    meta["obs_spec"]["force"]["shape"] = [7]
    (path / "artifact.json").write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match=r"obs\['force'\]: artifact float32\(7,\), env float32\(6,\)"):
        load(path, joint_env)
    meta["obs_spec"]["force"]["shape"] = [6]
    meta["config"]["hidden"] = [64, 64]  # a config that builds another network than the stored arrays
    (path / "artifact.json").write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match=r"(?s)do not fit the network.*Dense_0'\]\['kernel'\]: stored float32\(1, 28, 32\), network needs"):
        load(path, joint_env)
    meta["config"]["hidden"] = [32, 32]
    (path / "artifact.json").write_text(json.dumps(meta))
    load(path, joint_env)  # restored: loads again
    blob = bytearray((path / "params.npz").read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    (path / "params.npz").write_bytes(bytes(blob))
    with pytest.raises(ArtifactError, match="params.npz is corrupt: its sha256"):
        load(path, joint_env)
    (path / "artifact.json").write_text("{not json")
    with pytest.raises(ArtifactError, match="unreadable or corrupt"):
        read_spec(path)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(ArtifactError, match="is not a policy artifact"):
        save(tmp_path / "other", family="dqn", params=trainer.params(state), config={}, env=joint_env)


def test_mlp_and_hrl_artifacts_round_trip(joint_env, steps, tmp_path):
    train, val = steps
    bc = mlp_bc.BCConfig(hidden=(16, 16), fit=mlp_bc.FitConfig(steps=10, steps_per_chunk=10))
    problem = mlp_bc.make_bc(train, val, bc)
    fit_state = jax.tree_util.tree_map(lambda a: a[0], mlp_bc.fit_seeds(problem.fitter, problem.train, problem.val, [0])[0])
    ee_env = make("desk", action_space="ee_delta")
    params = problem.params(fit_state)
    path = save(tmp_path / "mlp", family="mlp", params=params, config=mlp_bc.artifact_config(problem, bc.hidden), env=ee_env)
    policy, loaded = load(path, ee_env)
    _same_leaves(loaded, params)
    assert set(read_spec(path).normalizers) == {".obs_norm", ".dq_norm"}
    # The same network acting on the joint lattice (Table 1's setting): one artifact per action space.
    joint_cfg = mlp_bc.artifact_config(problem, bc.hidden, "joint_delta", deadband=0.6)
    path = save(tmp_path / "mlp_joint", family="mlp", params=params, config=joint_cfg, env=joint_env)
    assert read_spec(path).action_space == "joint_delta"
    policy, loaded = load(path, joint_env)
    obs, key = _obs(joint_env, 1), jax.random.PRNGKey(0)
    action, _ = jax.jit(lambda p, o: policy.apply(p, o, policy.init(p, o, key), key))(loaded, obs)
    assert action.dtype == jnp.int32 and 0 <= int(action) < joint_env.num_actions
    with pytest.raises(ArtifactError, match="acting in 'joint_delta'"):
        load(path, ee_env)

    config = hrl.HRLConfig(subgoal_hidden=(16, 16), subgoal_fit=mlp_bc.FitConfig(steps=10, steps_per_chunk=10))
    agent = hrl.make_hrl(joint_env, config, CONFIG, train, val)
    q = agent.trainer.params(agent.trainer.init(jax.random.PRNGKey(0), 1.0))
    path = save(tmp_path / "hrl", family="hrl", params=q, config=hrl.artifact_config(agent, CONFIG, config), env=joint_env)
    policy, loaded = load(path, joint_env)
    _same_leaves(loaded, q)
    original = dqn.q_policy(joint_env, agent.trainer.net, agent.trainer.encoder)
    obs, key = _obs(joint_env, 1), jax.random.PRNGKey(0)
    act = lambda pol, p: int(jax.jit(lambda p, o: pol.apply(p, o, pol.init(p, o, key), key)[0])(p, obs))  # noqa: E731
    assert act(policy, loaded) == act(original, q)


def test_placement_streams_are_disjoint():
    seeds, indices = (0, 1, 7, MAX_SEED), np.arange(64)
    keys = {p: np.concatenate([np.asarray(placement_keys(p, s, indices)) for s in seeds]) for p in PURPOSES}
    every = np.concatenate(list(keys.values()))
    assert len({tuple(k) for k in every}) == len(every)  # no two (purpose, seed, index) share a key
    # ... and none equals a plain PRNGKey(seed) fold, which training RNG uses
    plain = {tuple(np.asarray(jax.random.fold_in(jax.random.PRNGKey(s), i))) for s in seeds for i in range(64)}
    assert not plain & {tuple(k) for k in every}
    np.testing.assert_array_equal(placement_keys("test", 3, [5, 6]), placement_keys("test", 3, [5, 6]))
    # Random training placements (DQN's online episodes) live in purpose 0, outside every stream.
    random = np.asarray(training_keys(jax.random.split(jax.random.PRNGKey(0), 4096)))
    assert np.all(random[:, 0] >> 30 == 0) and np.all(every[:, 0] >> 30 >= 1)
    with pytest.raises(ValueError, match="unknown placement purpose 'train'"):
        placement_keys("train", 0, [0])
    with pytest.raises(ValueError, match=r"seed -1 must be an int in \[0, 1073741823\]"):
        placement_keys("test", -1, [0])
    with pytest.raises(ValueError, match="unknown placement purpose"):
        EvalConfig(purpose="demo")


def test_placements_of_purposes_differ(joint_env):
    """The initial panel placements themselves differ between purposes for the same seed and indices."""
    reset = jax.jit(jax.vmap(joint_env.reset))
    panels = {p: np.asarray(reset(placement_keys(p, 0, np.arange(4))).obs["object"][:, :3]) for p in PURPOSES}
    for a in PURPOSES:
        for b in PURPOSES:
            if a < b:
                gaps = np.linalg.norm(panels[a][:, None] - panels[b][None], axis=-1)
                assert gaps.min() > 1e-6, (a, b, gaps)


# -- interrupts -------------------------------------------------------------------------------------
def _counter(interrupt_at=None, how=None):
    """A chunk fn adding 1; at chunk `interrupt_at` it is interrupted by `how` (a callable)."""
    calls = {"n": 0}

    def chunk(state):
        calls["n"] += 1
        if calls["n"] == interrupt_at:
            how()
        return {"x": state["x"] + 1}, {"x": state["x"].sum()}

    return chunk


@pytest.mark.parametrize("how", ["raise", "sigint", "sigterm"])
def test_interrupt_right_after_a_periodic_checkpoint_resumes(tmp_path, capsys, how):
    """Ctrl-C / SIGTERM in the chunk after a periodic save: no second save of that step, one line."""
    interrupt = {"raise": lambda: (_ for _ in ()).throw(KeyboardInterrupt()),
                 "sigint": lambda: os.kill(os.getpid(), signal.SIGINT),
                 "sigterm": lambda: os.kill(os.getpid(), signal.SIGTERM)}[how]
    state, meta = {"x": jnp.zeros(2)}, {"scene": "desk"}
    previous = signal.getsignal(signal.SIGTERM)
    with pytest.raises(loop.Interrupted):
        loop.run_resumable([("s", _counter(3, interrupt), 6)], state, directory=tmp_path, meta=meta, every=2)
    assert signal.getsignal(signal.SIGTERM) is previous  # handlers restored
    err = capsys.readouterr().err
    assert "stopped after" in err and "checkpoint saved" in err and "--resume" in err
    # The signal lands between chunks 2 and 3 (raise: inside chunk 3): step 2 is the latest either way.
    assert ckpt.latest_step(tmp_path) == 2
    final, history = loop.run_resumable([("s", _counter(), 6)], state, directory=tmp_path, meta=meta, every=2, resume=True)
    np.testing.assert_array_equal(final["x"], [6, 6])
    assert [row["x"] for row in history] == [0, 2, 4, 6, 8, 10]


def test_signal_during_a_save_waits_for_it(tmp_path, monkeypatch):
    state, meta, real_save = {"x": jnp.zeros(2)}, {"scene": "desk"}, ckpt.save

    def save_then_signal(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)  # arrives mid-save: held until the save is complete
        return real_save(*args, **kwargs)

    monkeypatch.setattr(loop, "save", save_then_signal)  # the save run_resumable calls
    with pytest.raises(loop.Interrupted, match="SIGTERM"):
        loop.run_resumable([("s", _counter(), 6)], state, directory=tmp_path, meta=meta, every=2)
    assert ckpt.latest_step(tmp_path) == 2
    restored, _, _ = ckpt.restore(tmp_path, like=state)
    np.testing.assert_array_equal(restored["x"], [2, 2])
