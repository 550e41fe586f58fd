"""Hierarchical agent: a subgoal-discovery MLP over two phase-specific Q-networks.

High level (an MLP, trained by supervised learning on the demonstrations): from o_t it predicts
the phase (pickup vs installation) and both phases' subgoal poses: the grasp (the cup pose at
which the demonstrator switched the suction on) and the placement (the panel's final pose).
Low level: two Q-networks, one per phase, trained separately with the DQN imitation losses
(`mjxbench.agents.dqn`: own parameters, loss, optimizer state and demonstration data per
phase). Each sees o_t plus its subgoal relative to what it moves: the grasp relative to the cup
(cup pose by forward kinematics of q_t) for pickup, the placement relative to the panel for
installation. During a rollout the high level picks the phase at every step, so control hands
over from the pickup network to the installation network once the panel is held (and back if it
is dropped); a pickup transition that ends in the installation phase bootstraps from the
installation network.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mjxbench.agents.dqn import DQNConfig, Encoder, Trainer, make_trainer, normalizer_like, q_network, q_params_like, q_policy
from mjxbench.agents.dqn import artifact_config as dqn_artifact_config
from mjxbench.agents.mlp_bc import FitConfig, fit_seeds, make_fit
from mjxbench.agents.networks import MLP
from mjxbench.envs.controllers import JOINT_DELTA
from mjxbench.learn.demos import DemoSteps
from mjxbench.learn.normalize import Normalizer
from mjxbench.envs.rotations import quat_conj, quat_mul, quat_to_axis_angle
from mjxbench.policies.artifact import Family, register_family

PICKUP, INSTALL = 0, 1
PHASES = ("pickup", "installation")
_POS_SCALE = 10.0  # relative subgoal positions in decimetres: the same order as the standardised features


@dataclasses.dataclass(frozen=True)
class HRLConfig:
    subgoal_hidden: tuple[int, ...] = (256, 256)
    subgoal_fit: FitConfig = FitConfig(steps=2000)
    subgoal_weight: float = 1.0  # weight of the subgoal-pose MSE against the phase cross-entropy

    def __post_init__(self):
        if self.subgoal_weight < 0:
            raise ValueError(f"subgoal_weight={self.subgoal_weight} must be >= 0")


class HRLConsts(NamedTuple):
    """The frozen high level: its weights and normalisers (the Q-heads' encoder constants)."""

    obs_norm: Normalizer
    subgoal: Any
    goal_norm: Normalizer  # of the 14 subgoal numbers [grasp pose, placement pose]


def _canonical(quat):
    return quat * jnp.where(quat[..., :1] < 0, -1.0, 1.0)  # q and -q are one rotation: fix w >= 0


def goal_labels(steps: DemoSteps) -> np.ndarray:
    return np.asarray(jnp.concatenate([steps.grasp[:, :3], _canonical(steps.grasp[:, 3:]),
                                       steps.placed[:, :3], _canonical(steps.placed[:, 3:])], axis=1))


def subgoal_model(config: HRLConfig) -> MLP:
    return MLP(config.subgoal_hidden, 2 + 14)


def make_subgoal_fit(train: DemoSteps, val: DemoSteps, config: HRLConfig):
    """(fitter, train data, val data, obs normaliser, goal normaliser) of the high level."""
    obs_norm, goal_norm = Normalizer.fit(train.obs), Normalizer.fit(goal_labels(train))
    model = subgoal_model(config)

    def data(steps):
        return {"x": jnp.asarray(obs_norm.normalize(steps.obs)), "phase": jnp.asarray(steps.phase),
                "goal": jnp.asarray(goal_norm.normalize(goal_labels(steps)))}

    def loss(params, batch):
        out = model.apply(params, batch["x"])
        ce = optax.softmax_cross_entropy_with_integer_labels(out[:, :2], batch["phase"]).mean()
        mse = jnp.mean((out[:, 2:] - batch["goal"]) ** 2)
        pos_err = jnp.abs(goal_norm.unnormalize(out[:, 2:]) - goal_norm.unnormalize(batch["goal"]))[:, jnp.array([0, 1, 2, 7, 8, 9])]
        aux = {"phase_accuracy": jnp.mean(jnp.argmax(out[:, :2], -1) == batch["phase"]),
               "subgoal_pos_error": pos_err.mean()}
        return ce + config.subgoal_weight * mse, aux

    fitter = make_fit(model, loss, obs_norm.normalize(train.obs[0]), config.subgoal_fit)
    return fitter, data(train), data(val), obs_norm, goal_norm


def hrl_encoder(env, config: HRLConfig) -> Encoder:
    n = env.n_joints
    model = subgoal_model(config)
    size = 6 + 2 * n + 1 + 7 + 6

    def encode(c: HRLConsts, feat):
        x = c.obs_norm.normalize(feat)
        out = model.apply(c.subgoal, x)
        goals = c.goal_norm.unnormalize(out[2:]).reshape(2, 7)
        goal_quat = goals[:, 3:] / jnp.linalg.norm(goals[:, 3:], axis=1, keepdims=True)
        cup_pos, cup_quat = env.site_pose_at(feat[6 : 6 + n])
        obj_pos, obj_quat = feat[-7:-4], feat[-4:]

        def relative(goal_pos, goal_q, pos, quat):
            return jnp.concatenate([_POS_SCALE * (goal_pos - pos), quat_to_axis_angle(quat_mul(goal_q, quat_conj(quat)))])

        rel = jnp.stack([relative(goals[0, :3], goal_quat[0], cup_pos, cup_quat),
                         relative(goals[1, :3], goal_quat[1], obj_pos, obj_quat)])
        inputs = jnp.concatenate([jnp.broadcast_to(x, (2, x.shape[0])), rel], axis=1)
        return jnp.argmax(out[:2]).astype(jnp.int32), inputs

    return Encoder(2, size, encode)


class HRLAgent(NamedTuple):
    trainer: Trainer  # the two Q-heads' trainer (encoder = the frozen high level)
    subgoal_history: dict  # the high level's training curves {metric: (chunks,)}


def make_hrl(env, config: HRLConfig, dqn_config: DQNConfig, train: DemoSteps, val: DemoSteps, seed: int = 0) -> HRLAgent:
    """Fit the high level on the demonstrations' transitions, then build the two-head Q trainer on top of it."""
    train, val = train.transitions(), val.transitions()
    fitter, tr, va, obs_norm, goal_norm = make_subgoal_fit(train, val, config)
    state, history = fit_seeds(fitter, tr, va, [seed])
    consts = HRLConsts(obs_norm, jax.tree_util.tree_map(lambda a: a[0], state.params), goal_norm)
    trainer = make_trainer(env, dqn_config, train, val, encoder=hrl_encoder(env, config), consts=consts,
                           heads=lambda s: (s.phase, s.next_phase))
    curves = {k: np.asarray(v)[:, 0] for k, v in jax.device_get(history).items()}
    return HRLAgent(trainer, curves)


# -- the artifact family ---------------------------------------------------------------------------
def artifact_config(agent: HRLAgent, dqn_config: DQNConfig, config: HRLConfig) -> dict:
    return {**dqn_artifact_config(agent.trainer, dqn_config), "subgoal_hidden": list(config.subgoal_hidden)}


def _build_artifact(config, env):
    hrl_config = HRLConfig(subgoal_hidden=tuple(config["subgoal_hidden"]))
    net, encoder, f = q_network(config, env), hrl_encoder(env, hrl_config), int(config["features"])
    subgoal = jax.eval_shape(subgoal_model(hrl_config).init, jax.random.PRNGKey(0), jnp.zeros((1, f)))
    consts = HRLConsts(normalizer_like(f), subgoal, normalizer_like(14))
    return q_policy(env, net, encoder), q_params_like(net, encoder, consts)


register_family(Family("hrl", JOINT_DELTA, _build_artifact, trainer="experiments/train_dqn.py --agent hrl"))
