"""Args and main of experiments/finetune_flow_head.py, importable (experiments/benchmark.py runs them in-process).

Usage and what the command writes: experiments/finetune_flow_head.py.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Annotated, Literal

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
import jax
import numpy as np

from mjxbench.commands.collect_demos import Args as CollectArgs
from mjxbench.commands.collect_demos import collect_to_store
from mjxbench.demos.collect import CollectConfig
from mjxbench.demos.dataset import Dataset
from mjxbench.envs import make
from mjxbench.eval.evaluator import EvalConfig, Evaluator
from mjxbench.learn.curves import plot_history
from mjxbench.logs import cli_log
from mjxbench.provenance import provenance, write_result_json
from mjxbench.vla import data as vdata
from mjxbench.policies.artifact import ARTIFACT_DIR
from mjxbench.vla.policy import (POLICY_DIR, VisionEnv, export_artifact, head_cameras, make_vla_policy, restore_policy, save_policy,
                                 vla_params, extra_state)
from mjxbench.vla.train import TrainConfig, check_lora_rank, fit
from mjxbench.vla.variants import make_policy_params, make_variant

LABELS = {"pi0": "pi0", "pi05": "pi0.5", "openvla": "OpenVLA"}
HORIZON = 10  # the default run's chunk length (see Head)


@dataclasses.dataclass(frozen=True)
class Head:
    """Head-size overrides (None: the variant's default, ~1M parameters, horizon 50 / 1).

    The chunk defaults to HORIZON steps for pi0/pi05 (openvla predicts one): a 50-step chunk
    costs ~3x the time per training step on CPU (issue 13: 26.6 vs 7.8 s per 25 steps, run side
    by side), too slow for the default run; pass --head.horizon 50 for openpi's.
    """

    horizon: int | None = None  # None: HORIZON for the chunked variants
    width: int | None = None
    depth: int | None = None
    num_heads: int | None = None
    mlp_dim: int | None = None
    num_steps: int | None = None  # Euler steps per chunk at inference
    # FlowHeadConfig.state_path / state_octaves of pi0/pi05 ("expert": the action expert reads the
    # state too, through a sin/cos encoding of that many octaves); None: the variant's default.
    # openvla's one-step token head has no action expert.
    state_path: Literal["prefix", "expert"] | None = None
    state_octaves: int | None = None

    def explicit(self) -> dict:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}

    def overrides(self, variant: str) -> dict:
        """make_variant overrides: the explicit ones over the default run's chunk length."""
        return ({"horizon": HORIZON} if variant != "openvla" else {}) | self.explicit()


@dataclasses.dataclass(frozen=True)
class Args:
    scene: str = "desk"
    variant: Literal["pi0", "pi05", "openvla"] = "pi0"
    demos: pathlib.Path | None = None  # episode store with images; None: collect into <out>/demos
    n_demos: int | None = None  # demonstrations to use (default: collect 10, or all of --demos)
    demo_seed: int = 0  # of the collected demonstrations (their placement stream) and the train/validation split
    image_size: int = 64  # camera side when collecting (a given store's own size is used)
    collect_max_steps: int = 200  # scan length per collected rollout (the expert needs ~60 desk, ~110 ground)
    from_: Annotated[pathlib.Path | None, tyro.conf.arg(name="from")] = None  # policy checkpoint to start from
    out: pathlib.Path = pathlib.Path("runs/flow")
    resume: bool = False
    perturbation: str = "paper"
    replan_every: int = 5  # execute this many actions of each chunk (openpi LIBERO: 5; openvla: 1)
    eval_rollouts: int = 10  # perturbed rollouts (the paper's protocol: 50)
    eval_seed: int = 0  # of the test placement stream, disjoint from the demonstrations' by construction
    eval_max_steps: int | None = None  # None: twice the longest demonstration used (desk ~140, ground ~240)
    latency_calls: int = 10
    tensorboard: bool = True  # write <out>/tensorboard event files (losses, throughput, evaluation)
    head: Head = Head()
    train: Annotated[TrainConfig, tyro.conf.OmitArgPrefixes] = TrainConfig()
    data: vdata.DataConfig = vdata.DataConfig()


def get_demos(args: Args) -> tuple[Dataset, int]:
    """(store, number of its episodes to use): --demos, or scripted-expert demos in <out>/demos."""
    if args.demos is None:
        n = 10 if args.n_demos is None else args.n_demos
        collect = CollectConfig(seed=args.demo_seed, batch_size=min(n, 10), max_steps=args.collect_max_steps, image_size=args.image_size)
        store = CollectArgs(
            scene=args.scene, n_demos=n, out=args.out / "demos", perturbation=args.perturbation, collect=collect
        )
        path = collect_to_store(store)
    else:
        path, n = args.demos, args.n_demos
    ds = Dataset(path)
    if ds.scene != args.scene:
        raise ValueError(
            f"demonstrations in {path} are of scene {ds.scene!r}, not {args.scene!r}; "
            f"pass --scene {ds.scene} or another --demos store"
        )
    vdata.require_images(ds)
    return ds, len(ds) if n is None else n


def build_variant(args: Args):
    """-> (variant, base head params or None, base policy meta or None, replan_every).

    Checks the --from / --lora-rank combination before any demonstration is collected."""
    replan = 1 if args.variant == "openvla" else args.replan_every
    if args.from_ is None:
        if args.train.lora_rank:
            raise ValueError(
                f"--lora-rank {args.train.lora_rank} trains adapters on a frozen, already trained head: "
                "pass --from CHECKPOINT (a head trained on another scene), or drop --lora-rank"
            )
        variant = make_variant(args.variant, state_dim=vdata.state_dim(args.data.extra_state), image_grid=args.data.image_grid,
                               **args.head.overrides(args.variant))
        return variant, None, None, replan
    if args.head.explicit():
        raise ValueError(
            f"--head.* {args.head.explicit()} conflicts with --from: the head's shape comes from "
            f"{args.from_}; drop the --head flags"
        )
    variant, head, meta = restore_policy(args.from_, expect_variant=args.variant)
    if extra_state(meta) != args.data.extra_state:
        raise ValueError(
            f"{args.from_} was trained with extra_state={extra_state(meta)}, this run has --data.extra-state "
            f"{' '.join(args.data.extra_state) or '(none)'}: an adapted head keeps its inputs; pass "
            f"--data.extra-state {' '.join(extra_state(meta))}"
        )
    if variant.config.image_grid != args.data.image_grid:
        raise ValueError(
            f"{args.from_} reads its images on a {variant.config.image_grid} x {variant.config.image_grid} grid, this run "
            f"has --data.image-grid {args.data.image_grid}: an adapted head keeps its inputs; pass "
            f"--data.image-grid {variant.config.image_grid}"
        )
    if args.train.lora_rank:
        check_lora_rank(head["model"], args.train.lora_rank)
    return variant, head["model"], meta, int(meta["replan_every"])


def chunk_latency(policy, params, obs, n: int) -> dict:
    """Median wall time of one policy call that replans (backbone + head) and one that does not."""
    apply = jax.jit(policy.apply)
    carry = policy.init(params, obs, jax.random.PRNGKey(0))
    times = {"replan": [], "execute": []}
    for i in range(n + 1):
        for name, c in (("replan", carry), ("execute", {**carry, "step": carry["step"] + 1})):
            t0 = time.perf_counter()
            jax.block_until_ready(apply(params, obs, c, jax.random.PRNGKey(i)))
            if i:  # the first call compiles
                times[name].append(time.perf_counter() - t0)
    return {f"{name}_ms": 1e3 * float(np.median(t)) for name, t in times.items()}


def main(args: Args) -> dict:
    t_start = time.perf_counter()
    variant, base, base_meta, replan_every = build_variant(args)
    ds, n_demos = get_demos(args)
    frames = vdata.load_frames(ds, n_demos, args.data)
    train_frames, val_frames = frames.split(args.data.val_fraction, args.demo_seed)
    state_norm, action_norm = vdata.fit_normalizers(train_frames, args.data)
    train_batch = vdata.training_batch(train_frames, variant, state_norm, action_norm)
    val_batch = None if val_frames is None else vdata.training_batch(val_frames, variant, state_norm, action_norm)
    sizes = {cam: int(ds.load(0, [f"images/{cam}"])[f"images/{cam}"].shape[1]) for cam in vdata.CAMERAS}
    print(
        f"[{args.scene}] {variant.name}: {n_demos} demos ({len(train_frames)} training / "
        f"{0 if val_frames is None else len(val_frames)} validation frames), {sizes['agent']}px cameras"
        + (f", LoRA rank {args.train.lora_rank} on {args.from_}" if args.train.lora_rank else "")
    )

    demos = {
        "source": str(ds.path),
        "count": n_demos,
        "frames": len(frames),
        "store_indices": list(ds.indices[:n_demos]),
    }
    run_meta = {
        "trainer": "finetune_flow_head",
        "scene": args.scene,
        "variant": variant.name,
        # Flat keys, so a refused resume names the very setting that changed.
        **{f"head.{k}": v for k, v in dataclasses.asdict(variant.config).items()},
        **{f"train.{k}": v for k, v in dataclasses.asdict(args.train).items()},
        **{f"data.{k}": v for k, v in dataclasses.asdict(args.data).items()},
        "demos": demos,
        "demo_seed": args.demo_seed,
        "from": None if args.from_ is None else str(args.from_),
    }
    chunk = args.train.steps_per_chunk
    log = cli_log(args, {"fit": {"steps": chunk, "examples": chunk * args.train.batch_size}})
    trained = fit(
        variant,
        train_batch,
        val_batch,
        args.train,
        directory=args.out / "checkpoints",
        meta=run_meta,
        resume=args.resume,
        base=base,
        on_row=log.row,
    )
    head = make_policy_params(variant, trained.head, state_norm, action_norm)
    policy_meta = {
        "scene": args.scene,
        "image_size": sizes["agent"],
        "wrist_size": sizes["wrist"],
        "backbone": args.data.backbone,
        "replan_every": replan_every,
        "lockstep": True,  # evaluated with lockstep replanning and rendering (policy.lockstep)
        "extra_state": list(args.data.extra_state),
        "instruction": ds.instructions[0],
        "n_demos": n_demos,
        "train_steps": args.train.steps,
        "init": None
        if args.from_ is None
        else {"from": str(args.from_), "from_scene": base_meta["scene"], "lora_rank": args.train.lora_rank},
    }
    save_policy(args.out / POLICY_DIR, args.train.steps, variant, head, policy_meta)
    artifact_path = export_artifact(args.out / POLICY_DIR, args.out / ARTIFACT_DIR)
    panels = {"loss": ["train_loss", "val_loss"]}
    if variant.config.subtasks:
        panels["flow / subtask"] = ["train_flow_mse", "train_subtask_ce", "val_subtask_acc"]
    elif variant.config.num_phases:
        panels["flow / phase"] = ["train_flow_mse", "train_phase_ce", "val_phase_acc"]
    elif variant.name == "openvla":
        panels["token accuracy"] = ["train_token_acc", "val_token_acc"]
    plot_history(
        trained.history,
        args.out / "loss.png",
        panels,
        title=f"{LABELS[variant.name]} on {args.scene}: {n_demos} demos, {args.train.steps_per_chunk} steps per chunk",
    )

    env = VisionEnv(make(args.scene, action_space="ee_delta", perturbation=args.perturbation), sizes["agent"],
                    sizes["wrist"], render_every=replan_every, cameras=head_cameras(variant))
    policy = make_vla_policy(variant, replan_every, args.data.backbone, sizes, extra_state=args.data.extra_state)
    params = vla_params(head, env.task.instruction, args.data.backbone)
    latency = chunk_latency(policy, params, jax.jit(env.reset)(jax.random.PRNGKey(0)).obs, args.latency_calls)
    max_steps = args.eval_max_steps or min(2 * max(frames.lengths), env.episode_steps)
    evaluator = Evaluator(
        env, policy, EvalConfig(n_rollouts=args.eval_rollouts, seed=args.eval_seed, max_steps=max_steps)
    )
    t_eval = time.perf_counter()
    result = evaluator.evaluate(params)
    log.rates(len(trained.history), result)
    log.close()
    label = LABELS[variant.name]
    if args.from_ is not None:
        how = f"LoRA r{args.train.lora_rank}" if args.train.lora_rank else "fine-tuned"
        label += f" ({how} from {base_meta['scene']})"
    last = trained.history[-1]
    result.update(
        policy=label,
        variant=variant.name,
        n_demos=n_demos,
        demos=demos,
        checkpoint=str(args.out / POLICY_DIR),
        artifact=str(artifact_path),
        final_train_loss=last["train_loss"],
        final_val_loss=last.get("val_loss"),
        history=trained.history,
        train_steps=args.train.steps,
        train_steps_per_second=trained.steps_per_second,
        train_examples_per_second=None
        if trained.steps_per_second is None
        else trained.steps_per_second * args.train.batch_size,
        train_seconds=trained.seconds,
        chunk_latency=latency,
        eval_seconds=time.perf_counter() - t_eval,
        eval_compile_seconds=evaluator.compile_seconds,
        wall_seconds=time.perf_counter() - t_start,
        **provenance(args),
    )
    path = write_result_json(args.out / "result.json", result)
    pct = lambda b: f"{100 * b['rate']:.0f}% [{100 * b['ci'][0]:.0f}, {100 * b['ci'][1]:.0f}]"  # noqa: E731
    rate = "n/a" if trained.steps_per_second is None else f"{trained.steps_per_second:.1f}"
    print(f"{label} on {args.scene} ({n_demos} demos, {args.train.steps} steps, {args.eval_rollouts} rollouts):")
    print(f"  pickup {pct(result['pickup'])}  place {pct(result['place'])}  align {pct(result['align'])}")
    print(
        f"  loss {last['train_loss']:.4f} (val {last.get('val_loss', float('nan')):.4f}); {rate} steps/s "
        f"(batch {args.train.batch_size}); chunk latency {latency['replan_ms']:.1f} ms "
        f"(non-replanning step {latency['execute_ms']:.1f} ms)"
    )
    print(f"  total {result['wall_seconds']:.0f}s; wrote {path}, {args.out / 'loss.png'}, {args.out / POLICY_DIR}")
    print(f"  policy artifact: {artifact_path}  (python experiments/evaluate.py --policy {artifact_path})")
    return result
