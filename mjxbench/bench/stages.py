"""The benchmark's stages beyond Tables 1 and 2, called by experiments/benchmark.py:

    --stage sweep       sample efficiency: success vs 10, 20, ..., 200 demonstrations per learner
                        (mjxbench.bench.sweep: the lattice MLP and the DQN on joint_delta stores, the
                        label MLP on ee_delta ones), -> <out>/sweep/<scene>.{json,md,png} per scene of
                        --rl-scenes; --reuse keeps the curves of learners whose settings and store match
    --stage robustness  success vs perturbation magnitude of the shipped policies in --policies (the RL
                        families of --robust-families and the VLA heads of --robustness-vla.policies,
                        mjxbench.bench.robustness_vla), and the DQN noise-injection ablation (Stage I's DQN, noise off and on; off reuses
                        Stage I's run under --stage all or --reuse), -> <out>/robustness/
    --stage 3           best RL vs best VLA per scene from <out>'s result files (mjxbench.bench.compare),
                        -> <out>/stage3/comparison.{json,md,png}

Each JSON carries the config, git revision, versions, machine load and wall / CPU seconds.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
from mjxbench.commands import collect_demos, train_dqn
from mjxbench.agents.dqn import NoiseConfig
from mjxbench.demos.collect import CollectConfig
from mjxbench.learn.demos import load_demos
from mjxbench.bench import compare, robustness, robustness_vla, sweep
from mjxbench.envs import make
from mjxbench.policies import artifact
from mjxbench.provenance import machine_load, provenance, to_json_safe, write_result_json

RL_FAMILIES = ("mlp", "dqn", "hrl")


BOOKKEEPING = ("out", "resume", "tensorboard")  # settings that do not change a run's numbers


def finished(run_args) -> dict | None:
    """The result.json of a completed run with the same config as `run_args` (else None)."""
    path = run_args.out / "result.json"
    if not path.is_file():
        return None
    result = json.loads(path.read_text())
    same = lambda config: {k: v for k, v in config.items() if k not in BOOKKEEPING}  # noqa: E731
    return result if same(result["config"]) == same(to_json_safe(dataclasses.asdict(run_args), "config")) else None


def run(args, name: str, main, run_args) -> dict:
    """The trainer's result: a finished run of the same config with --reuse, else a fresh (or resumed) one."""
    result = finished(run_args) if args.reuse else None
    if result is None:
        return main(run_args)
    print(f"{name}: reusing {run_args.out / 'result.json'} (same config)")
    return result


# The stage Stage I's (and the sweep's) joint_delta demonstrations must reach, per scene (default align). The
# joint_delta expert lifts the ground panel in 16 of 16 test placements but inserts it in none (0 of 400
# collection attempts aligned: the 0.1 rad lattice), so ground's are the ones that pick up. ee_delta
# demonstrations align (the ee_delta expert inserts the ground panel).
RL_DEMO_REQUIRE = {"ground": "pickup"}


def collect(args, scene: str, n: int, action_space: str, images: bool = False,
            require: str = "align") -> pathlib.Path:
    """A scripted-expert demonstration store <data>/<scene><n><kind> (resumed or reused by a rerun). Its
    first episodes are those of a smaller store of the same kind (Stage I's 100 of the sweep's 200): a new
    one starts as a copy of the largest such store there and collects only the rest."""
    kind = f"_{action_space}" + ("_images" if images else "") + ("" if require == "align" else f"_{require}")
    # Stage II as finetune_flow_head.py collects: 64 px cameras, 200-step scans (ground needs ~110).
    cfg = (CollectConfig(batch_size=min(n, args.image_collect_batch), max_steps=200, image_size=64) if images
           else CollectConfig(require=require))
    smaller = [int(count) for p in args.data.glob(f"{scene}*{kind}")
               if (count := p.name[len(scene):len(p.name) - len(kind)]).isdigit() and int(count) < n]
    return collect_demos.collect_to_store(collect_demos.Args(
        scene=scene, n_demos=n, out=args.data / f"{scene}{n}{kind}", action_space=action_space, collect=cfg,
        expert=args.demo_expert, start_from=args.data / f"{scene}{max(smaller)}{kind}" if smaller else None))


def stage2_demos(args, scene: str) -> int:
    return args.n_demos_desk if scene == "desk" else args.n_demos_ground


