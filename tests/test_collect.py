"""Demonstration collection on the real desk scene: both action labels, images, resumable store."""


import dataclasses

import jax
import numpy as np
import pytest

from mjxbench.commands import collect_demos
from mjxbench.demos import expert as ex
from mjxbench.demos.collect import CollectConfig, Collector, joint_delta_labels
from mjxbench.demos.dataset import Dataset
from mjxbench.envs import make


CFG = CollectConfig(batch_size=2, max_steps=100, image_size=16)
NOISY = collect_demos.Args().expert  # the collection CLI's default: action noise and waypoint jitter


@pytest.fixture(scope="module")
def env():
    return make("desk", perturbation="paper")


@pytest.fixture(scope="module")
def episodes(env):
    return list(Collector(env, ex.make_expert(env, NOISY), config=CFG).episodes(2))


def _obs(ep, t):
    return {k: ep[f"obs/{k}"][t] for k in ("force", "joints", "object", "ee", "target", "suction")}


def _collection_keys(ep):
    """(policy init key, per-step keys) the collection gave episode `ep`: a replay draws the same noise."""
    _, k_init, k_run = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(CFG.seed), ep.seed), 3)
    return k_init, jax.random.split(k_run, CFG.max_steps)


def test_expert_label_is_its_noiseless_intention(env, episodes):
    """Pre-placing with a jittered waypoint and action noise: it executes a perturbed action, but
    its label is what the expert without either would do from the same observation and phase."""
    assert NOISY.action_noise > 0 and NOISY.waypoint_jitter > 0
    noisy, clean = ex.make_expert(env, NOISY), ex.make_expert(env)
    obs = _obs(episodes[0], int(np.argmax(episodes[0]["stage/pickup"])) + 5)  # lifted, on the way
    carry = noisy.init(None, obs, jax.random.PRNGKey(0))._replace(
        phase=np.int32(ex.PREPLACE), jitter=np.array([0.01, -0.01, 0.01], np.float32)
    )
    executed, after = jax.jit(noisy.apply)(None, obs, carry, jax.random.PRNGKey(1))
    intended, _ = jax.jit(clean.apply)(None, obs, carry._replace(jitter=np.zeros(3, np.float32)), jax.random.PRNGKey(1))
    np.testing.assert_allclose(after.label, intended, atol=1e-6)
    assert np.abs(np.asarray(executed) - np.asarray(intended))[:6].max() > 0.01
    assert ex.intended_action(after, executed) is after.label
    assert ex.intended_action(None, executed) is executed  # other policies: the executed action


def test_same_seed_collects_the_same_episodes(env, episodes):
    """The project's "same seed, same numbers" on one machine: a fresh collector (traced and
    compiled again, or loaded from the cache) with the same config gives the same arrays bit for bit.
    Holds per batch layout only: another batch size or host device count vectorises the rollouts
    differently, and the float rounding this changes grows into other episodes."""
    again = list(Collector(env, ex.make_expert(env, NOISY), config=CFG).episodes(2))
    for a, b in zip(episodes, again, strict=True):
        assert a.seed == b.seed and a.arrays.keys() == b.arrays.keys()
        for k in a.arrays:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_carry_noise_perturbs_the_transport_only(env, episodes):
    """Carry noise widens the executed actions' noise while the piece is carried far from the
    target, never the label, and is off within quiet_radius, where the expert must meet its
    pre-place tolerances (with it on there, 0 of 256 ground collection attempts aligned)."""
    cfg = ex.ExpertConfig(action_noise=0.05, carry_noise=0.3)
    expert = ex.make_expert(env, cfg)
    apply = jax.jit(jax.vmap(expert.apply, in_axes=(None, None, None, 0)))
    keys = jax.random.split(jax.random.PRNGKey(0), 256)
    ep = episodes[0]
    for t, std in ((int(np.argmax(ep["stage/pickup"])) + 5, np.hypot(0.05, 0.3)), (ep.length - 2, 0.05)):
        obs = _obs(ep, t)
        far = np.linalg.norm(obs["object"][:3] - obs["target"][:3]) > cfg.quiet_radius
        assert far == (std > 0.05), "the chosen frames must lie on either side of quiet_radius"
        carry = expert.init(None, obs, jax.random.PRNGKey(0))._replace(phase=np.int32(ex.PREPLACE))
        executed, after = apply(None, obs, carry, keys)
        noise = np.asarray(executed - after.label)[:, :6]
        unclipped = np.abs(np.asarray(after.label)[0, :6]) < 0.3  # the executed action is clipped to [-1, 1]
        assert unclipped.any()
        np.testing.assert_allclose(noise[:, unclipped].std(0), std, rtol=0.25)
        np.testing.assert_allclose(np.asarray(after.label), np.broadcast_to(after.label[0], after.label.shape))


