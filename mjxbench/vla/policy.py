"""The VLA heads as evaluable policies: images in the observation, frozen backbone, chunked head.

The evaluator hands a policy only ``state.obs``, so camera images must be part of it:
:class:`VisionEnv` wraps an env and adds ``obs["images/agent"]`` / ``obs["images/wrist"]``
(uint8), rendered from the MJX data by the same pure-JAX renderer and state the demonstration
collector used, so the policy sees at test time exactly the pictures it was trained on.

:func:`make_vla_policy` turns a variant into a ``Policy``: at every replanning step it computes
the backbone features of the images (inside a ``lockstep.lockstep_cond`` on the carried step
counter: a real branch even under the evaluator's vmap, so the backbone and the head run only every
``replan_every`` steps) and executes the chunk through ``variants.make_chunked_policy``. Its
params are ``{"head": make_policy_params(...), "backbone": frozen variables, "instruction": (384,)}``.

Policy checkpoints (:func:`save_policy`) hold the head and its normalisers plus meta naming the
variant, its head config, scene, camera sizes, backbone and replanning period; :func:`load_policy`
rebuilds the policy from them and refuses another scene or action space.
"""

from __future__ import annotations

import dataclasses
import pathlib
import shutil
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp

from mjxbench.learn import state as ckpt
from mjxbench.lockstep import lockstep_cond
from mjxbench.policies import Policy
from mjxbench.policies.core import env_identity
from mjxbench.programs import fingerprint
from mjxbench.policies.artifact import Family, register_family
from mjxbench.policies.artifact import META_FILE as ARTIFACT_META
from mjxbench.policies.artifact import read_params, read_spec
from mjxbench.policies.artifact import save as save_artifact
from mjxbench.vla.backbone import get_backbone, grid_pool
from mjxbench.vla.data import CAMERA_KEYS, check_extra_state, obs_state
from mjxbench.learn.normalize import Normalizer
from mjxbench.vla.flow_head import FlowHeadConfig
from mjxbench.vla.text import embed_instructions
from mjxbench.vla.variants import TokenVariant, make_chunked_policy, make_policy_params, make_variant

POLICY_KIND = "mjxbench.vla.policy"
POLICY_DIR = "policy"  # the policy checkpoint inside a finetune_flow_head.py run directory
ACTION_SPACE = "ee_delta"


