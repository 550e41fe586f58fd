"""Scripted-expert episodes for the generated task corpus: one compiled program per task family.

Tasks of a family (`mjxbench.scenes.corpus`) share their model structure, so their envs differ
only in arrays: the MJX model's numbers (body poses, geom sizes, masses, colours, camera poses),
the home data and the panel's start and size. `FamilyData` stacks what differs across the tasks
and `bind` puts one task's slice into a copy of the family's first env, inside the traced rollout:
one jitted, vmapped program then runs the expert on every task of the family at once, the task
of each rollout passed as data. Episodes go to one store per task (``<out>/<task name>``), so a
task's episodes have its own instruction and scene; collection proceeds in rounds (every task
once per slot of a round) and resumes after a crash: finished rounds are recorded in
``<out>/<family>.progress.json``, and a rollout already stored (its seed) is never written twice.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjxbench.demos.collect import CollectConfig, _image_observer, episode_from_batch, scene_config
from mjxbench.demos.dataset import Dataset, EpisodeWriter
from mjxbench.demos.expert import ExpertConfig, intended_action, make_expert
from mjxbench.envs.panel_env import PanelEnv
from mjxbench.eval.evaluator import make_rollout, per_rollout, rollout_keys
from mjxbench.scenes.corpus import by_family
from mjxbench.sharding import batch_sharding, check_cpu_batch, devices_for

# PanelEnv's per-task arrays: everything its reset/step/observation reads that a task changes.
BOUND_ATTRS = ("mjx_model", "_data0", "_piece_start", "_target_mocap0", "_base_eq_data", "piece_half")
# Static (non-array) model fields that may differ across a family: the names (the model is named
# after its task), and what only height fields and keyframes read, neither of which a rollout
# uses (reset starts from the env's own data).
_IGNORED_STATIC = ("names", "_impl.geom_rbound_hfield", "key_qpos", "key_qvel", "key_mpos", "key_mquat", "key_ctrl")


def _static_fields(node, prefix: str = "") -> dict[str, np.ndarray]:
    """The numpy (static, non-pytree) fields of an MJX dataclass tree, by dotted path."""
    out = {}
    if dataclasses.is_dataclass(node):
        for f in dataclasses.fields(node):
            value = getattr(node, f.name)
            if isinstance(value, np.ndarray):
                out[prefix + f.name] = value
            elif dataclasses.is_dataclass(value):
                out.update(_static_fields(value, f"{prefix}{f.name}."))
    return out


def _normalise_model(model, template):
    """``model`` with the static fields in _IGNORED_STATIC set to ``template``'s."""
    def get(node, dotted):
        for part in dotted.split("."):
            node = getattr(node, part)
        return node

    return model.tree_replace({k: get(template, k) for k in _IGNORED_STATIC})


@dataclasses.dataclass(frozen=True)
class FamilyData:
    """Per-task env arrays of a family: the first task's tree, and the leaves that differ, stacked."""

    treedef: object
    leaves: tuple  # the first task's leaves
    varying: tuple[int, ...]  # positions of the leaves that differ across tasks
    stacked: tuple  # (n_tasks, ...) per varying leaf

    @classmethod
    def of(cls, envs: list[PanelEnv]) -> FamilyData:
        template = envs[0]
        trees = []
        for env in envs:
            attrs = {name: getattr(env, name) for name in BOUND_ATTRS}
            attrs["mjx_model"] = _normalise_model(env.mjx_model, template.mjx_model)
            trees.append(attrs)
        flat = [jax.tree_util.tree_flatten(t) for t in trees]
        treedef = flat[0][1]
        for env, (_, td) in zip(envs, flat, strict=True):
            if td != treedef:
                a, b = _static_fields(template.mjx_model), _static_fields(env.mjx_model)
                differ = sorted(k for k in a if k not in _IGNORED_STATIC and not np.array_equal(a[k], b[k]))
                raise ValueError(
                    f"tasks {template.task.name!r} and {env.task.name!r} differ in model structure "
                    f"(static fields {differ or 'of the data'}); one family's tasks may differ only in numbers. "
                    "Put them in separate families."
                )
        leaves = [np.asarray(leaf) for leaf in flat[0][0]]
        varying = tuple(
            i for i, leaf in enumerate(leaves)
            if any(not np.array_equal(leaf, np.asarray(f[0][i])) for f in flat[1:])
        )
        stacked = tuple(jnp.stack([jnp.asarray(f[0][i]) for f in flat]) for i in varying)
        return cls(treedef, tuple(flat[0][0]), varying, stacked)

    @property
    def n_tasks(self) -> int:
        return int(self.stacked[0].shape[0]) if self.stacked else 1

    def select(self, task_index: np.ndarray) -> tuple:
        """The varying leaves of the given tasks, one row per rollout."""
        return tuple(x[np.asarray(task_index)] for x in self.stacked)

    def rebuild(self, varying_leaves) -> dict:
        """One task's attribute tree from its varying leaves (traced inside a vmapped program)."""
        leaves = list(self.leaves)
        for i, leaf in zip(self.varying, varying_leaves, strict=True):
            leaves[i] = leaf
        return jax.tree_util.tree_unflatten(self.treedef, leaves)


def bind(template: PanelEnv, attrs: dict) -> PanelEnv:
    """A shallow copy of ``template`` whose per-task arrays are ``attrs`` (FamilyData.rebuild)."""
    env = copy.copy(template)
    for name, value in attrs.items():
        setattr(env, name, value)
    return env


