"""Policies by name for the evaluator CLI: built-in ones, and trained ones from checkpoints.

Each learned family exposes `load_policy(env, checkpoint) -> (Policy, params)` in its own module
(and refuses a checkpoint of another scene, action space or network shape there).
"""

from __future__ import annotations

import importlib
from pathlib import Path

from mjxbench.demos.expert import make_expert
from mjxbench.policies import noop_policy, random_policy

BUILTIN = {"expert": make_expert, "random": random_policy, "noop": noop_policy}
# policy name -> (module with load_policy, action space it acts in, how to train one)
LEARNED = {
    "mlp": ("mjxbench.agents.mlp_bc", "joint_delta", "experiments/train_mlp.py"),
    "dqn": ("mjxbench.agents.dqn", "joint_delta", "experiments/train_dqn.py"),
    "hrl": ("mjxbench.agents.hrl", "joint_delta", "experiments/train_dqn.py --agent hrl"),
    "flow": ("mjxbench.vla.policy", "ee_delta", "experiments/finetune_flow_head.py"),
}
POLICIES = (*BUILTIN, *LEARNED)


def policy_action_space(name: str, checkpoint: Path | None = None) -> str:
    _check_name(name)
    return LEARNED[name][1] if name in LEARNED else "ee_delta"


def load_policy(name: str, env, checkpoint: Path | None = None):
    """-> (Policy, params) for `env`."""
    _check_name(name)
    if name in BUILTIN:
        return BUILTIN[name](env), None
    module, _, trainer = LEARNED[name]
    if checkpoint is None:
        raise ValueError(f"policy {name!r} needs --checkpoint PATH; train one with `python {trainer}`.")
    checkpoint = Path(checkpoint)
    if not checkpoint.exists():
        raise FileNotFoundError(
            f"checkpoint {str(checkpoint)!r} for policy {name!r} does not exist; train one with `python {trainer}`."
        )
    return importlib.import_module(module).load_policy(env, checkpoint)


def _check_name(name: str) -> None:
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; choose one of {list(POLICIES)}.")
