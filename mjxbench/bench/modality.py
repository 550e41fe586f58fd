"""Modality matching (issue 12 item 4): one learner with an extra input against its default inputs.

Each arm is a full training run of the learner's own command on the same demonstrations, budget
and seed, evaluated on the same test placements; only the input option differs (the flow head's
``DataConfig.extra_state``, the MLP's ``BCConfig.agent_image``, the DQN's ``DQNConfig.agent_image``).
``ComparisonArgs`` are the settings every comparison's arms share; ``write_comparison`` keeps every
arm's Table 2 quantities and writes the JSON (with provenance) and its markdown table.
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys
from collections.abc import Mapping, Sequence
from typing import Any

from mjxbench.eval.report import format_rate
from mjxbench.eval.stats import paired_test
from mjxbench.provenance import provenance, write_result_json

KEPT = ("pickup", "place", "align", "episode_length", "peak_force", "n_rollouts", "seed", "final_train_loss",
        "final_val_loss", "train_seconds", "train_steps_per_second", "eval_seconds", "chunk_latency", "artifact",
        "checkpoint", "wall_seconds", "alpha", "random_policy")


@dataclasses.dataclass(frozen=True, kw_only=True)
class ComparisonArgs:
    """What both arms of a comparison share (each script adds its learner's settings)."""

    scene: str = "desk"
    demo_seed: int = 0
    out: pathlib.Path = pathlib.Path("runs/modality")
    eval_rollouts: int = 50  # test placements per arm
    eval_seed: int = 0
    reuse: bool = False  # keep an arm whose <out>/<arm>/result.json has the same config (an arm added later)

    def meta(self, learner: str, n_demos: int, demos, **extra) -> dict:
        """``write_comparison``'s meta for these settings."""
        return {"learner": learner, "scene": self.scene, "n_demos": n_demos,
                "eval": {"n_rollouts": self.eval_rollouts, "seed": self.eval_seed}, "demos": str(demos), **extra}


STAGES = ("pickup", "place", "align")


def arm_row(inputs: str, obs_dim: int, result: Mapping[str, Any]) -> dict:
    """One arm: its input option, observation size, the kept quantities of its trainer's result and,
    where the result has them (one evaluated policy), its per-placement successes for the paired
    test against the first arm."""
    row = {"inputs": inputs, "obs_dim": int(obs_dim), **{k: result[k] for k in KEPT if k in result}}
    if "per_rollout" in result:
        row["per_rollout"] = {stage: [bool(x) for x in result["per_rollout"][stage]] for stage in STAGES}
    return row


def paired(row: Mapping[str, Any], base: Mapping[str, Any]) -> str:
    """Place and align of ``row`` against the first arm on the same placements: placements only the
    first arm / only this arm succeeded on, and the exact McNemar p-value (mjxbench.eval.stats)."""
    if row is base or "per_rollout" not in row or "per_rollout" not in base:
        return "-"
    tests = {stage: paired_test(base["per_rollout"][stage], row["per_rollout"][stage]) for stage in ("place", "align")}
    return ", ".join(f"{stage} {t['only_a']} / {t['only_b']} (p={t['p']:.2f})" for stage, t in tests.items())


def table(payload: Mapping[str, Any]) -> str:
    lines = [f"| {payload['learner']} inputs ({payload['scene']}, {payload['n_demos']} demos) | Input dim | "
             "Train / val loss | Pickup | Place | Align | Paired vs first: only first / only this |",
             "|---|---|---|---|---|---|---|"]
    base = payload["rows"][0]
    for row in payload["rows"]:
        lines.append(f"| {row['inputs']} | {row['obs_dim']} | {row['final_train_loss']:.3f} / "
                     f"{row['final_val_loss']:.3f} | {format_rate(row['pickup'])} | {format_rate(row['place'])} | "
                     f"{format_rate(row['align'])} | {paired(row, base)} |")
    return "\n".join(lines)


def write_comparison(rows: Sequence[dict], meta: Mapping[str, Any], path, args, seconds: float) -> dict:
    """Write ``path`` (JSON: rows, meta, the command, provenance of ``args``) and ``path`` .md.

    ``meta`` names the learner, scene, n_demos and eval {"n_rollouts", "seed"} the arms shared."""
    payload = {**meta, "rows": list(rows), "wall_seconds": seconds,
               "command": "python " + " ".join([pathlib.Path(sys.argv[0]).as_posix(), *sys.argv[1:]]),
               **provenance(args)}
    path = write_result_json(path, payload)
    md = table(payload)
    path.with_suffix(".md").write_text(
        md + f"\n\n95% Wilson intervals, {meta['eval']['n_rollouts']} test placements each (seed {meta['eval']['seed']}). "
        f"Command (git {payload['git_rev'][:12]}, {seconds:.0f} s wall; the arms' own runs "
        f"{sum(row.get('wall_seconds', 0.0) for row in rows):.0f} s):\n\n    {payload['command']}\n")
    print(md)
    print(f"wrote {path} and {path.with_suffix('.md')} in {seconds:.0f}s")
    return payload
