"""Args and main of experiments/benchmark.py, importable (experiments/demo_sources.py runs Stage I's
trainers through stage1_runs, tests/test_benchmark.py reads a quick run's Args).

Usage and what the command writes: experiments/benchmark.py.
"""


from __future__ import annotations

import dataclasses
import os
import pathlib
import time
from typing import Literal

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
from mjxbench.bench import stages as bench_stages
from mjxbench.bench.stages import RL_DEMO_REQUIRE, collect, finished, run, stage1_store, stage2_demos  # noqa: F401  (finished, RL_DEMO_REQUIRE: also experiments/demo_sources.py)
from mjxbench.commands import collect_demos, finetune_flow_head, train_dqn, train_mlp
from mjxbench.demos.expert import ExpertConfig
from mjxbench.agents.dqn import DQNConfig
from mjxbench.agents.mlp_bc import LABEL_MLP, BCConfig, FitConfig
from mjxbench.bench.robustness import RobustnessConfig
from mjxbench.bench.robustness_vla import VLARobustnessConfig
from mjxbench.bench.sweep import SweepConfig
from mjxbench.demos.filters import SmoothingConfig
from mjxbench.eval import report
from mjxbench.policies import reference
from mjxbench.policies.artifact import default_command
from mjxbench.provenance import write_result_json
from mjxbench.vla.train import TrainConfig
from mjxbench.vla import data as vdata

VARIANTS = ("pi0", "pi05", "openvla")


@dataclasses.dataclass(frozen=True)
class MLPRow:
    """A Stage I MLP row: the action space of its demonstrations (and the one it acts in) and how it learns."""

    action_space: Literal["joint_delta", "ee_delta"] = "joint_delta"
    bc: BCConfig = BCConfig()

    def __post_init__(self):
        if self.bc.target == "label" and self.action_space != "ee_delta":
            raise ValueError(f"an MLP row with bc.target='label' acts in ee_delta, got action_space={self.action_space!r}")


# Lattice demonstrations move one joint 0.1 rad per step; the paper's 25 x 2 moving average
# blurs that into a few hundredths of a radian spread over every joint in use (desk, 100
# demos: 84% [71, 92] pickup), a 5-sample single pass keeps it (98% [90, 100]).
TABLE1_MLP = MLPRow("joint_delta", BCConfig(smoothing=SmoothingConfig(window=5, passes=1)))
# Ground: the joint_delta expert never inserts the panel (RL_DEMO_REQUIRE), and the lattice MLP on
# its pickup demonstrations places on 0-5%; the label MLP (mlp_bc.LABEL_MLP) on ee_delta
# demonstrations places (results/ground_place/).
GROUND_MLP = MLPRow("ee_delta", LABEL_MLP)
TABLE1_SCENE = "desk"  # the paper's Table 1; Stage I on another scene gets its own table
EXTRA_ROWS = ("mlp_ee",)  # Table 1's labelled extra rows, shipped as <scene>_<row> (not the scene's reference policy of the family)