def test_store_config_names_carry_noise_only_when_used(env):
    """A store collected without carry noise records the expert as before it existed (resumable)."""
    quiet = collect_demos.demo_source(collect_demos.Args(), env)[2]["expert"]
    assert "carry_noise" not in quiet and "quiet_radius" not in quiet
    noisy = collect_demos.Args(expert=ex.ExpertConfig(action_noise=0.05, carry_noise=0.3))
    assert collect_demos.demo_source(noisy, env)[2]["expert"]["carry_noise"] == 0.3
    assert "preplace_gate" not in quiet
    wide = collect_demos.Args(expert=ex.ExpertConfig(preplace_gate=3.0))
    assert collect_demos.demo_source(wide, env)[2]["expert"]["preplace_gate"] == 3.0


def test_wider_preplace_gate_starts_the_insertion_sooner(env, episodes):
    """Replayed through the same observations of a transport (with the collection's keys, so the
    same waypoint jitter), the expert with the wider pre-place gate turns into the insertion on an
    earlier frame; both reach the insertion."""
    ep = episodes[0]
    k_init, keys = _collection_keys(ep)

    def first_place_frame(gate):
        expert = ex.make_expert(env, dataclasses.replace(NOISY, preplace_gate=gate))
        apply, carry = jax.jit(expert.apply), expert.init(None, _obs(ep, 0), k_init)
        for t in range(ep.length):
            carry = apply(None, _obs(ep, t), carry, keys[t])[1]
            if int(carry.phase) >= ex.PLACE:
                return t
        raise AssertionError(f"gate {gate}: no insertion within the episode's {ep.length} frames")

    assert first_place_frame(3.0) < first_place_frame(1.0)
    with pytest.raises(ValueError, match="preplace_gate=0"):
        ex.ExpertConfig(preplace_gate=0.0)


def test_episodes_record_labels_not_executed_actions(env, episodes):
    """Replaying the noisy expert through a stored episode's observations (same keys as the
    collection) reproduces its executed actions; the store holds the labels, which differ."""
    ep = episodes[0]
    k_init, keys = _collection_keys(ep)
    noisy = ex.make_expert(env, NOISY)
    apply = jax.jit(noisy.apply)
    carry = noisy.init(None, _obs(ep, 0), k_init)
    executed, labels = [], []
    for t in range(ep.length):
        action, carry = apply(None, _obs(ep, t), carry, keys[t])
        executed.append(np.asarray(action))
        labels.append(np.asarray(carry.label))
    np.testing.assert_allclose(ep["action/ee_delta"], np.stack(labels), atol=1e-5)
    assert np.abs(ep["action/ee_delta"] - np.stack(executed)).max() > 0.05
    # The suction state and target pose are recorded as the env observed them.
    assert ep["obs/suction"].shape == (ep.length, 2) and ep["obs/target"].shape == (ep.length, 7)
    attached = ep["obs/suction"][:, 1] > 0.5
    assert not attached[0] and attached.any() and np.all(ep["obs/suction"][attached, 0] > 0.5)
    np.testing.assert_allclose(ep["obs/target"], np.broadcast_to(ep["obs/target"][0], (ep.length, 7)), atol=1e-5)


