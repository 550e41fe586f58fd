"""Policies for the evaluator CLI: built-in ones by name, trained ones as policy artifacts.

`--policy PATH` is an artifact (mjxbench.policies.artifact) or a run directory holding one;
`--policy NAME --checkpoint PATH` names a learned family and a run, an artifact or a training
checkpoint: a checkpoint without an artifact is exported to a temporary one first, so every
trained policy goes through the one loader, `mjxbench.policies.load`.
"""

from __future__ import annotations

import contextlib
import pathlib
import tempfile
from collections.abc import Iterator

from mjxbench.demos.expert import make_expert
from mjxbench.policies import artifact
from mjxbench.policies.core import noop_policy, random_policy

BUILTIN = {"expert": make_expert, "random": random_policy, "noop": noop_policy}
# learned policy name -> (artifact families it accepts, how to train one)
LEARNED = {
    "mlp": (("mlp",), "experiments/train_mlp.py"),
    "dqn": (("dqn",), "experiments/train_dqn.py"),
    "hrl": (("hrl",), "experiments/train_dqn.py --agent hrl"),
    "flow": (("pi0", "pi05", "openvla"), "experiments/finetune_flow_head.py"),
}
POLICIES = (*BUILTIN, *LEARNED)


def is_artifact_name(policy: str) -> bool:
    """A --policy value that is not a built-in or learned name is a path to an artifact."""
    return policy not in POLICIES


@contextlib.contextmanager
def artifact_path(policy: str, checkpoint: pathlib.Path | None = None) -> Iterator[pathlib.Path | None]:
    """The artifact a --policy / --checkpoint pair means (None for a built-in policy).

    A training checkpoint is exported into a temporary directory that lives for the `with` block.
    """
    if policy in BUILTIN:
        if checkpoint is not None:
            raise ValueError(f"policy {policy!r} is built in and takes no --checkpoint (got {checkpoint})")
        yield None
        return
    if policy in LEARNED:
        accepted, trainer = LEARNED[policy]
        if checkpoint is None:
            raise ValueError(f"policy {policy!r} needs --checkpoint PATH; train one with `python {trainer}`, "
                             "or pass its artifact as --policy PATH")
        path = pathlib.Path(checkpoint)
    else:
        accepted, trainer, path = None, None, pathlib.Path(policy)
        if checkpoint is not None:
            raise ValueError(f"--policy {policy} is an artifact path; drop --checkpoint {checkpoint}")
    if not path.exists():
        how = f"train one with `python {trainer}`" if trainer else f"choose one of {list(POLICIES)} or an artifact path"
        raise FileNotFoundError(f"{'checkpoint' if trainer else 'policy'} {str(path)!r} does not exist; {how}.")
    with contextlib.ExitStack() as stack:
        if not artifact.is_artifact(path):
            from mjxbench.policies.export import export_run

            tmp = pathlib.Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="mjxbench-export-")))
            path = export_run(path, tmp / artifact.ARTIFACT_DIR)
        spec = artifact.read_spec(path)
        if accepted is not None and spec.family not in accepted:
            raise artifact.ArtifactError(f"{spec.path} holds a {spec.family!r} policy, not {policy!r}; evaluate it with "
                                         f"--policy {spec.path}")
        yield spec.path
