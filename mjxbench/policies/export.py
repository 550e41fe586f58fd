"""Export a training run's checkpoint to a policy artifact.

    python -m mjxbench.policies.export RUN_DIR [--step N] [--out DIR]     # default DIR: RUN_DIR/artifact

RUN_DIR is a train_mlp.py / train_dqn.py run (its `checkpoints/`, or one step directory in it)
or a finetune_flow_head.py run (its `policy/` checkpoint). RL trainers store in every checkpoint
what the artifact needs beyond the weights: the run meta's "artifact" recipe (family, network
config, scene, how to pick the exported run among seeds x alphas) and the deployed policy's
constants (normalisers) beside the state. The exported artifact equals the one the trainer
writes at the end of the same run.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Annotated

import numpy as np
import tyro

from mjxbench.policies import artifact

RECIPE_KEY = "artifact"
WEIGHTS = ("net", "params")  # the deployed params' field <- the training state's field


def recipe(family: str, config: dict, scene: str, select: dict | None = None) -> dict:
    """The run-meta entry a trainer stores so its checkpoints can be exported.

    `select` = {"metric": name, "groups": G}: the runs (leading state axis) form G equal groups
    (alphas x seeds, alpha-major); the group with the best mean final `metric` is exported,
    its first run. None: run 0.
    """
    fam = artifact.families()[family]
    return {"family": family, "module": fam.build.__module__, "config": config, "scene": scene, "select": select}


def select_run(rec: dict, history: list) -> int:
    select = rec.get("select")
    if not select:
        return 0
    values = np.asarray(history[-1][select["metric"]], float).reshape(int(select["groups"]), -1)
    return int(np.argmax(values.mean(1))) * values.shape[1]


def _pick(nested, path):
    """The value at a jax key path (of the deployed params) in orbax's nested dicts and lists."""
    import jax

    node = nested
    for entry in path:
        if isinstance(entry, jax.tree_util.GetAttrKey):
            node = node[entry.name]
        elif isinstance(entry, jax.tree_util.DictKey):
            node = node[entry.key]
        elif isinstance(entry, jax.tree_util.SequenceKey):
            node = node[entry.idx] if isinstance(node, (list, tuple)) else node[str(entry.idx)]
        else:
            raise TypeError(f"unsupported key path entry {entry!r}")
    return node


def shaped_like(like, nested):
    """`nested` (dicts/lists of arrays) as the pytree structure of the template `like`."""
    import jax
    import jax.numpy as jnp

    leaves, treedef = jax.tree_util.tree_flatten_with_path(like)
    out = []
    for path, leaf in leaves:
        try:
            value = np.asarray(_pick(nested, path))
        except (KeyError, IndexError) as e:
            raise artifact.ArtifactError(f"the checkpoint has no {jax.tree_util.keystr(path)} ({e})") from e
        if value.shape != tuple(leaf.shape):
            raise artifact.ArtifactError(f"{jax.tree_util.keystr(path)}: checkpoint {value.shape}, network {tuple(leaf.shape)}")
        out.append(jnp.asarray(value, leaf.dtype))
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(like), out)


def _checkpoint_dir(run_dir: pathlib.Path, step: int | None) -> tuple[pathlib.Path, int | None]:
    if (run_dir / "checkpoints").is_dir():
        return run_dir / "checkpoints", step
    if run_dir.name.isdigit() and step is None:  # a step directory
        return run_dir.parent, int(run_dir.name)
    return run_dir, step


def export_run(run_dir, out=None, step: int | None = None) -> pathlib.Path:
    """Write the policy artifact of a training run's checkpoint (default: the latest) -> its path."""
    from mjxbench.learn import state as ckpt
    from mjxbench.envs import make

    run_dir = pathlib.Path(run_dir)
    command = f"python -m mjxbench.policies.export {run_dir}" + ("" if step is None else f" --step {step}")
    from mjxbench.vla.policy import POLICY_DIR, export_artifact

    if (run_dir / POLICY_DIR).is_dir() or run_dir.name == POLICY_DIR:
        root = run_dir if (run_dir / POLICY_DIR).is_dir() else run_dir.parent
        return export_artifact(run_dir, out or root / artifact.ARTIFACT_DIR, command=command)
    directory, step = _checkpoint_dir(run_dir, step)
    meta, step = ckpt.read_meta(directory, step)
    rec = meta.get(RECIPE_KEY)
    if rec is None:
        raise artifact.ArtifactError(
            f"checkpoint {directory / str(step)} (trainer {meta.get('trainer')!r}) records no artifact recipe: it was "
            "written before checkpoints could be exported; retrain with the same command"
        )
    fam = artifact._family(rec["family"], rec["module"])
    spaces = (fam.action_space,) if isinstance(fam.action_space, str) else fam.action_space
    env = make(rec["scene"], action_space=rec["config"].get("action_space", spaces[0]))
    _, like = fam.build(rec["config"], env)
    tree, meta, step = ckpt.restore_raw(directory, step)
    run = select_run(rec, meta["history"])
    field, state_field = WEIGHTS
    weights = _pick(tree["state"], [_attr(state_field)])
    fields = {**tree["constants"], field: _index(weights, run)}
    params = shaped_like(like, fields)
    root = directory.parent if directory.name == "checkpoints" else directory
    extra = {"exported_from": str(directory / str(step)), "step": step, "total_chunks": meta.get("total_chunks"),
             "run": run, "trainer": meta.get("trainer"), "train_config": meta.get("config")}
    return artifact.save(out or root / artifact.ARTIFACT_DIR, family=rec["family"], params=params, config=rec["config"],
                         env=env, command=command, extra=extra)


def _attr(name):
    import jax

    return jax.tree_util.GetAttrKey(name)


def _index(tree, i: int):
    import jax

    return jax.tree_util.tree_map(lambda a: np.asarray(a)[i], tree)


@dataclasses.dataclass(frozen=True)
class Args:
    run_dir: Annotated[pathlib.Path, tyro.conf.Positional]
    out: pathlib.Path | None = None  # default: RUN_DIR/artifact
    step: int | None = None  # default: the latest checkpoint


def main(args: Args) -> pathlib.Path:
    path = export_run(args.run_dir, args.out, args.step)
    print(f"wrote policy artifact {path}")
    return path


if __name__ == "__main__":
    import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)

    main(tyro.cli(Args))