class VisionEnv:
    """``env`` with camera images in every observation; everything else is delegated.

    ``obs["images/agent"]`` (image_size x image_size x 3) and ``obs["images/wrist"]`` (wrist_size,
    default image_size) are rendered from ``state.data`` after reset and after every step.

    ``cameras`` names the views rendered (default both; an RL agent with image features reads the
    agent view only, ``mjxbench.agents.mlp_bc``).

    ``render_every`` k > 1 is for a policy that reads the cameras only when it replans, every k
    steps from the episode start (``make_vla_policy`` with ``replan_every`` k): the images are
    rendered after reset and after the steps that bring ``info["step"]`` to a multiple of k while
    the episode runs (not done, not aligned: the evaluator holds a finished rollout), and carried
    unchanged otherwise (``lockstep.lockstep_cond``: the rollouts of a batch render together).
    """

    def __init__(self, env, image_size: int, wrist_size: int | None = None, render_every: int = 1,
                 cameras: tuple[str, ...] = ("agent", "wrist")):
        from mjxbench.envs.render import make_renderer

        wrist_size = image_size if wrist_size is None else wrist_size
        for name, size in (("image_size", image_size), ("wrist_size", wrist_size)):
            if not isinstance(size, int) or size < 8:
                raise ValueError(f"VisionEnv {name}={size!r} must be an int >= 8 pixels.")
        if not isinstance(render_every, int) or render_every < 1:
            raise ValueError(f"VisionEnv render_every={render_every!r} must be an int >= 1 (1: every step).")
        unknown = sorted(set(cameras) - {"agent", "wrist"})
        if unknown or not cameras:
            raise ValueError(f"VisionEnv cameras={cameras!r}: name one or both of 'agent', 'wrist'.")
        self.env = env
        self.image_size, self.wrist_size, self.render_every = image_size, wrist_size, render_every
        self.cameras = tuple(cameras)
        views = {"agent": ("agentview", image_size), "wrist": ("wrist", wrist_size)}
        self._render = {cam: make_renderer(env.mj_model, views[cam][0], views[cam][1], views[cam][1])
                        for cam in self.cameras}

    @property
    def identity(self) -> str | None:
        """The wrapped env's identity with what the renderers add (`mjxbench.programs`)."""
        inner = env_identity(self.env)
        # Both cameras (the default) keep the identity VisionEnvs had before ``cameras`` existed.
        views = () if self.cameras == ("agent", "wrist") else (self.cameras,)
        return None if inner is None else fingerprint("VisionEnv", inner, self.image_size, self.wrist_size,
                                                      self.render_every, *views)

    def __getattr__(self, name):
        # Only reached for attributes VisionEnv lacks: task, action_space, episode_steps, ...
        if name == "env":  # not set yet (e.g. mid-copy): no recursion into ourselves
            raise AttributeError(name)
        return getattr(self.env, name)

    def _images(self, data) -> dict:
        return {f"images/{cam}": render(data)[0] for cam, render in self._render.items()}

    def reset(self, rng, magnitude=None):
        # magnitude: the wrapped env's perturbation scale (the evaluator's fixed placement passes 0).
        state = self.env.reset(rng) if magnitude is None else self.env.reset(rng, magnitude)
        return state.replace(obs={**state.obs, **self._images(state.data)})

    def step(self, state, action):
        new = self.env.step(state, action)
        if self.render_every == 1:
            return new.replace(obs={**new.obs, **self._images(new.data)})
        live = (state.done <= 0) & (state.metrics["align"] <= 0)
        fresh = live & (new.info["step"] % self.render_every == 0)
        held = {key: state.obs[key] for key in (f"images/{cam}" for cam in self._render)}
        images = lockstep_cond(fresh, lambda data, held: self._images(data), lambda data, held: held, new.data, held)
        return new.replace(obs={**new.obs, **images})

    @property
    def observation_size(self):
        return {k: v.shape for k, v in jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs.items()}


def _check_images(obs, cameras, sizes: Mapping[str, int]):
    for cam in cameras:
        key = f"images/{cam}"
        if key not in obs:
            raise ValueError(
                f"the observation has no {key!r} (keys: {sorted(obs)}); a VLA policy needs camera images: "
                f"evaluate it on mjxbench.vla.policy.VisionEnv(env, image_size={sizes['agent']}, "
                f"wrist_size={sizes['wrist']}) (wrap_env(env, checkpoint) reads the sizes from a checkpoint)"
            )
        shape = tuple(obs[key].shape[-3:])
        if shape != (sizes[cam], sizes[cam], 3):
            raise ValueError(
                f"obs[{key!r}] is {shape} but the head was trained on {sizes[cam]}x{sizes[cam]} images; "
                f"build the VisionEnv with the checkpoint's sizes"
            )


def head_cameras(variant) -> tuple[str, ...]:
    """The cameras a head reads (its feature inputs): the VisionEnv it runs in renders only these.
    OpenVLA reads the agent view alone, and rendering the wrist view too was ~40 % of its control step
    on 2 CPU cores (benchmarks/RESULTS.md, session 14)."""
    return tuple(cam for cam, key in CAMERA_KEYS.items() if key in variant.config.feature_dims)


