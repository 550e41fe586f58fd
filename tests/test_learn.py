"""mjxbench.learn: the one episode split and the one Normalizer the RL agents and the VLA heads share,
and format-1 RL artifacts (normalisers stored as .mean/.std) loading as the current format."""

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mjxbench.learn.demos import DemoSteps
from mjxbench.learn.normalize import Normalizer
from mjxbench.learn.splits import episode_split
from mjxbench.vla.data import Frames

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"


def _frames(lengths):
    n = sum(lengths)
    episode = np.repeat(np.arange(len(lengths)), lengths).astype(np.float32)
    col = lambda d: np.repeat(episode[:, None], d, 1)  # noqa: E731  (each row says its episode)
    return Frames(agent_image=col(4), wrist_image=col(4), instruction=col(2), state=col(10), action=col(7),
                  prev_action=col(7), phase=np.zeros(n, np.int32), lengths=tuple(lengths))


@pytest.mark.parametrize("n,fraction,seed", [(10, 0.2, 0), (10, 0.2, 3), (7, 0.1, 1), (3, 0.9, 2)])
def test_rl_and_vla_hold_out_the_same_episodes(n, fraction, seed):
    train_eps, val_eps = episode_split(n, fraction, seed)
    assert sorted([*train_eps, *val_eps]) == list(range(n))
    assert 1 <= len(val_eps) <= n - 1 and len(val_eps) == min(n - 1, max(1, round(fraction * n)))
    rl_train, rl_val = DemoSteps.synthetic(3, rows=5 * n, episodes=n).split(fraction, seed)
    assert set(rl_val.episode) == set(val_eps) and set(rl_train.episode) == set(train_eps)
    vla_train, vla_val = _frames([3 + i % 4 for i in range(n)]).split(fraction, seed)
    assert set(vla_val.action[:, 0].astype(int)) == set(val_eps)
    assert set(vla_train.action[:, 0].astype(int)) == set(train_eps)


def test_split_edges():
    assert [len(s) for s in episode_split(5, 0.0, 0)] == [5, 0]  # VLA: no validation asked
    assert [len(s) for s in episode_split(1, 0.5, 0)] == [1, 0]
    assert _frames([4]).split(0.5, 0)[1] is None
    with pytest.raises(ValueError, match="needs >= 2 demonstrations, got 1"):
        DemoSteps.synthetic(3, rows=4, episodes=1).split(0.5, 0)  # RL model selection needs held-out episodes
    with pytest.raises(ValueError, match=r"val_fraction=1.0 must be in \[0, 1\)"):
        episode_split(4, 1.0, 0)


def test_normalizer_floors_the_scale_of_both_statistics():
    x = np.random.default_rng(0).normal([1.0, -2.0, 0.0], [2.0, 0.5, 0.0], size=(1000, 3))
    for stat in ("mean_std", "quantile"):
        norm = Normalizer.fit(x, stat, min_scale=0.05)
        assert float(norm.scale[2]) == pytest.approx(0.05) and float(norm.scale[0]) > 1.0
        np.testing.assert_allclose(norm.unnormalize(norm.normalize(x)), x, atol=1e-4)
    m = Normalizer.fit(x)  # the RL agents' default: mean/std, floor 1e-3
    np.testing.assert_allclose(m.center, x.mean(0), atol=1e-5)
    np.testing.assert_allclose(m.scale, np.maximum(x.std(0), 1e-3), rtol=1e-6)
    with pytest.raises(ValueError, match="at least 2 samples"):
        Normalizer.fit(x[:1])
    with pytest.raises(ValueError, match="min_scale=0"):
        Normalizer.fit(x, min_scale=0)


_FORMAT_1_LEAVES = ((".center", ".mean"), (".scale", ".std"))  # format 2's leaf suffixes, format 1's


def _as_format_1(src: Path, dst: Path) -> Path:
    """A copy of the format-2 artifact `src` written as format 1 wrote it (the committed desk RL
    checkpoints until session 8): normaliser leaves and fields named .mean/.std. The arrays are
    stored by index, so params.npz and its sha256 are unchanged."""
    shutil.copytree(src, dst)
    meta = json.loads((dst / "artifact.json").read_text())
    assert meta["format"] == "mjxbench.policy/2"
    meta["format"] = "mjxbench.policy/1"
    for leaf in meta["params"]["leaves"]:
        for new, old in _FORMAT_1_LEAVES:
            if leaf[0].endswith(new):
                leaf[0] = leaf[0][: -len(new)] + old
    meta["normalizers"] = {head: {"mean": f["center"], "std": f["scale"]} for head, f in meta["normalizers"].items()}
    (dst / "artifact.json").write_text(json.dumps(meta))
    return dst


