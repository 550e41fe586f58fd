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
mid-save leaves the previous checkpoint as the latest.

The run plumbing the trainers' CLIs share sits here too. `run_resumable` is the chunked
training loop: it calls jitted chunk
functions, shows a tqdm bar, checkpoints every few chunks and on Ctrl-C, and continues from the
latest checkpoint with `resume=True`, so an interrupted run ends with the same state as an
uninterrupted one (the state pytree must hold everything the chunks read: RNG, counters,
optimizer, buffers). `plot_history` draws its curves, `evaluate_pooled` scores one policy per
seed with a shared (compiled-once) Evaluator.
"""

from __future__ import annotations

import contextlib
import json
import pathlib
import signal
import sys
import threading
from collections.abc import Callable, Mapping, Sequence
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


# -- the resumable chunked loop ------------------------------------------------------------------
Stage = tuple[str, Callable[[Any], tuple[Any, dict]], int]  # (name, jitted chunk fn, number of chunks)


class Interrupted(KeyboardInterrupt):
    """Training stopped by Ctrl-C or SIGTERM after its checkpoint was saved (the message is printed)."""


class _Signals:
    """SIGINT and SIGTERM both raise KeyboardInterrupt, except inside `deferred()`.

    A signal arriving while a checkpoint is written is held until the write is complete, so a
    second Ctrl-C (or a scheduler's SIGTERM right after a SIGINT) cannot leave half a save
    behind or a traceback. Installed only in the main thread (Python delivers signals there).
    """

    def __init__(self):
        self.depth, self.pending, self.previous = 0, None, {}

    def _handler(self, signum, frame):
        if self.depth:
            self.pending = signum
        else:
            raise KeyboardInterrupt(signal.Signals(signum).name)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc):
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)

    @contextlib.contextmanager
    def deferred(self, reraise: bool = True):
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1
        if reraise and self.pending is not None and not self.depth:
            signum, self.pending = self.pending, None
            raise KeyboardInterrupt(signal.Signals(signum).name)


def run_resumable(
    stages: Sequence[Stage],
    state,
    *,
    directory,
    meta: Mapping[str, Any],
    resume: bool = False,
    every: int = 5,
    postfix: Callable[[str, dict], dict] | None = None,
    desc: str = "train",
    max_to_keep: int = 3,
    constants=None,
    on_row: Callable[[int, str, dict], None] | None = None,
):
    """Run `stages` in order from `state`; -> (final state, history: list of per-chunk metric dicts).

    Each chunk fn maps state -> (state, metrics); metrics (floats, or lists over a leading run
    axis such as seeds) are kept in the history, which travels in the checkpoint's meta
    so the curves of a resumed run equal those of an uninterrupted one. `meta` identifies the run
    (config, scene, shapes): resuming from a checkpoint whose meta differs raises CheckpointError.
    `constants` (a pytree the chunks do not change, e.g. the normalisers a deployed policy needs)
    is stored in every checkpoint beside the state, so a checkpoint can be exported to a policy
    artifact on its own (`mjxbench.policies.export`).

    `on_row(chunks_done, stage, row)` sees each new row as it is made (mjxbench.logs.TrainLog.row).

    Ctrl-C or SIGTERM at any moment saves the current state (unless the latest checkpoint
    already holds it), prints one line and raises `Interrupted`.
    """
    if every < 1:
        raise ValueError(f"checkpoint every={every} chunks must be >= 1")
    directory = pathlib.Path(directory)
    total = sum(n for _, _, n in stages)
    done, history = 0, []
    stored_tree = (lambda s: s) if constants is None else (lambda s: {"state": s, "constants": constants})
    if resume:
        restored, stored, done = restore(directory, like=stored_tree(state), expect_meta=meta)
        state = restored if constants is None else restored["state"]
        history = list(stored["history"])
        if len(history) != done:
            raise CheckpointError(f"checkpoint {directory / str(done)} is inconsistent: {len(history)} history rows")
    elif latest_step(directory) is not None:
        raise CheckpointError(
            f"{directory} already holds checkpoints (latest step {latest_step(directory)}); pass --resume "
            "to continue that run, or choose another --out"
        )

    def checkpoint(state, done):
        with guard.deferred(reraise=False):
            if latest_step(directory) != done:  # a periodic save of this very step may exist already
                save(directory, done, stored_tree(state), {**meta, "history": history, "total_chunks": total},
                     max_to_keep=max_to_keep)

    from tqdm import tqdm

    bar = tqdm(total=total, initial=done, desc=desc, unit="chunk", dynamic_ncols=True)
    with _Signals() as guard:
        try:
            offset = 0
            for name, fn, n in stages:
                for _ in range(max(0, done - offset), n):
                    new_state, metrics = fn(state)
                    # JSON-normalised now (NaN -> None), so a resumed history equals an uninterrupted one
                    row = to_json_safe({"stage": name, **jax.device_get(metrics)}, "chunk metrics")
                    with guard.deferred():  # state, history and counter advance together
                        state = new_state
                        history.append(row)
                        done += 1
                    bar.update(1)
                    if postfix is not None:
                        bar.set_postfix(postfix(name, row), refresh=False)
                    if on_row is not None:
                        on_row(done, name, row)
                    if done % every == 0 or done == total:
                        checkpoint(state, done)
                        if guard.pending is not None:
                            raise KeyboardInterrupt(signal.Signals(guard.pending).name)
                offset += n
        except KeyboardInterrupt as e:
            bar.close()
            checkpoint(state, done)
            print(f"\n{e or 'interrupted'}: stopped after {done}/{total} chunks; checkpoint saved in {directory}. "
                  "Rerun the same command with --resume to continue.", file=sys.stderr)
            raise Interrupted(str(e)) from None
    bar.close()
    return state, history


def run_cli(main: Callable[[Any], Any], args) -> Any:
    """Run a training CLI's `main(args)`: Ctrl-C or SIGTERM anywhere ends it with one line and exit 130.

    Inside `run_resumable` the interrupt saves a checkpoint and says so; before training starts
    (collecting demonstrations, compiling) or after it (evaluating) there is nothing to lose:
    a rerun with --resume continues from the last checkpoint, or starts when there is none.
    """
    with _Signals():
        try:
            return main(args)
        except Interrupted:
            sys.exit(130)
        except KeyboardInterrupt as e:
            print(f"\n{e or 'interrupted'}: stopped outside the training loop; rerun the same command "
                  "(with --resume once a checkpoint exists) to continue.", file=sys.stderr)
            sys.exit(130)


def plot_history(history: Sequence[Mapping[str, Any]], path, panels: Mapping[str, Sequence[str]], title: str = ""):
    """One PNG of per-chunk curves: a panel per title, a line per metric (per run when metrics are lists)."""
    from matplotlib.figure import Figure

    path = pathlib.Path(path)
    fig = Figure(figsize=(4.2 * len(panels), 3.4))
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    x = np.arange(1, len(history) + 1)
    for ax, (panel, keys) in zip(axes, panels.items(), strict=True):
        for key in keys:
            values = [np.atleast_1d(np.asarray(row.get(key), float)) for row in history]
            width = max(v.size for v in values)
            y = np.stack([np.broadcast_to(v, (width,)) for v in values])
            if np.all(np.isnan(y)):
                continue
            for run in range(y.shape[1]):
                ax.plot(x, y[:, run], "o-", markersize=2, label=key if run == 0 else None,
                        color=f"C{keys.index(key)}", alpha=1.0 if y.shape[1] == 1 else 0.6)
            if "loss" in panel and np.nanmin(y) > 0:
                ax.set_yscale("log")  # losses span decades (TD jumps at each target-network copy)
        stages = [row.get("stage") for row in history]
        for i in range(1, len(stages)):
            if stages[i] != stages[i - 1]:
                ax.axvline(i + 0.5, color="grey", linestyle=":", linewidth=1)
        ax.set_title(panel)
        ax.set_xlabel("chunk")
        ax.set_xlim(0.5, len(history) + 0.5)
        if any(ax.get_legend_handles_labels()[1]):
            ax.legend(fontsize="small")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def evaluate_pooled(evaluator, params_per_seed: Sequence[Any]) -> dict:
    """Evaluator results of each seed's params, pooled: stage blocks over all seeds' rollouts.

    -> the first seed's result dict (scene, tolerances, perturbation, ...) with "pickup"/"place"/
    "align" replaced by pooled rates and "per_seed" holding each seed's own rates.
    """
    from mjxbench.eval.evaluator import STAGES
    from mjxbench.eval.stats import rate_with_ci

    results = [evaluator.evaluate(p) for p in params_per_seed]
    pooled = dict(results[0])
    rollouts = [r.pop("per_rollout") for r in results]
    pooled.pop("per_rollout")
    for stage in STAGES:
        pooled[stage] = rate_with_ci(np.concatenate([np.asarray(r[stage], bool) for r in rollouts]))
    pooled["per_seed"] = [{s: r[s]["rate"] for s in STAGES} for r in results]
    pooled["n_seeds"] = len(results)
    return pooled
