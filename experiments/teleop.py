"""Teleoperate the robot in MuJoCo's interactive viewer and record demonstrations (desktop only).

    python experiments/teleop.py --scene desk --interface keyboard --out data/mine [--episodes N]
    python experiments/teleop.py --scene desk --interface sliders --out data/mine_joint --ctrl-hz 100

keyboard: w/s +/-x, a/d +/-y, r/f +/-z, i/k, j/l, u/o +/- rotation about x, y, z; space toggles
          suction. The viewer reports key-down and auto-repeat but no key-up, so each key event
          moves the end effector for one control step; hold a key to repeat it.
sliders:  drag the "Control" sliders (servo1..7) in the right panel: each joint follows its slider
          0.1 rad per control step (slider values snap to that grid); space toggles suction. The
          "Joint" sliders above them set positions directly and are overridden by the simulation.
Both:     Enter saves the episode and starts the next, Backspace discards it, Esc quits (an
          unsaved episode is dropped). Rerunning with the same --out appends to the store.

The simulation is the MJX env (the learners' physics); the viewer only displays it. MuJoCo's
viewer also binds most letters to visualisation toggles (D static bodies, F contact forces, ...);
the teleop keys would flip them, so this front end holds those options at their initial values.
"""

from __future__ import annotations

import dataclasses
import math
import queue
import time
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
from mjxbench.demos.dataset import Dataset, EpisodeWriter
from mjxbench.demos.teleop import JointSliderInterface, KeyboardEEInterface, TeleopSession, key_name
from mjxbench.envs import make
from mjxbench.scenes.registry import get_task

ONE_SHOT = ("enter", "backspace", "escape")
# Auto-repeat sends a held key again every ~30 ms after ~0.3-0.5 s: events of a toggle key closer
# than this to the previous one are the same press.
DEBOUNCE_S = 0.25
STATUS_EVERY = 10  # control steps between terminal status lines


@dataclasses.dataclass(frozen=True)
class Args:
    scene: str = "desk"
    interface: Literal["keyboard", "sliders"] = "keyboard"
    out: Path = Path("data/teleop")
    episodes: int = 1  # episodes to save before exiting
    seed: int | None = None  # first episode's seed; default: after the store's last one
    speed: float = 1.0  # keyboard: fraction of the full 0.05 m / 0.5 rad step per control step
    perturbation: str = "paper"
    ctrl_hz: float | None = None  # control and recording rate; default the task's (20 Hz)
    max_seconds: float = 600.0  # an episode ends (and is saved) after this long

    def __post_init__(self):
        if self.episodes < 1:
            raise ValueError(f"--episodes {self.episodes} must be >= 1")
        if self.max_seconds <= 0:
            raise ValueError(f"--max-seconds {self.max_seconds} must be > 0")
        if self.ctrl_hz is not None and self.ctrl_hz <= 0:
            raise ValueError(f"--ctrl-hz {self.ctrl_hz} must be > 0")


def make_session(args: Args, seed: int = 0) -> TeleopSession:
    """The env (with the requested control rate and episode cap) and a session on it."""
    overrides = {} if args.ctrl_hz is None else {"ctrl_dt": 1.0 / args.ctrl_hz}
    action_space = "ee_delta" if args.interface == "keyboard" else "joint_delta"
    steps = math.ceil(args.max_seconds / overrides.get("ctrl_dt", get_task(args.scene).ctrl_dt))
    env = make(args.scene, action_space=action_space, perturbation=args.perturbation, episode_steps=steps, **overrides)
    if args.interface == "keyboard":
        interface = KeyboardEEInterface(speed=args.speed)
    else:
        interface = JointSliderInterface(
            env.n_joints, env.mj_model.jnt_range[: env.n_joints], step=env.controller.joint_step
        )
    return TeleopSession(env, interface, seed)


class _Keys:
    """Key codes from the viewer's thread -> names on the main loop's, toggles debounced.

    The viewer applies its own shortcut (e.g. D hides static bodies) just before calling the
    callback, on the same thread, so restoring the visual flags there undoes it before any frame.
    Render flags (R reflection, ...) live in the viewer's own scene, reachable only through
    `user_scn` at a sync: `pin_render_flags` restores those once per frame.
    """

    def __init__(self, toggles):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._toggles, self._last = set(toggles), {}
        self._opt = self._flags = None

    def hold_visuals(self, viewer) -> None:
        self._opt, self._flags = viewer.opt, viewer.opt.flags.copy()
        self._scn, self._render_flags = viewer.user_scn, viewer.user_scn.flags.copy()

    def pin_render_flags(self) -> None:
        """Call under the viewer's lock before each sync."""
        self._scn.flags[:] = self._render_flags

    def callback(self, code: int) -> None:
        if self._opt is not None:
            self._opt.flags[:] = self._flags
        self._queue.put((key_name(code), time.monotonic()))

    def drain(self) -> list[str]:
        names = []
        while not self._queue.empty():
            name, t = self._queue.get()
            if name is None:
                continue
            if name in self._toggles:
                previous, self._last[name] = self._last.get(name, -math.inf), t
                if t - previous < DEBOUNCE_S:
                    continue
            names.append(name)
        return names


