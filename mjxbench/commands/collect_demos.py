"""Args and main of experiments/collect_demos.py, importable (experiments/benchmark.py runs them in-process).

Usage and what the command writes: experiments/collect_demos.py.
"""

import dataclasses
import shutil
import time
from pathlib import Path
from typing import Literal

from tqdm import tqdm

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
from mjxbench.demos.collect import CollectConfig, Collector, scene_config
from mjxbench.demos.dataset import Dataset, EpisodeWriter, same_setup
from mjxbench.demos.expert import ExpertConfig, make_expert
from mjxbench.demos.operator import PRESETS, OperatorConfig, make_operator
from mjxbench.envs import make
from mjxbench.provenance import provenance

@dataclasses.dataclass(frozen=True)
class Args:
    scene: str = "desk"
    n_demos: int = 20
    out: Path = Path("data/desk20")
    action_space: str = "ee_delta"
    perturbation: str = "paper"
    collect: CollectConfig = CollectConfig()
    expert: ExpertConfig = ExpertConfig(action_noise=0.05, waypoint_jitter=0.01)
    source: Literal["expert", "operator"] = "expert"
    operator: OperatorConfig = PRESETS["typical"]  # --source operator: its habits (default: the typical preset)
    # A store of the same scene and setup whose episodes are this one's first (a smaller store of the same
    # stream): when --out does not exist yet it starts as a copy of it and collects only the rest.
    start_from: Path | None = None


def demo_source(args: Args, env):
    """-> (policy, its params, what the store's config records about the source)."""
    expert = dataclasses.asdict(args.expert)
    # Stores record a field added later only when it is used, so the older stores stay resumable.
    if not args.expert.carry_noise:
        expert = {k: v for k, v in expert.items() if k not in ("carry_noise", "quiet_radius")}
    if args.expert.preplace_gate == 1.0:
        expert.pop("preplace_gate")
    info = {"expert": expert}  # an expert store's config as before operators existed
    if args.source == "expert":
        return make_expert(env, args.expert), None, info
    info.update(source="operator", operator=dataclasses.asdict(args.operator))
    return make_operator(env, args.expert), args.operator.params(), info


def start_from_store(args: Args, config: dict) -> None:
    earlier = Dataset(args.start_from)
    if not same_setup(args.start_from, args.scene, config):
        print(f"{args.start_from} was collected with another setup: collecting {args.out} from the start")
    elif len(earlier) > args.n_demos:
        print(f"{args.start_from} holds {len(earlier)} episodes, more than --n-demos {args.n_demos}: collecting "
              f"{args.out} from the start")
    else:
        shutil.copytree(args.start_from, args.out)
        print(f"{args.out} starts with a copy of the {len(earlier)} episodes of {args.start_from}")


def collect_to_store(args: Args) -> Path:
    env = make(args.scene, action_space=args.action_space, perturbation=args.perturbation)
    policy, params, source = demo_source(args, env)
    collector = Collector(env, policy, params, args.collect)
    config = {**scene_config(env, args.collect), **source}
    if args.start_from is not None and not args.out.exists():
        start_from_store(args, config)
    # The batch size and devices only change how the episodes were collected, not what they hold:
    # provenance, so a store collected 10 at a time resumes 50 at a time (e.g. on a GPU).
    with EpisodeWriter(args.out, args.scene, config, provenance=provenance(args)) as writer:
        done = len(writer.completed)
        # Rollout indices are the episodes' seeds: continue after the last stored one.
        start = Dataset(args.out)[-1].seed + 1 if done else 0
        if done >= args.n_demos:
            print(f"{args.out} already holds {done} episodes")
            return args.out
        t0, frames = time.perf_counter(), 0
        with tqdm(total=args.n_demos, initial=done, desc=f"{args.scene} demos", unit="ep") as bar:
            for episode in collector.episodes(args.n_demos - done, start=start):
                writer.write(episode)
                frames += episode.length
                bar.update(1)
                bar.set_postfix(frames=frames)
        seconds = time.perf_counter() - t0
    print(f"wrote {args.n_demos - done} episodes ({frames} frames) to {args.out} in {seconds:.0f}s "
          f"({(args.n_demos - done) / seconds:.2f} episodes/s, {frames / seconds:.0f} frames/s incl. compile)")
    return args.out
