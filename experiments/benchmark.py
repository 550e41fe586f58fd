"""The paper's benchmark stages from one command: result JSONs, regenerated tables, shipped policies.

    python experiments/benchmark.py --stage 1                 # Table 1: the paper's protocol (desk)
    python experiments/benchmark.py --stage 2                 # Table 2: pi0 / pi05 / openvla per scene
    python experiments/benchmark.py --stage all --quick      # every stage at CI size, under runs/benchmark-quick/
    python experiments/benchmark.py --stage 1 --checkpoints checkpoints/  # also rebuild the shipped policies
    python experiments/benchmark.py --stage 3 | sweep | robustness      # see experiments/bench_stages.py

Stage 1 (Table 1 as the paper ran it): --n-demos scripted-expert demonstrations of the desk scene
driven in joint_delta (the demonstration placement stream), then on the SAME demonstrations the
MLP (regression, acting on the joint lattice), the DQN and the hierarchical agent, each evaluated
on the same --eval-rollouts perturbed test placements and the fixed placement. Stage 2: the three VLA
variants per scene through experiments/finetune_flow_head.py (--n-demos-desk / --n-demos-ground
demonstrations with images). Every trainer's own main runs with its own defaults except what is
set here; each writes its run under <runs>/, and its result JSON (config, seeds, git revision,
versions, placement stream) is copied to <out>/table1/ or <out>/table2/, after which
<out>/README.md's tables are regenerated (python -m mjxbench.eval.report <out>).

With --checkpoints DIR each trained policy's artifact is copied to DIR/<scene>_<family>/ beside
an expected.json for tests/test_cli_smoke.py: the rates it must reproduce on --ci-rollouts
test placements (the 95% interval measured on --eval-rollouts placements, widened to the interval
of the few-placement measurement itself if that falls outside it).
--quick: CI size (few demonstrations, short training, few rollouts); its numbers are no result.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import shutil
import time
from typing import Literal

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
import bench_stages
from mjxbench.learn.loop import run_cli
from mjxbench.commands import collect_demos, evaluate, finetune_flow_head, train_dqn, train_mlp
from mjxbench.agents.dqn import DQNConfig
from mjxbench.agents.mlp_bc import BCConfig, FitConfig
from mjxbench.bench.robustness import RobustnessConfig
from mjxbench.bench.sweep import SweepConfig
from mjxbench.demos.filters import SmoothingConfig
from mjxbench.eval import report
from mjxbench.eval.stats import wilson_interval
from mjxbench.policies import artifact
from mjxbench.provenance import to_json_safe, write_result_json

STAGES = ("pickup", "place", "align")
VARIANTS = ("pi0", "pi05", "openvla")


@dataclasses.dataclass(frozen=True)
class Args:
    stage: Literal["1", "2", "sweep", "robustness", "3", "all"] = "all"  # all: in this order
    quick: bool = False  # CI size: every stage end to end in minutes; the numbers are no result
    out: pathlib.Path = pathlib.Path("results")
    runs: pathlib.Path = pathlib.Path("runs/benchmark")  # trainer run directories (checkpoints, curves)
    data: pathlib.Path = pathlib.Path("data/benchmark")  # demonstration stores (reused by a rerun)
    checkpoints: pathlib.Path | None = None  # also ship the trained policies here (checkpoints/)
    eval_rollouts: int = 50  # perturbed test placements per policy (the paper's protocol)
    ci_rollouts: int = 6  # test placements CI replays per shipped policy
    n_demos: int = 100  # Stage I desk demonstrations (the paper's)
    n_demos_desk: int = 100  # Stage II demonstrations per scene (the paper's 100 desk / 200 ground)
    n_demos_ground: int = 200
    scenes: tuple[str, ...] = ("desk", "ground")  # Stage II scenes
    variants: tuple[str, ...] = VARIANTS  # Stage II VLA variants
    agents: tuple[str, ...] = ("mlp", "dqn", "hrl")  # Stage I rows
    resume: bool = False  # continue killed trainer runs
    reuse: bool = False  # Stage I: keep a run whose <runs>/<row>/result.json has the same config
    sweep: SweepConfig = SweepConfig()  # --stage sweep: counts x seeds, one program per learner
    robustness: RobustnessConfig = RobustnessConfig()  # --stage robustness: magnitudes, placements
    policies: pathlib.Path = pathlib.Path("checkpoints")  # shipped policies robustness (and Stage III) evaluate
    robust_families: tuple[str, ...] = bench_stages.RL_FAMILIES  # of --policies; the VLA ones render cameras
    # The DQN of the noise-injection ablation (trained twice, --dqn.noise.enabled off and on): Stage I's.
    ablation: DQNConfig = train_dqn.Args().dqn


def quick(args: Args) -> Args:
    """CI size; its runs, demonstrations and results go under runs/benchmark-quick/ unless given,
    so a quick run never overwrites the committed results/."""
    base = pathlib.Path("runs/benchmark-quick")
    defaults = Args()
    where = {name: base / sub for name, sub in (("out", "results"), ("runs", "runs"), ("data", "data"))
             if getattr(args, name) == getattr(defaults, name)}
    tiny = FitConfig(steps=100, steps_per_chunk=100)
    return dataclasses.replace(
        args, **where, n_demos=8, n_demos_desk=4, n_demos_ground=4, eval_rollouts=4, ci_rollouts=2, scenes=("desk",),
        sweep=dataclasses.replace(args.sweep, counts=(4, 8), seeds=2, rollouts=4, bootstrap=200,
                                  bc=dataclasses.replace(args.sweep.bc, fit=tiny),
                                  dqn=dataclasses.replace(args.sweep.dqn, offline_updates=100, steps_per_chunk=100)),
        robustness=dataclasses.replace(args.robustness, magnitudes=(0.0, 1.0, 2.0), rollouts=4),
        robust_families=("mlp",), ablation=QUICK_DQN)


QUICK_DQN = DQNConfig(offline_updates=100, online_iterations=20, steps_per_chunk=10, num_envs=4)


def stage1_runs(args: Args, demos: pathlib.Path) -> dict[str, tuple]:
    """(trainer main, its Args) per Table 1 row; --quick shortens only the training budgets."""
    common = dict(scene="desk", demos=demos, eval_rollouts=args.eval_rollouts, resume=args.resume, tensorboard=False)
    # Lattice demonstrations move one joint 0.1 rad per step; the paper's 25 x 2 moving average
    # blurs that into a few hundredths of a radian spread over every joint in use (desk, 100
    # demos: 84% [71, 92] pickup), a 5-sample single pass keeps it (98% [90, 100]).
    mlp = train_mlp.Args(**common, demo_action_space="joint_delta", action_space="joint_delta",
                         bc=BCConfig(smoothing=SmoothingConfig(window=5, passes=1)), out=args.runs / "mlp")
    dqn = train_dqn.Args(**common, agent="dqn", out=args.runs / "dqn")
    if args.quick:
        mlp = dataclasses.replace(mlp, bc=dataclasses.replace(mlp.bc, fit=FitConfig(steps=200, steps_per_chunk=100)))
        dqn = dataclasses.replace(dqn, dqn=QUICK_DQN)
    runs = {"mlp": (train_mlp.main, mlp), "dqn": (train_dqn.main, dqn),
            "hrl": (train_dqn.main, dataclasses.replace(dqn, agent="hrl", out=args.runs / "hrl"))}
    unknown = set(args.agents) - set(runs)
    if unknown:
        raise ValueError(f"--agents {sorted(unknown)} unknown; choose from {sorted(runs)}")
    return {name: runs[name] for name in args.agents}


def stage1(args: Args) -> list[pathlib.Path]:
    demos = collect_demos.collect_to_store(collect_demos.Args(
        scene="desk", n_demos=args.n_demos, out=args.data / f"desk{args.n_demos}_joint_delta", action_space="joint_delta"))
    written = []
    for name, (main, run_args) in stage1_runs(args, demos).items():
        result = finished(run_args) if args.reuse else None
        if result is None:
            result = main(run_args)
        else:
            print(f"{name}: reusing {run_args.out / 'result.json'} (same config)")
        written.append(record(args, "table1", f"desk_{name}", result, run_args))
        if args.checkpoints is not None:
            ship(args, run_args.out / artifact.ARTIFACT_DIR, result)
    return written


BOOKKEEPING = ("out", "resume", "tensorboard")  # settings that do not change a run's numbers


def finished(run_args) -> dict | None:
    """The result.json of a completed run with the same config as `run_args` (else None)."""
    path = run_args.out / "result.json"
    if not path.is_file():
        return None
    result = json.loads(path.read_text())
    same = lambda config: {k: v for k, v in config.items() if k not in BOOKKEEPING}  # noqa: E731
    return result if same(result["config"]) == same(to_json_safe(dataclasses.asdict(run_args), "config")) else None


def stage2(args: Args) -> list[pathlib.Path]:
    written = []
    for scene in args.scenes:
        n = args.n_demos_desk if scene == "desk" else args.n_demos_ground
        for variant in args.variants:
            run_args = finetune_flow_head.Args(scene=scene, variant=variant, n_demos=n, eval_rollouts=args.eval_rollouts,
                                               out=args.runs / f"{scene}_{variant}", resume=args.resume,
                                               tensorboard=False)
            if args.quick:
                run_args = dataclasses.replace(run_args, train=dataclasses.replace(run_args.train, steps=50, warmup_steps=5))
            result = finetune_flow_head.main(run_args)
            written.append(record(args, "table2", f"{scene}_{variant}", result, run_args))
    return written


def record(args: Args, table: str, name: str, result: dict, run_args) -> pathlib.Path:
    """The trainer's result (its provenance included) under <out>/<table>/, with how the benchmark ran it."""
    kept = {k: v for k, v in result.items() if k not in ("history", "subgoal_history")}  # curves stay in the run
    kept["benchmark"] = {"command": artifact.default_command(), "quick": args.quick, "run": str(run_args.out)}
    return write_result_json(args.out / table / f"{name}.json", kept)