def make_vla_policy(
    variant, replan_every: int, backbone: str = "efficientnet_lite0", image_sizes: Mapping[str, int] | None = None,
    lockstep: bool = True, extra_state: Sequence[str] = (),
) -> Policy:
    """Policy for ``VisionEnv`` observations; params from :func:`vla_params`.

    ``extra_state``: the observations the head's state carries beyond the cup's (``DataConfig.extra_state``).

    ``image_sizes`` ({"agent": S, "wrist": S}) makes a wrong camera size fail at trace time
    instead of silently feeding the head features of pictures it never saw. ``lockstep``: see
    ``variants.make_chunked_policy`` (a stored policy without the key ran with False, see
    :func:`execution`).
    """
    policy_fn, init_carry = make_chunked_policy(variant, replan_every, lockstep)
    cond = lockstep_cond if lockstep else jax.lax.cond
    bb = get_backbone(backbone)
    cameras = head_cameras(variant)
    grid, shapes = variant.config.image_grid, variant.config.feature_shapes

    def init(params, obs, key):
        return init_carry(())

    def apply(params, obs, carry, key):
        if image_sizes is not None:
            _check_images(obs, cameras, image_sizes)

        def features(variables, images):
            out = {}
            for cam in cameras:  # one call per camera: the wrist view may have another size
                flat = bb.features(variables, images[cam].reshape(-1, *images[cam].shape[-3:]), pooled=grid == 1)
                # Grid 1 keeps the backbone's own pooled program: the shipped heads' replays were recorded with it.
                flat = flat if grid == 1 else grid_pool(flat, grid)
                out[CAMERA_KEYS[cam]] = flat.reshape(*images[cam].shape[:-3], *shapes[CAMERA_KEYS[cam]])
            return out

        def stale(variables, images):
            # Not replanning: the chunked policy reads its carried chunk, not these.
            return {CAMERA_KEYS[cam]: jnp.zeros((*images[cam].shape[:-3], *shapes[CAMERA_KEYS[cam]])) for cam in cameras}

        replan = carry["step"] % replan_every == 0
        images = {cam: obs[f"images/{cam}"] for cam in cameras}
        obs_features = cond(replan, features, stale, params["backbone"], images)
        state = obs_state(obs, extra_state)
        obs_features["state"] = state
        obs_features["instruction"] = jnp.broadcast_to(
            params["instruction"], (*state.shape[:-1], variant.config.text_dim)
        )
        return policy_fn(params["head"], obs_features, carry, key)

    return Policy(init=init, apply=apply)


def vla_params(head: Mapping[str, Any], instruction: str, backbone: str = "efficientnet_lite0") -> dict:
    """Params of :func:`make_vla_policy`: the head, the backbone's variables, the embedded instruction."""
    return {
        "head": head,
        "backbone": get_backbone(backbone).variables(),
        "instruction": jnp.asarray(embed_instructions([instruction])[0]),
    }


def variant_spec(variant) -> dict:
    """JSON description from which :func:`variant_from_spec` rebuilds the variant exactly."""
    spec = {"name": variant.name, "config": dataclasses.asdict(variant.config)}
    if isinstance(variant, TokenVariant):
        spec["num_bins"] = variant.num_bins
    return spec


def variant_from_spec(spec: Mapping[str, Any]):
    """The variant a stored spec describes. A config field it lacks was added after it was written and
    takes FlowHeadConfig's default, which is what heads had before (not the variant's newer
    default: a pi05 stored without ``subtasks`` is the phase-classifier head it was trained as)."""
    extra = {"num_bins": spec["num_bins"]} if "num_bins" in spec else {}
    stored = {f.name: f.default for f in dataclasses.fields(FlowHeadConfig)} | dict(spec["config"])
    return make_variant(spec["name"], **stored, **extra)


def _policy_like(variant) -> dict:
    c: FlowHeadConfig = variant.config
    return make_policy_params(
        variant,
        variant.init(jax.random.PRNGKey(0)),
        Normalizer.identity(c.state_dim),
        Normalizer.identity(c.action_dim),
    )


def save_policy(path, step: int, variant, head: Mapping[str, Any], meta: Mapping[str, Any]) -> pathlib.Path:
    """Write a policy checkpoint: ``head`` from make_policy_params, meta with the fields
    scene, image_size, wrist_size, backbone, replan_every (and any provenance).

    Replaces an earlier policy checkpoint at ``path``; refuses to overwrite anything else.
    """
    required = ("scene", "image_size", "wrist_size", "backbone", "replan_every")
    missing = [k for k in required if k not in meta]
    if missing:
        raise ValueError(f"save_policy: meta lacks {missing}; a policy checkpoint needs {list(required)}")
    full = {**meta, "kind": POLICY_KIND, "variant": variant_spec(variant), "action_space": ACTION_SPACE}
    path = pathlib.Path(path)
    if path.exists() and any(path.iterdir()):
        # A policy checkpoint is derived from the train state (a resumed or rerun training
        # rewrites it); anything else there is not ours to delete.
        read_policy_meta(path)
        shutil.rmtree(path)
    return ckpt.save(path, step, head, full, max_to_keep=1)


