"""The resumable chunked training loop every trainer runs, and the interrupt handling of their CLIs.

`run_resumable` calls jitted chunk functions, shows a tqdm bar, checkpoints (mjxbench.learn.state)
every few chunks and on Ctrl-C or SIGTERM, and continues from the latest checkpoint with
`resume=True`, so an interrupted run ends with the same state as an uninterrupted one (the state
pytree must hold everything the chunks read: RNG, counters, optimizer, buffers). `run_cli` runs a
training CLI's main so that an interrupt anywhere ends it with one line and exit status 130.
"""

from __future__ import annotations

import contextlib
import pathlib
import signal
import sys
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax

from mjxbench.learn.state import CheckpointError, latest_step, restore, save
from mjxbench.provenance import to_json_safe

# Trainer flags left out of the config a checkpoint must match to be resumed: evaluation, bookkeeping,
# and how many demonstrations a program run collects (the same placements; the float rounding of
# another batch layout can change the episodes, which the meta's demonstration digest catches).
NOT_TRAINING = ("resume", "out", "eval_rollouts", "fixed_rollouts", "eval_seed", "checkpoint_every", "tensorboard",
                "collect_batch")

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