def stage1_store(args, scene: str, action_space: str) -> pathlib.Path:
    """Stage I's demonstrations in `action_space`. --quick: the ee_delta row learns from Stage II's
    image store (its first --n-demos-<scene>), which saves CI a collection program of its own."""
    if args.quick and action_space == "ee_delta":
        return collect(args, scene, stage2_demos(args, scene), action_space, images=True)
    return collect(args, scene, args.n_demos, action_space, require=stage1_require(args, scene, action_space))


def stage1_require(args, scene: str, action_space: str) -> str:
    """The stage Stage I's demonstrations in `action_space` reach (--rl-demo-require, else RL_DEMO_REQUIRE's)."""
    return args.rl_demo_require or (RL_DEMO_REQUIRE.get(scene, "align") if action_space == "joint_delta" else "align")


def write(out: pathlib.Path, stem: str, payload: dict, markdown: str, fig) -> list[pathlib.Path]:
    json_path = write_result_json(out / f"{stem}.json", payload)
    (out / f"{stem}.md").write_text(markdown + "\n")
    fig.savefig(out / f"{stem}.png", dpi=110)
    return [json_path, out / f"{stem}.md", out / f"{stem}.png"]


def steps_of(args, scene: str) -> int:
    """Stage I's episode length on `scene` (its training, evaluation and the sweep's)."""
    return args.episode_steps_desk if scene == "desk" else args.episode_steps_ground


def sweep_stage(args) -> list[pathlib.Path]:
    """The sample-efficiency curves of every Stage I scene (--rl-scenes) -> <out>/sweep/<scene>.*"""
    written = []
    for scene in args.rl_scenes:
        written += sweep_scene(args, scene)
    return written


def sweep_store(args, scene: str, action_space: str, n: int) -> tuple[pathlib.Path, str]:
    """(store, the stage its demonstrations reach) of the sweep's `action_space` learners: Stage I's
    demonstrations and more, as Stage I collects them (stage1_store): episode i is
    demonstration-stream placement i among those reaching that stage, so the store's first
    --n-demos episodes are Stage I's. --quick: Stage I's own store (the ee_delta one is Stage II's
    image store, which saves CI a collection; the quick counts fit it)."""
    require = stage1_require(args, scene, action_space)
    if args.quick:
        return stage1_store(args, scene, action_space), require
    return collect(args, scene, max(args.n_demos, n), action_space, require=require), require


def sweep_scene(args, scene: str) -> list[pathlib.Path]:
    """One scene's sweep. --reuse keeps the curve of a learner whose settings and store match the
    earlier <out>/sweep/<scene>.json (sweep.reusable): adding a learner trains only that one."""
    config = args.sweep
    t0, c0 = time.perf_counter(), time.process_time()
    n = max(config.counts)
    steps = steps_of(args, scene)
    path = args.out / "sweep" / f"{scene}.json"
    previous = json.loads(path.read_text()) if args.reuse and path.is_file() else None
    demos, stores, reuse = {}, {}, {}
    for space in sorted({sweep.LEARNERS[learner].action_space for learner in config.learners}):
        env = make(scene, action_space=space, perturbation="paper", episode_steps=steps)
        store, require = sweep_store(args, scene, space, n)
        episodes, info = load_demos(env, store, n)
        demos[space], stores[space] = (env, episodes), {"demos": info, "demo_require": require}
    for learner in config.learners:
        kept = sweep.reusable(previous, learner, config, stores[sweep.LEARNERS[learner].action_space]["demos"], steps)
        if kept is not None:
            reuse[learner] = kept
    learners = {name: {**entry, **stores[sweep.LEARNERS[name].action_space]}
                for name, entry in sweep.run(demos, config, reuse).items()}
    payload = {"scene": scene, "episode_steps": steps, "learners": learners, "machine": machine_load(),
               "wall_seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0,
               "benchmark": {"command": artifact.default_command(), "quick": args.quick},
               **provenance(config)}
    offline = (f"; the DQN trains its offline phase only ({config.dqn.offline_updates} updates, no online "
               f"interaction)" if "dqn" in config.learners else "")
    sources = "; ".join(
        ", ".join(sweep.LEARNERS[m].title for m in config.learners if sweep.LEARNERS[m].action_space == space)
        + f": {space} demonstrations reaching {stores[space]['demo_require']}" for space in stores)
    title = (f"Fewest demonstrations reaching each threshold ({scene}; {sources}; "
             f"{config.seeds} seeds x {config.eval_rollouts} test placements per count, counts "
             f"{config.counts[0]}..{config.counts[-1]}, {steps}-step episodes{offline}; "
             f"[95% bootstrap interval])")
    return write(args.out / "sweep", scene, payload, title + "\n\n" + sweep.table(payload), sweep.figure(payload))


