"""VLA pipeline on real rendered desk demos: feature cache, chunks, training, LoRA, evaluation, errors."""

import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from mjxbench.learn import image_input
from mjxbench.learn.state import CheckpointError
from mjxbench.commands import finetune_flow_head
from mjxbench.demos.collect import CollectConfig, Collector
from mjxbench.demos.dataset import Dataset, Episode, EpisodeWriter
from mjxbench.envs import make
from mjxbench.eval.evaluator import EvalConfig, Evaluator
from mjxbench.vla import data as vdata
from mjxbench.vla.backbone import get_backbone
from mjxbench.policies import artifact
from mjxbench.vla.policy import (
    VisionEnv,
    export_artifact,
    extra_state,
    head_cameras,
    load_policy,
    make_vla_policy,
    read_policy_meta,
    restore_policy,
    save_policy,
    vla_params,
    wrap_env,
)
from mjxbench.vla.train import (
    TrainConfig,
    check_lora_rank,
    fit,
    init_train_state,
    jitted_chunk,
    pad_rows,
    validation_subset,
)
from mjxbench.vla.variants import make_policy_params, make_variant

pytestmark = pytest.mark.slow  # collects demos and compiles the evaluator with the backbone inside

SIZE = 32  # the backbone's smallest input
TINY = dict(state_dim=vdata.STATE_DIM, width=32, depth=1, num_heads=2, mlp_dim=64, horizon=8, num_steps=4)
CFG = TrainConfig(steps=60, steps_per_chunk=20, batch_size=16, learning_rate=3e-3, warmup_steps=5, checkpoint_every=1)


@pytest.fixture(scope="module")
def env():
    return make("desk", perturbation="paper")


@pytest.fixture(scope="module")
def episodes(env):
    return list(Collector(env, config=CollectConfig(batch_size=2, max_steps=100, image_size=SIZE)).episodes(2))


def _store(path, episodes, env, images=True, upscale=1):
    """The episodes as a store; ``upscale``: their images that many times larger (pixels repeated)."""
    with EpisodeWriter(path, "desk", {"image_size": SIZE * upscale if images else None}) as writer:
        for ep in episodes:
            arrays = {k: v.repeat(upscale, -3).repeat(upscale, -2) if k.startswith("images/") else v
                      for k, v in ep.arrays.items() if images or not k.startswith("images/")}
            writer.write(Episode(arrays, ep.instruction, ep.scene, ep.seed, ep.success, ep.n_joints))
    return Dataset(path)


@pytest.fixture(scope="module")
def store(tmp_path_factory, episodes, env):
    return _store(tmp_path_factory.mktemp("vla") / "desk2", episodes, env)


@pytest.fixture(scope="module")
def frames(store):
    return vdata.load_frames(store)


@pytest.fixture(scope="module")
def variant():
    return make_variant("pi0", **TINY)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, frames, variant):
    state_norm, action_norm = vdata.fit_normalizers(frames)
    batch = vdata.training_batch(frames, variant, state_norm, action_norm)
    directory = tmp_path_factory.mktemp("ckpt") / "train"
    result = fit(variant, batch, batch, CFG, directory=directory, meta={"run": "test"})
    head = make_policy_params(variant, result.head, state_norm, action_norm)
    policy_dir = directory.parent / "policy"
    meta = {
        "scene": "desk",
        "image_size": SIZE,
        "wrist_size": SIZE,
        "backbone": "efficientnet_lite0",
        "replan_every": 4,
        "lockstep": True,
    }
    save_policy(policy_dir, CFG.steps, variant, head, meta)
    return {"result": result, "head": head, "batch": batch, "train_dir": directory, "policy_dir": policy_dir}