@dataclasses.dataclass(frozen=True)
class Args:
    stage: Literal["1", "2", "sweep", "robustness", "3", "all"] = "all"  # all: in this order
    quick: bool = False  # CI size: every stage end to end in minutes; the numbers are no result
    out: pathlib.Path = pathlib.Path("results")
    runs: pathlib.Path = pathlib.Path("runs/benchmark")  # trainer run directories (checkpoints, curves)
    data: pathlib.Path = pathlib.Path("data/benchmark")  # demonstration stores (reused by a rerun)
    checkpoints: pathlib.Path | None = None  # also ship the trained policies here (checkpoints/)
    eval_rollouts: int = 50  # perturbed test placements per policy (the paper's protocol)
    ci_rollouts: int = 4  # test placements CI replays per shipped policy
    n_demos: int = 100  # Stage I demonstrations per scene (the paper's, desk)
    rl_scenes: tuple[str, ...] = ("desk", "ground")  # Stage I scenes
    episode_steps_desk: int = 150  # Stage I episode length (the desk expert aligns in ~80 steps)
    # Ground: the expert needs ~110 steps in ee_delta; its joint_delta length is not measured yet.
    episode_steps_ground: int = 250
    n_demos_desk: int = 100  # Stage II demonstrations per scene (the paper's 100 desk / 200 ground)
    n_demos_ground: int = 200
    scenes: tuple[str, ...] = ("desk", "ground")  # Stage II scenes
    variants: tuple[str, ...] = VARIANTS  # Stage II VLA variants
    # Stage II heads' training (finetune_flow_head.py's defaults, sized for its CPU default run).
    vla_train: TrainConfig = TrainConfig()
    # Stage II heads' shape overrides (finetune_flow_head.py's --head.*; the state path applies to pi0/pi05).
    vla_head: finetune_flow_head.Head = finetune_flow_head.Head()
    # Stage II heads' inputs (finetune_flow_head.py's --data.*; e.g. --vla-data.extra-state object target).
    vla_data: vdata.DataConfig = vdata.DataConfig()
    # Actions of each chunk the pi0 / pi05 heads execute before replanning (<= --vla-head.horizon; openvla: 1).
    vla_replan_every: int = finetune_flow_head.Args().replan_every
    image_collect_batch: int = 10  # Stage II demonstrations collected per batch (more on a GPU)
    # The scripted expert of every collected store (its noise acts in ee_delta only): the collection
    # CLI's. Ground's heads need --demo-expert.carry-noise 0.3: demonstrations that show corrections
    # on the way to the frame (issue 13; mjxbench.demos.expert.ExpertConfig.carry_noise).
    demo_expert: ExpertConfig = collect_demos.Args().expert
    agents: tuple[str, ...] = ("mlp", "dqn", "hrl", "mlp_ee")  # Stage I rows (mlp_ee: desk only)
    mlp: MLPRow = TABLE1_MLP  # the Stage I MLP on desk (Table 1, the paper's protocol) and on scenes but ground
    mlp_ground: MLPRow = GROUND_MLP  # the Stage I MLP on ground
    mlp_ee: BCConfig = LABEL_MLP  # Table 1's extra row (desk, ee_delta demonstrations, acting in ee_delta)
    # Stage I keeps demonstrations reaching this stage; None: RL_DEMO_REQUIRE's per scene.
    rl_demo_require: Literal["pickup", "place", "align"] | None = None
    resume: bool = False  # continue killed trainer runs
    reuse: bool = False  # keep a run whose <runs>/<name>/result.json has the same config
    sweep: SweepConfig = SweepConfig()  # --stage sweep: counts x seeds, one program per learner
    robustness: RobustnessConfig = RobustnessConfig()  # --stage robustness: magnitudes, placements
    policies: pathlib.Path = pathlib.Path("checkpoints")  # shipped policies robustness (and Stage III) evaluate
    robust_families: tuple[str, ...] = bench_stages.RL_FAMILIES  # of --policies; the VLA ones render cameras
    robustness_vla: VLARobustnessConfig = VLARobustnessConfig()  # the VLA heads of --policies robustness evaluates
    # The DQN of the noise-injection ablation (noise off and on): Stage I's, whose run is then the off arm.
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
        rl_scenes=("desk",),
        # Counts within Stage II's 4 quick desk demonstrations: the label learner's ee_delta store is that
        # one (no collection of its own), and its 4 settings x 4 placements are the shape of
        # desk_mlp_ee's quick robustness grid, one program for both.
        sweep=dataclasses.replace(args.sweep, counts=(2, 4), seeds=2, eval_rollouts=4, bootstrap=200,
                                  bc=dataclasses.replace(args.sweep.bc, fit=tiny),
                                  label=dataclasses.replace(args.sweep.label, fit=tiny),
                                  dqn=dataclasses.replace(args.sweep.dqn, offline_updates=100, steps_per_chunk=100)),
        robustness=dataclasses.replace(args.robustness, magnitudes=(0.0, 1.0, 2.0), eval_rollouts=4),
        robust_families=("mlp",), ablation=QUICK_DQN,
        # No VLA head unless asked for (each renders two cameras per step).
        robustness_vla=args.robustness_vla if args.robustness_vla != defaults.robustness_vla else VLARobustnessConfig(policies=()))