@pytest.mark.parametrize("name", ["desk_mlp", "desk_dqn", "desk_hrl"])
def test_format_1_artifact_loads_its_normalisers(name, tmp_path):
    from mjxbench.envs import make
    from mjxbench.policies import load, read_spec

    spec = read_spec(_as_format_1(CHECKPOINTS / name, tmp_path / name))
    assert spec.format == "mjxbench.policy/1"
    _, params = load(spec.path, make("desk", action_space=spec.action_space))
    stored = json.loads((spec.path / "artifact.json").read_text())["normalizers"]
    loaded = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        key = jax.tree_util.keystr(path)
        head, _, field = key.rpartition(".")
        if field in ("center", "scale"):
            loaded.setdefault(head, {})[field] = np.asarray(leaf)
    assert set(loaded) == set(stored)
    for head, fields in stored.items():
        np.testing.assert_allclose(loaded[head]["center"], fields["mean"], atol=1e-6)
        np.testing.assert_allclose(loaded[head]["scale"], fields["std"], atol=1e-6)


def test_vla_and_learn_do_not_import_the_rl_agents():
    root = Path(__file__).resolve().parents[1] / "mjxbench"
    offenders = [str(p.relative_to(root)) for sub in ("vla", "learn") for p in (root / sub).glob("*.py")
                 if "from mjxbench.agents" in p.read_text() or "import mjxbench.agents" in p.read_text()]
    assert not offenders, f"{offenders} import mjxbench.agents: move what they share into mjxbench.learn"


def _suction_episode(label_on, attached, seed, n_joints=7):
    """An Episode whose only content is its suction record: label (action/ee_delta's suction) on
    over `label_on` steps, panel attached at the observations in `attached`; the rest is motion
    noise so the regression has something to fit."""
    from mjxbench.demos.dataset import Episode

    t = 12
    rng = np.random.default_rng(seed)
    label = np.full(t, -1.0, np.float32)
    label[list(label_on)] = 1.0
    suction = np.zeros((t, 2), np.float32)
    suction[1:, 0] = label[:-1] > 0  # the command in force at t is the label of step t-1
    suction[list(attached), 1] = 1.0
    pose = np.tile(np.array([0, 0, 0, 1, 0, 0, 0], np.float32), (t, 1))
    arrays = {"obs/force": np.zeros((t, 6), np.float32), "obs/joints": rng.normal(size=(t, 2 * n_joints)).astype(np.float32),
              "obs/object": pose, "obs/ee": pose, "obs/suction": suction, "obs/target": pose,
              "action/joint_delta": np.zeros(t, np.int32),
              "action/ee_delta": np.concatenate([rng.normal(size=(t, 6)).astype(np.float32), label[:, None]], 1),
              **{f"stage/{s}": np.zeros(t, bool) for s in ("pickup", "place", "align")}}
    return Episode(arrays=arrays, instruction="install the panel", scene="ground", seed=seed,
                   success={"pickup": True, "place": False, "align": False}, n_joints=n_joints)


def test_release_weight_selects_the_release_rows_and_one_is_the_unweighted_loss():
    from mjxbench.agents import mlp_bc
    from mjxbench.learn.demos import demo_steps

    episodes = [
        _suction_episode(range(2, 8), range(4, 9), 0),  # attached at obs 4..8, released by step 8
        _suction_episode(range(1, 12), range(3, 12), 1),  # still holding at its end: no release
        _suction_episode([], [], 2),  # starts with the label off right after one that held: no release
        _suction_episode(range(0, 5), range(2, 7), 3),  # off from step 5, the panel comes away a step late
    ]
    steps = demo_steps(episodes)
    rows = np.flatnonzero(steps.release_frames())
    starts = np.r_[0, np.cumsum([ep.length for ep in episodes])[:-1]]
    assert rows.tolist() == [starts[0] + 8, starts[3] + 5, starts[3] + 6]
    assert steps.select(steps.episode != 1).release_frames().sum() == 3  # selecting rows keeps them

    steps = steps.transitions()  # the joint-motion regression's rows (no release is terminal here)
    rows = np.flatnonzero(steps.release_frames())
    problem = mlp_bc.make_bc(steps, steps, mlp_bc.BCConfig(hidden=(8,)))
    params = problem.fitter.init(jax.random.PRNGKey(0)).params
    loss = mlp_bc.bc_loss(problem.model, problem.n_joints, problem.dq_norm, 1.0)
    batch = problem.train
    out = problem.model.apply(params, batch["x"])
    n = problem.n_joints
    per_row = (np.mean(np.square(out[:, :n] - problem.dq_norm.normalize(batch["dq"])), 1)
               + np.asarray(optax.sigmoid_binary_cross_entropy(out[:, n], batch["suction"])))
    assert np.all(np.asarray(batch["weight"]) == 1.0)
    np.testing.assert_allclose(loss(params, batch)[0], per_row.mean(), rtol=1e-6)
    heavy = {**batch, "weight": jnp.asarray(mlp_bc.row_weights(steps, 30.0))}
    np.testing.assert_allclose(loss(params, heavy)[0], (per_row.sum() + 29 * per_row[rows].sum()) / len(per_row), rtol=1e-5)