def ship(args: Args, source: pathlib.Path, result: dict) -> pathlib.Path:
    """Copy an artifact to <checkpoints>/<scene>_<family>/ with the expected.json CI replays."""
    spec = artifact.read_spec(source)
    dest = args.checkpoints / f"{spec.scene}_{spec.family}"
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(source, dest)
    # The episode length the trainer evaluated with (150 desk steps), not the env's longer default.
    max_steps = result["config"]["episode_steps"]
    check = evaluate.main(evaluate.Args(policy=str(dest), eval_rollouts=args.ci_rollouts, eval_seed=0, eval_max_steps=max_steps))
    expected = {"rollouts": args.ci_rollouts, "seed": 0, "max_steps": max_steps, "perturbation": "paper"}
    for stage in STAGES:
        lo, hi = result[stage]["ci"]
        rate = check[stage]["rate"]
        if not lo <= rate <= hi:  # a few placements can land outside the 50-placement interval
            lo, hi = wilson_interval(check[stage]["successes"], args.ci_rollouts)
        expected[stage] = [float(lo), float(hi)]
        expected[f"{stage}_measured"] = {"few": rate, "rollouts": result[stage]}
    (dest / "expected.json").write_text(json.dumps(expected, indent=2) + "\n")
    write_checkpoints_readme(args.checkpoints)
    return dest


