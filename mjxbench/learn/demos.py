"""Demonstrations as the RL learners' training rows: every step of every episode, with what each
learner regresses or recomputes its reward from (`DemoSteps`), loaded from an episode store or
collected fresh (`load_demos`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from mjxbench.learn.features import SUCTION_COLUMN, episode_features, feature_size, suction_command
from mjxbench.learn.splits import episode_split

class DemoSteps(NamedTuple):
    """Every step t < T of a list of demonstrations, concatenated (numpy, N rows).

    A store records the observations before each step, not the one after an episode's last step,
    so that step (`terminal`) has no next observation: its `next_obs`, `next_ee`, `next_phase`,
    `attached`, `target` and `dq` repeat the step's own observation (zero motion). Learners of
    transitions (the DQN's TD targets, the joint-motion regression) take `transitions()`; the
    label regression keeps the terminal rows, whose labels are often the release (36 of 96
    ground ee_delta demonstrations switch the suction off on their last step).

    `dq` is the demonstrated joint motion q_{t+1} - q_t after the paper's filter (see
    `smoothed_motion`): the regression target of joint-space policies and the reference of the
    joint-angle error. `attached` and `target` are the recorded suction attachment and target
    pose after the step (what the env's reward is computed from). `phase` is 0 (pickup) until the suction command first switches on and 1
    (installation) from then on; `grasp` is the cup pose at that moment and `placed` the panel's
    final pose, per step's episode (the two subgoals of the hierarchical agent).
    """

    obs: np.ndarray  # (N, F)
    next_obs: np.ndarray  # (N, F)
    ee: np.ndarray  # (N, 7) cup pose before the step
    next_ee: np.ndarray  # (N, 7) and after it
    q: np.ndarray  # (N, n) measured joint angles
    dq: np.ndarray  # (N, n) smoothed joint motion of the step
    suction: np.ndarray  # (N,) suction command after the step (0/1)
    action: np.ndarray  # (N,) joint_delta label
    phase: np.ndarray  # (N,)
    next_phase: np.ndarray  # (N,)
    grasp: np.ndarray  # (N, 7)
    placed: np.ndarray  # (N, 7)
    attached: np.ndarray  # (N,) the panel is held by the cup after the step (0/1)
    target: np.ndarray  # (N, 7) target piece pose after the step
    label: np.ndarray  # (N, 7) the stored ee_delta label of the step: the expert's intended action, noise-free
    episode: np.ndarray  # (N,) index of the step's episode in the input list
    terminal: np.ndarray  # (N,) bool: the episode's last recorded step (no next observation stored)

    @classmethod
    def synthetic(cls, n_joints: int, rows: int, episodes: int = 2, seed: int = 0) -> DemoSteps:
        """Random rows of the right shapes, for compiling or timing programs before real demos exist."""
        rng = np.random.default_rng(seed)
        f = feature_size(n_joints)
        pose = np.tile(np.array([0, 0, 0, 1, 0, 0, 0], np.float32), (rows, 1))
        normal = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
        return cls(obs=normal(rows, f), next_obs=normal(rows, f), ee=pose, next_ee=pose, q=normal(rows, n_joints),
                   dq=0.01 * normal(rows, n_joints), suction=np.zeros(rows, np.float32),
                   action=rng.integers(0, 2 * n_joints + 3, rows).astype(np.int32),
                   phase=np.zeros(rows, np.int32), next_phase=np.zeros(rows, np.int32), grasp=pose, placed=pose,
                   attached=np.zeros(rows, np.float32), target=pose, label=np.zeros((rows, 7), np.float32), episode=(np.arange(rows) % episodes).astype(np.int32),
                   terminal=np.zeros(rows, bool))

    @property
    def n_episodes(self) -> int:
        return int(self.episode.max()) + 1

    def select(self, mask) -> DemoSteps:
        return DemoSteps(*(np.asarray(a)[mask] for a in self))

    def transitions(self) -> DemoSteps:
        """The rows with a recorded next observation (all but each episode's terminal step)."""
        return self.select(~self.terminal)

    def split(self, val_fraction: float, seed: int) -> tuple[DemoSteps, DemoSteps]:
        """(train, validation) by whole episodes (mjxbench.learn.splits); the RL learners need both."""
        if not 0 < val_fraction < 1:
            raise ValueError(f"val_fraction={val_fraction} must be in (0, 1)")
        if self.n_episodes < 2:
            raise ValueError(f"a train/validation split needs >= 2 demonstrations, got {self.n_episodes}; collect more")
        _, val_eps = episode_split(self.n_episodes, val_fraction, seed)
        is_val = np.isin(self.episode, val_eps)
        return self.select(~is_val), self.select(is_val)

    def release_frames(self) -> np.ndarray:
        """(N,) bool: the steps whose label switches the suction off while the cup holds the panel.

        The expert releases the aligned panel once per demonstration, so a cloned policy sees one
        such row in ~110 and rarely lets go (issue 13: pickups, almost no placements); learners
        weight these rows up. Held before the step is the previous row's `attached` (recorded
        after that step) within the same episode; rows are contiguous per episode in step order
        (`demo_steps`, kept by `select`), and nothing is held before an episode's first step.
        """
        first = np.r_[True, self.episode[1:] != self.episode[:-1]]
        held_before = np.where(first, False, np.r_[False, self.attached[:-1] > 0.5])
        return held_before & (self.suction < 0.5)


def smoothed_motion(q: np.ndarray, suction_after: np.ndarray, smoothing) -> np.ndarray:
    """(T-1, n) per-step joint motion of a (T, n) joint trajectory, filtered within suction phases.

    The filter (moving average, `smoothing.window` samples, `smoothing.passes` times) runs over
    each run of steps with the same suction command separately. Across a switch the motion
    reverses (down onto the panel, suction on, up with it), and one 25-sample average over the
    switch would replace the final approach by the mean of approach and lift: a policy cloned
    from that stops short of the panel (measured: 0-12% pickups instead of 100% on the desk
    scene). A phase shorter than the window is filtered with the longest odd window it holds.
    """
    from mjxbench.demos.filters import SmoothingConfig, smooth

    motion = np.diff(np.asarray(q, np.float64), axis=0)
    out = np.empty_like(motion)
    switches = np.flatnonzero(np.diff(suction_after[: len(motion)]) != 0) + 1
    for segment in np.split(np.arange(len(motion)), switches):
        window = min(smoothing.window, len(segment) - (1 - len(segment) % 2))
        out[segment] = smooth(motion[segment], SmoothingConfig(window, smoothing.passes))
    return out


def demo_steps(episodes: Sequence, smoothing=None, images: Sequence[np.ndarray] | None = None) -> DemoSteps:
    """DemoSteps of demonstrations (mjxbench.demos.dataset.Episode or anything indexable alike).

    `smoothing` is a mjxbench.demos.filters.SmoothingConfig (default: the paper's 25 x 2).
    `images`: per episode, (T, D) frozen-backbone features of its agent view, appended to every
    observation vector as `obs_features(obs, image)` appends them at test time.
    """
    from mjxbench.demos.filters import SmoothingConfig

    smoothing = smoothing or SmoothingConfig()
    episodes = list(episodes)
    if not episodes:
        raise ValueError("no demonstrations given; collect some with experiments/collect_demos.py")
    n_joints = {int(ep.n_joints) for ep in episodes}
    scenes = {ep.scene for ep in episodes}
    if len(n_joints) > 1 or len(scenes) > 1:
        raise ValueError(f"demonstrations mix scenes {sorted(scenes)} / arms with {sorted(n_joints)} joints; "
                         "train on one scene at a time")
    (n,) = n_joints
    if images is not None and [len(x) for x in images] != [ep.length for ep in episodes]:
        raise ValueError(f"images has {[len(x) for x in images]} frames per episode but the demonstrations have "
                         f"{[ep.length for ep in episodes]}: pass the features of these episodes, in order")
    parts = []
    for i, ep in enumerate(episodes):
        t = ep.length
        if t < 2:
            raise ValueError(f"demonstration {i} (seed {ep.seed}) has {t} step; a transition needs 2")
        feats = episode_features(ep)
        if images is not None:
            feats = np.concatenate([feats, np.asarray(images[i], np.float32)], axis=1)
        q = np.asarray(ep["obs/joints"][:, :n], np.float64)
        suction_after = ep["action/ee_delta"][:, SUCTION_COLUMN] > 0
        cmd = suction_command(ep)
        phase = (np.cumsum(cmd) > 0).astype(np.int32)
        first_on = int(np.argmax(phase)) if phase.any() else t - 1
        ee = np.asarray(ep["obs/ee"], np.float32)
        after = lambda x: np.concatenate([x[1:], x[-1:]])  # noqa: E731  (the terminal step repeats its own)
        motion = smoothed_motion(q, suction_after, smoothing).astype(np.float32)
        parts.append(DemoSteps(
            obs=feats,
            next_obs=after(feats),
            ee=ee,
            next_ee=after(ee),
            q=q.astype(np.float32),
            dq=np.concatenate([motion, np.zeros((1, n), np.float32)]),
            suction=suction_after.astype(np.float32),
            action=np.asarray(ep["action/joint_delta"], np.int32),
            phase=phase,
            next_phase=after(phase),
            grasp=np.repeat(ee[first_on][None], t, 0),
            placed=np.repeat(np.asarray(ep["obs/object"][-1], np.float32)[None], t, 0),
            attached=after(np.asarray(ep["obs/suction"][:, 1], np.float32)),
            target=after(np.asarray(ep["obs/target"], np.float32)),
            label=np.asarray(ep["action/ee_delta"], np.float32),
            episode=np.full(t, i, np.int32),
            terminal=np.arange(t) == t - 1,
        ))
    return DemoSteps(*(np.concatenate(cols) for cols in zip(*parts, strict=True)))


def load_demos(env, path=None, n: int | None = None, seed: int = 0, batch_size: int = 16) -> tuple[list, dict]:
    """Demonstrations for `env`'s scene: the episode store at `path`, or `n` fresh scripted-expert ones.

    Fresh ones are collected in `env`'s action space with mjxbench.demos.collect (successful
    episodes only), `batch_size` rollouts per program run (episode i is placement i whatever the
    batch). -> (episodes, info: source, action_space, count, sha256 of their contents).
    """
    import hashlib

    from mjxbench.demos.dataset import Dataset

    if path is not None:
        ds = Dataset(path)
        if ds.scene != env.task.name:
            raise ValueError(f"demonstrations in {path} are of scene {ds.scene!r}, not {env.task.name!r}; "
                             f"pass --scene {ds.scene} or another --demos store")
        if n is not None and n > len(ds):
            raise ValueError(f"asked for {n} demonstrations but {path} holds {len(ds)}; collect more or lower n")
        episodes = [ds.load(i, ()) for i in range(len(ds) if n is None else n)]  # the required fields, no images
        info = {"source": str(path), "action_space": ds.config.get("action_space")}
    else:
        if n is None or n < 2:
            raise ValueError(f"collecting demonstrations needs n >= 2 (a train/validation split), got {n}")
        from mjxbench.demos.collect import collect_episodes

        episodes = collect_episodes(env, n, seed=seed, batch_size=batch_size)
        info = {"source": "scripted expert", "action_space": env.action_space, "seed": seed}
    digest = hashlib.sha256()
    for ep in episodes:
        for key in ("obs/joints", "action/joint_delta", "action/ee_delta"):
            digest.update(np.ascontiguousarray(ep[key]).tobytes())
    return episodes, {**info, "count": len(episodes), "sha256": digest.hexdigest()}


