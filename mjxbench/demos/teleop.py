"""The paper's two teleoperation interfaces, as window-free input state machines plus a recorder.

(i) `JointSliderInterface`: one target per joint on a 0.1 rad grid (the paper's slider precision);
    each control step issues the discrete joint_delta action that moves the joint furthest from
    its target one 0.1 rad step towards it, so a recorded episode is already in the DQN/MLP action
    space. (ii) `KeyboardEEInterface`: held keys -> the 7-D ee_delta action
    [dx, dy, dz, drx, dry, drz, g] (robosuite OSC_POSE scaling: 0.05 m / 0.5 rad per step at full
    speed) with a separate suction toggle key.

Neither knows about windows: a front end (experiments/teleop.py drives them from MuJoCo's viewer)
feeds key names / slider values, and tests feed scripted events. `TeleopSession` steps the MJX env
one control step per `tick()`, records it, and turns the recording into a dataset `Episode` that
holds both action spaces (the other one derived from the recorded motion, as for expert demos).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from types import MappingProxyType
from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np

from mjxbench.demos.collect import CollectConfig, ee_delta_labels, joint_delta_labels, scene_config
from mjxbench.demos.dataset import Episode
from mjxbench.envs import controllers as ctl

SUCTION = "suction"
STAGES = ("pickup", "place", "align")

DEFAULT_KEYS: Mapping[str, tuple[int, int] | str] = MappingProxyType(
    {
        "w": (0, +1), "s": (0, -1),  # +/- x (away from / towards the robot base)
        "a": (1, +1), "d": (1, -1),  # +/- y (left / right seen from behind the robot)
        "r": (2, +1), "f": (2, -1),  # +/- z (up / down)
        "i": (3, +1), "k": (3, -1),  # +/- rotation about world x
        "j": (4, +1), "l": (4, -1),  # +/- rotation about world y
        "u": (5, +1), "o": (5, -1),  # +/- rotation about world z
        "space": SUCTION,  # toggles the suction cup
    }
)  # fmt: skip
"""Key name -> (ee_delta axis 0..5, sign) or SUCTION. Names are lower-case (see `key_name`)."""

# MuJoCo's key codes (mjtKey, equal to GLFW's) for the keys that have no printable character.
_SPECIAL_KEYS = MappingProxyType(
    {
        32: "space", 256: "escape", 257: "enter", 258: "tab", 259: "backspace", 260: "insert",
        261: "delete", 262: "right", 263: "left", 264: "down", 265: "up", 266: "page_up",
        267: "page_down", 268: "home", 269: "end", 335: "enter",  # 335: keypad enter
    }
)  # fmt: skip


def key_name(code: int) -> str | None:
    """The name of a MuJoCo viewer key code ('w', 'space', 'enter', ...), or None if unnamed."""
    if code in _SPECIAL_KEYS:
        return _SPECIAL_KEYS[code]
    if 33 <= code <= 126:  # printable ASCII; letters arrive upper-case from GLFW
        return chr(code).lower()
    return None


class TeleopInterface(Protocol):
    """What `TeleopSession` needs from an input device."""

    name: str
    action_space: str

    def begin(self, obs: Mapping[str, np.ndarray], q_target: np.ndarray) -> None:
        """A new episode starts from `obs` (the reset observation)."""

    def act(self, obs: Mapping[str, np.ndarray], q_target: np.ndarray) -> np.ndarray | int:
        """The action for this control step, given the latest observation and servo targets."""


class KeyboardEEInterface:
    """Keyboard end-effector control: held keys -> a 7-D ee_delta action, one per control step.

    Each held key contributes its sign to its axis; opposite keys cancel; the result is scaled by
    `speed` (a fraction of the controller's 0.05 m / 0.5 rad per step). The suction key toggles
    the cup on its press (not while held). `press`/`release` suit front ends that report key-up;
    `tap` holds a key for the next `action()` only, for front ends (like MuJoCo's viewer) that
    report key-down and auto-repeat events but no releases: a held key then repeats.
    """

    name = "keyboard"
    action_space = ctl.EE_DELTA

    def __init__(self, key_map: Mapping[str, tuple[int, int] | str] = DEFAULT_KEYS, speed: float = 1.0):
        if not 0.0 < speed <= 1.0:
            raise ValueError(
                f"speed={speed} must be in (0, 1]: it scales the controller's full step "
                "(0.05 m / 0.5 rad per control step); change ControllerConfig for larger steps."
            )
        self.key_map = self._check_key_map(key_map)
        self.speed = float(speed)
        self.reset()

    @staticmethod
    def _check_key_map(key_map) -> dict[str, tuple[int, int] | str]:
        out: dict[str, tuple[int, int] | str] = {}
        for key, binding in key_map.items():
            if not isinstance(key, str) or not key:
                raise TypeError(f"key_map keys must be non-empty key names, got {key!r}")
            name = key.lower()
            if name in out:
                raise ValueError(f"key_map binds {name!r} twice (names are case-insensitive)")
            if binding != SUCTION:
                ok = (
                    isinstance(binding, tuple)
                    and len(binding) == 2
                    and binding[0] in range(6)
                    and binding[1] in (-1, 1)
                )
                if not ok:
                    raise ValueError(
                        f"key_map[{key!r}]={binding!r}: bind a key to (axis 0..5, sign +1/-1) "
                        f"for [dx, dy, dz, drx, dry, drz], or to {SUCTION!r}."
                    )
            out[name] = binding
        if list(out.values()).count(SUCTION) != 1:
            raise ValueError(f"key_map must bind exactly one key to {SUCTION!r}")
        return out

    def reset(self) -> None:
        """Release every key and switch suction off (the env's reset state)."""
        self._held: set[str] = set()
        self._tapped: set[str] = set()
        self.suction = False

    def begin(self, obs, q_target) -> None:
        self.reset()

    def _bound(self, key: str) -> str | None:
        name = key.lower()
        return name if name in self.key_map else None

    def press(self, key: str) -> bool:
        """Key down; True if the key is bound. Repeated presses of a held key change nothing."""
        name = self._bound(key)
        if name is None:
            return False
        if self.key_map[name] == SUCTION and name not in self._held:
            self.suction = not self.suction
        self._held.add(name)
        return True

    def release(self, key: str) -> bool:
        name = self._bound(key)
        if name is None:
            return False
        self._held.discard(name)
        return True

    def tap(self, key: str) -> bool:
        """Hold `key` for the next `action()` only (the suction key toggles on every tap)."""
        name = self._bound(key)
        if name is None:
            return False
        if self.key_map[name] == SUCTION:
            self.suction = not self.suction
        else:
            self._tapped.add(name)
        return True

    def action(self) -> np.ndarray:
        """[dx, dy, dz, drx, dry, drz, g] in [-1, 1]; g = +1 suction on, -1 off. Consumes taps."""
        a = np.zeros(7, np.float32)
        for name in self._held | self._tapped:
            binding = self.key_map[name]
            if binding != SUCTION:
                a[binding[0]] += binding[1]
        self._tapped.clear()
        a[:6] = np.clip(a[:6], -1.0, 1.0) * self.speed
        a[6] = 1.0 if self.suction else -1.0
        return a

    def act(self, obs, q_target) -> np.ndarray:
        return self.action()


class JointSliderInterface:
    """Joint sliders: one target per joint on a `step` grid; actions chase the targets step by step.

    The grid runs through `origin` (by default the episode's initial joint angles, set by `begin`),
    so the env's discrete +/-step joint actions land exactly on slider values; targets are clipped
    to the last grid point inside the joint limits. `action` returns the joint_delta action index:
    a suction change first, else +/-step on the joint with the largest error (at least step/2),
    else 0 (no-op).
    """

    name = "sliders"
    action_space = ctl.JOINT_DELTA

    def __init__(self, n_joints: int, limits, step: float = 0.1, origin: Sequence[float] | None = None):
        if isinstance(n_joints, bool) or not isinstance(n_joints, (int, np.integer)) or n_joints < 1:
            raise ValueError(f"n_joints={n_joints!r} must be a positive int")
        limits = np.asarray(limits, np.float64)
        if limits.shape != (n_joints, 2) or not np.all(limits[:, 0] < limits[:, 1]):
            raise ValueError(
                f"limits must be (n_joints={n_joints}, 2) rows of [low, high] with low < high, "
                f"got shape {limits.shape}: {limits.tolist()}"
            )
        if not step > 0:
            raise ValueError(f"step={step} must be > 0 (the paper's slider precision is 0.1 rad)")
        self.n_joints, self.limits, self.step = int(n_joints), limits, float(step)
        self.reset(np.zeros(n_joints) if origin is None else origin)

    def reset(self, origin: Sequence[float]) -> None:
        """Anchor the grid at `origin` (clipped into the limits), targets there, suction off."""
        origin = np.asarray(origin, np.float64)
        if origin.shape != (self.n_joints,) or not np.all(np.isfinite(origin)):
            raise ValueError(f"origin must be {self.n_joints} finite joint angles, got {origin.tolist()}")
        self.origin = np.clip(origin, self.limits[:, 0], self.limits[:, 1])
        self.targets = self.origin.copy()
        self.suction = False

    def begin(self, obs, q_target) -> None:
        self.reset(q_target)

    def _joint(self, j) -> int:
        if isinstance(j, bool) or not isinstance(j, (int, np.integer)) or not 0 <= j < self.n_joints:
            raise IndexError(f"joint {j!r} out of range: the arm has joints 0..{self.n_joints - 1}")
        return int(j)

    def set_slider(self, j: int, value: float) -> float:
        """Set joint j's target to the grid point nearest `value` inside the limits; returns it."""
        j = self._joint(j)
        if not np.isfinite(value):
            raise ValueError(f"slider value {value!r} for joint {j} must be a finite angle in rad")
        lo, hi = (self.limits[j] - self.origin[j]) / self.step
        # A tiny tolerance keeps a limit that sits on the grid (up to rounding) reachable.
        k = np.clip(np.round((value - self.origin[j]) / self.step), np.ceil(lo - 1e-9), np.floor(hi + 1e-9))
        self.targets[j] = self.origin[j] + k * self.step
        return float(self.targets[j])

    def nudge(self, j: int, direction: int) -> float:
        """Move joint j's target one grid step up (direction=+1) or down (-1); returns it."""
        if direction not in (-1, 1):
            raise ValueError(f"direction={direction!r} must be +1 or -1")
        j = self._joint(j)
        return self.set_slider(j, self.targets[j] + direction * self.step)

    def toggle_suction(self) -> bool:
        self.suction = not self.suction
        return self.suction

    def action(self, current_q, suction_state) -> int:
        """The discrete joint_delta action moving `current_q` towards the targets (see class doc)."""
        n = self.n_joints
        if bool(np.asarray(suction_state) > 0.5) != self.suction:
            return ctl.suction_on_action(n) if self.suction else ctl.suction_off_action(n)
        current_q = np.asarray(current_q, np.float64)
        if current_q.shape != (n,):
            raise ValueError(f"current_q must have shape ({n},), got {current_q.shape}")
        error = self.targets - current_q
        j = int(np.argmax(np.abs(error)))
        if abs(error[j]) < self.step / 2:
            return 0
        return ctl.joint_action_index(j, 1 if error[j] > 0 else -1)

    def act(self, obs, q_target) -> int:
        # Chase the servo targets, not the measured angles: a lagging arm would otherwise receive
        # extra steps and overshoot; the targets move by exactly one grid step per action.
        return self.action(q_target, obs["suction"][0])


@dataclasses.dataclass(frozen=True)
class _Snapshot:
    obs: dict[str, np.ndarray]
    metrics: dict[str, np.ndarray]
    q_target: np.ndarray
    done: bool


class TeleopSession:
    """Steps an env one control step per `tick()` with an interface's actions, and records them.

    The env's reset/step are jitted once per session; `reset(seed)` starts further episodes with
    the same compiled programs. A seed fully determines an episode's initial scene
    (`env.reset(PRNGKey(seed))`). Every step records the observation the action was chosen from,
    the action and the stage metrics after it; `finish()` returns the dataset `Episode`.

    Recording rate: one sample per control step, i.e. at 1 / task.ctrl_dt (20 Hz by default,
    the paper's end-effector rate) while MuJoCo's physics runs at 1 / sim_dt = 200 Hz in between.
    The paper's joint-slider interface sampled "up to 100 Hz": build the env with
    `make(scene, action_space="joint_delta", ctrl_dt=0.01)` (two physics steps per control step)
    to record at 100 Hz; each sample is a full [q, qdot], panel pose and wrist force/torque frame.
    """

    def __init__(self, env, interface: TeleopInterface, seed: int = 0):
        if interface.action_space != env.action_space:
            raise ValueError(
                f"the {interface.name!r} interface produces {interface.action_space} actions but the "
                f"env was made with action_space={env.action_space!r}; use "
                f"make(scene, action_space={interface.action_space!r})."
            )
        self.env, self.interface = env, interface
        self._reset = jax.jit(env.reset)
        self._step = jax.jit(env.step)
        self._dtype = jnp.int32 if env.action_space == ctl.JOINT_DELTA else jnp.float32
        # Dataset-level description, the same for every episode (the store's config); per-episode
        # seeds live in each Episode, so scene_config's collection seed is left out.
        config = {k: v for k, v in scene_config(env, CollectConfig()).items() if k != "seed"}
        self.config = {**config, "source": "teleop", "interface": interface.name}
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode (by default with the next seed), dropping any unsaved recording."""
        seed = self.seed + 1 if seed is None else seed
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise TypeError(f"seed must be an int, got {seed!r}")
        self.seed = int(seed)
        self.state = self._reset(jax.random.PRNGKey(self.seed))
        self._snaps = [self._snapshot(self.state)]
        self._actions: list[np.ndarray] = []
        self.interface.begin(self.obs, self._snaps[-1].q_target)

    @staticmethod
    def _snapshot(state) -> _Snapshot:
        obs, metrics, q_target, done = jax.device_get((state.obs, state.metrics, state.info["q_target"], state.done))
        return _Snapshot(obs, metrics, q_target, bool(done > 0))

    @property
    def obs(self) -> dict[str, np.ndarray]:
        """The latest observation (host arrays)."""
        return self._snaps[-1].obs

    @property
    def metrics(self) -> dict[str, np.ndarray]:
        return self._snaps[-1].metrics

    @property
    def steps(self) -> int:
        return len(self._actions)

    @property
    def done(self) -> bool:
        """The env ended the episode (step limit reached, or the simulation diverged)."""
        return self._snaps[-1].done

    def tick(self):
        """Advance one control step with the interface's action; returns that action."""
        if self.done:
            raise RuntimeError(
                f"episode (seed {self.seed}) is over after {self.steps} steps: finish()/save() "
                "it or reset(); make the env with a larger episode_steps for longer episodes."
            )
        last = self._snaps[-1]
        action = np.asarray(self.interface.act(last.obs, last.q_target))
        self.state = self._step(self.state, jnp.asarray(action, self._dtype))
        self._actions.append(action)
        self._snaps.append(self._snapshot(self.state))
        return action

    def finish(self) -> Episode:
        """The recorded episode with both action spaces' labels, the instruction and stage flags."""
        if not self._actions:
            raise ValueError(f"episode (seed {self.seed}) has no steps: tick() at least once first")
        env = self.env
        obs = {k: np.stack([s.obs[k] for s in self._snaps]) for k in self._snaps[0].obs}
        stages = {s: np.array([snap.metrics[s] > 0 for snap in self._snaps[1:]]) for s in STAGES}
        actions = np.stack(self._actions)
        # Observations 0..T: the other action space's labels explain each step's recorded motion.
        if env.action_space == ctl.JOINT_DELTA:
            joint_actions, ee_actions = actions, ee_delta_labels(env, obs["ee"], obs["suction"][:, 0])
        else:
            joint_actions = joint_delta_labels(env, obs["joints"], obs["suction"][:, 0])
            ee_actions = actions
        arrays = {
            **{f"obs/{k}": obs[k][:-1] for k in ("force", "joints", "object", "ee", "suction", "target")},
            "action/joint_delta": joint_actions,
            "action/ee_delta": ee_actions,
            **{f"stage/{s}": flags for s, flags in stages.items()},
        }
        return Episode(
            arrays=arrays,
            instruction=env.task.instruction,
            scene=env.task.name,
            seed=self.seed,
            success={s: bool(stages[s][-1]) for s in STAGES},
            n_joints=env.n_joints,
            scene_config=self.config,
        )

    def save(self, writer) -> int:
        """Commit the episode to an `EpisodeWriter` (opened with `self.config`); its store index."""
        return writer.write(self.finish())
