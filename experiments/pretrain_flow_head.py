"""Pretrain a VLA head on the generated task corpus, then fine-tune it on a paper scene with few demos.

    python experiments/pretrain_flow_head.py --out runs/pretrain \
        --artifact checkpoints/pretrained_pi05 --result results/pretrain/desk_pi05.json

(``checkpoints/pretrained_pi05``'s own command, a GPU's worth of corpus, is in results/pretrain/README.md.)

Stages (``--stages``, each resumable; rerun the same command after a crash):

- ``corpus``: generate the task families (`mjxbench.scenes.corpus`, desk and ground held out) and
  collect scripted-expert episodes with 64 px images for every task, one compiled program per
  family (`mjxbench.demos.corpus`), keeping only episodes that reach ``align``. Writes
  ``<out>/corpus/<task>/`` stores and ``<out>/corpus/tally.json`` (expert success per family).
- ``pretrain``: train the head on every corpus frame; writes the policy checkpoint
  ``<out>/pretrain/policy`` and its artifact (``--artifact``, default ``<out>/pretrain/artifact``).
- ``compare``: collect ``max(n_demos)`` demonstrations of ``--scene``; for each count train
  from scratch, fine-tune the whole pretrained head, and train LoRA adapters on it (trunk only),
  all with the same optimiser steps; evaluate these heads and the pretrained head itself
  (zero-shot) on the same test placements in one program; write the comparison JSON.

``--init PATH`` (an artifact or policy checkpoint of a pretrained head) skips pretraining.
Fine-tuned heads keep the pretrained head's normalisers; heads from scratch fit theirs on their own
demonstrations. ``--refit-norms`` fits the fine-tuned heads' normalisers on their demonstrations too,
as ``finetune_flow_head.py --from`` does. Use it where the pretrained normalisers do not span the
scene's ranges:
- a head trained on the other paper scene (cross-scene transfer, e.g. ``--init checkpoints/desk_pi0
  --scene ground``);
- a head pretrained on a corpus without the ur5e families. The 12-episode panda corpus of
  sessions 5-10 put ground's end-effector heights at up to 2.2 normalised units; the shipped
  32-task head spans both scenes (results/pretrain/README.md).
The comparison is also written as a markdown table beside the JSON (same name, ``.md``).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys
import time
from typing import Literal

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
import jax
import numpy as np

from mjxbench.commands.collect_demos import Args as CollectArgs
from mjxbench.commands.collect_demos import collect_to_store
from mjxbench.commands.finetune_flow_head import Head
from mjxbench.learn import state as ckpt
from mjxbench.learn.loop import run_cli
from mjxbench.learn.normalize import Normalizer
from mjxbench.demos.collect import CollectConfig
from mjxbench.demos.corpus import collect_corpus
from mjxbench.demos.dataset import Dataset
from mjxbench.demos.expert import ExpertConfig
from mjxbench.envs import make
from mjxbench.eval.report import format_rate
from mjxbench.eval.evaluator import rollout_keys
from mjxbench.provenance import provenance, write_result_json
from mjxbench.scenes.corpus import CorpusConfig, generate_tasks
from mjxbench.scenes.registry import get_task
from mjxbench.vla import data as vdata
from mjxbench.vla.policy import POLICY_DIR, VisionEnv, export_artifact, make_vla_policy, restore_policy, save_policy
from mjxbench.vla.policy import head_cameras, vla_params
from mjxbench.vla.pretrain import corpus_frames, evaluate_heads, heads_program
from mjxbench.vla.train import TrainConfig, fit
from mjxbench.vla.variants import make_policy_params, make_variant


METHODS = ("scratch", "full", "lora")
STAGE_NAMES = ("corpus", "pretrain", "compare")  # "warmup" (compile the evaluation ahead) runs only when named


@dataclasses.dataclass(frozen=True)
class Args:
    out: pathlib.Path = pathlib.Path("runs/pretrain")
    stages: tuple[Literal["corpus", "warmup", "pretrain", "compare"], ...] = STAGE_NAMES
    corpus: CorpusConfig = CorpusConfig()
    episodes_per_task: int = 3  # successful expert episodes kept per generated task
    max_rounds: int = 6  # collection rounds per family at most (each runs every task per_task times)
    per_task: int = 2
    image_size: int = 64
    collect_max_steps: int = 200
    # The scripted expert of the corpus and of the comparison's demonstrations alike.
    expert: ExpertConfig = ExpertConfig(action_noise=0.05, waypoint_jitter=0.01)
    variant: Literal["pi0", "pi05", "openvla"] = "pi05"
    head: Head = Head()  # the head's form (finetune_flow_head's --head.*: chunk 10, state path, ...)
    pretrain: TrainConfig = TrainConfig(steps=1500)
    init: pathlib.Path | None = None  # a pretrained head (artifact or policy checkpoint): skip pretraining
    artifact: pathlib.Path | None = None  # where the pretrained head's artifact goes; None: <out>/pretrain/artifact
    scene: str = "desk"  # the paper scene of the fine-tuning comparison
    n_demos: tuple[int, ...] = (5, 10, 20)
    collect_demos: int = 20  # demonstrations collected for the comparison (each count takes the first n)
    collect_batch: int = 10  # episodes collected at once (a GPU collects the paper's 200 ground demos 50 at a time)
    methods: tuple[Literal["scratch", "full", "lora"], ...] = METHODS
    finetune: TrainConfig = TrainConfig(steps=500)
    lora_rank: int = 16
    replan_every: int = 5
    eval_rollouts: int = 10
    eval_seed: int = 0
    eval_max_steps: int | None = None  # None: twice the longest demonstration used
    result: pathlib.Path | None = None  # the comparison JSON; None: <out>/comparison.json
    evaluate: bool = True  # False: only train the compare heads (e.g. from scratch while the corpus is collected)
    demo_seed: int = 0  # the train/validation split of every training set
    refit_norms: bool = False  # fine-tuned heads fit their normalisers on the demonstrations (see above)
    data: vdata.DataConfig = vdata.DataConfig()


def _fit(variant, frames: vdata.Frames, norms, cfg: TrainConfig, directory: pathlib.Path, meta: dict,
         data: vdata.DataConfig, demo_seed: int, base=None, pad_to: int | None = None):
    train_frames, val_frames = frames.split(data.val_fraction, demo_seed)
    state_norm, action_norm = norms if norms is not None else vdata.fit_normalizers(train_frames, data)
    train = vdata.training_batch(train_frames, variant, state_norm, action_norm)
    val = None if val_frames is None else vdata.training_batch(val_frames, variant, state_norm, action_norm)
    trained = fit(variant, train, val, cfg, directory=directory / "checkpoints", meta=meta,
                  resume=ckpt.latest_step(directory / "checkpoints") is not None, base=base, pad_to=pad_to)
    return make_policy_params(variant, trained.head, state_norm, action_norm), trained


def _summary(trained) -> dict:
    last = trained.history[-1]
    return {"final_train_loss": last["train_loss"], "final_val_loss": last.get("val_loss"),
            "train_seconds": trained.seconds, "train_steps_per_second": trained.steps_per_second}


def stage_corpus(args: Args) -> list[dict]:
    tasks = generate_tasks(args.corpus)
    collect = CollectConfig(max_steps=args.collect_max_steps, image_size=args.image_size)
    t0 = time.perf_counter()
    tally = collect_corpus(args.out / "corpus", tasks, args.episodes_per_task, args.max_rounds, args.expert,
                           collect, args.per_task)
    seconds = time.perf_counter() - t0
    payload = {"families": tally, "instructions": {t.name: t.instruction for t in tasks}, "seconds": seconds,
               **provenance(args)}
    write_result_json(args.out / "corpus" / "tally.json", payload)
    for fam in tally:
        print(f"[corpus] {fam['family']}: expert align {fam['align']['successes']}/{fam['attempts']} "
              f"(pickup {fam['pickup']['successes']}), kept {sum(fam['episodes'].values())} episodes, "
              f"{fam['frames']} frames")
    return tally


def build_variant(args: Args):
    return make_variant(args.variant, state_dim=vdata.state_dim(args.data.extra_state), image_grid=args.data.image_grid,
                        **args.head.overrides(args.variant))


def replan_every(args: Args) -> int:
    return 1 if args.variant == "openvla" else args.replan_every


def stage_pretrain(args: Args) -> pathlib.Path:
    variant = build_variant(args)
    frames, stores = corpus_frames(args.out / "corpus", args.data)
    print(f"[pretrain] {variant.name}: {frames.n_episodes} episodes, {len(frames)} frames from {len(stores)} tasks")
    meta = {"trainer": "pretrain_flow_head", "variant": variant.name, "stores": [p.name for p in stores],
            **{f"head.{k}": v for k, v in dataclasses.asdict(variant.config).items()},
            **{f"train.{k}": v for k, v in dataclasses.asdict(args.pretrain).items()}}
    head, trained = _fit(variant, frames, None, args.pretrain, args.out / "pretrain", meta, args.data, args.demo_seed)
    policy_meta = {"scene": args.scene, "image_size": args.image_size, "wrist_size": args.image_size,
                   "backbone": args.data.backbone, "replan_every": replan_every(args), "lockstep": True,
                   "extra_state": list(args.data.extra_state),
                   "instruction": get_task(args.scene).instruction, "pretrained_on": "generated task corpus",
                   "held_out": ["desk", "ground"], "corpus_tasks": len(stores), "corpus_episodes": frames.n_episodes,
                   "corpus_frames": len(frames), "train_steps": args.pretrain.steps, **_summary(trained),
                   "init": None}
    policy = args.out / "pretrain" / POLICY_DIR
    save_policy(policy, args.pretrain.steps, variant, head, policy_meta)
    artifact = export_artifact(policy, args.artifact or args.out / "pretrain" / "artifact",
                               command="python experiments/pretrain_flow_head.py " + " ".join(sys.argv[1:]))
    print(f"[pretrain] loss {trained.history[-1]['train_loss']:.4f}; policy {policy}; artifact {artifact}")
    return artifact


def eval_setup(args: Args, variant):
    """(VisionEnv of the scene, the chunked policy, the params every head shares: backbone, instruction)."""
    env = VisionEnv(make(args.scene, action_space="ee_delta", perturbation="paper"), args.image_size,
                    render_every=replan_every(args), cameras=head_cameras(variant))
    policy = make_vla_policy(variant, replan_every(args), args.data.backbone,
                             {"agent": args.image_size, "wrist": args.image_size}, extra_state=args.data.extra_state)
    shared = vla_params(None, env.task.instruction, args.data.backbone)
    del shared["head"]
    return env, policy, shared


def stage_warmup(args: Args) -> None:
    """Compile the comparison's evaluation program into the persistent cache (it depends on shapes only)."""
    if args.eval_max_steps is None:
        raise ValueError("--stages warmup needs --eval-max-steps (the default depends on the demonstrations); "
                         "pass the same value to the compare stage")
    variant = build_variant(args)
    env, policy, shared = eval_setup(args, variant)
    c = variant.config
    head = make_policy_params(variant, variant.init(jax.random.PRNGKey(0)), Normalizer.identity(c.state_dim),
                              Normalizer.identity(c.action_dim))
    batch = (1 + len(args.methods) * len(args.n_demos)) * args.eval_rollouts
    run, sharding, replicated = heads_program(env, policy, batch, args.eval_max_steps)
    per_rollout = jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (batch, *x.shape)), head)
    keys = rollout_keys(args.eval_seed, np.arange(batch), "test")
    t0 = time.perf_counter()
    run.lower(jax.device_put(per_rollout, sharding), jax.device_put(keys, sharding),
              jax.device_put(shared, replicated)).compile()
    print(f"[warmup] compiled the evaluation of {batch} rollouts in {time.perf_counter() - t0:.0f}s")


