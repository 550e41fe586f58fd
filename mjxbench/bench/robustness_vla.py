"""Robustness of the shipped VLA heads: their rows of the success-vs-perturbation-magnitude curves.

    python -m mjxbench.bench.robustness_vla [--out results/robustness] [--vla.policies desk_pi0 ground_openvla]
        [--vla.eval-rollouts 50] [--robustness.magnitudes 0 0.5 1 1.5 2]

A VLA head renders the cameras it reads (both for pi0 / pi0.5, the agent view for OpenVLA) at
every control step it replans, so its rows cost far more than the RL ones and
get their own placement count (`eval_rollouts`, default the RL rows'). As in the RL rows
(`robustness.curve`) the magnitude is data and every magnitude sees the same test placements (the
same unit draws scaled by m), but the magnitude is a per-rollout input of the evaluator's rollout
batch (`make_rollout(...)(params, keys, magnitude)`, as its fixed-placement column), not a vmap
over settings around it: the grid's settings vmap around a head's rollout, whose lockstep conds
run the backbone, the renderers and the chunk sampler only at replan steps for the whole batch,
fails to lower (jax 0.10.2: "No constant handler for type DynamicJaxprTracer"; a closed-over
tracer, not diagnosed further). One compiled program runs one magnitude's placements per call,
so every magnitude reuses it.

`--stage robustness` adds these rows to the RL ones (mjxbench.bench.stages); this command adds
them to an existing <out>/robustness.{json,md,png} without re-evaluating the RL rows.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from mjxbench.bench import robustness
from mjxbench.bench.grid import CHUNK_STEPS
from mjxbench.envs.placements import placement_keys
from mjxbench.eval.evaluator import STAGES, make_rollout
from mjxbench.eval.loading import LEARNED
from mjxbench.sharding import batch_sharding
from mjxbench.policies import artifact
from mjxbench.provenance import git_revision, machine_load, package_versions, provenance, write_result_json

VLA_FAMILIES = LEARNED["flow"][0]


@dataclasses.dataclass(frozen=True)
class VLARobustnessConfig:
    # Shipped heads (directory names under --policies); the best per scene at 1x (Table 2).
    policies: tuple[str, ...] = ("desk_pi0", "ground_openvla")
    eval_rollouts: int | None = None  # test placements per magnitude; None: the RL rows' (--robustness.eval-rollouts)

    def __post_init__(self):
        if self.eval_rollouts is not None and self.eval_rollouts < 1:
            raise ValueError(f"eval_rollouts={self.eval_rollouts} must be >= 1 or None (None: the RL rows' count)")


def heads(policies_dir: pathlib.Path, names: tuple[str, ...], scenes: tuple[str, ...] | None = None) -> dict[str, pathlib.Path]:
    """{name: artifact path} of the VLA heads `names` under `policies_dir` (of `scenes`, if given)."""
    policies_dir = pathlib.Path(policies_dir)
    found = {}
    for name in names:
        path = policies_dir / name
        if not artifact.is_artifact(path):
            have = sorted(d.name for d in policies_dir.glob("*") if artifact.is_artifact(d)
                          and artifact.read_spec(d).family in VLA_FAMILIES) if policies_dir.is_dir() else []
            raise FileNotFoundError(f"no policy artifact {str(path)!r}; VLA heads under {policies_dir}: {have}")
        spec = artifact.read_spec(path)
        if spec.family not in VLA_FAMILIES:
            raise ValueError(f"{path} holds a {spec.family!r} policy, not a VLA head ({VLA_FAMILIES}); "
                             "its curve is an RL row (--robust-families)")
        if scenes is None or spec.scene in scenes:
            found[name] = path
    return found


def curve(path, config: robustness.RobustnessConfig) -> dict:
    """`robustness.curve`'s result for the VLA head at `path`: success at every magnitude."""
    path = pathlib.Path(path)
    spec, env = robustness.policy_env(path, config)
    policy, params = artifact.load(path, env)
    steps, n = int(env.episode_steps), config.eval_rollouts
    n_dev = jax.local_device_count()
    batch = -(-n // n_dev) * n_dev  # equal shares per device; the padding rollouts are dropped
    sharding = batch_sharding(n_dev)
    replicated = NamedSharding(sharding.mesh, PartitionSpec())
    run = jax.jit(make_rollout(env, policy, steps, chunk_steps=CHUNK_STEPS),
                  in_shardings=(replicated, sharding, sharding), out_shardings=sharding)
    params = jax.device_put(params, replicated)
    keys = placement_keys("test", config.seed, np.arange(batch))
    rows, timing = [], {"magnitude_seconds": []}
    t0, c0 = time.perf_counter(), time.process_time()
    for m in config.magnitudes:
        t = time.perf_counter()
        rows.append({k: v[:n] for k, v in jax.device_get(run(params, keys, np.full(batch, m, np.float32))).items()})
        timing["magnitude_seconds"].append(time.perf_counter() - t)
        print(f"robustness {path} at {m:g}x: pickup {rows[-1]['pickup'].mean():.2f} place {rows[-1]['place'].mean():.2f} "
              f"({timing['magnitude_seconds'][-1]:.0f}s)", flush=True)
    timing.update(wall_seconds=time.perf_counter() - t0, cpu_seconds=time.process_time() - c0)
    outcomes = {k: np.stack([r[k] for r in rows]) for k in (*STAGES, "peak_force")}
    return robustness.curve_result(spec, path, steps, config, outcomes, timing)


def curves(paths: dict[str, pathlib.Path], config: robustness.RobustnessConfig, vla: VLARobustnessConfig,
           out: pathlib.Path, machine: dict) -> dict[str, dict]:
    """Each head's curve on the RL rows' magnitudes and placement stream, written to <out>/<name>.json."""
    config = dataclasses.replace(config, eval_rollouts=vla.eval_rollouts or config.eval_rollouts)
    result = {}
    for name, path in paths.items():
        result[name] = curve(path, config)
        payload = {**result[name], "machine": machine,
                   **provenance({"robustness": dataclasses.asdict(config), "vla": dataclasses.asdict(vla)})}
        write_result_json(pathlib.Path(out) / f"{name}.json", payload)
    return result


def note(curves_by_name: dict[str, dict], vla_names, seed: int) -> str:
    """The md's paragraph on the VLA rows: their placements, program and provenance ("" without VLA rows)."""
    vla = {name: curves_by_name[name] for name in vla_names}
    if not vla:
        return ""
    most = max(c["eval_rollouts"] for c in curves_by_name.values())
    counts = ", ".join(f"{name} {c['eval_rollouts']}" for name, c in vla.items())
    steps = ", ".join(f"{name} {c['max_steps']}" for name, c in vla.items())
    versions = package_versions()
    # A redraw reads the rows' JSONs: their git revision, not the redrawing one.
    revs = ", ".join(sorted({c.get("git_rev") or git_revision() for c in vla.values()}))
    fewer = "" if all(c["eval_rollouts"] == most for c in vla.values()) else (
        f" (the first of the other rows' {most}: each VLA step renders two cameras)")
    return (f"\n\nVLA rows ({', '.join(vla)}; mjxbench.bench.robustness_vla): test placements per magnitude "
            f"{counts}{fewer}, seed {seed} of the same test stream as the RL rows, episode steps {steps}; the "
            "magnitude is a per-rollout input of one compiled rollout program. At 0x their rollouts share the "
            "one fixed placement but not the flow head's sampling noise (an RL row's 0x is one rollout "
            f"{most} times). git {revs}, jax {versions.get('jax')}, mujoco {versions.get('mujoco')}, "
            f"mujoco-mjx {versions.get('mujoco-mjx')}.")


def add_rows(out: pathlib.Path, vla_curves: dict[str, dict], summary_extra: dict,
             rl_rows: tuple[str, ...] = (), arm_training: dict | None = None,
             rows_from: dict | None = None) -> list[pathlib.Path]:
    """Rewrite <out>/robustness.{json,md,png} with `vla_curves` and the RL rows `rl_rows` (their
    <out>/<name>.json, e.g. a newly shipped policy's) added to the rows it lists; `arm_training`
    ({ablation arm: training record}) replaces those arms' records, `rows_from` ({row: where it was
    made}) is kept under the summary's "rows_from". The table's other VLA rows (its summary's
    vla.policies) stay VLA rows, so re-evaluating one head keeps the others beside it."""
    from mjxbench.bench.stages import write

    out = pathlib.Path(out)
    summary = json.loads((out / "robustness.json").read_text())
    if arm_training:
        summary["ablation"] = {**summary.get("ablation", {}), **arm_training}
    if rows_from:
        summary["rows_from"] = {**summary.get("rows_from", {}), **rows_from}
    kept_vla = [n for n in summary.get("vla", {}).get("policies", ()) if n not in vla_curves]
    vla_rows = robustness.load_rows(out, kept_vla) | vla_curves
    names = [n for n in sorted({*summary["policies"], *rl_rows}) if n not in vla_rows]
    # The md's order: the shipped RL policies, the ablation's arms, then the VLA heads.
    ablation = [n for n in names if n in summary.get("ablation", {})]
    ordered = [n for n in names if n not in ablation] + ablation
    rows = robustness.load_rows(out, ordered) | vla_rows
    config = summary["config"]
    summary.update(policies=sorted(rows), vla={**summary_extra, "policies": sorted(vla_rows)})
    title = (f"Success vs perturbation magnitude ({config['eval_rollouts']} test placements per magnitude; 1x = the "
             f"'{config['perturbation']}' range the policies were trained on)")
    md = title + "\n\n" + robustness.table(rows) + note(rows, vla_rows, config["seed"])
    return write(out, "robustness", summary, md, robustness.figure(rows))


@dataclasses.dataclass(frozen=True)
class Args:
    out: pathlib.Path = pathlib.Path("results/robustness")  # holds the RL rows' robustness.json
    policies: pathlib.Path = pathlib.Path("checkpoints")
    robustness: robustness.RobustnessConfig = robustness.RobustnessConfig()
    vla: VLARobustnessConfig = VLARobustnessConfig()
    redraw: bool = False  # only redraw robustness.{md,png} from the VLA rows' JSONs in --out (no evaluation)


def main(args: Args) -> list[pathlib.Path]:
    summary = json.loads((args.out / "robustness.json").read_text())
    if [float(m) for m in summary["config"]["magnitudes"]] != list(args.robustness.magnitudes) or \
            summary["config"]["seed"] != args.robustness.seed:
        raise ValueError(f"{args.out}/robustness.json's rows use magnitudes {summary['config']['magnitudes']}, seed "
                         f"{summary['config']['seed']}; pass the same (--robustness.magnitudes, --robustness.seed)")
    if args.redraw:
        return add_rows(args.out, robustness.load_rows(args.out, args.vla.policies), summary["vla"])
    t0, c0 = time.perf_counter(), time.process_time()
    machine = machine_load()
    rows = curves(heads(args.policies, args.vla.policies), args.robustness, args.vla, args.out, machine)
    extra = {"evaluated": sorted(rows), "machine": machine,
             "wall_seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0,
             "command": artifact.default_command(), **provenance(args)}
    return add_rows(args.out, rows, extra)


if __name__ == "__main__":
    import tyro

    for path in main(tyro.cli(Args)):
        print(f"wrote {path}")