def _show(session: TeleopSession, m, d) -> None:
    import mujoco

    data = session.state.data
    d.qpos[:] = np.asarray(data.qpos)
    d.mocap_pos[:] = np.asarray(data.mocap_pos)
    d.mocap_quat[:] = np.asarray(data.mocap_quat)
    mujoco.mj_forward(m, d)


def _status(session: TeleopSession, saved: int, args: Args) -> str:
    stages = " ".join(s for s in ("pickup", "place", "align") if session.metrics[s] > 0) or "-"
    suction = ("on" if session.obs["suction"][0] > 0 else "off") + (
        " (holding)" if session.obs["suction"][1] > 0 else ""
    )
    return (
        f"saved {saved}/{args.episodes} | seed {session.seed} | step {session.steps} "
        f"({session.steps * session.env.dt:.1f} s) | suction {suction} | stages {stages} | "
        f"peak force {float(session.metrics['peak_force']):.1f} N"
    )


def _commit(session: TeleopSession, writer: EpisodeWriter, what: str) -> int:
    episode = session.finish()
    index = writer.write(episode)
    print(f"\n{what} episode {index} (seed {episode.seed}, {episode.length} steps, success {dict(episode.success)})")
    session.reset()
    return 1


def run(args: Args) -> int:
    """Collect `args.episodes` episodes interactively; returns how many were saved."""
    import mujoco
    import mujoco.viewer

    session = make_session(args)
    env, sliders = session.env, args.interface == "sliders"
    n = env.n_joints
    with EpisodeWriter(args.out, args.scene, session.config) as writer:
        stored = len(writer.completed)
        first = args.seed if args.seed is not None else (Dataset(args.out)[-1].seed + 1 if stored else 0)
        print("compiling the MJX step (once per run) ...", flush=True)
        session.tick()  # a throwaway step, so the window does not freeze on the first real one
        session.reset(first)
        keys = _Keys({"space", *ONE_SHOT})
        m, d = env.mj_model, mujoco.MjData(env.mj_model)
        print(__doc__.split("\n\n")[2])
        print(
            f"recording {args.scene!r} at {1 / env.dt:.0f} Hz into {args.out} ({stored} stored); "
            f"instruction: {env.task.instruction!r}"
        )
        saved = 0
        with mujoco.viewer.launch_passive(
            m, d, key_callback=keys.callback, show_left_ui=False, show_right_ui=sliders
        ) as viewer:
            keys.hold_visuals(viewer)
            written = session.interface.targets.copy() if sliders else None
            next_t, quit_ = time.monotonic(), False
            while viewer.is_running() and saved < args.episodes and not quit_:
                boundary = False
                for name in keys.drain():
                    if name == "escape":
                        quit_ = True
                    elif name == "enter" and session.steps:
                        saved += _commit(session, writer, "saved")
                        boundary = True
                    elif name == "backspace":
                        print(f"\ndiscarded seed {session.seed} after {session.steps} steps")
                        session.reset()
                        boundary = True
                    elif sliders and name == "space":
                        session.interface.toggle_suction()
                    elif not sliders:
                        session.interface.tap(name)
                if quit_ or saved >= args.episodes:
                    break
                if boundary:
                    # Backspace is also the viewer's own "reset" of d (applied at its next sync):
                    # let it happen before writing this episode's state and sliders into d.
                    viewer.sync()
                with viewer.lock():
                    if sliders:
                        if not boundary:
                            for j in np.flatnonzero(np.abs(d.ctrl[:n] - written) > 1e-9):
                                session.interface.set_slider(int(j), float(d.ctrl[j]))
                        written = session.interface.targets.copy()
                        d.ctrl[:n] = written
                    keys.pin_render_flags()
                session.tick()
                if session.done:
                    unstable = session.metrics["unstable"] > 0
                    if unstable:
                        print(f"\nseed {session.seed}: the simulation diverged; episode discarded")
                        session.reset()
                    else:
                        saved += _commit(session, writer, "time limit: saved")
                with viewer.lock():
                    _show(session, m, d)
                viewer.sync()
                # The status goes to the terminal: the viewer's set_texts waits for its render
                # thread while holding the GIL, which deadlocks against a key callback.
                if session.steps % STATUS_EVERY == 0:
                    print("\r" + _status(session, saved, args), end="", flush=True)
                next_t += env.dt
                lag = next_t - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
                else:
                    next_t = time.monotonic()  # running slower than real time: don't burst to catch up
    print(f"\nsaved {saved} episodes to {args.out}")
    return saved


if __name__ == "__main__":
    run(tyro.cli(Args))