class FamilyCollector:
    """One compiled recorded expert rollout for every task of a family; rounds of them."""

    def __init__(self, tasks, expert: ExpertConfig, config: CollectConfig, per_task: int = 1,
                 perturbation: str = "paper"):
        if per_task < 1:
            raise ValueError(f"per_task={per_task} must be >= 1 (rollouts of each task per round).")
        self.envs = [PanelEnv(task, action_space="ee_delta", perturbation=perturbation) for task in tasks]
        self.tasks, self.config, self.expert, self.per_task = list(tasks), config, expert, per_task
        self.data = FamilyData.of(self.envs)
        self.max_steps = int(config.max_steps or self.envs[0].episode_steps)
        template = self.envs[0]

        def rollout(varying, key):
            env = bind(template, self.data.rebuild(varying))
            run = make_rollout(env, make_expert(env, expert), self.max_steps, record=True,
                               observe=_image_observer(env, config), label=intended_action)
            return per_rollout(run)(None, key)

        self.batch_size = len(tasks) * per_task
        n_dev = devices_for(self.batch_size)
        check_cpu_batch(self.batch_size, n_dev, "tasks per family x per_task")
        self._sharding = batch_sharding(n_dev)
        self._run = jax.jit(jax.vmap(rollout), in_shardings=(self._sharding, self._sharding),
                            out_shardings=self._sharding)

    def round(self, r: int):
        """Round ``r``: every task ``per_task`` times -> (per rollout (task, index, episode or None), outcome)."""
        task_of = np.tile(np.arange(len(self.tasks)), self.per_task)
        index = r * self.batch_size + np.arange(self.batch_size)
        keys = rollout_keys(self.config.seed, index, self.config.purpose)
        varying, keys = jax.device_put((self.data.select(task_of), keys), self._sharding)
        outcome, traj = jax.device_get(self._run(varying, keys))
        episodes = [
            (int(t), int(i), episode_from_batch(self.envs[t], self.config, self.max_steps, b, int(i), outcome, traj))
            for b, (t, i) in enumerate(zip(task_of, index, strict=True))
        ]
        return episodes, outcome


def _write_json(path: Path, value) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(value, f, indent=1)
    os.replace(tmp, path)


def store_config(env: PanelEnv, config: CollectConfig, expert: ExpertConfig) -> dict:
    return {**scene_config(env, config), "expert": dataclasses.asdict(expert), "task": dataclasses.asdict(env.task)}


def collect_family(out: Path, tasks, episodes_per_task: int, max_rounds: int, expert: ExpertConfig,
                   config: CollectConfig, per_task: int = 1, log=print) -> dict:
    """Collect until every task has ``episodes_per_task`` successful episodes or ``max_rounds`` ran.

    Returns the family's tally: attempts and successes per stage over all rounds (resumed ones
    included), episodes kept per task.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    family = "_".join(tasks[0].name.split("_")[1:3])
    progress_path = out / f"{family}.progress.json"
    progress = json.loads(progress_path.read_text()) if progress_path.exists() else {"rounds": {}}
    names = [t.name for t in tasks]
    collector = None
    writers = {}
    try:
        for r in range(max_rounds):
            if all(c >= episodes_per_task for c in _counts(out, names).values()):
                break
            if str(r) in progress["rounds"]:
                continue
            if collector is None:
                collector = FamilyCollector(tasks, expert, config, per_task)
                for env in collector.envs:
                    writers[env.task.name] = EpisodeWriter(out / env.task.name, env.task.name,
                                                           store_config(env, config, expert))
            episodes, outcome = collector.round(r)
            for t, index, episode in episodes:
                writer = writers[names[t]]
                if episode is not None and index not in writer.seeds and len(writer.completed) < episodes_per_task:
                    writer.write(episode)
            progress["rounds"][str(r)] = {
                "tasks": [names[t] for t, _, _ in episodes],
                **{s: np.asarray(outcome[s]).astype(bool).tolist() for s in ("pickup", "place", "align")},
            }
            _write_json(progress_path, progress)
            kept = {n: len(w.completed) for n, w in writers.items()}
            log(f"[{family}] round {r}: align {int(np.sum(outcome['align']))}/{len(episodes)}; kept {kept}")
    finally:
        for w in writers.values():
            w.close()
    return family_tally(out, family, names, progress)


def _counts(out: Path, names: list[str]) -> dict[str, int]:
    return {n: len(Dataset(out / n)) if (out / n / "meta.json").exists() else 0 for n in names}


def family_tally(out: Path, family: str, names: list[str], progress: dict) -> dict:
    rounds = progress["rounds"].values()
    attempts = sum(len(r["tasks"]) for r in rounds)
    tally = {"family": family, "tasks": len(names), "attempts": attempts}
    for stage in ("pickup", "place", "align"):
        hits = sum(sum(r[stage]) for r in rounds)
        tally[stage] = {"successes": hits, "rate": hits / attempts if attempts else None}
    tally["episodes"] = _counts(out, names)
    tally["frames"] = sum(sum(Dataset(out / n).lengths) for n in names if (out / n / "meta.json").exists())
    return tally


def collect_corpus(out: Path, tasks, episodes_per_task: int, max_rounds: int, expert: ExpertConfig,
                   config: CollectConfig, per_task: int = 1, log=print) -> list[dict]:
    """Every family of ``tasks`` (one compile each) into ``out``; the per-family tallies."""
    return [collect_family(out, fam_tasks, episodes_per_task, max_rounds, expert, config, per_task, log)
            for fam_tasks in by_family(list(tasks)).values()]
