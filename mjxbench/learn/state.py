"""Orbax checkpoints of any training-state pytree, refused loudly when they do not fit the run.

    save(path, step, state, meta)                       -> path/<step>/{state, meta}
    state, meta, step = restore(path, like=init_state, expect_meta={"scene": "desk", ...})

`meta` is a JSON dict (config, scene, network shape, progress, loss history). Next to it the
checkpoint records the tree signature of `state` (every leaf's path, shape and dtype), so a
restore checks three things before reading a single array, each with its own message: the
checkpoint exists and is readable; every `expect_meta` entry equals the stored one (another
scene, another config); the stored tree has the structure, shapes and dtypes of `like` (another
network shape, another number of environments). Saves are synchronous so a checkpoint written
on Ctrl-C is complete when the process exits, and orbax's rename-on-commit means a run killed
mid-save leaves the previous checkpoint as the latest. The chunked loop that writes them is
mjxbench.learn.loop.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from mjxbench.provenance import to_json_safe

_TREE_KEY = "__tree__"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable, or belongs to another run; the message says which."""


def tree_signature(tree) -> dict[str, list]:
    """{leaf path: [shape, dtype]} of a pytree (arrays or ShapeDtypeStructs)."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {
        jax.tree_util.keystr(path): [list(np.shape(leaf)), str(getattr(leaf, "dtype", None) or np.asarray(leaf).dtype)]
        for path, leaf in leaves
    }


def _manager(path: pathlib.Path, max_to_keep: int | None = None, create: bool = True) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep, create=create, enable_async_checkpointing=False
    )
    return ocp.CheckpointManager(path.absolute(), options=options, item_names=("state", "meta"))


def save(path, step: int, pytree_state, meta: Mapping[str, Any], *, max_to_keep: int | None = 3) -> pathlib.Path:
    """Write `pytree_state` and `meta` as checkpoint `step` under `path`; keeps the newest `max_to_keep`."""
    path = pathlib.Path(path)
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
        raise ValueError(f"checkpoint step must be an int >= 0, got {step!r}")
    if _TREE_KEY in meta:
        raise ValueError(f"meta key {_TREE_KEY!r} is reserved for the tree signature")
    stored_meta = {**to_json_safe(dict(meta), "checkpoint meta"), _TREE_KEY: tree_signature(pytree_state)}
    with _manager(path, max_to_keep) as mngr:
        mngr.save(
            int(step),
            args=ocp.args.Composite(state=ocp.args.StandardSave(_without_empty(pytree_state)),
                                    meta=ocp.args.JsonSave(stored_meta)),
            force=True,
        )
        mngr.wait_until_finished()
    return path / str(int(step))


def latest_step(path) -> int | None:
    """The newest committed checkpoint step under `path`, or None if there is none."""
    path = pathlib.Path(path)
    if not path.is_dir():
        return None
    with _manager(path, create=False) as mngr:
        return mngr.latest_step()


def read_meta(path, step: int | None = None) -> tuple[dict, int]:
    """(meta, step) of checkpoint `step` (default: the latest), without reading the state."""
    path = pathlib.Path(path)
    step = _resolve_step(path, step)
    try:
        with _manager(path, create=False) as mngr:
            meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as e:  # orbax raises many types for a damaged directory
        raise CheckpointError(
            f"checkpoint {path / str(step)} is unreadable or corrupt ({type(e).__name__}: {e}); "
            "delete that step directory to fall back to the previous one, or start without --resume"
        ) from e
    if not isinstance(meta, dict) or _TREE_KEY not in meta:
        raise CheckpointError(f"checkpoint {path / str(step)} has no tree signature; it was not written by mjxbench")
    return meta, step


def restore(path, like, expect_meta: Mapping[str, Any] | None = None, step: int | None = None):
    """-> (state shaped like `like`, meta, step). Raises CheckpointError naming what does not fit."""
    path = pathlib.Path(path)
    meta, step = read_meta(path, step)
    where = path / str(step)
    if expect_meta:
        expected = to_json_safe(dict(expect_meta), "expect_meta")
        diffs = [key for key in expected if meta.get(key, _Missing) != expected[key]]
        if diffs:
            lines = [f"  {k}: checkpoint has {_short(meta.get(k, '<absent>'))}, this run has {_short(expected[k])}"
                     for k in diffs]
            raise CheckpointError(
                f"checkpoint {where} belongs to a different run:\n" + "\n".join(lines) +
                "\nresume with the original settings, or point --out at a new directory"
            )
    stored, wanted = meta.pop(_TREE_KEY), tree_signature(like)
    if stored != wanted:
        missing = sorted(set(wanted) - set(stored))
        extra = sorted(set(stored) - set(wanted))
        changed = [k for k in wanted if k in stored and stored[k] != wanted[k]]
        lines = [f"  {k}: checkpoint {stored[k][1]}{tuple(stored[k][0])}, expected {wanted[k][1]}{tuple(wanted[k][0])}"
                 for k in changed[:8]]
        lines += [f"  {k}: not in the checkpoint" for k in missing[:4]]
        lines += [f"  {k}: in the checkpoint but not in this run's state" for k in extra[:4]]
        raise CheckpointError(
            f"checkpoint {where} does not fit this run's state (network shape, number of envs or "
            "buffer size differ):\n" + "\n".join(lines)
        )
    abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, _without_empty(like))
    try:
        with _manager(path, create=False) as mngr:
            state = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))["state"]
    except Exception as e:
        raise CheckpointError(
            f"checkpoint {where} could not be read ({type(e).__name__}: {e}); it is corrupt or "
            "incomplete: delete that step directory to fall back to the previous one"
        ) from e
    leaves, treedef = jax.tree_util.tree_flatten(like)
    restored = jax.tree_util.tree_leaves(state, is_leaf=lambda x: x is None)
    return jax.tree_util.tree_unflatten(treedef, [a if r is None else r for a, r in zip(leaves, restored, strict=True)]), meta, step


def restore_raw(path, step: int | None = None) -> tuple[Any, dict, int]:
    """(stored tree as nested dicts/lists of arrays, meta, step) without a template of the state.

    For readers that need a part of a checkpoint (e.g. an exporter taking the network weights)
    and cannot build the whole training state; NamedTuple fields come back as dict keys.
    """
    path = pathlib.Path(path)
    meta, step = read_meta(path, step)
    try:
        with _manager(path, create=False) as mngr:
            tree = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))["state"]
    except Exception as e:
        raise CheckpointError(f"checkpoint {path / str(step)} could not be read ({type(e).__name__}: {e}); it is "
                              "corrupt or incomplete: delete that step directory to fall back to the previous one") from e
    meta.pop(_TREE_KEY)
    return tree, meta, step


def _without_empty(tree):
    """Zero-size leaves (e.g. MJX's empty actuator-activation array) as None: orbax cannot store them."""
    return jax.tree_util.tree_map(lambda x: None if np.size(x) == 0 else x, tree)


def _resolve_step(path: pathlib.Path, step: int | None) -> int:
    available = []
    if path.is_dir():
        with _manager(path, create=False) as mngr:
            available = list(mngr.all_steps())
    if not available:
        raise CheckpointError(f"no checkpoint found under {path}; train without --resume first")
    if step is None:
        return max(available)
    if step not in available:
        raise CheckpointError(f"checkpoint step {step} not found under {path}; available steps: {sorted(available)}")
    return int(step)


class _MissingType:
    def __repr__(self):
        return "<absent>"


_Missing = _MissingType()


def _short(value, limit: int = 160) -> str:
    text = json.dumps(value, sort_keys=True) if not isinstance(value, str) else repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."