CHECKPOINTS_HEAD = """# Shipped reference policies

Each directory is a policy artifact (`python experiments/evaluate.py --policy checkpoints/<name>`)
with `expected.json`, the rates `tests/test_cli_smoke.py` replays on its first few test placements
and the intervals they must fall in. Rebuild the RL ones (and this list) with

    python experiments/benchmark.py --stage 1 --checkpoints checkpoints/

Success on the test placements (95% Wilson interval), as measured when each was trained:

| Policy | Scene | Acts in | Test placements | Pickup | Place | Align | Size |
|---|---|---|---|---|---|---|---|
"""


CHECKPOINTS_END = "<!-- end of the generated list: write_checkpoints_readme keeps what follows -->\n"


def write_checkpoints_readme(root: pathlib.Path) -> pathlib.Path:
    """checkpoints/README.md: one row per shipped policy, from its artifact and expected.json."""
    rows = []
    for d in sorted(p for p in root.iterdir() if (p / "expected.json").is_file()):
        spec, expected = artifact.read_spec(d), json.loads((d / "expected.json").read_text())
        measured = [expected.get(f"{s}_measured", {}).get("rollouts") for s in STAGES]
        cells = [report.format_rate(m) if m else "see expected.json" for m in measured]
        n = measured[0]["n"] if measured[0] and "n" in measured[0] else "—"
        size = sum(f.stat().st_size for f in d.iterdir()) / 1e6
        rows.append(f"| `{d.name}` | {spec.scene} | {spec.action_space} | {n} | " + " | ".join(cells) + f" | {size:.2f} MB |")
    path = root / "README.md"
    # What follows the generated list (e.g. the VLA policies' section) is kept as it is.
    old = path.read_text() if path.is_file() else ""
    kept = old.split(CHECKPOINTS_END, 1)[1] if CHECKPOINTS_END in old else ""
    path.write_text(CHECKPOINTS_HEAD + "\n".join(rows) + "\n\n" + CHECKPOINTS_END + kept)
    return path


def main(args: Args) -> list[pathlib.Path]:
    t0 = time.perf_counter()
    args = quick(args) if args.quick else args
    written = []
    if args.stage in ("1", "all"):
        written += stage1(args)
    if args.stage in ("2", "all"):
        written += stage2(args)
    if args.stage in ("sweep", "all"):
        written += bench_stages.sweep_stage(args)
    if args.stage in ("robustness", "all"):
        written += bench_stages.robustness_stage(args)
    if args.stage in ("3", "all"):
        written += bench_stages.stage3(args)
    report.regenerate_readme(args.out)
    print(f"benchmark stage {args.stage}{' (quick)' if args.quick else ''}: {len(written)} result files in "
          f"{args.out}, tables in {args.out / report.README}, {time.perf_counter() - t0:.0f}s")
    return written


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))
