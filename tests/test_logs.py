"""TensorBoard logs of a training run: the per-chunk rows of run_resumable, read back with TensorBoard's reader."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from mjxbench.learn import loop
from mjxbench.logs import TrainLog


def _read(logdir):
    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0, "tensors": 0})
    acc.Reload()
    return acc


def _curve(acc, tag):
    events = acc.Scalars(tag)
    return [e.step for e in events], [e.value for e in events]


def _chunk(state):
    """Two 'runs' (seeds) whose loss halves each chunk; the second has no online episode (NaN) at first."""
    loss = state["loss"] / 2
    online = jnp.where(state["n"] > 0, 0.25 * state["n"], jnp.nan)
    return {"loss": loss, "n": state["n"] + 1}, {"train_loss": loss, "online_place": jnp.stack([online, online + 0.5]),
                                                 "epsilon": 0.1}


STATE = {"loss": jnp.array([1.0, 3.0]), "n": jnp.zeros((), jnp.int32)}


def test_rows_config_and_rates_are_read_back(tmp_path):
    config = {"scene": "desk", "lr": 1e-3}
    with TrainLog(tmp_path / "tb", config=config, per_chunk={"fit": {"updates": 100}}) as log:
        _, history = loop.run_resumable([("fit", _chunk, 3)], STATE, directory=tmp_path / "ck", meta={}, every=1,
                                        on_row=log.row)
        log.rates(3, {"pickup": {"rate": 0.5}, "place": {"rate": 0.25}, "align": {"rate": 0.0}})
    acc = _read(tmp_path / "tb")
    steps, runs0 = _curve(acc, "train_loss/run0")
    assert steps == [1, 2, 3] and np.allclose(runs0, [0.5, 0.25, 0.125])
    assert np.allclose(_curve(acc, "train_loss/run1")[1], [1.5, 0.75, 0.375])
    assert np.allclose(_curve(acc, "train_loss")[1], [1.0, 0.5, 0.25])  # mean over runs
    # NaN (no episode ended in chunk 1) is left out, not drawn as 0
    assert _curve(acc, "online_place/run0") == ([2, 3], [0.25, 0.5])
    assert _curve(acc, "epsilon")[1] == pytest.approx([0.1] * 3)
    assert np.allclose([r["train_loss"] for r in history], [[0.5, 1.5], [0.25, 0.75], [0.125, 0.375]])
    seconds = _curve(acc, "throughput/chunk_seconds")[1]
    rates = _curve(acc, "throughput/updates_per_s")[1]
    assert len(seconds) == 3 and all(s > 0 for s in seconds)
    assert np.allclose(rates, 100 / np.asarray(seconds), rtol=1e-5)
    assert _curve(acc, "eval/place") == ([3], [0.25])
    text = acc.Tensors("config/text_summary")[0].tensor_proto.string_val[0].decode()
    assert json.loads("\n".join(line[4:] for line in text.splitlines())) == config


def test_resumed_run_continues_the_same_curve(tmp_path):
    def interrupt_after_two(step, stage, row):
        log.row(step, stage, row)
        if step == 2:
            raise KeyboardInterrupt

    log = TrainLog(tmp_path / "tb")
    with pytest.raises(KeyboardInterrupt):
        loop.run_resumable([("fit", _chunk, 4)], STATE, directory=tmp_path / "ck", meta={}, every=10,
                           on_row=interrupt_after_two)
    log.close()
    with TrainLog(tmp_path / "tb") as log:
        loop.run_resumable([("fit", _chunk, 4)], STATE, directory=tmp_path / "ck", meta={}, resume=True,
                           on_row=log.row)
    steps, values = _curve(_read(tmp_path / "tb"), "train_loss/run0")
    assert steps == [1, 2, 3, 4] and np.allclose(values, [0.5, 0.25, 0.125, 0.0625])


def test_disabled_log_writes_nothing(tmp_path):
    log = TrainLog(tmp_path / "tb", config={"a": 1}, enabled=False)
    loop.run_resumable([("fit", _chunk, 2)], STATE, directory=tmp_path / "ck", meta={}, on_row=log.row)
    log.rates(2, {"pickup": {"rate": 1.0}, "place": {"rate": 1.0}, "align": {"rate": 1.0}})
    log.close()
    assert not (tmp_path / "tb").exists()