STAGE1_DQN = "desk_dqn"  # Stage I's desk DQN run under --runs (experiments/benchmark.py stage1_runs)


def ablation_runs(args) -> dict[str, train_dqn.Args]:
    """Stage I's desk DQN run (its demonstrations and settings) with noise injection off and on, all else equal."""
    base = train_dqn.Args(scene="desk", agent="dqn", demos=stage1_store(args, "desk", "joint_delta"), eval_rollouts=args.eval_rollouts,
                          episode_steps=steps_of(args, "desk"), resume=args.resume, tensorboard=False, dqn=args.ablation)
    return {f"desk_dqn_noise_{state}": dataclasses.replace(
        base, out=args.runs / f"dqn_noise_{state}",
        dqn=dataclasses.replace(args.ablation, noise=NoiseConfig(enabled=state == "on"))) for state in ("off", "on")}


def robustness_stage(args) -> list[pathlib.Path]:
    config, out = args.robustness, args.out / "robustness"
    t0, c0 = time.perf_counter(), time.process_time()
    specs = {d: artifact.read_spec(d) for d in sorted(args.policies.iterdir()) if (d / "artifact.json").is_file()}
    # Of the scenes the benchmark runs (--scenes): --quick evaluates desk only.
    policies = {d.name: d for d, spec in specs.items() if spec.family in args.robust_families and spec.scene in args.scenes}
    ablation, steps = {}, {}
    for name, run_args in ablation_runs(args).items():
        # With the ablation's DQN config Stage I's (the default), the off arm is Stage I's run: that
        # one, not a second training, when Stage I ran it in this command (or under --reuse).
        stage1 = dataclasses.replace(run_args, out=args.runs / STAGE1_DQN)
        result = finished(stage1) if args.stage == "all" or args.reuse else None
        if result is not None:
            print(f"{name}: Stage I's run {stage1.out} (same config)")
            run_args = stage1
        else:
            result = run(args, name, train_dqn.main, run_args)
        policies[name], steps[name] = run_args.out / artifact.ARTIFACT_DIR, run_args.episode_steps
        ablation[name] = {s: result[s] for s in ("pickup", "place", "align")} | {"train_seconds": result["train_seconds"]}
    if not policies:
        raise FileNotFoundError(f"no policy artifacts of families {args.robust_families} in {args.policies}")
    curves, written = {}, []
    for name, path in policies.items():
        curves[name] = robustness.curve(path, config, max_steps=steps.get(name))
        payload = {**curves[name], "machine": machine_load(), **provenance(config)}
        if name in ablation:
            payload["ablation"] = {"noise": name.rsplit("_", 1)[1], "training": ablation[name],
                                   "dqn": dataclasses.asdict(args.ablation)}
        written.append(write_result_json(out / f"{name}.json", payload))
    vla = robustness_vla.heads(args.policies, args.robustness_vla.policies, args.scenes)
    curves |= robustness_vla.curves(vla, config, args.robustness_vla, out, machine_load())
    written += [out / f"{name}.json" for name in vla]
    summary = {"policies": sorted(curves), "ablation": ablation, "machine": machine_load(),
               "vla": {"policies": sorted(vla), "config": dataclasses.asdict(args.robustness_vla)},
               "wall_seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0,
               "benchmark": {"command": artifact.default_command(), "quick": args.quick}, **provenance(config)}
    title = (f"Success vs perturbation magnitude ({config.eval_rollouts} test placements per magnitude; 1x = the "
             f"'{config.perturbation}' range the policies were trained on)")
    md = title + "\n\n" + robustness.table(curves) + robustness_vla.note(curves, vla, config.seed)
    return written + write(out, "robustness", summary, md, robustness.figure(curves))


def stage3(args) -> list[pathlib.Path]:
    t0, c0 = time.perf_counter(), time.process_time()
    comparison = compare.compare(args.out, args.checkpoints or args.policies)
    payload = {**comparison, "machine": machine_load(), "wall_seconds": time.perf_counter() - t0,
               "cpu_seconds": time.process_time() - c0,
               "benchmark": {"command": artifact.default_command(), "quick": args.quick},
               **provenance({"out": str(args.out), "checkpoints": str(args.checkpoints or args.policies)})}
    title = (f"Best RL vs best VLA per scene ({comparison['rule']}; latency measured on this machine, load "
             f"{json.dumps(payload['machine']['loadavg'])})")
    return write(args.out / "stage3", "comparison", payload, title + "\n\n" + compare.table(comparison),
                 compare.figure(comparison))
