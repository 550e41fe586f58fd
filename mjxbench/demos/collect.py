"""Batched demonstration collection: expert rollouts in MJX, recorded into canonical episodes.

Rollout i of a collection uses the placement key ("demonstration", seed, i) (see
mjxbench.envs.placements: never one of the evaluator's test placements), so a collection is
reproducible and resumable by index. Each episode holds the actions in both action
spaces: the one the policy used, and the other derived from the recorded motion (joint_delta:
the largest joint move quantised to +/-step, suction changes first; ee_delta: the cup's pose
change scaled back to [-1, 1]). The policy's own action space records the expert's noiseless
intention (`expert.intended_action`): its noise perturbs what is executed, for coverage, never
the label. Episodes also store the suction state [command, attached] and the target pose.

Bit-reproducible for a fixed seed, batch_size and host device count on one machine (also when a
store resumes at another rollout index: an episode does not depend on its lane in the batch). Not
across batch layouts: another per-device batch vectorises differently; the rounding that changes
(1.5e-8 in the joints after one step; the cup quaternion, w = 0 at the start pose, may flip sign)
grows into other episodes (other discrete actions after ~90 steps). Across machines XLA:CPU
compiles for the host's ISA, so a store's checksum may differ there too.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import jax
import jax.numpy as jnp
import numpy as np

from mjxbench import programs
from mjxbench.demos.dataset import Episode
from mjxbench.demos.expert import intended_action, make_expert
from mjxbench.envs import controllers as ctl
from mjxbench.envs.placements import check_purpose, stream
from mjxbench.envs.rotations import quat_conj, quat_mul, quat_to_axis_angle
from mjxbench.eval.evaluator import make_rollout, rollout_keys
from mjxbench.policies.core import env_identity
from mjxbench.sharding import batch_sharding, check_cpu_batch, devices_for


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    seed: int = 0
    batch_size: int = 16  # rollouts per compiled program run
    max_steps: int | None = None  # defaults to the env's episode length
    image_size: int | None = None  # render agent-view and wrist RGB at this square size; None: no images
    wrist_size: int | None = None  # defaults to image_size
    require: str | None = "align"  # keep only episodes reaching this stage (None keeps all)
    purpose: str = "demonstration"  # placement stream (mjxbench.envs.placements)

    def __post_init__(self):
        check_purpose(self.purpose)
        if self.batch_size < 1:
            raise ValueError(f"batch_size={self.batch_size} must be >= 1.")
        if self.require not in (None, "pickup", "place", "align"):
            raise ValueError(f"require={self.require!r}; use None, 'pickup', 'place' or 'align'.")
        if self.image_size is not None and self.image_size < 8:
            raise ValueError(f"image_size={self.image_size} must be >= 8 pixels (or None for no images).")


def _image_observer(env, cfg: CollectConfig):
    if cfg.image_size is None:
        return None
    from mjxbench.envs.render import make_renderer

    agent = make_renderer(env.mj_model, "agentview", cfg.image_size, cfg.image_size)
    wrist_size = cfg.wrist_size or cfg.image_size
    wrist = make_renderer(env.mj_model, "wrist", wrist_size, wrist_size)
    # Sizes and colours from env.mjx_model: a task family's bound env carries its own task's.
    return lambda state: {"agent": agent(state.data, env.mjx_model)[0], "wrist": wrist(state.data, env.mjx_model)[0]}


def joint_delta_labels(env, joints: np.ndarray, suction_cmd: np.ndarray) -> np.ndarray:
    """Discrete actions explaining each recorded step (T,) from q (T+1, n) and suction (T+1,)."""
    n, step = env.n_joints, env.controller.joint_step
    dq = np.diff(joints[:, :n], axis=0)
    j = np.abs(dq).argmax(axis=1)
    move = 1 + 2 * j + (dq[np.arange(len(j)), j] < 0)
    labels = np.where(np.abs(dq[np.arange(len(j)), j]) >= step / 2, move, 0)
    turned_on = (suction_cmd[1:] > 0.5) & (suction_cmd[:-1] < 0.5)
    turned_off = (suction_cmd[1:] < 0.5) & (suction_cmd[:-1] > 0.5)
    labels = np.where(turned_on, ctl.suction_on_action(n), labels)
    labels = np.where(turned_off, ctl.suction_off_action(n), labels)
    return labels.astype(np.int32)


def ee_delta_labels(env, ee: np.ndarray, suction_cmd: np.ndarray) -> np.ndarray:
    """ee_delta actions (T, 7) explaining the cup's recorded motion ee (T+1, 7)."""
    c = env.controller
    dpos = np.diff(ee[:, :3], axis=0) / c.max_translation
    drot = np.asarray(quat_to_axis_angle(quat_mul(jnp.asarray(ee[1:, 3:]), quat_conj(jnp.asarray(ee[:-1, 3:])))))
    suction = np.where(suction_cmd[1:] > 0.5, 1.0, -1.0)[:, None]
    return np.clip(np.concatenate([dpos, drot / c.max_rotation, suction], axis=1), -1, 1).astype(np.float32)


