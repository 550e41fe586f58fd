"""Ship one trained policy as a reference, or re-record a shipped one's expected.json (no retraining).

    python experiments/ship_policy.py runs/desk_pi0/artifact --result runs/desk_pi0/result.json
    python experiments/ship_policy.py checkpoints/desk_pi0 --result results/table2/desk_pi0.json
    python experiments/ship_policy.py runs/pretrain/artifact --result runs/pretrain/test.json --name pretrained_pi05

The artifact is copied to <checkpoints>/<scene>_<family>/ (or --name; unless it is already there), replayed
on its first --ci-rollouts test placements exactly as tests/test_cli_smoke.py replays it, and
expected.json records that replay's config and, per stage, the hull of the replay's interval and
the one in --result (the policy's evaluator result on its test placements, e.g. 50 of them); see
mjxbench.policies.reference. experiments/benchmark.py --checkpoints ships every policy it trains
through the same function.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
from mjxbench.eval.report import format_rate
from mjxbench.policies import reference

ROOT = pathlib.Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class Args:
    artifact: tyro.conf.Positional[pathlib.Path]  # a policy artifact (or a run directory holding one)
    result: pathlib.Path  # its evaluator result JSON on the test placements (a trainer's or evaluate.py's)
    checkpoints: pathlib.Path = ROOT / "checkpoints"
    ci_rollouts: int = 4  # test placements the CI check replays
    name: str | None = None  # its directory under --checkpoints (default <scene>_<family>, e.g. pretrained_pi05)


def main(args: Args) -> pathlib.Path:
    test = json.loads(args.result.read_text())
    dest = reference.ship(args.artifact, args.checkpoints, test, args.ci_rollouts, args.name)
    exp = reference.expected(dest)
    print(f"{dest}: " + "  ".join(
        f"{s} {format_rate(test[s])} over {test[s]['n']}, replay {exp[f'{s}_measured']['replay']['successes']}/"
        f"{args.ci_rollouts} -> [{exp[s][0]:.2f}, {exp[s][1]:.2f}]" for s in reference.STAGES))
    return dest


if __name__ == "__main__":
    main(tyro.cli(Args))
