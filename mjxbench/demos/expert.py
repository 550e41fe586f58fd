"""Scripted expert: a closed-loop waypoint plan over the observed piece and target poses.

Phases: approach above the piece, touch, suction on, lift, transport to a pre-place pose offset
along the target fixture's approach axis (straight down onto the stand; down the channel axis of
the tilted frame), place/insert, release, retreat. Waypoints are recomputed every step from the
observation, so the plan follows the perturbed poses. The cup pose that puts the piece at a
desired pose uses the grasp measured at attachment, so an off-centre grasp still places exactly.

It is a `Policy` (carry = phase and grasp), runs batched under vmap/scan, and drives either action
space: ee_delta directly, joint_delta by quantising the IK step to one joint's +/-0.1 rad move.
Optional noise (per-step action noise, more of it while carrying the piece, per-episode waypoint
jitter) gives datasets variety and shows the corrections a learner needs. It
perturbs only what is executed: the carry's `label` is the action the noiseless expert intends
from the same observation and phase (no action noise, the un-jittered pre-place waypoint), which
is what demonstrations record as the action label (mjxbench.demos.collect).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjxbench.envs import controllers as ctl
from mjxbench.envs.rotations import quat_angle, quat_conj, quat_mul, quat_to_mat
from mjxbench.policies import Policy
from mjxbench.policies.core import identity_of
from mjxbench.scenes.template import _euler_to_quat

APPROACH, DESCEND, LIFT, PREPLACE, PLACE, RELEASE, RETREAT = range(7)
PHASE_NAMES = ("approach", "descend", "lift", "preplace", "place", "release", "retreat")
# The cup's z points into the face it holds: 180 degrees about x from the piece frame.
_FLIP_X = jnp.array([0.0, 1.0, 0.0, 0.0])
_FLIP_Z = jnp.array([0.0, 0.0, 0.0, 1.0])


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    hover: float = 0.08  # m above the face before descending
    lift: float = 0.25  # m the piece rises before transport
    preplace: float = 0.10  # m back along the approach axis before the final move
    place_clearance: float = 0.004  # m short of the target when releasing
    retreat: float = 0.10  # m back along the tool axis after release
    gain: float = 1.0
    max_speed: float = 0.6  # fraction of the action range used for translation
    action_noise: float = 0.0  # std of Gaussian noise added to ee_delta actions
    # Extra std of that noise while the piece is carried (lift, transport) and is farther than
    # `quiet_radius` m from the target: demonstrations then show the corrections from the
    # deviations a learner makes on the way (DART-style, labels stay clean); the last stretch is
    # quiet so the expert still meets its tight pre-place tolerances.
    carry_noise: float = 0.0
    quiet_radius: float = 0.15
    waypoint_jitter: float = 0.0  # m, per-episode uniform offset of the pre-place waypoint
    release_steps: int = 4
    # Scale of the pre-place gate: the position and orientation tolerances within which the stand-off
    # pose counts as reached and the insertion starts (ee_delta: 1 cm and 0.03 rad at 1). Short of the
    # gate the label is the small correction towards the stand-off. A cloned policy a few degrees off
    # there imitates that near-zero correction and holds the panel until the episode ends: every ground
    # failure of the label MLP did so (benchmarks/RESULTS.md, session 15). At 3 the label points into
    # the insertion from 3 cm and 0.09 rad out, and the expert still aligns on 100 of 100 ground test placements.
    preplace_gate: float = 1.0

    def __post_init__(self):
        if not self.preplace_gate > 0:
            raise ValueError(f"preplace_gate={self.preplace_gate} must be > 0 (1: the original 1 cm / 0.03 rad gate)")


class ExpertCarry(NamedTuple):
    phase: jax.Array
    timer: jax.Array
    grasp_pos: jax.Array  # cup position in the piece frame at attachment
    grasp_quat: jax.Array  # cup orientation in the piece frame at attachment
    lift_pos: jax.Array  # cup position to lift to
    retreat_pos: jax.Array
    jitter: jax.Array
    q_cmd: jax.Array  # joint_delta: the servo targets this expert has commanded
    stuck: jax.Array  # joint_delta: no single 0.1 rad move brings the cup closer to the waypoint
    label: jax.Array  # the last apply's noiseless intention (joint_delta: its action; no noise there)


# Phase-completion tolerances: (approach pos, approach rot, lift pos, preplace pos, preplace rot,
# place pos, place rot, depth pressed into the face, face gap that switches suction on).
# joint_delta moves on a 0.1 rad lattice, so its waypoints are only reachable to a few cm.
_FINE = (0.01, 0.05, 0.02, 0.01, 0.03, 0.006, 0.03, 0.004, 0.012)
_COARSE = (0.03, 0.2, 0.05, 0.03, 0.12, 0.02, 0.08, 0.02, 0.015)
# Weight of orientation error against position error (m per rad) when ranking joint moves.
_ROT_WEIGHT = 0.15


def _frame_apply(pos, quat, local_pos, local_quat):
    return pos + quat_to_mat(quat) @ local_pos, quat_mul(quat, local_quat)


def make_expert(env, cfg: ExpertConfig = ExpertConfig()) -> Policy:
    task = env.task
    half = env.piece_half
    # The target fixture's z axis expressed in the target piece frame: the approach direction.
    piece_in_fixture = _euler_to_quat(task.target.piece_euler)
    rot = np.zeros(9)
    import mujoco

    mujoco.mju_quat2Mat(rot, piece_in_fixture)
    approach_local = jnp.asarray(rot.reshape(3, 3).T @ np.array([0.0, 0.0, 1.0]))

    def default_grasp(obs):
        """Cup at the centre of the +z face, turned whichever way of the two symmetric ones is nearer."""
        piece_quat = obs["object"][3:]
        options = jnp.stack([_FLIP_X, quat_mul(_FLIP_Z, _FLIP_X)])
        world = jax.vmap(lambda q: quat_mul(piece_quat, q))(options)
        nearest = jnp.argmin(jax.vmap(lambda q: quat_angle(q, obs["ee"][3:]))(world))
        return jnp.array([0.0, 0.0, half[2]]), options[nearest]

    def init(params, obs, key):
        gpos, gquat = default_grasp(obs)
        jitter = jax.random.uniform(key, (3,), minval=-1.0, maxval=1.0) * cfg.waypoint_jitter
        zero3 = jnp.zeros(3)
        label = jnp.zeros(7) if env.action_space == ctl.EE_DELTA else jnp.zeros((), jnp.int32)
        return ExpertCarry(
            jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), gpos, gquat, zero3, zero3, jitter,
            obs["joints"][: env.n_joints], jnp.zeros((), bool), label,
        )

    coarse = env.action_space == ctl.JOINT_DELTA
    (approach_pos, approach_rot, lift_pos, pre_pos, pre_rot, place_pos, place_rot, press, suction_gap) = (
        _COARSE if coarse else _FINE
    )
    pre_pos, pre_rot = pre_pos * cfg.preplace_gate, pre_rot * cfg.preplace_gate

    def plan(obs, carry: ExpertCarry):
        """-> (desired cup pos, its noiseless version, desired cup quat, suction command, next carry)."""
        piece_pos, piece_quat = obs["object"][:3], obs["object"][3:]
        target_pos, target_quat = obs["target"][:3], obs["target"][3:]
        ee_pos, ee_quat = obs["ee"][:3], obs["ee"][3:]
        attached = obs["suction"][1] > 0.5
        phase, timer = carry.phase, carry.timer

        # Before attachment, keep re-deriving the grasp from the (possibly moving) piece.
        gpos, gquat = default_grasp(obs)
        gpos = jnp.where(phase <= DESCEND, gpos, carry.grasp_pos)
        gquat = jnp.where(phase <= DESCEND, gquat, carry.grasp_quat)
        grasp_world_pos, grasp_world_quat = _frame_apply(piece_pos, piece_quat, gpos, gquat)
        normal = quat_to_mat(piece_quat)[:, 2]
        approach = quat_to_mat(target_quat) @ approach_local

        def cup_for_piece(pos, quat):
            return _frame_apply(pos, quat, carry.grasp_pos, carry.grasp_quat)

        def waypoints(jitter):
            return jnp.stack(
                [
                    grasp_world_pos + cfg.hover * normal,
                    grasp_world_pos - press * normal,
                    carry.lift_pos,
                    cup_for_piece(target_pos + cfg.preplace * approach + jitter, target_quat)[0],
                    cup_for_piece(target_pos + cfg.place_clearance * approach, target_quat)[0],
                    ee_pos,
                    carry.retreat_pos,
                ]
            )

        waypoints_pos = waypoints(carry.jitter)
        place_quat = cup_for_piece(target_pos, target_quat)[1]
        waypoints_quat = jnp.stack(
            [grasp_world_quat, grasp_world_quat, ee_quat, place_quat, place_quat, ee_quat, ee_quat]
        )
        want_pos, want_quat = waypoints_pos[phase], waypoints_quat[phase]
        clean_pos = waypoints(jnp.zeros(3))[phase]
        pos_err = jnp.linalg.norm(want_pos - ee_pos)
        rot_err = quat_angle(want_quat, ee_quat)

        # Phase transitions.
        stuck = carry.stuck & coarse
        reached = {
            APPROACH: (pos_err < approach_pos) & (rot_err < approach_rot) | stuck,
            DESCEND: attached,
            LIFT: (pos_err < lift_pos) | stuck,
            PREPLACE: (pos_err < pre_pos) & (rot_err < pre_rot) | stuck,
            PLACE: (pos_err < place_pos) & (rot_err < place_rot) | stuck,
            RELEASE: (timer >= cfg.release_steps) & ~attached,
            RETREAT: jnp.zeros((), bool),
        }
        advance = jnp.stack([reached[i] for i in range(7)])[phase]
        next_phase = jnp.where(advance, jnp.minimum(phase + 1, RETREAT), phase)
        # Measure the grasp the moment the piece is attached, and fix the lift/retreat waypoints.
        measured_pos = quat_to_mat(piece_quat).T @ (ee_pos - piece_pos)
        measured_quat = quat_mul(quat_conj(piece_quat), ee_quat)
        just_attached = (phase == DESCEND) & advance
        new_carry = ExpertCarry(
            phase=next_phase,
            timer=jnp.where(advance, 0, timer + 1),
            grasp_pos=jnp.where(just_attached, measured_pos, carry.grasp_pos),
            grasp_quat=jnp.where(just_attached, measured_quat, carry.grasp_quat),
            lift_pos=jnp.where(just_attached, ee_pos + jnp.array([0.0, 0.0, cfg.lift]), carry.lift_pos),
            retreat_pos=jnp.where(
                (phase == PLACE) & advance,
                ee_pos - cfg.retreat * quat_to_mat(ee_quat)[:, 2],
                carry.retreat_pos,
            ),
            jitter=carry.jitter,
            q_cmd=carry.q_cmd,
            stuck=jnp.where(advance, False, carry.stuck),
            label=carry.label,
        )
        face_gap = jnp.dot(ee_pos - piece_pos, normal) - half[2]
        suction = (phase == DESCEND) & (face_gap < suction_gap) | ((phase >= LIFT) & (phase <= PLACE))
        suction = suction | (attached & (phase == DESCEND))
        return want_pos, clean_pos, want_quat, suction, new_carry

    def ee_action(obs, want_pos, want_quat, suction):
        err = env.ee_pose_error(obs, want_pos, want_quat)
        c = env.controller
        trans = jnp.clip(cfg.gain * err[:3] / c.max_translation, -cfg.max_speed, cfg.max_speed)
        rot = jnp.clip(cfg.gain * err[3:] / c.max_rotation, -1.0, 1.0)
        return jnp.concatenate([trans, rot, jnp.where(suction, 1.0, -1.0)[None]])

    if env.action_space == ctl.EE_DELTA:

        def apply(params, obs, carry, key):
            far = jnp.linalg.norm(obs["object"][:3] - obs["target"][:3]) > cfg.quiet_radius
            carrying = ((carry.phase == LIFT) | (carry.phase == PREPLACE)) & far
            want_pos, clean_pos, want_quat, suction, carry = plan(obs, carry)
            action = ee_action(obs, want_pos, want_quat, suction)
            std = jnp.where(carrying, np.hypot(cfg.action_noise, cfg.carry_noise), cfg.action_noise)
            noise = std * jax.random.normal(key, (7,)).at[6].set(0.0)
            label = ee_action(obs, clean_pos, want_quat, suction)
            return jnp.clip(action + noise, -1.0, 1.0), carry._replace(label=label)

    else:
        n = env.n_joints

        table = jnp.asarray(ctl.joint_delta_table(n, env.controller.joint_step))[: 1 + 2 * n]
        limits = env.joint_limits

        def apply(params, obs, carry, key):
            """Two-move lookahead on the joint lattice; executes the first move of the best pair.

            Single joint moves cannot descend straight down (each also turns the cup), so ranking
            pairs of moves avoids the lattice's shallow local minima.
            """
            # No action noise here; the waypoint jitter is part of the executed lattice plan.
            want_pos, _, want_quat, suction, carry = plan(obs, carry)
            pairs = table[:, None, :] + table[None, :, :]
            candidates = jnp.clip(carry.q_cmd + pairs.reshape(-1, n), limits[:, 0], limits[:, 1])
            pos, quat = jax.vmap(env.site_pose_at)(candidates)
            # Near the face only position matters; the grasp orientation was fixed on approach.
            rot_weight = jnp.where((carry.phase == DESCEND) | (carry.phase == LIFT), 0.02, _ROT_WEIGHT)
            score = jnp.linalg.norm(pos - want_pos, axis=1) + rot_weight * jax.vmap(
                lambda q: quat_angle(q, want_quat)
            )(quat)
            best = jnp.argmin(score.reshape(len(table), len(table)).min(axis=1))
            first = jnp.clip(carry.q_cmd + table[best], limits[:, 0], limits[:, 1])
            commanded = obs["suction"][0] > 0.5
            switch = suction != commanded
            suction_action = jnp.where(suction, ctl.suction_on_action(n), ctl.suction_off_action(n))
            action = jnp.where(switch, suction_action, best)
            carry = carry._replace(
                q_cmd=jnp.where(switch, carry.q_cmd, first),
                stuck=~switch & (best == 0),
                label=action.astype(jnp.int32),
            )
            return action.astype(jnp.int32), carry

    return Policy(init=init, apply=apply, identity=identity_of("expert", env, cfg))


def intended_action(carry, action: jax.Array) -> jax.Array:
    """The action label of a step: the expert's noiseless intention, else the executed action."""
    return carry.label if isinstance(carry, ExpertCarry) else action