class Collector:
    """Compiles the recorded batched rollout once; yields episodes by rollout index."""

    def __init__(self, env, policy=None, params=None, config: CollectConfig = CollectConfig()):
        self.env, self.config, self.params = env, config, params
        self.policy = policy if policy is not None else make_expert(env)
        self.max_steps = int(config.max_steps or env.episode_steps)
        rollout = make_rollout(
            env, self.policy, self.max_steps, record=True, observe=_image_observer(env, config), label=intended_action
        )
        # Rollouts are split across local devices (both CPU cores) when they divide the batch.
        check_cpu_batch(config.batch_size, devices_for(config.batch_size), "CollectConfig.batch_size")
        sharding = batch_sharding(devices_for(config.batch_size))
        env_id = env_identity(env)
        identity = None if env_id is None or self.policy.identity is None else (
            env_id, self.policy.identity, self.max_steps, config.image_size, config.wrist_size)
        self._run = programs.jit(rollout, name="collect", identity=identity, in_shardings=(None, sharding),
                                 out_shardings=sharding)

    def batch(self, start: int) -> list[tuple[int, Episode | None]]:
        """Rollouts start .. start+batch_size-1 as (index, episode or None when it failed `require`)."""
        idx = np.arange(start, start + self.config.batch_size)
        outcome, traj = jax.device_get(self._run(self.params, rollout_keys(self.config.seed, idx, self.config.purpose)))
        return [
            (int(i), episode_from_batch(self.env, self.config, self.max_steps, b, int(i), outcome, traj))
            for b, i in enumerate(idx)
        ]

    def episodes(self, n: int, start: int = 0, max_attempts: int | None = None) -> Iterator[Episode]:
        """Yield `n` episodes meeting `require`, trying rollout indices from `start` on."""
        limit = max_attempts if max_attempts is not None else max(4 * n, n + 64)
        made, tried, index = 0, 0, start
        while made < n:
            if tried >= limit:
                raise RuntimeError(
                    f"only {made} of {n} rollouts reached {self.config.require!r} in {tried} attempts; "
                    "the policy is failing — check it, or pass require=None to keep failures."
                )
            for _, ep in self.batch(index):
                tried += 1
                if ep is not None and made < n:
                    made += 1
                    yield ep
            index += self.config.batch_size


def episode_from_batch(env, cfg: CollectConfig, max_steps: int, b: int, index: int, outcome, traj) -> Episode | None:
    """Rollout `b` of a recorded batch (`outcome`, `traj` on the host) of `env` as an Episode.

    None when it failed `cfg.require`. `index` is its rollout index, stored as the episode's seed.
    """
    req = cfg.require
    if req is not None and not outcome[req][b]:
        return None
    length = int(outcome["episode_length"][b])
    take = lambda x: np.asarray(x[b])  # noqa: E731
    obs = {k: take(v) for k, v in traj["obs"].items()}
    t = slice(0, length)
    # Observations 0..length (the state after each step); past the scan's end the last repeats.
    after = lambda x: np.concatenate([x[t], x[min(length, max_steps - 1)][None]])  # noqa: E731
    joints_next, ee_next, suction_next = after(obs["joints"]), after(obs["ee"]), after(obs["suction"][:, 0])
    action = take(traj["label"])[t]
    if env.action_space == ctl.EE_DELTA:
        ee_actions, joint_actions = action, joint_delta_labels(env, joints_next, suction_next)
    else:
        joint_actions, ee_actions = action, ee_delta_labels(env, ee_next, suction_next)
    arrays = {
        "obs/force": obs["force"][t],
        "obs/joints": obs["joints"][t],
        "obs/object": obs["object"][t],
        "obs/ee": obs["ee"][t],
        "obs/suction": obs["suction"][t],
        "obs/target": obs["target"][t],
        "action/joint_delta": joint_actions,
        "action/ee_delta": ee_actions,
        **{f"stage/{s}": take(traj["metrics"][s])[t] > 0 for s in ("pickup", "place", "align")},
    }
    if "observed" in traj:
        arrays["images/agent"] = take(traj["observed"]["agent"])[t]
        arrays["images/wrist"] = take(traj["observed"]["wrist"])[t]
    return Episode(
        arrays=arrays,
        instruction=env.task.instruction,
        scene=env.task.name,
        seed=index,
        success={s: bool(outcome[s][b]) for s in ("pickup", "place", "align")},
        n_joints=env.n_joints,
        scene_config=scene_config(env, cfg),
    )


def scene_config(env, cfg: CollectConfig) -> dict:
    return {
        "scene": env.task.name,
        "action_space": env.action_space,
        "ctrl_dt": env.task.ctrl_dt,
        "max_steps": int(cfg.max_steps or env.episode_steps),
        "seed": cfg.seed,
        "stream": stream(cfg.purpose, cfg.seed),
        "image_size": cfg.image_size,
        "perturbation": dataclasses.asdict(env.perturbation),
        "tolerances": dataclasses.asdict(env.task.tolerances),
    }


def collect_episodes(env, n: int, seed: int = 0, policy=None, params=None, **config) -> list[Episode]:
    """`n` expert (or `policy`) episodes of `env` in memory; `config` are CollectConfig fields."""
    collector = Collector(env, policy, params, CollectConfig(seed=seed, **config))
    return list(collector.episodes(n))
