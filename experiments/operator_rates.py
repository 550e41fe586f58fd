"""The simulated operator on its own: success and episode length on test placements, per scene and
interface, against the scripted expert it drives.

    python experiments/operator_rates.py                                   # desk + ground, 50 placements
    python experiments/operator_rates.py --scenes desk --interfaces sliders --rollouts 10

Per (scene, interface) one evaluator is compiled; every operator setting is data for it
(mjxbench.demos.operator), the expert included: on the keyboard it is the `raw` setting (no key
quantisation), on the sliders the ideal operator (the expert's actions already are slider steps).
Writes <out> (JSON: rates with 95% Wilson intervals, mean episode length of the aligned rollouts
with a normal 95% interval, the settings, provenance) and the same as a markdown table beside it.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Literal

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
import numpy as np

from mjxbench.commands import collect_demos
from mjxbench.demos.operator import PRESETS, make_operator
from mjxbench.envs import make
from mjxbench.eval.evaluator import EvalConfig, Evaluator
from mjxbench.eval.report import format_rate
from mjxbench.provenance import provenance, write_result_json

INTERFACES = {"keyboard": "ee_delta", "sliders": "joint_delta"}


@dataclasses.dataclass(frozen=True)
class Args:
    scenes: tuple[str, ...] = ("desk", "ground")
    interfaces: tuple[Literal["keyboard", "sliders"], ...] = ("keyboard", "sliders")
    presets: tuple[str, ...] = ("ideal", "typical", "novice")
    rollouts: int = 50  # test placements per cell (the paper's protocol)
    seed: int = 0  # test placement stream
    max_steps: int | None = None  # defaults to the env's episode length (desk/ground: 300)
    perturbation: str = "paper"
    habits: bool = False  # also each habit of every non-ideal preset alone ("typical:delay", ...)
    out: pathlib.Path = pathlib.Path("results/demo_sources/operator_rates.json")


HABITS = {"delay": ("delay",), "overshoot": ("overshoot", "overshoot_prob"), "pause": ("pause_prob", "pause_steps"),
          "mistake": ("mistake_prob", "mistake_steps")}


def settings(interface: str, presets, habits: bool = False) -> dict:
    unknown = set(presets) - set(PRESETS)
    if unknown:
        raise ValueError(f"--presets {sorted(unknown)} unknown; choose from {sorted(PRESETS)}")
    out = {"expert": dataclasses.replace(PRESETS["ideal"], raw=True)} if interface == "keyboard" else {}
    for name in presets:
        if habits and name != "ideal":
            out.update({f"{name}:{habit}": dataclasses.replace(PRESETS["ideal"], **{f: getattr(PRESETS[name], f) for f in fields})
                        for habit, fields in HABITS.items()})
        out[name] = PRESETS[name]
    return out


def length_summary(lengths: np.ndarray, aligned: np.ndarray) -> dict:
    ok = lengths[aligned].astype(float)
    if len(ok) == 0:
        return {"mean": None, "ci": None, "n": 0}
    half = 1.96 * ok.std(ddof=1) / np.sqrt(len(ok)) if len(ok) > 1 else float("nan")
    return {"mean": float(ok.mean()), "ci": [float(ok.mean() - half), float(ok.mean() + half)], "n": int(len(ok))}


def main(args: Args) -> dict:
    expert_cfg = collect_demos.Args().expert  # the demonstrations' expert (action noise, waypoint jitter)
    cells = []
    for scene in args.scenes:
        for interface in args.interfaces:
            env = make(scene, action_space=INTERFACES[interface], perturbation=args.perturbation)
            evaluator = Evaluator(env, make_operator(env, expert_cfg),
                                  EvalConfig(n_rollouts=args.rollouts, seed=args.seed, max_steps=args.max_steps))
            for name, operator in settings(interface, args.presets, args.habits).items():
                t0 = time.perf_counter()
                result = evaluator.evaluate(operator.params())
                seconds = time.perf_counter() - t0
                per = result["per_rollout"]
                cell = {
                    "scene": scene, "interface": interface, "action_space": env.action_space, "setting": name,
                    "operator": dataclasses.asdict(operator), "stream": result["stream"],
                    "n_rollouts": args.rollouts, "max_steps": result["max_steps"],
                    **{s: result[s] for s in ("pickup", "place", "align")},
                    "episode_length_aligned": length_summary(np.asarray(per["episode_length"]), np.asarray(per["align"])),
                    "peak_force": result["peak_force"], "seconds": seconds,
                }
                cells.append(cell)
                length = cell["episode_length_aligned"]
                print(f"{scene:6s} {interface:8s} {name:8s} pickup {format_rate(cell['pickup'])}  "
                      f"align {format_rate(cell['align'])}  length {length['mean']}  ({seconds:.0f}s incl. compile)",
                      flush=True)
                payload = write(args, cells, expert_cfg)  # after every cell: a killed run keeps what it measured
    print(f"wrote {args.out} and {args.out.with_suffix('.md')}")
    return payload


def write(args: Args, cells: list, expert_cfg) -> dict:
    payload = {"cells": cells, "expert": dataclasses.asdict(expert_cfg), **provenance(args)}
    path = write_result_json(args.out, payload)
    path.with_suffix(".md").write_text(markdown(cells))
    return payload


def markdown(cells) -> str:
    def rate(block):
        lo, hi = block["ci"]
        return f"{100 * block['rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"

    def length(block):
        if block["mean"] is None:
            return "-"
        lo, hi = block["ci"]
        return f"{block['mean']:.0f} [{lo:.0f}, {hi:.0f}]" if np.isfinite(lo) else f"{block['mean']:.0f}"

    lines = ["| Scene | Interface | Source | Pickup | Place | Align | Steps (aligned) |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {c['scene']} | {c['interface']} | {c['setting']} | {rate(c['pickup'])} | {rate(c['place'])} | "
              f"{rate(c['align'])} | {length(c['episode_length_aligned'])} |" for c in cells]
    n = {c["n_rollouts"] for c in cells}
    return ("Operator-like demonstration source vs the scripted expert, on "
            f"{'/'.join(map(str, sorted(n)))} test placements per cell (95% Wilson intervals; steps: mean "
            "episode length of the aligned rollouts, normal 95% interval).\n\n" + "\n".join(lines) + "\n")


if __name__ == "__main__":
    main(tyro.cli(Args))