def resolve_checkpoint(checkpoint) -> pathlib.Path:
    """A run directory of finetune_flow_head.py means its policy checkpoint."""
    path = pathlib.Path(checkpoint)
    return path / POLICY_DIR if (path / POLICY_DIR).is_dir() else path


def read_policy_meta(checkpoint) -> tuple[dict, int, pathlib.Path]:
    """(meta, step, checkpoint dir) of a policy checkpoint; a clear error for anything else."""
    path = resolve_checkpoint(checkpoint)
    meta, step = ckpt.read_meta(path)
    if meta.get("kind") != POLICY_KIND:
        raise ckpt.CheckpointError(
            f"{path} is not a VLA policy checkpoint (kind {meta.get('kind')!r}, trainer "
            f"{meta.get('trainer')!r}); pass the run directory or <run>/{POLICY_DIR} written by "
            "experiments/finetune_flow_head.py"
        )
    return meta, step, path


def restore_policy(checkpoint, expect_variant: str | None = None):
    """-> (variant, head params, meta) of a policy checkpoint or a VLA policy artifact.

    ``expect_variant`` refuses a checkpoint of another variant (e.g. a pi0 head given to a pi05 run).
    """
    if (pathlib.Path(checkpoint) / ARTIFACT_META).is_file():  # the artifact directory itself
        return _restore_artifact(checkpoint, expect_variant)
    meta, step, path = read_policy_meta(checkpoint)
    name = meta["variant"]["name"]
    if expect_variant is not None and name != expect_variant:
        raise ckpt.CheckpointError(
            f"{path} holds a {name!r} head but this run is --variant {expect_variant}; pass --variant {name} "
            f"or a checkpoint trained as {expect_variant}"
        )
    variant = variant_from_spec(meta["variant"])
    head, meta, _ = ckpt.restore(path, like=_policy_like(variant), step=step)
    return variant, head, meta


def _restore_artifact(path, expect_variant: str | None):
    """restore_policy for a policy artifact (e.g. the shipped pretrained heads in checkpoints/)."""
    spec = read_spec(path)
    if spec.family not in ("pi0", "pi05", "openvla"):
        raise ckpt.CheckpointError(f"{spec.path} is a {spec.family!r} artifact, not a VLA head (pi0, pi05, openvla)")
    variant = variant_from_spec(spec.config["variant"])
    if expect_variant is not None and variant.name != expect_variant:
        raise ckpt.CheckpointError(
            f"{spec.path} holds a {variant.name!r} head but this run is --variant {expect_variant}; "
            f"pass --variant {variant.name}"
        )
    head = read_params(spec, jax.eval_shape(lambda: _policy_like(variant)))
    meta = {**spec.extra, **{k: v for k, v in spec.config.items() if k != "variant"}, "scene": spec.scene}
    return variant, head, meta


def image_sizes(meta: Mapping[str, Any]) -> dict[str, int]:
    return {"agent": int(meta["image_size"]), "wrist": int(meta["wrist_size"])}


def lockstep(stored: Mapping[str, Any]) -> bool:
    """Whether a stored policy (checkpoint meta or artifact config) replans in lockstep. Those stored
    before the key existed ran the select program their recorded replay rates come from."""
    return bool(stored.get("lockstep", False))


def vision_env(env, stored: Mapping[str, Any]) -> VisionEnv:
    """``env`` as the VisionEnv a stored policy needs (camera sizes, rendering only when it replans)."""
    if isinstance(env, VisionEnv):
        return env
    render_every = int(stored["replan_every"]) if lockstep(stored) else 1
    return VisionEnv(env, int(stored["image_size"]), int(stored["wrist_size"]), render_every,
                     head_cameras(variant_from_spec(stored["variant"])))


