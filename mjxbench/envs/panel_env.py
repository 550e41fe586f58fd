"""The panel-installation environment: pure-functional MJX reset/step over a State pytree.

Conforms to `brax.envs.base.Env`, so Brax's wrappers (vmap, episode, auto-reset) and trainers run
on it. A seed fully determines an episode: perturbations are sampled from the reset key.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjxbench.envs._mjx import contacts, efc_force, mjx  # before brax, which imports MJX too

from brax.envs import base as brax_base  # noqa: E402
from flax import struct  # noqa: E402

from mjxbench import programs
from mjxbench.envs import controllers as ctl
from mjxbench.envs import success
from mjxbench.envs.rotations import mat_to_quat, quat_conj, quat_mul, quat_to_axis_angle, yaw_quat
from mjxbench.scenes.template import (
    PERTURBATIONS,
    InstallationTask,
    PerturbationConfig,
    _site_world_pose,
    compile_task,
)
from mjxbench.scenes.physics import PhysicsConfig, as_physics
from mjxbench.scenes.registry import get_task

OBS_KEYS = ("force", "joints", "object", "ee", "target", "suction")
# Brax's and MuJoCo Playground's network factories read one flat vector, `obs["state"]` by default
# (`obs_key="state"`): the named parts above concatenated in this order, 6 + 2n + 7 + 7 + 7 + 2 wide.
STATE_KEY = "state"


@struct.dataclass
class State(brax_base.State):
    """brax's State (pipeline_state, obs, reward, done, metrics, info); `data` names the MJX data."""

    @property
    def data(self) -> mjx.Data:
        return self.pipeline_state


def _as_perturbation(value) -> PerturbationConfig:
    if isinstance(value, PerturbationConfig):
        return value
    if isinstance(value, str):
        if value not in PERTURBATIONS:
            raise ValueError(
                f"unknown perturbation {value!r}; use one of {sorted(PERTURBATIONS)} or a "
                "PerturbationConfig."
            )
        return PERTURBATIONS[value]
    if isinstance(value, dict):
        return PerturbationConfig(**value)
    raise TypeError(f"perturbation={value!r} must be a name, a dict or a PerturbationConfig.")


