"""One command-line vocabulary across experiments/ (README, "Command-line vocabulary"): no script spells
a setting another script names differently, and --demos is always an episode store."""

import dataclasses
import importlib
import importlib.util
import pathlib
import sys
import typing

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
COMMANDS = ("collect_demos", "evaluate", "train_mlp", "train_dqn", "finetune_flow_head")  # mjxbench.commands
SCRIPTS = ("benchmark", "quickstart", "ship_policy", "serve_policy", "train_brax", "teleop", "pretrain_flow_head")  # experiments/ only
# A field spelled like the left side names what the vocabulary calls the right side.
SYNONYMS = {
    "n": "n_demos", "num_demos": "n_demos", "demos_desk": "n_demos_desk", "demos_ground": "n_demos_ground",
    "rollouts": "eval_rollouts", "n_rollouts": "eval_rollouts", "test_rollouts": "eval_rollouts",
    "check_rollouts": "ci_rollouts", "lr": "learning_rate", "chunk": "steps_per_chunk", "eval_every": "steps_per_chunk",
    "chunk_steps": "steps_per_chunk", "split_seed": "demo_seed", "test_seed": "eval_seed",
}


def args_class(name: str) -> type:
    if name in COMMANDS:
        return importlib.import_module(f"mjxbench.commands.{name}").Args
    spec = importlib.util.spec_from_file_location(f"_script_{name}", ROOT / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # for the annotations of its dataclasses
    spec.loader.exec_module(module)  # the script's __main__ block does not run
    return module.Args


def flags(cls: type, prefix: str = ""):
    """(dotted field path, field name, annotation) of a tyro Args dataclass and its nested configs."""
    hints = typing.get_type_hints(cls, include_extras=True)
    for field in dataclasses.fields(cls):
        hint = hints[field.name]
        inner = typing.get_args(hint)[0] if typing.get_origin(hint) is typing.Annotated else hint
        yield f"{prefix}{field.name}", field.name, inner
        if dataclasses.is_dataclass(inner):
            yield from flags(inner, f"{prefix}{field.name}.")


@pytest.mark.parametrize("name", COMMANDS + SCRIPTS)
def test_every_flag_uses_the_shared_vocabulary(name):
    found = list(flags(args_class(name)))
    wrong = {path: SYNONYMS[field] for path, field, _ in found if field in SYNONYMS}
    assert not wrong, f"experiments/{name}.py: rename {wrong} (README: Command-line vocabulary)"
    demos = {path: hint for path, field, hint in found if field == "demos"}
    assert all(pathlib.Path in typing.get_args(h) or h is pathlib.Path for h in demos.values()), (
        f"experiments/{name}.py: --demos is an episode store path everywhere, got {demos}; counts are --n-demos")


def test_no_script_imports_another_through_sys_path():
    offenders = [p.name for p in (ROOT / "experiments").glob("*.py") if "sys.path" in p.read_text()]
    assert not offenders, f"{offenders} edit sys.path: import shared code from mjxbench (mjxbench.commands)"