def extra_state(stored: Mapping[str, Any]) -> tuple[str, ...]:
    """The observations a stored policy's state carries beyond the cup's. Those stored before the key
    recorded only whether it carried the wrist force/torque (``wrist_force``)."""
    if "extra_state" in stored:
        return check_extra_state(stored["extra_state"])
    return ("force",) if stored.get("wrist_force", False) else ()


def stored_policy(variant, stored: Mapping[str, Any]) -> Policy:
    return make_vla_policy(variant, int(stored["replan_every"]), stored["backbone"], image_sizes(stored),
                           lockstep(stored), extra_state(stored))


def wrap_env(env, checkpoint) -> VisionEnv:
    """``env`` as the VisionEnv the checkpoint's policy needs (from its meta)."""
    return vision_env(env, read_policy_meta(checkpoint)[0])


def load_policy(env, checkpoint) -> tuple[Policy, dict]:
    """-> (Policy, params) for ``env`` (a VisionEnv; see wrap_env) from a policy checkpoint.

    Refuses a checkpoint trained on another scene or for another action space.
    """
    meta, _, path = read_policy_meta(checkpoint)
    scene = env.task.name
    if meta["scene"] != scene:
        raise ckpt.CheckpointError(
            f"{path} was trained on scene {meta['scene']!r}, not {scene!r}: evaluate it with --scene "
            f"{meta['scene']}, or adapt it first: python experiments/finetune_flow_head.py --scene {scene} "
            f"--variant {meta['variant']['name']} --from {path} --lora-rank 16"
        )
    if env.action_space != ACTION_SPACE:
        raise ValueError(
            f"VLA heads act in the {ACTION_SPACE!r} action space; the env uses {env.action_space!r}: "
            f"build it with make({scene!r}, action_space={ACTION_SPACE!r})"
        )
    variant, head, meta = restore_policy(path)
    return stored_policy(variant, meta), vla_params(head, env.task.instruction, meta["backbone"])


# -- the artifact families (pi0, pi05, openvla) ------------------------------------------------------
def artifact_config(variant, sizes: Mapping[str, int], backbone: str, replan_every: int, lockstep: bool,
                    extra_state: Sequence[str] = ()) -> dict:
    return {"variant": variant_spec(variant), "image_size": int(sizes["agent"]), "wrist_size": int(sizes["wrist"]),
            "backbone": backbone, "replan_every": int(replan_every), "lockstep": bool(lockstep),
            "extra_state": list(extra_state)}


def _build_artifact(config, env):
    variant = variant_from_spec(config["variant"])
    return stored_policy(variant, config), jax.eval_shape(lambda: _policy_like(variant))


def _deploy(head, config, env):
    # The backbone is frozen pretrained weights: not stored in the artifact, loaded by name.
    return vla_params(head, env.task.instruction, config["backbone"])


for _name in ("pi0", "pi05", "openvla"):
    register_family(Family(_name, ACTION_SPACE, _build_artifact, trainer=f"experiments/finetune_flow_head.py --variant {_name}",
                           deploy=_deploy, wrap_env=lambda config, env: vision_env(env, config)))


def export_artifact(checkpoint, out, command: str | None = None) -> pathlib.Path:
    """Write the policy artifact of a VLA policy checkpoint (a finetune_flow_head.py run or its policy/)."""
    from mjxbench.envs import make

    variant, head, meta = restore_policy(checkpoint)
    sizes = image_sizes(meta)
    env = VisionEnv(make(meta["scene"], action_space=ACTION_SPACE), sizes["agent"], sizes["wrist"],
                    cameras=head_cameras(variant))
    config = artifact_config(variant, sizes, meta["backbone"], int(meta["replan_every"]), lockstep(meta),
                             extra_state(meta))
    extra = {k: v for k, v in meta.items()
             if k not in ("kind", "variant", "history", "lockstep", "wrist_force", "extra_state")}
    return save_artifact(out, family=variant.name, params=head, config=config, env=env, command=command, extra=extra)
