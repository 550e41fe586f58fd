"""TensorBoard event files of a training run: its per-chunk metrics, throughput and config.

    log = TrainLog(out / "tensorboard", config=meta, per_chunk={"fit": {"updates": 100}})
    run_resumable(..., on_row=log.row)      # one point per chunk, step = chunks done
    log.scalars(step, {"eval/pickup": 0.8}) # anything else, e.g. the final evaluation
    log.close()

`tensorboard --logdir runs/` then shows every run side by side, live while it trains. Each
numeric entry of a history row becomes a scalar under its own name; a list over a leading run
axis (seeds, or seeds x alphas) becomes its mean under the name plus one `<name>/run<i>` curve
per run. NaN entries (stored as None in the JSON-safe history, e.g. an online success rate in a
chunk where no episode ended) are skipped rather than drawn as zeros. Throughput is wall time
between rows: `throughput/chunk_seconds`, and `throughput/<unit>_per_s` for the units a stage
declares in `per_chunk` (the first row includes compilation). The config goes in once as JSON
text. A resumed run appends a new event file to the same directory and continues the steps, so
TensorBoard draws one curve. `enabled=False` writes nothing (the trainers' `--no-tensorboard`).
"""

from __future__ import annotations

import json
import pathlib
import time
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np

from mjxbench.provenance import to_json_safe

LOG_DIR = "tensorboard"  # beside a run's checkpoints: <out>/tensorboard


class TrainLog:
    def __init__(
        self,
        logdir,
        *,
        config: Mapping[str, Any] | None = None,
        per_chunk: Mapping[str, Mapping[str, float]] | None = None,
        enabled: bool = True,
    ):
        self.logdir = pathlib.Path(logdir)
        self.enabled = enabled
        self._per_chunk = {stage: dict(units) for stage, units in (per_chunk or {}).items()}
        self._last = time.perf_counter()
        self._writer = None
        if not enabled:
            return
        from tensorboardX import SummaryWriter

        self.logdir.mkdir(parents=True, exist_ok=True)
        # Event files are named by the second they were opened in; the suffix keeps a resumed run
        # that reopens the directory within that second from overwriting the earlier file.
        self._writer = SummaryWriter(str(self.logdir), filename_suffix=f".{time.time_ns()}")
        if config is not None:
            text = json.dumps(to_json_safe(dict(config), "log config"), indent=2, sort_keys=True)
            # TensorBoard renders text as markdown: indent it so it shows as a code block.
            self._writer.add_text("config", "\n".join("    " + line for line in text.splitlines()), 0)

    def scalars(self, step: int, values: Mapping[str, Any]) -> None:
        """Write every numeric entry of `values` at `step` (lists over runs: mean + per-run curves)."""
        if self._writer is None:
            return
        for key, value in values.items():
            for tag, number in _scalar_entries(key, value):
                self._writer.add_scalar(tag, number, int(step))

    def row(self, step: int, stage: str, row: Mapping[str, Any]) -> None:
        """`run_resumable`'s per-chunk hook: the row's metrics plus the chunk's throughput."""
        now = time.perf_counter()
        seconds, self._last = now - self._last, now
        if self._writer is None:
            return
        throughput = {"throughput/chunk_seconds": seconds}
        throughput.update({f"throughput/{unit}_per_s": n / seconds for unit, n in self._per_chunk.get(stage, {}).items()})
        self.scalars(step, {**{k: v for k, v in row.items() if k != "stage"}, **throughput})
        self._writer.flush()

    def curves(self, prefix: str, curves: Mapping[str, Any]) -> None:
        """Whole curves {metric: (chunks, ...)} (e.g. a sub-network fitted before the main loop) at steps 1..n."""
        for key, values in curves.items():
            for i, value in enumerate(np.asarray(values, float)):
                self.scalars(i + 1, {f"{prefix}/{key}": value})

    def rates(self, step: int, result: Mapping[str, Any], prefix: str = "eval") -> None:
        """An evaluator result's stage success rates as `<prefix>/<stage>` scalars."""
        from mjxbench.eval.evaluator import STAGES

        self.scalars(step, {f"{prefix}/{stage}": result[stage]["rate"] for stage in STAGES})
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _scalar_entries(key: str, value) -> list[tuple[str, float]]:
    if value is None or isinstance(value, (str, bytes)):
        return []
    if isinstance(value, Mapping):
        return [entry for k, v in value.items() for entry in _scalar_entries(f"{key}/{k}", v)]
    try:
        array = np.asarray(value, float)
    except (TypeError, ValueError):
        return []
    if array.ndim == 0:
        return [] if np.isnan(array) else [(key, float(array))]
    array = array.reshape(-1)
    if array.size == 1:
        return _scalar_entries(key, array[0])
    entries = [(f"{key}/run{i}", float(v)) for i, v in enumerate(array) if not np.isnan(v)]
    if entries:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            entries.insert(0, (key, float(np.nanmean(array))))
    return entries


def cli_log(args, per_chunk: Mapping[str, Mapping[str, float]] | None = None) -> TrainLog:
    """A training CLI's log: `<args.out>/tensorboard`, the CLI's provenance (config, git rev,
    versions) as its config text, off when `args.tensorboard` is False."""
    from mjxbench.provenance import provenance

    return TrainLog(pathlib.Path(args.out) / LOG_DIR, config=provenance(args), per_chunk=per_chunk,
                    enabled=args.tensorboard)