class PanelEnv(brax_base.Env):
    def __init__(
        self,
        task: InstallationTask,
        action_space: str = ctl.EE_DELTA,
        perturbation: str | PerturbationConfig | dict | None = None,
        controller: ctl.ControllerConfig = ctl.ControllerConfig(),
        episode_steps: int | None = None,
    ):
        if action_space not in ctl.ACTION_SPACES:
            raise ValueError(f"unknown action_space {action_space!r}; use one of {ctl.ACTION_SPACES}.")
        if episode_steps is not None and episode_steps < 1:
            raise ValueError(f"episode_steps={episode_steps} must be >= 1.")
        self.task = task
        self.action_space = action_space
        self.perturbation = _as_perturbation(task.perturbation if perturbation is None else perturbation)
        self.controller = controller
        self.episode_steps = int(episode_steps or task.episode_steps)
        self.mj_model = compile_task(task)
        self.mjx_model = mjx.put_model(self.mj_model)
        m = self.mj_model
        self.n_joints = task.arm.n_joints
        self.joint_limits = jnp.asarray(m.jnt_range[: self.n_joints], jnp.float32)
        self._piece_body = m.body("piece").id
        self._cup_body = m.body("suction_cup").id
        self._cup_site = m.site("cup").id
        self._target_site = m.site(f"{task.target.name}_piece_site").id
        self._target_mocap = int(m.body_mocapid[m.body(task.target.name).id])
        self._piece_qpos = int(m.jnt_qposadr[m.joint("piece_free").id])
        self._piece_dof = int(m.jnt_dofadr[m.joint("piece_free").id])
        self._piece_geom = m.geom("piece_geom").id
        # An array attribute, not task.piece.size, so a task family can pass it as data.
        self.piece_half = jnp.asarray(task.piece.size, jnp.float32)
        self._weld = m.equality("suction").id
        self._force_adr = int(m.sensor_adr[m.sensor("wrist_force").id])
        self._torque_adr = int(m.sensor_adr[m.sensor("wrist_torque").id])
        # MuJoCo may swap a pair's geoms when compiling: take whichever side is not the piece.
        target_pairs = [i for i in range(m.npair) if m.pair(i).name.startswith("target_")]
        self._target_geoms = np.array(
            [g for i in target_pairs for g in (m.pair_geom1[i], m.pair_geom2[i]) if g != self._piece_geom]
        )
        source_pos, source_quat = _site_world_pose(task.source)
        self._piece_start = (jnp.asarray(source_pos), jnp.asarray(source_quat))
        self._target_mocap0 = (
            jnp.asarray(m.body_pos[m.body(task.target.name).id]),
            jnp.asarray(m.body_quat[m.body(task.target.name).id]),
        )
        self._joint_table = jnp.asarray(ctl.joint_delta_table(self.n_joints, controller.joint_step))
        key_id = m.key("home").id
        d0 = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d0, key_id)
        mujoco.mj_forward(m, d0)
        self._data0 = mjx.put_data(m, d0)
        self._base_eq_data = jnp.asarray(m.eq_data)
        self._randomise_model = self.perturbation.friction_scale > 0 or self.perturbation.mass_scale > 0

    @property
    def identity(self) -> str:
        """Everything this env's reset and step close over, for `mjxbench.programs`."""
        return programs.fingerprint("PanelEnv", self.task, self.action_space, self.perturbation, self.controller,
                                    self.episode_steps)

    # -- brax.envs.base.Env interface -------------------------------------------------------------
    @property
    def observation_size(self):
        return {k: v.shape for k, v in jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs.items()}

    @property
    def action_size(self) -> int:
        """Continuous action dimension (ee_delta) or the number of discrete actions (joint_delta)."""
        return self.num_actions if self.action_space == ctl.JOINT_DELTA else 7

    @property
    def num_actions(self) -> int:
        return ctl.num_discrete_actions(self.n_joints)

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return self.task.ctrl_dt

    # -- reset ------------------------------------------------------------------------------------
    def reset(self, rng: jax.Array, magnitude=None) -> State:
        """`magnitude` scales every half-range of the perturbation (None: as configured, 0: the
        fixed placement); it may be traced, so one compiled program sweeps it
        (mjxbench.bench.robustness). The same key gives the same unit draws at every magnitude.
        Friction and mass scales are clipped to stay positive beyond magnitude 1. None leaves the
        program exactly as without the argument (same numbers, same compilation-cache entries)."""
        p = self.perturbation
        k_piece, k_target, k_model, k_next = jax.random.split(rng, 4)

        def draw(key, n):
            unit = jax.random.uniform(key, (n,), minval=-1.0, maxval=1.0)
            return unit if magnitude is None else magnitude * unit

        u = draw(k_piece, 3)
        pos0, quat0 = self._piece_start
        piece_pos = pos0 + jnp.array([u[0] * p.piece_xy[0], u[1] * p.piece_xy[1], 0.0])
        piece_quat = quat_mul(yaw_quat(u[2] * p.piece_yaw), quat0)
        v = draw(k_target, 3)
        mocap_pos0, mocap_quat0 = self._target_mocap0
        mocap_pos = mocap_pos0 + jnp.array([v[0] * p.target_xy[0], v[1] * p.target_xy[1], 0.0])
        mocap_quat = quat_mul(yaw_quat(v[2] * p.target_yaw), mocap_quat0)
        w = draw(k_model, 2)
        model_scale = jnp.array([1.0 + w[0] * p.friction_scale, 1.0 + w[1] * p.mass_scale])
        if magnitude is not None:
            model_scale = jnp.maximum(model_scale, 0.05)

        d = self._data0
        qpos = d.qpos.at[self._piece_qpos : self._piece_qpos + 3].set(piece_pos)
        qpos = qpos.at[self._piece_qpos + 3 : self._piece_qpos + 7].set(piece_quat)
        d = d.replace(
            qpos=qpos,
            qvel=jnp.zeros_like(d.qvel),
            mocap_pos=d.mocap_pos.at[self._target_mocap].set(mocap_pos),
            mocap_quat=d.mocap_quat.at[self._target_mocap].set(mocap_quat),
            eq_active=jnp.zeros_like(d.eq_active),
        )
        d = self._pose_only_forward(self._model(self._base_eq_data, model_scale), d)
        info = {
            "rng": k_next,
            "step": jnp.zeros((), jnp.int32),
            "q_target": d.qpos[: self.n_joints],
            "suction_cmd": jnp.zeros((), bool),
            "attached": jnp.zeros((), bool),
            "eq_data": self._base_eq_data,
            "model_scale": model_scale,
            "piece_start_z": piece_pos[2],
        }
        zero = jnp.zeros(())
        metrics = {
            "pickup": zero,
            "place": zero,
            "align": zero,
            "distance": zero,
            "peak_force": zero,
            "unstable": zero,
        }
        metrics["distance"] = self._distance(d, info["attached"])
        return State(d, self._obs(d, info), -metrics["distance"], zero, metrics, info)

    # -- step -------------------------------------------------------------------------------------
    def step(self, state: State, action: jax.Array) -> State:
        action = self._check_action(action)
        info = dict(state.info)
        d = state.pipeline_state
        q = d.qpos[: self.n_joints]
        if self.action_space == ctl.JOINT_DELTA:
            dq, suction_cmd = ctl.decode_joint_delta(action, self._joint_table, info["suction_cmd"])
        else:
            twist, suction_cmd = ctl.decode_ee_delta(action, self.controller)
            dq = ctl.dls_joint_step(self._site_jacobian(d), twist, self.controller.ik_damping)
        q_target = ctl.servo_target(
            q, info["q_target"], dq, self.joint_limits, self.controller.max_target_lead
        )

        touching = self._touching(d)
        attach_now = suction_cmd & ~info["attached"] & touching
        attached = suction_cmd & (info["attached"] | touching)
        eq_data = jnp.where(attach_now, self._weld_data_now(d), info["eq_data"])
        d = d.replace(eq_active=d.eq_active.at[self._weld].set(attached), ctrl=q_target)
        model = self._model(eq_data, info["model_scale"])

        def substep(_, data):
            return mjx.step(model, data)

        new_d = jax.lax.fori_loop(0, self.task.n_substeps, substep, d)
        # A diverged environment is frozen at its last finite state and flagged, so it can neither
        # spread NaNs into batched statistics nor be mistaken for a success.
        finite = jnp.all(jnp.isfinite(new_d.qpos)) & jnp.all(jnp.isfinite(new_d.qvel))
        finite &= jnp.all(jnp.abs(new_d.qvel) < 1e3)
        new_d = jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new_d, d)

        info.update(
            step=info["step"] + 1,
            q_target=q_target,
            suction_cmd=suction_cmd,
            attached=attached,
            eq_data=eq_data,
        )
        metrics = dict(state.metrics)
        stages = success.stages(
            self._piece_state(new_d, info),
            *self._target_pose(new_d),
            success.Stages(metrics["pickup"] > 0, metrics["place"] > 0, metrics["align"] > 0),
            self.task.tolerances,
            self.task.symmetric_yaw,
        )
        unstable = (metrics["unstable"] > 0) | ~finite
        distance = self._distance(new_d, attached)
        metrics.update(
            pickup=stages.pickup.astype(jnp.float32),
            place=stages.place.astype(jnp.float32),
            align=stages.align.astype(jnp.float32),
            distance=distance,
            peak_force=jnp.maximum(metrics["peak_force"], self.installation_force(model, new_d)),
            unstable=unstable.astype(jnp.float32),
        )
        done = (info["step"] >= self.episode_steps) | unstable
        return state.replace(
            pipeline_state=new_d,
            obs=self._obs(new_d, info),
            reward=-distance,
            done=done.astype(jnp.float32),
            metrics=metrics,
            info=info,
        )

    # -- pieces -----------------------------------------------------------------------------------
    def _check_action(self, action) -> jax.Array:
        action = jnp.asarray(action)
        if self.action_space == ctl.JOINT_DELTA:
            if action.shape != () or not jnp.issubdtype(action.dtype, jnp.integer):
                continuous = " Continuous-action trainers (Brax's PPO/SAC) need action_space='ee_delta'." * bool(
                    jnp.issubdtype(action.dtype, jnp.floating))
                raise ValueError(
                    f"joint_delta actions are scalar integer indices in [0, {self.num_actions}); got "
                    f"shape {action.shape} dtype {action.dtype}. Batch with jax.vmap, not by shape.{continuous}"
                )
            if not isinstance(action, jax.core.Tracer) and not 0 <= int(action) < self.num_actions:
                raise ValueError(
                    f"joint_delta action {int(action)} is out of range [0, {self.num_actions})."
                )
            return action
        if action.shape != (7,) or not jnp.issubdtype(action.dtype, jnp.floating):
            raise ValueError(
                "ee_delta actions are float vectors [dx, dy, dz, drx, dry, drz, suction] of shape (7,); "
                f"got shape {action.shape} dtype {action.dtype}."
            )
        return action

    def _model(self, eq_data, model_scale) -> mjx.Model:
        model = self.mjx_model.replace(eq_data=eq_data)
        if self._randomise_model:
            m = self.mjx_model
            model = model.replace(
                geom_friction=m.geom_friction.at[self._piece_geom, 0].multiply(model_scale[0]),
                body_mass=m.body_mass.at[self._piece_body].multiply(model_scale[1]),
            )
        return model

    @staticmethod
    def _pose_only_forward(model: mjx.Model, d: mjx.Data) -> mjx.Data:
        """Everything reset's observation and the first step read, without dynamics or contacts.

        The first `mjx.step` recomputes contacts, constraints and forces from qpos/qvel anyway,
        and at rest, away from the cup, the wrist force/torque sensor reads what it reads at the
        home keyframe (kept from `_data0`). A full `mjx.forward` here compiled collision and the
        solver a second time into every program that resets (half the compile of a rollout).
        """
        d = mjx.kinematics(model, d)
        d = mjx.com_pos(model, d)
        return mjx.camlight(model, d)

    def _site_jacobian(self, d: mjx.Data) -> jnp.ndarray:
        jacp, jacr = mjx.jac(self.mjx_model, d, d.site_xpos[self._cup_site], self._cup_body)
        return jnp.concatenate([jacp.T, jacr.T])[:, : self.n_joints]

    def site_pose_at(self, q: jax.Array) -> tuple[jnp.ndarray, jnp.ndarray]:
        """The cup site's world (pos, quat) at arm configuration q (forward kinematics, for planners)."""
        d = self._data0.replace(qpos=self._data0.qpos.at[: self.n_joints].set(q))
        d = mjx.kinematics(self.mjx_model, d)
        return d.site_xpos[self._cup_site], mat_to_quat(d.site_xmat[self._cup_site])

    def _touching(self, d: mjx.Data) -> jnp.ndarray:
        return success.touching(d.site_xpos[self._cup_site], d.xpos[self._piece_body], d.xmat[self._piece_body],
                                self.piece_half, self.task.tolerances.touch_distance)

    def _weld_data_now(self, d: mjx.Data) -> jnp.ndarray:
        """Weld parameters holding the piece exactly where it is relative to the cup (no jump)."""
        cup_rot = d.xmat[self._cup_body]
        relpos = cup_rot.T @ (d.xpos[self._piece_body] - d.xpos[self._cup_body])
        relquat = quat_mul(quat_conj(d.xquat[self._cup_body]), d.xquat[self._piece_body])
        row = self._base_eq_data[self._weld]
        row = row.at[0:3].set(0.0).at[3:6].set(relpos).at[6:10].set(relquat).at[10].set(1.0)
        return self._base_eq_data.at[self._weld].set(row)

    def _target_pose(self, d: mjx.Data):
        return d.site_xpos[self._target_site], mat_to_quat(d.site_xmat[self._target_site])

    def _piece_state(self, d: mjx.Data, info) -> success.PieceState:
        return success.PieceState(
            pos=d.xpos[self._piece_body],
            quat=d.xquat[self._piece_body],
            linvel=d.qvel[self._piece_dof : self._piece_dof + 3],
            attached=info["attached"],
            start_z=info["piece_start_z"],
        )

    def _distance(self, d: mjx.Data, attached) -> jnp.ndarray:
        return success.shaped_distance(d.site_xpos[self._cup_site], d.xpos[self._piece_body], d.xquat[self._piece_body],
                                       d.site_xpos[self._target_site], attached, self.piece_half)

    def installation_force(self, model: mjx.Model, d: mjx.Data) -> jnp.ndarray:
        """Total normal force (N) between the piece and the target fixture at this instant."""
        contact = contacts(d)
        g1, g2 = contact.geom1, contact.geom2
        piece_target = ((g1 == self._piece_geom) & jnp.isin(g2, self._target_geoms)) | (
            (g2 == self._piece_geom) & jnp.isin(g1, self._target_geoms)
        )
        normal = _contact_normal_forces(model, d)
        return jnp.sum(jnp.where(piece_target, normal, 0.0))

    def _obs(self, d: mjx.Data, info) -> dict[str, jax.Array]:
        n = self.n_joints
        force = jnp.concatenate(
            [
                d.sensordata[self._force_adr : self._force_adr + 3],
                d.sensordata[self._torque_adr : self._torque_adr + 3],
            ]
        )
        target_pos, target_quat = self._target_pose(d)
        parts = {
            "force": force,
            "joints": jnp.concatenate([d.qpos[:n], d.qvel[:n]]),
            "object": jnp.concatenate([d.xpos[self._piece_body], d.xquat[self._piece_body]]),
            "ee": jnp.concatenate(
                [d.site_xpos[self._cup_site], mat_to_quat(d.site_xmat[self._cup_site])]
            ),
            "target": jnp.concatenate([target_pos, target_quat]),
            "suction": jnp.stack([info["suction_cmd"], info["attached"]]).astype(jnp.float32),
        }
        return {**parts, STATE_KEY: jnp.concatenate([parts[k] for k in OBS_KEYS])}

    def ee_pose_error(self, obs, target_pos, target_quat) -> jnp.ndarray:
        """[dpos, drot] (world frame) from the cup's pose in `obs` to a target pose."""
        drot = quat_to_axis_angle(quat_mul(target_quat, quat_conj(obs["ee"][3:])))
        return jnp.concatenate([target_pos - obs["ee"][:3], drot])


