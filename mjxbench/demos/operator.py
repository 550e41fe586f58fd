"""An operator-like demonstration source: the scripted expert driven through a teleoperation
interface by a simulated, imperfect human.

The paper's demonstrations are human teleoperation through the two interfaces of
mjxbench.demos.teleop; the scripted expert is perfect. Here the expert decides what to do from
each observation, and an operator turns that intention into key presses or slider steps with the
human's delays and errors. Per control step:

1. Intention through the interface. Keyboard (ee_delta): each of the 6 motion axes becomes a held
   key moving at the interface's speed (`KeyboardEEInterface`'s scaling), `speed` or, with the
   precision modifier held when every axis is close to its goal, `fine_speed`; the suction key
   toggles the cup when the intended state differs from the commanded one. Sliders
   (joint_delta): the expert's action already is one slider's 0.1 rad step or a suction toggle.
2. Reaction delay: what is executed at step t is the intention of step t - `delay` (before the
   first intention arrives no key is held). The operator remembers what it pressed but has not
   seen act yet, and takes it off the expert's intention (keyboard: the pending key motion off
   the commanded motion where that is the pose error, i.e. unsaturated; sliders: the expert
   plans from the slider positions already set).
   Without that prediction a bang-bang key loop with a 200 ms delay limit-cycles around every
   waypoint (measured on desk, keyboard: 0/8 aligned).
3. Overshoot: when a held key is released or reversed, with probability `overshoot_prob` it
   stays held for `overshoot` more steps (a slider dragged past its target).
4. Corrections: with probability `mistake_prob` per step a wrong key (random axis and sign) is
   pressed for `mistake_steps` steps. Nothing scripts the correction: the expert is closed loop
   on the observations, so it steers back from a mistake as from an overshoot.
5. Pauses: with probability `pause_prob` per step the operator lets go of every key for
   `pause_steps` steps (no suction toggle meanwhile).

Every setting is data (`OperatorParams`, the policy's params), so one compiled collector or
evaluator serves every setting. The recorded label is the executed action (that is what a human
demonstration records): `expert.intended_action` falls back to it for this carry.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mjxbench.demos.expert import ExpertConfig, make_expert
from mjxbench.envs import controllers as ctl
from mjxbench.policies import Policy
from mjxbench.policies.core import identity_of

MAX_DELAY = 16  # control steps (0.8 s at 20 Hz); the delay queue's static length


@dataclasses.dataclass(frozen=True)
class OperatorConfig:
    """A simulated operator's habits (host side); `params()` is the data the policy reads."""

    delay: int = 0  # reaction delay, control steps
    overshoot: int = 0  # extra steps a released key stays held
    overshoot_prob: float = 0.0  # chance a release overshoots
    pause_prob: float = 0.0  # chance per step of starting a pause
    pause_steps: int = 0  # length of a pause, control steps
    mistake_prob: float = 0.0  # chance per step of pressing a wrong key
    mistake_steps: int = 0  # how long a wrong key stays held
    speed: float = 0.5  # keyboard: a held key moves this fraction of 0.05 m / 0.5 rad per step
    fine_speed: float = 0.05  # keyboard, precision modifier held: the fraction it moves then
    raw: bool = False  # keyboard: bypass the key quantisation (the expert's continuous command)

    def __post_init__(self):
        if not 0 <= self.delay <= MAX_DELAY:
            raise ValueError(f"delay={self.delay} must be in 0..{MAX_DELAY} control steps "
                             "(mjxbench.demos.operator.MAX_DELAY bounds the delay queue)")
        for name in ("overshoot", "pause_steps", "mistake_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 0 control steps")
        for name in ("overshoot_prob", "pause_prob", "mistake_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}={getattr(self, name)} must be a probability in [0, 1]")
        if not 0.0 < self.speed <= 1.0:
            raise ValueError(f"speed={self.speed} must be in (0, 1]: a fraction of the controller's full step")
        if not 0.0 < self.fine_speed <= self.speed:
            raise ValueError(f"fine_speed={self.fine_speed} must be in (0, speed={self.speed}]")

    def params(self) -> OperatorParams:
        f, i = jnp.float32, jnp.int32
        return OperatorParams(
            delay=jnp.asarray(self.delay, i), overshoot=jnp.asarray(self.overshoot, i),
            overshoot_prob=jnp.asarray(self.overshoot_prob, f), pause_prob=jnp.asarray(self.pause_prob, f),
            pause_steps=jnp.asarray(self.pause_steps, i), mistake_prob=jnp.asarray(self.mistake_prob, f),
            mistake_steps=jnp.asarray(self.mistake_steps, i), speed=jnp.asarray(self.speed, f),
            fine_speed=jnp.asarray(self.fine_speed, f),
            raw=jnp.asarray(self.raw),
        )