def test_feature_cache_round_trip(store, episodes):
    feats = vdata.cached_features(store, [0, 1])
    n0, n1 = store.lengths
    assert feats["agent"].shape == (n0 + n1, 1280) and feats["wrist"].shape == (n0 + n1, 1280)
    bb = get_backbone("efficientnet_lite0")
    direct = np.asarray(bb.features(bb.variables(), episodes[1]["images/wrist"][:4]))
    # The cache ran the backbone over whole episodes, this over 4 images: float32 convolutions batched
    # differently round differently on some CPUs (1.1e-5 on one of 5120 features on an AVX2 host, within 1e-5 with
    # AVX-512). A wrong episode, frame or camera is off by ~0.1.
    np.testing.assert_allclose(feats["wrist"][n0 : n0 + 4], direct, rtol=1e-4, atol=1e-4)
    cache = vdata.feature_cache_dir(store, "efficientnet_lite0")
    stamp = (cache / "agent.npy").stat().st_mtime_ns
    again = vdata.cached_features(store, [1])  # a subset of what is cached: read, not recomputed
    assert (cache / "agent.npy").stat().st_mtime_ns == stamp
    np.testing.assert_array_equal(again["agent"], feats["agent"][n0:])
    assert not np.allclose(feats["agent"][0], feats["agent"][n0 - 1])  # frames differ


def test_frames_phases_and_chunks(frames, store):
    assert frames.lengths == store.lengths and frames.state.shape == (len(frames), vdata.STATE_DIM)
    n0 = frames.lengths[0]
    for ep in (frames.select([0]), frames.select([1])):
        assert ep.phase[0] == 0 and ep.phase[-1] == 4
        assert np.all(np.diff(ep.phase) >= 0) and set(ep.phase) == {0, 1, 2, 3, 4}
        np.testing.assert_array_equal(ep.prev_action[1:], ep.action[:-1])
        assert not ep.prev_action[0].any()
        # The suction command in the state follows the previous action's.
        np.testing.assert_array_equal(ep.state[1:, -1], ep.action[:-1, 6] > 0)
    # Rotation columns are unit vectors: no quaternion sign ambiguity reaches the head.
    np.testing.assert_allclose(np.linalg.norm(frames.state[:, 3:6], axis=1), 1.0, atol=1e-5)
    chunks = vdata.action_chunks(frames, 8)
    np.testing.assert_array_equal(chunks[3], frames.action[3:11])
    last = chunks[n0 - 1]  # the first episode's last frame: one real action, then padding
    np.testing.assert_array_equal(last[0], frames.action[n0 - 1])
    assert not last[1:, :6].any() and np.all(last[1:, 6] == frames.action[n0 - 1, 6])