def test_episodes_hold_both_action_spaces_and_images(env, episodes):
    for ep in episodes:
        T = ep.length
        assert 40 < T <= 100
        assert ep["images/agent"].shape == (T, 16, 16, 3) and ep["images/agent"].dtype == np.uint8
        assert ep["images/agent"].std() > 5  # a real picture, not a blank
        assert ep["action/ee_delta"].shape == (T, 7)
        labels = ep["action/joint_delta"]
        assert labels.dtype == np.int32 and labels.min() >= 0 and labels.max() < env.num_actions
        assert (labels == 1 + 2 * env.n_joints).sum() == 1  # suction switched on once
        assert ep["stage/align"][-1] and not ep["stage/pickup"][0]
        assert ep.success == {"pickup": True, "place": True, "align": True}
        assert ep.instruction == env.task.instruction
    assert episodes[0].seed != episodes[1].seed


def test_joint_labels_explain_joint_motion(env):
    q = np.zeros((4, 2 * env.n_joints))
    q[1, 2] = 0.1  # joint 2 up
    q[2, 2] = 0.1
    q[3, 2] = 0.1
    q[3, 0] = -0.1  # joint 0 down
    suction = np.array([0, 0, 1, 1], float)
    labels = joint_delta_labels(env, q, suction)
    assert labels.tolist() == [1 + 2 * 2, 1 + 2 * env.n_joints, 2 + 2 * 0]


def test_store_resumes_where_it_stopped(tmp_path):
    out = tmp_path / "desk"
    args = collect_demos.Args(scene="desk", n_demos=2, out=out, collect=CollectConfig(batch_size=2, max_steps=100))
    collect_demos.collect_to_store(args)
    first = [(ep.seed, ep["obs/joints"].sum()) for ep in Dataset(out)]
    collect_demos.collect_to_store(collect_demos.Args(**{**args.__dict__, "n_demos": 3}))
    ds = Dataset(out)
    assert len(ds) == 3
    assert [(ep.seed, ep["obs/joints"].sum()) for ep in ds][:2] == first
    assert ds[2].seed > ds[1].seed
    # Each session's batch size is provenance, not part of the config that must match to resume.
    assert [(p["first_index"], p["config"]["collect"]["batch_size"]) for p in ds.provenance] == [(0, 2), (2, 2)]
    assert "batch_size" not in ds.config
    with pytest.raises(ValueError, match="scene|config"):
        collect_demos.collect_to_store(collect_demos.Args(**{**args.__dict__, "scene": "ground", "n_demos": 4}))


def test_store_starts_from_a_smaller_one_of_the_same_setup(tmp_path):
    args = collect_demos.Args(scene="desk", n_demos=2, out=tmp_path / "desk2", collect=CollectConfig(batch_size=2, max_steps=100))
    collect_demos.collect_to_store(args)
    first = [(ep.seed, ep["obs/joints"].sum()) for ep in Dataset(args.out)]
    larger = collect_demos.Args(**{**args.__dict__, "n_demos": 3, "out": tmp_path / "desk3", "start_from": args.out})
    collect_demos.collect_to_store(larger)
    ds = Dataset(larger.out)
    assert [(ep.seed, ep["obs/joints"].sum()) for ep in ds][:2] == first
    # The copy's session, then one that collected the third episode only.
    assert [p["first_index"] for p in ds.provenance] == [0, 2]
    # A store of another setup, or of more episodes than asked for, is not copied.
    other = dataclasses.replace(larger, out=tmp_path / "other3")
    collect_demos.start_from_store(other, {**ds.config, "max_steps": 99})
    collect_demos.start_from_store(dataclasses.replace(other, n_demos=1), ds.config)
    assert not other.out.exists()
    collect_demos.start_from_store(other, ds.config)
    assert len(Dataset(other.out)) == 2