# 20 Hz control: a 200 ms reaction (4 steps) and a 0.5 s pause (10 steps) are typical of
# teleoperation; the novice reacts in 300 ms, overshoots more and hesitates for a second.
PRESETS = {
    "ideal": OperatorConfig(),
    "typical": OperatorConfig(delay=4, overshoot=2, overshoot_prob=0.5, pause_prob=0.02, pause_steps=10,
                              mistake_prob=0.01, mistake_steps=2),
    "novice": OperatorConfig(delay=6, overshoot=3, overshoot_prob=0.7, pause_prob=0.04, pause_steps=20,
                             mistake_prob=0.03, mistake_steps=3),
}


class OperatorParams(NamedTuple):
    delay: jax.Array
    overshoot: jax.Array
    overshoot_prob: jax.Array
    pause_prob: jax.Array
    pause_steps: jax.Array
    mistake_prob: jax.Array
    mistake_steps: jax.Array
    speed: jax.Array
    fine_speed: jax.Array
    raw: jax.Array


class Hands(NamedTuple):
    """The operator's state between steps; commands are (A + 1,): A motion axes, then suction 0/1."""

    queue: jax.Array  # (MAX_DELAY + 1, A + 1) intentions, newest first
    previous: jax.Array  # (A,) last step's delayed motion command (what a release is measured against)
    held: jax.Array  # (A,) the motion an overshooting key keeps
    held_left: jax.Array  # (A,) steps it stays held
    mistake: jax.Array  # (A,) the wrong key's motion
    mistake_left: jax.Array
    pause_left: jax.Array


def hands_init(axes: int, suction: jax.Array) -> Hands:
    """No key held; the queue is filled with "no motion, suction as commanded now"."""
    idle = jnp.zeros(axes + 1).at[axes].set(suction)
    zeros, izeros = jnp.zeros(axes), jnp.zeros(axes, jnp.int32)
    return Hands(jnp.tile(idle, (MAX_DELAY + 1, 1)), zeros, zeros, izeros, zeros, jnp.zeros((), jnp.int32),
                 jnp.zeros((), jnp.int32))


def hands_step(params: OperatorParams, hands: Hands, intention: jax.Array, suction_now: jax.Array,
               mistake_size: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array, Hands]:
    """One step of the operator: intention (A + 1,) -> (command (A + 1,), priority (A,), hands).

    `suction_now` is the cup's commanded state (what a pause keeps); `mistake_size` the magnitude
    of a wrong key's motion. `priority` is 2 on a mistaken axis, 1 on an overshooting one, else 0
    (a one-slider interface moves those first).
    """
    axes = intention.shape[0] - 1
    k_over, k_mis, k_axis, k_sign, k_pause = jax.random.split(key, 5)
    queue = jnp.concatenate([intention[None], hands.queue[:-1]])
    delayed = queue[params.delay]
    motion = delayed[:axes]

    released = (hands.previous != 0) & (motion != hands.previous) & (hands.held_left == 0)
    starts = released & (jax.random.uniform(k_over, (axes,)) < params.overshoot_prob) & (params.overshoot > 0)
    held = jnp.where(starts, hands.previous, hands.held)
    held_left = jnp.where(starts, params.overshoot, hands.held_left)
    holding = held_left > 0
    out = jnp.where(holding, held, motion)

    new_mistake = (hands.mistake_left == 0) & (jax.random.uniform(k_mis) < params.mistake_prob) & (params.mistake_steps > 0)
    sign = jnp.where(jax.random.bernoulli(k_sign), 1.0, -1.0)
    wrong = jnp.zeros(axes).at[jax.random.randint(k_axis, (), 0, axes)].set(sign * mistake_size)
    mistake = jnp.where(new_mistake, wrong, hands.mistake)
    mistake_left = jnp.where(new_mistake, params.mistake_steps, hands.mistake_left)
    mistaken = (mistake_left > 0) & (mistake != 0)
    out = jnp.where(mistaken, mistake, out)

    new_pause = (hands.pause_left == 0) & (jax.random.uniform(k_pause) < params.pause_prob) & (params.pause_steps > 0)
    pause_left = jnp.where(new_pause, params.pause_steps, hands.pause_left)
    paused = pause_left > 0
    out = jnp.where(paused, 0.0, out)
    suction = jnp.where(paused, suction_now, delayed[axes])

    priority = jnp.where(mistaken, 2, jnp.where(holding, 1, 0)) * ~paused
    hands = Hands(
        queue=queue,
        previous=motion,
        held=held,
        held_left=jnp.maximum(held_left - 1, 0),
        mistake=mistake,
        mistake_left=jnp.maximum(mistake_left - 1, 0),
        pause_left=jnp.maximum(pause_left - 1, 0),
    )
    return jnp.concatenate([out, suction[None]]), priority, hands


class OperatorCarry(NamedTuple):
    expert: Any  # the expert's carry (its phase, grasp, ...)
    hands: Hands
    q_cmd: jax.Array  # sliders: the servo targets the executed actions have commanded