def test_label_target_regresses_the_stored_label_motion_and_bad_targets_are_refused():
    from mjxbench.agents import mlp_bc
    from mjxbench.learn.demos import demo_steps

    episodes = [_suction_episode(range(2, 8), range(4, 9), 0), _suction_episode(range(1, 6), range(3, 7), 1)]
    steps = demo_steps(episodes)
    problem = mlp_bc.make_bc(steps, steps, mlp_bc.BCConfig(hidden=(8,), target="label"))
    labels = np.concatenate([ep["action/ee_delta"] for ep in episodes])  # every step's, the last ones too
    np.testing.assert_array_equal(problem.train["dq"], labels[:, :6])
    np.testing.assert_array_equal(problem.train["suction"], labels[:, 6] > 0)
    assert mlp_bc.artifact_config(problem, (8,))["target"] == "label"
    assert "target" not in mlp_bc.artifact_config(mlp_bc.make_bc(steps, steps, mlp_bc.BCConfig(hidden=(8,))), (8,))
    with pytest.raises(ValueError, match="target='joints' must be one of"):
        mlp_bc.BCConfig(target="joints")
    with pytest.raises(ValueError, match="release_weight=0"):
        mlp_bc.BCConfig(release_weight=0)


def test_a_release_on_the_last_recorded_step_reaches_the_label_learner():
    """The store has no observation after an episode's last step; that step stays a row (terminal),
    so a demonstration releasing on it still teaches the release to the label regression, while
    learners of transitions (joint motion, TD targets) never see its missing next state."""
    from mjxbench.agents import mlp_bc
    from mjxbench.learn.demos import demo_steps

    # Label on at steps 2..10, off at 11, the last; the panel attached at observations 4..11.
    last = _suction_episode(range(2, 11), range(4, 12), 0)
    other = _suction_episode(range(2, 8), range(4, 9), 1)  # releases at step 8, mid-episode
    steps = demo_steps([last, other])
    t = last.length
    assert len(steps.obs) == 2 * t and steps.terminal.tolist() == ([False] * (t - 1) + [True]) * 2
    assert np.flatnonzero(steps.release_frames()).tolist() == [t - 1, t + 8]
    feats = steps.obs[:t]
    np.testing.assert_array_equal(steps.next_obs[: t - 1], feats[1:])  # a transition's next row
    np.testing.assert_array_equal(steps.next_obs[t - 1], feats[-1])  # the terminal step repeats its own
    assert not steps.dq[t - 1].any() and steps.next_phase[t - 1] == steps.phase[t - 1]

    moves = steps.transitions()
    assert len(moves.obs) == 2 * (t - 1) and not moves.terminal.any()
    assert np.flatnonzero(moves.release_frames()).tolist() == [t - 1 + 8]  # only the mid-episode one

    config = mlp_bc.BCConfig(hidden=(8,), release_weight=3.0)
    label = mlp_bc.make_bc(steps, steps, dataclasses.replace(config, target="label"))
    assert len(label.train["x"]) == 2 * t and label.train["suction"][t - 1] == 0.0
    assert label.train["weight"][t - 1] == 3.0  # the last-step release, weighted as any release
    motion = mlp_bc.make_bc(steps, steps, config)
    assert len(motion.train["x"]) == 2 * (t - 1) and float(np.asarray(motion.train["weight"]).sum()) == 2 * (t - 1) + 2