def test_loss_falls_and_resume_matches(trained, variant):
    history = trained["result"].history
    assert len(history) == CFG.chunks
    assert history[-1]["train_loss"] < 0.7 * history[0]["train_loss"]
    assert history[-1]["val_loss"] < history[0]["val_loss"]
    assert trained["result"].steps_per_second > 0
    # Kill the run after chunk 2 (drop the last checkpoint) and resume: same weights as uninterrupted.
    directory = trained["train_dir"].parent / "resumed"
    shutil.copytree(trained["train_dir"], directory)
    shutil.rmtree(directory / str(CFG.chunks))
    batch = trained["batch"]
    resumed = fit(variant, batch, batch, CFG, directory=directory, meta={"run": "test"}, resume=True)
    assert resumed.history == history
    for a, b in zip(jax.tree.leaves(resumed.head), jax.tree.leaves(trained["result"].head), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(CheckpointError, match="different run"):
        fit(variant, batch, batch, CFG, directory=directory, meta={"run": "other"}, resume=True)


def test_padded_training_sets_share_one_program(trained, variant, tmp_path):
    batch, result = trained["batch"], trained["result"]
    n = batch["actions"].shape[0]
    program = jitted_chunk(variant, CFG)
    compiled = program._cache_size()
    padded = fit(variant, batch, batch, CFG, directory=tmp_path / "padded", meta={"run": "test"}, pad_to=n + 37)
    # The real examples' minibatches: the unpadded run's training curve and weights, bit for bit.
    assert [{k: v for k, v in row.items() if not k.startswith("val_")} for row in padded.history] == [
        {k: v for k, v in row.items() if not k.startswith("val_")} for row in result.history
    ]
    for a, b in zip(jax.tree.leaves(padded.head), jax.tree.leaves(result.head), strict=True):
        np.testing.assert_array_equal(a, b)
    assert all(np.isfinite(row["val_loss"]) for row in padded.history)
    # A smaller training and validation set runs the same compiled program.
    half = jax.tree.map(lambda x: x[: n // 2], batch)
    fit(variant, half, half, CFG, directory=tmp_path / "half", meta={"run": "test"}, pad_to=n + 37)
    assert program._cache_size() == compiled + 1
    # The padded validation rows weigh nothing: other content there, the same validation metrics.
    val = validation_subset(half, CFG.val_examples)
    m = val["actions"].shape[0]
    weights = (jnp.arange(CFG.val_examples) < m).astype(jnp.float32)
    edge = pad_rows(val, CFG.val_examples)
    other = jax.tree.map(lambda x: x.at[m:].set(jnp.flip(x, 0)[m:]), edge)
    state, train = init_train_state(variant, CFG), pad_rows(half, n + 37)

    def val_metrics(rows, w):
        _, out = program(state, train, rows, None, jnp.int32(n // 2), w)
        return {k: float(v) for k, v in out.items() if k.startswith("val_")}

    assert val_metrics(edge, weights) == val_metrics(other, weights)
    assert val_metrics(edge, weights) != val_metrics(other, weights.at[m].set(1.0))


def test_lora_trains_only_adapters(trained, variant, tmp_path):
    base = trained["head"]["model"]
    cfg = TrainConfig(steps=20, steps_per_chunk=20, batch_size=16, learning_rate=3e-3, warmup_steps=0, lora_rank=4)
    state = init_train_state(variant, cfg, base)
    paths = ["/".join(p) for p in traverse_util.flatten_dict(state["params"])]
    assert paths and all(p.startswith("trunk/") for p in paths)
    result = fit(variant, trained["batch"], None, cfg, directory=tmp_path, meta={"run": "lora"}, base=base)
    flat_base, flat_new = traverse_util.flatten_dict(base), traverse_util.flatten_dict(result.head)
    changed = {"/".join(p) for p in flat_base if not np.array_equal(flat_base[p], flat_new[p])}
    assert changed and all(p.startswith("trunk/") and p.endswith("kernel") for p in changed)


def test_policy_runs_in_the_evaluator(trained, env, tmp_path):
    vision_env = wrap_env(env, trained["policy_dir"])
    assert isinstance(vision_env, VisionEnv) and vision_env.image_size == SIZE
    _, direct = load_policy(vision_env, trained["policy_dir"].parent)  # a run dir means its policy
    # The policy artifact of the same checkpoint: the env it needs and the same params.
    path = export_artifact(trained["policy_dir"], tmp_path / "artifact")
    spec = artifact.read_spec(path)
    assert spec.family == "pi0" and {"images/agent", "images/wrist"} <= set(spec.obs_spec)
    vision_env = artifact.env_for(path, env)
    assert isinstance(vision_env, VisionEnv) and vision_env.image_size == SIZE
    with pytest.raises(artifact.ArtifactError, match=r"obs\['images/agent'\]: artifact uint8\(32, 32, 3\), env absent"):
        artifact.load(path, env)
    policy, params = artifact.load(path, vision_env)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(direct), strict=True):
        np.testing.assert_array_equal(a, b)
    # The artifact's env renders only when the policy replans (replan_every 4): the rollouts of rendering
    # every step, up to float rounding (another program: XLA rounds the physics differently).
    assert vision_env.render_every == 4
    config = EvalConfig(n_rollouts=2, max_steps=30)
    result = Evaluator(vision_env, policy, config).evaluate(params)
    assert result["n_rollouts"] == 2 and 0 <= result["pickup"]["rate"] <= 1
    every_step = Evaluator(VisionEnv(env, SIZE), policy, config).evaluate(params)
    for key in ("pickup", "place", "align", "episode_length"):
        assert every_step["per_rollout"][key] == result["per_rollout"][key]
    np.testing.assert_allclose(every_step["per_rollout"]["final_distance"], result["per_rollout"]["final_distance"],
                               atol=1e-3)
    assert all(0 < n <= 30 for n in result["per_rollout"]["episode_length"])
    assert all(np.isfinite(result["per_rollout"]["final_distance"]))


def test_extra_state_inputs_round_trip(store, frames, env, trained, tmp_path):
    """DataConfig.extra_state appends the wrist force/torque and the panel's and fixture's poses to
    the head's state; the policy reads those obs keys and its artifact records them, so the loaded
    policy acts on them. A policy stored before the key with wrist_force=True reads the force."""
    extra = ("force", "object", "target")
    cfg = vdata.DataConfig(extra_state=extra)
    wide = vdata.load_frames(store, None, cfg)
    assert wide.state.shape == (len(frames), vdata.state_dim(extra)) == (len(frames), vdata.STATE_DIM + 24)
    np.testing.assert_array_equal(wide.state[:, : vdata.STATE_DIM], frames.state)
    raw = {k: np.concatenate([store.load(p, [f"obs/{k}"])[f"obs/{k}"] for p in range(len(store))]) for k in extra}
    force, obj, target = np.split(wide.state[:, vdata.STATE_DIM :], [6, 15], axis=1)
    np.testing.assert_allclose(force, raw["force"])
    assert np.abs(raw["force"]).max() > 0  # the sensor reads the cup and panel
    for pose, recorded in ((obj, raw["object"]), (target, raw["target"])):
        np.testing.assert_allclose(pose[:, :3], recorded[:, :3])
        columns = pose[:, 3:].reshape(-1, 2, 3)  # two orthonormal rotation columns
        np.testing.assert_allclose(np.einsum("nij,nkj->nik", columns, columns), np.broadcast_to(np.eye(2), (len(pose), 2, 2)), atol=1e-5)
    assert np.ptp(raw["object"][:, 2]) > 0.05  # the panel is lifted in the demos
    with pytest.raises(ValueError, match="extra_state=\\('joints',\\).*one of"):
        vdata.DataConfig(extra_state=("joints",))
    with pytest.raises(ValueError, match="at most once"):
        vdata.DataConfig(extra_state=("force", "force"))
    variant = make_variant("pi0", **{**TINY, "state_dim": vdata.state_dim(extra)})
    with pytest.raises(ValueError, match="DataConfig.extra_state as the head was trained"):
        vdata.training_batch(frames, variant, *vdata.fit_normalizers(frames))
    with pytest.raises(ValueError, match="extra_state=\\(\\).*--data.extra-state force object target"):
        finetune_flow_head.build_variant(finetune_flow_head.Args(from_=trained["policy_dir"], data=cfg))
    assert extra_state({"wrist_force": True}) == ("force",) and extra_state({}) == ()
    head = make_policy_params(variant, variant.init(jax.random.PRNGKey(0)), *vdata.fit_normalizers(wide, cfg))
    meta = {"scene": "desk", "image_size": SIZE, "wrist_size": SIZE, "backbone": "efficientnet_lite0",
            "replan_every": 4, "lockstep": True, "extra_state": list(extra)}
    save_policy(tmp_path / "policy", 0, variant, head, meta)
    path = export_artifact(tmp_path / "policy", tmp_path / "artifact")
    spec = artifact.read_spec(path)
    assert spec.config["extra_state"] == list(extra) and {"force", "object", "target"} <= set(spec.obs_spec)
    assert restore_policy(path)[0].config.state_dim == vdata.STATE_DIM + 24
    vision_env = artifact.env_for(path, env)
    policy, params = artifact.load(path, vision_env)
    obs = jax.jit(vision_env.reset)(jax.random.PRNGKey(0)).obs
    key = jax.random.PRNGKey(1)
    carry = policy.init(params, obs, key)
    apply = jax.jit(policy.apply)
    # Same images, cup pose and noise: only the extra reading differs, so only it moves the action.
    pushed = {**obs, "force": obs["force"] + np.array([0.0, 0.0, -30.0, 0.0, 0.0, 2.0], np.float32)}
    moved = {**obs, "object": obs["object"] + np.array([0.1, -0.1, 0.05, 0, 0, 0, 0], np.float32)}
    acted = apply(params, obs, carry, key)[0]
    assert not np.allclose(acted, apply(params, pushed, carry, key)[0])
    assert not np.allclose(acted, apply(params, moved, carry, key)[0])


def test_image_grid_policy_sees_the_cells_it_was_trained_on(store, episodes, env, trained, tmp_path):
    """DataConfig.image_grid=2 on 64 px views: a camera is its backbone's 2 x 2 map, whose cells
    average to the pooled vector. The policy computes the same cells from the views, so on a
    demonstration's first frame it acts as the head predicts from the training features. A 32 px
    store's 1 x 1 map has no 2 x 2 grid, and a grid head refuses pooled frames."""
    big = _store(tmp_path / "desk64", episodes, env, upscale=2)
    cfg = vdata.DataConfig(image_grid=2)
    grid, pooled = vdata.load_frames(big, None, cfg), vdata.load_frames(big)
    assert grid.agent_image.shape == grid.wrist_image.shape == (len(pooled), 4, 1280)
    np.testing.assert_allclose(grid.agent_image.mean(1), pooled.agent_image, rtol=1e-4, atol=1e-5)
    assert np.abs(grid.agent_image[:, 0] - grid.agent_image[:, 3]).max() > 0.1  # the cells see different parts
    with pytest.raises(ValueError, match="image_grid=2 does not divide the backbone's 1x1 feature map"):
        vdata.load_frames(store, None, cfg)
    variant = make_variant("pi0", **TINY, image_grid=2, sample_noise=0.0)
    with pytest.raises(ValueError, match="--data.image-grid 2"):
        vdata.training_batch(pooled, variant, *vdata.fit_normalizers(pooled))
    with pytest.raises(ValueError, match="1 x 1 grid.*pass --data.image-grid 1"):
        finetune_flow_head.build_variant(finetune_flow_head.Args(from_=trained["policy_dir"], data=cfg))
    norms = vdata.fit_normalizers(grid)
    head = make_policy_params(variant, variant.init(jax.random.PRNGKey(0)), *norms)
    first = {k: v[:1] for k, v in vdata.training_batch(grid, variant, *norms)["cond"].items()}
    key = jax.random.PRNGKey(3)
    predicted = norms[1].unnormalize(variant.predict_chunk(head["model"], first, key)[0, 0])
    keys = ("images/agent", "images/wrist", "obs/ee", "obs/suction")
    ep = big.load(0, list(keys))
    obs = {k.removeprefix("obs/"): ep[k][0] for k in keys}
    policy = make_vla_policy(variant, 4, image_sizes={"agent": 2 * SIZE, "wrist": 2 * SIZE})
    params = vla_params(head, big.instructions[0])
    action = policy.apply(params, obs, policy.init(params, obs, key), key)[0]
    np.testing.assert_allclose(action, predicted, rtol=1e-3, atol=1e-4)


def test_mlp_with_agent_image_features(store, episodes, env, tmp_path):
    """BCConfig.agent_image: the MLP's observation gains the backbone's agent-view features (cached
    from the store in training, from the rendered view at test time); the artifact records it, rebuilds
    an env that renders the agent view only, and the loaded policy acts on the image."""
    from mjxbench.agents import mlp_bc
    from mjxbench.learn.demos import demo_steps
    from mjxbench.learn.features import feature_size

    feats = vdata.cached_features(store, [0, 1])["agent"]
    images = np.split(feats, [store.lengths[0]])
    plain, seen = demo_steps(episodes), demo_steps(episodes, images=images)
    assert seen.obs.shape == (len(plain.obs), feature_size(env.n_joints) + 1280)
    np.testing.assert_array_equal(seen.obs[:, : plain.obs.shape[1]], plain.obs)
    with pytest.raises(ValueError, match="frames per episode"):
        demo_steps(episodes, images=images[::-1])
    bc = mlp_bc.BCConfig(agent_image=True)
    problem = mlp_bc.make_bc(seen, seen, bc)
    image = {"backbone": "efficientnet_lite0", "image_size": SIZE}
    config = mlp_bc.artifact_config(problem, bc.hidden, "ee_delta", image=image)
    assert "agent_image" not in mlp_bc.artifact_config(problem, bc.hidden, "ee_delta")  # default: as before
    params = problem.params(problem.fitter.init(jax.random.PRNGKey(0)))
    vision_env = image_input.image_env(config, env)
    assert vision_env.cameras == ("agent",)
    # The evaluator's fixed placement resets with a perturbation magnitude (0): passed through.
    assert jax.eval_shape(vision_env.reset, jax.random.PRNGKey(0), 0.0).obs["images/agent"].shape == (SIZE, SIZE, 3)
    path = artifact.save(tmp_path / "mlp", family="mlp", params=params, config=config, env=vision_env)
    spec = artifact.read_spec(path)
    assert spec.config["agent_image"] == image
    assert "images/agent" in spec.obs_spec and "images/wrist" not in spec.obs_spec
    with pytest.raises(artifact.ArtifactError, match=r"obs\['images/agent'\].*env absent"):
        artifact.load(path, env)
    policy, loaded = artifact.load(path, artifact.env_for(path, env))
    obs = jax.jit(vision_env.reset)(jax.random.PRNGKey(0)).obs
    key = jax.random.PRNGKey(1)
    apply = jax.jit(lambda o: policy.apply(loaded, o, policy.init(loaded, o, key), key)[0])
    # Same state, another picture: only the image features move the action.
    flipped = {**obs, "images/agent": obs["images/agent"][::-1]}
    assert not np.allclose(apply(obs), apply(flipped))


def test_clear_errors(tmp_path, episodes, env, trained):
    # A warmup as long as the run leaves the cosine decay no step (optax refuses it deep inside).
    with pytest.raises(ValueError, match=r"warmup_steps=50 must be in \[0, steps=50\)"):
        TrainConfig(steps=50)
    no_images = _store(tmp_path / "noimg", episodes, env, images=False)
    with pytest.raises(ValueError, match="no camera images.*--collect.image-size"):
        vdata.load_frames(no_images)
    with pytest.raises(CheckpointError, match="trained on scene 'desk', not 'ground'"):
        load_policy(VisionEnv(make("ground"), SIZE), trained["policy_dir"])
    with pytest.raises(CheckpointError, match="holds a 'pi0' head but this run is --variant pi05"):
        restore_policy(trained["policy_dir"], expect_variant="pi05")
    with pytest.raises(CheckpointError, match="not a VLA policy checkpoint"):
        read_policy_meta(trained["train_dir"])
    with pytest.raises(ValueError, match=r"--lora-rank 1000 does not fit this head.*ranks 1\.\.32"):
        check_lora_rank(trained["head"]["model"], 1000)
    with pytest.raises(ValueError, match="--from CHECKPOINT"):
        finetune_flow_head.build_variant(finetune_flow_head.Args(train=TrainConfig(lora_rank=4)))
    args = finetune_flow_head.Args(variant="openvla", from_=trained["policy_dir"])
    with pytest.raises(CheckpointError, match="--variant openvla"):
        finetune_flow_head.build_variant(args)
    # A plain env's observation has no images: the policy says how to wrap it.
    policy = make_vla_policy(make_variant("pi0", **TINY), 4, image_sizes={"agent": SIZE, "wrist": SIZE})
    with pytest.raises(ValueError, match=r"no 'images/agent'.*VisionEnv\(env, image_size=32"):
        policy.apply({}, {"ee": np.zeros(7), "suction": np.zeros(2)}, {"step": 0}, None)


def test_default_run_chunks_and_head_flags():
    """The default run's chunk length applies to the chunked heads only, and an explicit head
    flag (not the default) conflicts with --from."""
    fh = finetune_flow_head
    variant, *_ = fh.build_variant(fh.Args())
    assert variant.config.horizon == fh.HORIZON
    assert fh.build_variant(fh.Args(variant="openvla"))[0].config.horizon == 1
    assert fh.build_variant(fh.Args(head=fh.Head(horizon=50)))[0].config.horizon == 50
    with pytest.raises(ValueError, match=r"--head.* \{'width': 64\} conflicts with --from"):
        fh.build_variant(fh.Args(from_=Path("/nonexistent"), head=fh.Head(width=64)))


def test_vision_env_renders_only_the_cameras_its_head_reads():
    """OpenVLA reads the agent view alone: its env renders no wrist image (nor does its artifact ask
    for one); pi0 reads both views."""
    shipped = Path(__file__).resolve().parents[1] / "checkpoints"
    base = make("desk", action_space="ee_delta", perturbation="paper")
    for name, cameras in (("desk_openvla", ("agent",)), ("desk_pi0", ("agent", "wrist"))):
        vision_env = artifact.env_for(shipped / name, base)
        assert vision_env.cameras == cameras, name
        obs = jax.eval_shape(vision_env.reset, jax.random.PRNGKey(0)).obs
        assert {k for k in obs if k.startswith("images/")} == {f"images/{c}" for c in cameras}
        assert {k for k in artifact.read_spec(shipped / name).obs_spec if k.startswith("images/")} == set(
            f"images/{c}" for c in cameras)
    assert head_cameras(make_variant("openvla", **TINY | {"horizon": 1})) == ("agent",)
    assert head_cameras(make_variant("pi0", **TINY)) == ("agent", "wrist")


def test_dqn_with_agent_image_features(store, episodes, tmp_path):
    """DQNConfig.agent_image: the Q-network's input gains the backbone's agent-view features (cached for
    the demonstrations, rendered for the online envs); the artifact records it and round-trips."""
    from mjxbench.agents import dqn
    from mjxbench.commands import train_dqn
    from mjxbench.learn.demos import demo_steps
    from mjxbench.learn.features import feature_size

    jenv = make("desk", action_space="joint_delta", perturbation="paper", episode_steps=20)
    f = feature_size(jenv.n_joints)
    images = np.split(vdata.cached_features(store, [0, 1])["agent"], [store.lengths[0]])
    plain, seen = demo_steps(episodes), demo_steps(episodes, images=images)
    # The reward reads the panel pose by its columns, not as the vector's last ones.
    np.testing.assert_array_equal(dqn.demo_distance(jenv, seen), dqn.demo_distance(jenv, plain))
    config = dqn.DQNConfig(alphas=(1.0,), offline_updates=0, online_iterations=2, steps_per_chunk=2, num_envs=2,
                           batch_size=8, buffer_size=16, hidden=(16,), agent_image=True)
    image = {"backbone": "efficientnet_lite0", "image_size": SIZE}
    with pytest.raises(ValueError, match=rf"online envs' observation vectors are \({f},\)"):
        dqn.make_trainer(jenv, config, seen, seen)  # online envs without the agent view
    vision_env = image_input.image_env(image_input.config_entry(image), jenv)
    trainer = dqn.make_trainer(vision_env, config, seen, seen, features=image_input.bound_reader(image))
    assert trainer.encoder.size == f + 1280 and trainer.demo["inputs"].shape == (len(seen.transitions().obs), 1, f + 1280)
    state = trainer.init(jax.random.PRNGKey(0), 1.0)
    state, metrics = jax.jit(trainer.online)(state, trainer.demo, trainer.val)
    stored = state.buffer.experience["inputs"].reshape(-1, f + 1280)[: config.num_envs * config.steps_per_chunk]
    assert np.all(np.isfinite(stored)) and np.ptp(stored[:, f:], axis=0).max() > 0  # the rendered views' features
    assert np.isfinite(float(metrics["train_td"]))

    cfg = dqn.artifact_config(trainer, config, image)
    assert cfg["agent_image"] == image and cfg["features"] == f + 1280
    assert "agent_image" not in dqn.artifact_config(trainer, config)  # default: as before
    path = artifact.save(tmp_path / "dqn", family="dqn", params=trainer.params(state), config=cfg, env=vision_env)
    assert artifact.read_spec(path).config["agent_image"] == image
    with pytest.raises(artifact.ArtifactError, match=r"obs\['images/agent'\].*env absent"):
        artifact.load(path, jenv)
    policy, loaded = artifact.load(path, artifact.env_for(path, jenv))
    for a, b in zip(jax.tree_util.tree_leaves(loaded["agent"]), jax.tree_util.tree_leaves(trainer.params(state)), strict=True):
        np.testing.assert_array_equal(a, b)
    obs = jax.jit(vision_env.reset)(jax.random.PRNGKey(0)).obs
    action = jax.jit(lambda o: policy.apply(loaded, o, policy.init(loaded, o, jax.random.PRNGKey(1)), jax.random.PRNGKey(1))[0])(obs)
    assert 0 <= int(action) < jenv.num_actions
    read = jax.jit(image_input.reader(image))
    x, x_flipped = read(loaded, obs)[1], read(loaded, {**obs, "images/agent": obs["images/agent"][::-1]})[1]
    np.testing.assert_array_equal(x[:f], x_flipped[:f])  # same state, another picture: only the image part moves
    assert not np.allclose(x[f:], x_flipped[f:])
    with pytest.raises(ValueError, match="--demos STORE"):
        train_dqn.Args(dqn=dqn.DQNConfig(agent_image=True))
    with pytest.raises(ValueError, match="--agent dqn"):
        train_dqn.Args(agent="hrl", demos=store.path, dqn=dqn.DQNConfig(agent_image=True))