def quantise_keys(motion: jax.Array, speed: jax.Array, fine_speed: jax.Array) -> jax.Array:
    """ee_delta motion (6,) -> the keyboard's: per axis the nearest of -s, 0, +s, where s is
    `fine_speed` (precision modifier) when every axis is nearer to fine_speed than to speed."""
    level = jnp.where(jnp.max(jnp.abs(motion)) < (speed + fine_speed) / 2, fine_speed, speed)
    return jnp.where(jnp.abs(motion) >= level / 2, jnp.sign(motion) * level, 0.0)


def pending(params: OperatorParams, hands: Hands) -> jax.Array:
    """(A,) motion pressed in the last `delay` steps whose effect the operator has not seen yet."""
    recent = jnp.arange(MAX_DELAY + 1) < params.delay
    return jnp.sum(jnp.where(recent[:, None], hands.queue[:, :-1], 0.0), axis=0)


def make_operator(env, expert: ExpertConfig = ExpertConfig()) -> Policy:
    """The expert driven through `env`'s interface (ee_delta: keyboard, joint_delta: sliders).

    Params: `OperatorParams` (`OperatorConfig(...).params()`); the zero setting is the
    interface-quantised expert (for sliders, the expert itself; with `raw`, the keyboard too).
    """
    inner = make_expert(env, expert)
    n = env.n_joints
    keyboard = env.action_space == ctl.EE_DELTA
    axes = 6 if keyboard else n
    table = jnp.asarray(ctl.joint_delta_table(n, env.controller.joint_step))

    def init(params, obs, key):
        q = obs["joints"][:n]
        return OperatorCarry(inner.init(None, obs, key), hands_init(axes, obs["suction"][0]), q)

    # The expert's ee command is its pose error in action units until it saturates (translation at
    # max_speed, rotation at 1); only there does the error it stands for drop by what is pending.
    saturation = jnp.array([expert.max_speed] * 3 + [1.0] * 3)

    def intention(params, obs, action, unseen):
        commanded = obs["suction"][0]
        if keyboard:
            wanted = jnp.where(jnp.abs(action[:6]) < saturation - 1e-6, action[:6] - unseen, action[:6])
            motion = jnp.where(params.raw, wanted, quantise_keys(wanted, params.speed, params.fine_speed))
            return jnp.concatenate([motion, (action[6] > 0).astype(jnp.float32)[None]])
        slider = jnp.clip(action - 1, 0, 2 * n - 1)
        moves = (action >= 1) & (action <= 2 * n)
        motion = jnp.zeros(n).at[slider // 2].set(jnp.where(slider % 2 == 0, 1.0, -1.0)) * moves
        suction = jnp.where(action == ctl.suction_on_action(n), 1.0,
                            jnp.where(action == ctl.suction_off_action(n), 0.0, commanded))
        return jnp.concatenate([motion, suction[None]])

    def execute(command, priority, obs):
        if keyboard:
            return jnp.concatenate([command[:6], jnp.where(command[6] > 0.5, 1.0, -1.0)[None]])
        motion, on = command[:n], command[n] > 0.5
        # One slider at a time: a mistaken or overshooting slider moves before the intended one.
        weight = jnp.abs(motion) * (1 + 2 * priority)
        j = jnp.argmax(weight)
        move = jnp.where(weight[j] > 0, ctl.joint_action_index(0, 1) + 2 * j + (motion[j] < 0), 0)
        toggle = on != (obs["suction"][0] > 0.5)
        return jnp.where(toggle, jnp.where(on, ctl.suction_on_action(n), ctl.suction_off_action(n)), move).astype(jnp.int32)

    def apply(params: OperatorParams, obs, carry: OperatorCarry, key):
        k_expert, k_hands = jax.random.split(key)
        expert_carry = carry.expert
        unseen = pending(params, carry.hands)
        if not keyboard:  # the expert plans its lattice moves from the slider positions already set
            sliders = carry.q_cmd + env.controller.joint_step * unseen
            expert_carry = expert_carry._replace(q_cmd=jnp.clip(sliders, env.joint_limits[:, 0], env.joint_limits[:, 1]))
        wanted, expert_carry = inner.apply(None, obs, expert_carry, k_expert)
        mistake_size = params.speed if keyboard else 1.0
        command, priority, hands = hands_step(params, carry.hands, intention(params, obs, wanted, unseen),
                                              obs["suction"][0], mistake_size, k_hands)
        action = execute(command, priority, obs)
        q_cmd = carry.q_cmd
        if not keyboard:
            q_cmd = jnp.clip(q_cmd + table[action], env.joint_limits[:, 0], env.joint_limits[:, 1])
        return action, OperatorCarry(expert_carry, hands, q_cmd)

    return Policy(init=init, apply=apply, identity=identity_of("operator", env, expert))