QUICK_DQN = DQNConfig(offline_updates=100, online_iterations=20, steps_per_chunk=10, num_envs=4)
# The HRL row at CI size trains offline only: its online phase is the DQN row's code with the HRL
# encoder, which would be a second online program to compile (~1.5-2 min here at load 4-6).
QUICK_HRL = dataclasses.replace(QUICK_DQN, online_iterations=0)
QUICK_VLA_STEPS = 60  # Stage II evaluation episode length at CI size (the desk expert places in ~60)


def stage1_runs(args: Args, scene: str, stores: dict[str, pathlib.Path] | None = None) -> dict[str, tuple]:
    """(trainer main, its Args) per Stage I row of `scene`; --quick shortens only the training budgets.
    `stores` ({action space: demonstration store}) replaces the scripted-expert stores Stage I collects."""
    unknown = set(args.agents) - {"mlp", "dqn", "hrl", *EXTRA_ROWS}
    if unknown:
        raise ValueError(f"--agents {sorted(unknown)} unknown; choose from mlp, dqn, hrl, {', '.join(EXTRA_ROWS)}")
    names = [n for n in args.agents if n not in EXTRA_ROWS or scene == TABLE1_SCENE]
    steps = args.episode_steps_desk if scene == "desk" else args.episode_steps_ground
    common = dict(scene=scene, eval_rollouts=args.eval_rollouts, resume=args.resume, tensorboard=False,
                  episode_steps=steps)
    row = args.mlp_ground if scene == "ground" else args.mlp
    # The demonstrations each row learns from, collected (or reused) only if a row needs them.
    spaces = {name: {"mlp_ee": "ee_delta", "mlp": row.action_space}.get(name, "joint_delta") for name in names}
    stores = stores or {space: stage1_store(args, scene, space) for space in sorted(set(spaces.values()))}
    missing = set(spaces.values()) - set(stores)
    if missing:
        raise ValueError(f"rows {sorted(names)} need demonstrations in {sorted(missing)}; stores holds {sorted(stores)}")
    lattice, ee = stores.get("joint_delta"), stores.get("ee_delta")
    mlp = train_mlp.Args(**common, demos=stores.get(row.action_space), demo_action_space=row.action_space,
                         action_space=row.action_space, bc=row.bc, out=args.runs / f"{scene}_mlp")
    dqn = train_dqn.Args(**common, demos=lattice, agent="dqn", out=args.runs / f"{scene}_dqn")
    runs = {"mlp": (train_mlp.main, mlp), "dqn": (train_dqn.main, dqn),
            "hrl": (train_dqn.main, dataclasses.replace(dqn, agent="hrl", out=args.runs / f"{scene}_hrl")),
            # The extra row: ee_delta demonstrations, acting through IK (--mlp-ee: its BC config).
            "mlp_ee": (train_mlp.main, dataclasses.replace(mlp, demos=ee, demo_action_space="ee_delta",
                                                           action_space="ee_delta", bc=args.mlp_ee,
                                                           out=args.runs / f"{scene}_mlp_ee"))}
    if args.quick:
        short = {train_mlp.Args: lambda a: dataclasses.replace(a, bc=dataclasses.replace(a.bc, fit=FitConfig(steps=200, steps_per_chunk=100))),
                 train_dqn.Args: lambda a: dataclasses.replace(a, dqn=QUICK_DQN if a.agent == "dqn" else QUICK_HRL)}
        runs = {name: (main, short[type(a)](a)) for name, (main, a) in runs.items()}
    return {name: runs[name] for name in names}