def stage_compare(args: Args, pretrained: pathlib.Path) -> dict | None:
    variant = build_variant(args)
    base_head, base_meta = None, {}
    if args.evaluate or set(args.methods) - {"scratch"}:
        restored, base_head, base_meta = restore_policy(pretrained, expect_variant=args.variant)
        asked = args.head.overrides(args.variant)
        differ = {k: getattr(restored.config, k) for k, v in asked.items() if getattr(restored.config, k) != v}
        if differ:
            raise ValueError(f"{pretrained} holds a head with {differ}, this run builds "
                             f"{ {k: asked[k] for k in differ} }; pass the --head.* it was pretrained with")
        # Heads from scratch take the pretrained head's form too (e.g. a pi05 stored before subtask text),
        # so every row of the comparison is the same head.
        variant = restored
    n_max = args.collect_demos
    if max(args.n_demos) > n_max:
        raise ValueError(f"--n-demos {args.n_demos} asks for more than --collect-demos {n_max} demonstrations")
    # Every count uses the first n of one store, so the 5 demos are among the 20.
    collect = CollectConfig(batch_size=min(n_max, args.collect_batch), max_steps=args.collect_max_steps, image_size=args.image_size)
    store = CollectArgs(scene=args.scene, n_demos=n_max, out=args.out / f"{args.scene}{n_max}", perturbation="paper",
                        expert=args.expert, collect=collect)
    ds = Dataset(collect_to_store(store))
    norms = None if base_head is None or args.refit_norms else (base_head["state_norm"], base_head["action_norm"])
    # Every count's training set padded to the largest count's frames: one compiled program trains every
    # head but LoRA's (one more), instead of one per count (each ~30 s to compile on a GPU).
    pad_to = int(sum(ds.lengths[:max(args.n_demos)]))
    conditions = [{"method": "pretrained (zero-shot)", "n_demos": 0}]
    heads = [base_head]
    longest = 0
    for n in args.n_demos:
        frames = vdata.load_frames(ds, n, args.data)
        longest = max(longest, max(frames.lengths))
        for method in args.methods:
            cfg = dataclasses.replace(args.finetune, lora_rank=args.lora_rank if method == "lora" else 0)
            # The scene and store are in the meta (and the directory): without them a ground run in
            # the out of a desk run resumed the desk heads as if trained (their checkpoints were complete).
            meta = {"trainer": "pretrain_flow_head/compare", "method": method, "n_demos": n,
                    "scene": args.scene, "demos": str(ds.path),
                    "from": None if method == "scratch" else str(pretrained),
                    **{f"train.{k}": v for k, v in dataclasses.asdict(cfg).items()}}
            head, trained = _fit(variant, frames, None if method == "scratch" else norms, cfg,
                                 args.out / "compare" / f"{args.scene}_{method}_{n}", meta, args.data, args.demo_seed,
                                 base=None if method == "scratch" else base_head["model"], pad_to=pad_to)
            print(f"[compare] {method} n={n}: loss {trained.history[-1]['train_loss']:.4f}")
            heads.append(head)
            conditions.append({"method": method, "n_demos": n, **_summary(trained)})
    if not args.evaluate:
        return None
    env, policy, shared = eval_setup(args, variant)
    replan = replan_every(args)
    max_steps = args.eval_max_steps or min(2 * longest, env.episode_steps)
    results, eval_seconds = evaluate_heads(env, policy, heads, shared, args.eval_rollouts, seed=args.eval_seed,
                                           max_steps=max_steps)
    rows = [{**c, **r} for c, r in zip(conditions, results, strict=True)]
    tally_path = args.out / "corpus" / "tally.json"
    payload = {
        "scene": args.scene, "variant": variant.name, "pretrained": str(pretrained),
        "pretrained_meta": {k: v for k, v in base_meta.items() if k != "history"},
        "corpus": json.loads(tally_path.read_text())["families"] if tally_path.exists() else None,
        "eval": {"n_rollouts": args.eval_rollouts, "seed": args.eval_seed, "stream": "test", "max_steps": max_steps,
                 "replan_every": replan, "seconds": eval_seconds},
        "demos": {"source": str(ds.path), "store_indices": list(ds.indices[:n_max])},
        "rows": rows, **provenance(args),
    }
    path = write_result_json(args.result or args.out / "comparison.json", payload)
    md = comparison_table(payload)
    path.with_suffix(".md").write_text(md + "\n")
    print(md)
    print(f"wrote {path}, {path.with_suffix('.md')} (evaluation {eval_seconds:.0f}s)")
    return payload