def _contact_normal_forces(model: mjx.Model, d: mjx.Data) -> jnp.ndarray:
    """(ncon,) normal force of every contact slot, as `mjx.contact_force(...)[0]` per slot.

    MJX's efc layout is static (numpy addresses), so one gather reads every slot's rows; calling
    contact_force slot by slot traced a separate slice-and-scatter per contact into the step.
    """
    contact = contacts(d)
    adr, dim = np.asarray(contact.efc_address), np.asarray(contact.dim)
    # Pyramidal cones: the normal force is the sum of a contact's 2(dim-1) pyramid rows (1 if
    # frictionless); elliptic cones keep it in the first row.
    pyramidal = int(model.opt.cone) == int(mujoco.mjtCone.mjCONE_PYRAMIDAL)
    rows = np.where(dim == 1, 1, 2 * (dim - 1)) if pyramidal else np.ones_like(dim)
    offsets = np.arange(max(int(rows.max(initial=1)), 1))
    index = np.maximum(adr, 0)[:, None] + offsets[None]
    valid = (offsets[None] < rows[:, None]) & (adr[:, None] >= 0)
    forces = efc_force(d)
    index = np.minimum(index, max(forces.shape[0] - 1, 0))
    return jnp.sum(jnp.where(valid, forces[index], 0.0), axis=1)


def make(
    name: str,
    *,
    action_space: str = ctl.EE_DELTA,
    perturbation: str | PerturbationConfig | dict | None = None,
    episode_steps: int | None = None,
    controller: ctl.ControllerConfig | None = None,
    physics: str | PhysicsConfig | dict | None = None,
    **task_overrides: Any,
) -> PanelEnv:
    """Build a registered task's env; `task_overrides` replace InstallationTask fields.

    `physics` replaces the task's MuJoCo settings: a preset name from `mjxbench.scenes.PHYSICS`
    (e.g. "fast"), a dict of PhysicsConfig fields or a PhysicsConfig.
    """
    task = get_task(name)
    if physics is not None:
        task = dataclasses.replace(task, physics=as_physics(physics))
    if task_overrides:
        valid = {f.name for f in dataclasses.fields(task)}
        unknown = sorted(set(task_overrides) - valid)
        if unknown:
            raise ValueError(
                f"unknown task option(s) {unknown} for scene {name!r}; valid options: {sorted(valid)}."
            )
        task = dataclasses.replace(task, **task_overrides)
    return PanelEnv(
        task,
        action_space=action_space,
        perturbation=perturbation,
        controller=controller or ctl.ControllerConfig(),
        episode_steps=episode_steps,
    )
