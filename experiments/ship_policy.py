"""Ship a trained policy as a reference: copy its artifact to checkpoints/<scene>_<family>/, write the
expected.json that tests/test_cli_smoke.py checks it against, and the result JSON for results/.

    python experiments/ship_policy.py runs/desk_pi0 --results results/table2/desk_pi0.json

<run> is a trainer's --out directory holding result.json (an evaluator result with per_rollout
outcomes over the test stream, e.g. finetune_flow_head.py --eval-rollouts 50) and the artifact it
names. expected.json is computed, never typed: the CI check replays the first --ci-rollouts of
those test placements with the same max_steps, and each stage's interval is the 95% Wilson
interval of what those rollouts scored here. Rollout i depends on its placement key alone
(mjxbench.eval.evaluator), so the replay scores the same unless loading, the env or the policy
changes behaviour; the interval leaves room for last-bit numeric drift across machines (one flipped
rollout out of 4) yet fails when a policy that picked up on 4 of 4 picks up on at most 1.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import shutil

import tyro

from mjxbench.eval.stats import wilson_interval
from mjxbench.policies import artifact

STAGES = ("pickup", "place", "align")
ROOT = pathlib.Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class Args:
    run: tyro.conf.Positional[pathlib.Path]  # a trainer's --out directory with result.json
    checkpoints: pathlib.Path = ROOT / "checkpoints"
    results: pathlib.Path | None = None  # also copy result.json here (e.g. results/table2/desk_pi0.json)
    ci_rollouts: int = 4  # test placements the CI check replays (the first ones of the evaluation)
    max_bytes: int = 5 * 2**20  # a shipped artifact's size limit (issue 11: under ~5 MB)


def expected_rates(result: dict, n: int) -> dict:
    """expected.json for the first n rollouts of an evaluator result."""
    per = result.get("per_rollout")
    if not per or len(per["pickup"]) < n:
        raise ValueError(
            f"the result holds {0 if not per else len(per['pickup'])} per-rollout outcomes, fewer than "
            f"--ci-rollouts {n}: evaluate more rollouts or lower --ci-rollouts"
        )
    expected = {"rollouts": n, "seed": result["seed"], "max_steps": result["max_steps"],
                "perturbation": result.get("config", {}).get("perturbation", "paper")}
    for stage in STAGES:
        k = int(sum(bool(x) for x in per[stage][:n]))
        lo, hi = wilson_interval(k, n)
        expected[stage] = [round(float(lo), 4), round(float(hi), 4)]
        expected[f"{stage}_observed"] = k / n
    return expected


def main(args: Args) -> pathlib.Path:
    result = json.loads((args.run / "result.json").read_text())
    if result.get("stream", {}).get("purpose") != "test":
        raise ValueError(f"{args.run}/result.json was not scored on the test stream ({result.get('stream')})")
    src = artifact.resolve(pathlib.Path(result.get("artifact") or args.run / artifact.ARTIFACT_DIR))
    spec = artifact.read_spec(src)
    dest = args.checkpoints / f"{spec.scene}_{spec.family}"
    size = sum(p.stat().st_size for p in src.rglob("*") if p.is_file())
    if size > args.max_bytes:
        raise ValueError(f"the artifact {src} is {size / 2**20:.1f} MiB, over {args.max_bytes / 2**20:.1f} MiB: "
                         "train a smaller head (--head.width / --head.depth)")
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(src, dest)
    (dest / "expected.json").write_text(json.dumps(expected_rates(result, args.ci_rollouts), indent=2) + "\n")
    if args.results is not None:
        args.results.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(args.run / "result.json", args.results)
    pct = lambda s: f"{100 * result[s]['rate']:.0f}% [{100 * result[s]['ci'][0]:.0f}, {100 * result[s]['ci'][1]:.0f}]"  # noqa: E731
    print(f"{dest} ({size / 2**20:.2f} MiB): " + "  ".join(f"{s} {pct(s)}" for s in STAGES)
          + f" over {result['n_rollouts']} test placements")
    return dest


if __name__ == "__main__":
    main(tyro.cli(Args))