def comparison_table(payload: dict) -> str:
    """The compare stage's rows as markdown: one line per head, rates with 95% Wilson intervals."""
    base = pathlib.Path(payload["pretrained"]).name
    lines = [f"| Head ({payload['variant']} on {payload['scene']}, from `{base}`) | Demos | Train / val loss | "
             f"Pickup | Place | Align |", "|---|---|---|---|---|---|"]
    for row in payload["rows"]:
        lines.append(f"| {row['method']} | {row['n_demos']} | {_losses(row)} | {format_rate(row['pickup'])} | "
                     f"{format_rate(row['place'])} | {format_rate(row['align'])} |")
    return "\n".join(lines)


def _losses(row: dict) -> str:
    if row.get("final_train_loss") is None:  # the base head, not trained here
        return "-"
    val = row.get("final_val_loss")
    return f"{row['final_train_loss']:.3f} / {'-' if val is None else f'{val:.3f}'}"


def main(args: Args):
    t0 = time.perf_counter()
    if "corpus" in args.stages:
        stage_corpus(args)
    if "warmup" in args.stages:
        stage_warmup(args)
    pretrained = args.init
    if "pretrain" in args.stages and pretrained is None:
        pretrained = stage_pretrain(args)
    if "compare" in args.stages:
        if pretrained is None:
            pretrained = args.artifact or args.out / "pretrain" / "artifact"
        stage_compare(args, pretrained)
    print(f"total {time.perf_counter() - t0:.0f}s")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))