def stage1(args: Args) -> list[pathlib.Path]:
    written = []
    for scene in args.rl_scenes:
        table = "table1" if scene == TABLE1_SCENE else f"table1_{scene}"
        for name, (main, run_args) in stage1_runs(args, scene).items():
            result = run(args, name, main, run_args)
            written.append(record(args, table, f"{scene}_{name}", result, run_args))
            if args.checkpoints is not None:
                ship(args, result, f"{scene}_{name}" if name in EXTRA_ROWS else None)
    return written


def stage2(args: Args) -> list[pathlib.Path]:
    written = []
    for scene in args.scenes:
        n = stage2_demos(args, scene)
        demos = collect(args, scene, n, "ee_delta", images=True)
        for variant in args.variants:
            run_args = finetune_flow_head.Args(scene=scene, variant=variant, demos=demos, n_demos=n,
                                               eval_rollouts=args.eval_rollouts, out=args.runs / f"{scene}_{variant}",
                                               resume=args.resume, tensorboard=False, train=args.vla_train,
                                               head=vla_head(args.vla_head, variant), data=args.vla_data,
                                               replan_every=args.vla_replan_every)
            if args.quick:
                # Short rollouts too: a VLA rollout step runs the backbone on both cameras.
                run_args = dataclasses.replace(run_args, train=dataclasses.replace(run_args.train, steps=50, warmup_steps=5),
                                               eval_max_steps=QUICK_VLA_STEPS)
            result = run(args, f"{scene}_{variant}", finetune_flow_head.main, run_args)
            written.append(record(args, "table2", f"{scene}_{variant}", result, run_args))
            if args.checkpoints is not None:
                ship(args, result)
    return written


def vla_head(head: finetune_flow_head.Head, variant: str) -> finetune_flow_head.Head:
    """The Stage II head overrides of one variant: openvla's token head has no action expert to take the state path."""
    if variant == "openvla":
        return dataclasses.replace(head, state_path=None, state_octaves=None)
    return head


def record(args: Args, table: str, name: str, result: dict, run_args) -> pathlib.Path:
    """The trainer's result (its provenance included) under <out>/<table>/, with how the benchmark ran it."""
    kept = {k: v for k, v in result.items() if k not in ("history", "subgoal_history")}  # curves stay in the run
    kept["benchmark"] = {"command": default_command(), "quick": args.quick, "run": str(run_args.out)}
    return write_result_json(args.out / table / f"{name}.json", kept)


def ship(args: Args, result: dict, name: str | None = None) -> pathlib.Path:
    """The run's artifact to <checkpoints>/<name or scene_family>/, replayed for its expected.json."""
    dest = reference.ship(result["artifact"], args.checkpoints, result, args.ci_rollouts, name=name)
    print(f"shipped {dest}")
    return dest


def main(args: Args) -> list[pathlib.Path]:
    t0 = time.perf_counter()
    args = quick(args) if args.quick else args
    written, seconds = [], {}
    # --stage all runs them in this order (Stage III reads the others' results).
    stages = {"1": stage1, "2": stage2, "sweep": bench_stages.sweep_stage, "robustness": bench_stages.robustness_stage,
              "3": bench_stages.stage3}
    for name, stage in stages.items():
        if args.stage in (name, "all"):
            t = time.perf_counter()
            written += stage(args)
            seconds[name] = time.perf_counter() - t
            print(f"benchmark stage {name}: {seconds[name]:.0f}s (load {os.getloadavg()[0]:.1f})", flush=True)
    report.regenerate_readme(args.out)
    print(f"benchmark stage {args.stage}{' (quick)' if args.quick else ''}: {len(written)} result files in "
          f"{args.out}, tables in {args.out / report.README}, {time.perf_counter() - t0:.0f}s "
          f"({', '.join(f'{k} {v:.0f}s' for k, v in seconds.items())})")
    return written

