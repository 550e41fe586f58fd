"""Trained policies as artifacts: one small directory per policy, one loader for every learner.

    save(path, family="dqn", params=params, config={...}, env=env)   # a trainer, at the end
    policy, params = load(path, env)                                 # anyone, to evaluate or deploy
    spec = read_spec(path)                                           # metadata only, no arrays

An artifact directory holds two files:

- `params.npz`: the inference parameters only (network weights and normalisers, no optimizer
  state, no replay buffer), one array per pytree leaf, named by position;
- `artifact.json`: the format version, the family, its network config, the scene, action space
  and observation spec (obs key -> shape, dtype) the policy was trained on, the command that
  trained it, provenance (git rev, library versions, seed), a readable copy of the normalisers,
  every parameter leaf's path, shape and dtype, and the sha256 of `params.npz`.

A family (mlp, dqn, hrl, pi0, ...) is registered once, in its own module, with `register_family`:
how to rebuild its Policy and a template of its stored params from (config, env). The module is
recorded in the artifact, so `load` imports it: a new learner adds one registration and nothing
else. `load` refuses an artifact of another scene, action space or observation spec (naming both
sides and the fix), and a missing, truncated or altered file with a clear error.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import io
import json
import os
import pathlib
import shlex
import shutil
import sys
import tempfile
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np

from mjxbench.policies.core import identity_of

FORMAT = "mjxbench.policy/2"
# Leaf-path renames that make an artifact of an earlier format read as the current one. Format 1
# stored the RL agents' normalisers as .mean/.std: the same numbers mjxbench.learn.normalize.Normalizer
# calls .center/.scale. Every committed checkpoint is format 2 (checkpoints/desk_{mlp,dqn,hrl} were
# format 1 until re-exported); the rename serves format-1 artifacts that users still hold, and
# tests/test_learn.py checks it on format-1 copies it writes of the committed desk artifacts.
_LEAF_RENAMES = {"mjxbench.policy/1": ((".mean", ".center"), (".std", ".scale")), FORMAT: ()}
META_FILE = "artifact.json"
PARAMS_FILE = "params.npz"
ARTIFACT_DIR = "artifact"  # where every trainer writes its policy inside its --out directory
_NORMALIZER_FIELDS = ("center", "scale")


class ArtifactError(ValueError):
    """A policy artifact is missing, corrupt, or does not fit the env it is loaded for."""


@dataclasses.dataclass(frozen=True)
class Family:
    """How to rebuild one learner's policy from its artifact.

    build(config, env) -> (Policy, template of the stored params: arrays or ShapeDtypeStructs);
    deploy(stored params, config, env) -> the params the Policy takes (default: the stored ones),
    for families whose policies also need what is not trained (a frozen pretrained backbone);
    wrap_env(config, env) -> the env the policy observes (e.g. one that renders camera images).
    """

    name: str
    action_space: str | tuple[str, ...]  # one, or every action space its policies can act in
    build: Callable[[Mapping, Any], tuple[Any, Any]]
    trainer: str  # the command that trains one, for error messages
    deploy: Callable[[Any, Mapping, Any], Any] | None = None
    wrap_env: Callable[[Mapping, Any], Any] | None = None


_FAMILIES: dict[str, Family] = {}


def register_family(family: Family, overwrite: bool = False) -> Family:
    if family.name in _FAMILIES and not overwrite and _FAMILIES[family.name].build is not family.build:
        raise ValueError(f"policy family {family.name!r} is already registered; pass overwrite=True to replace it")
    _FAMILIES[family.name] = family
    return family


def families() -> dict[str, Family]:
    return dict(_FAMILIES)


@dataclasses.dataclass(frozen=True)
class ArtifactSpec:
    path: pathlib.Path
    format: str  # one of _LEAF_RENAMES
    family: str
    module: str  # the module that registers the family
    scene: str
    action_space: str
    obs_spec: dict  # obs key -> {"shape": [...], "dtype": str}
    config: dict  # the family's network config
    command: str | None
    provenance: dict
    normalizers: dict
    extra: dict
    params: dict  # {"file", "sha256", "leaves": [[path, shape, dtype], ...]}


def observation_spec(env) -> dict:
    """{obs key: {"shape": [...], "dtype": str}} of `env`'s observations (traced, not run)."""
    obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    return {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in sorted(obs.items())}


def _leaves(tree) -> list[tuple[str, Any]]:
    return [(jax.tree_util.keystr(p), leaf) for p, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _signature(tree) -> list[list]:
    return [[path, list(np.shape(leaf)), str(np.dtype(leaf.dtype))] for path, leaf in _leaves(tree)]


def _normalizers(tree) -> dict:
    """A readable copy of the (small) normaliser vectors: {path of the normaliser: {field: values}}."""
    out: dict[str, dict] = {}
    for path, leaf in _leaves(tree):
        head, _, field = path.rpartition(".")
        if field in _NORMALIZER_FIELDS and np.size(leaf) <= 64:
            out.setdefault(head or ".", {})[field] = np.asarray(leaf, np.float64).round(6).tolist()
    return out


def default_command() -> str:
    return shlex.join(["python", *sys.argv])


def resolve(path) -> pathlib.Path:
    """An artifact directory; a trainer's run directory means its `artifact/`."""
    path = pathlib.Path(path)
    if not (path / META_FILE).is_file() and (path / ARTIFACT_DIR / META_FILE).is_file():
        return path / ARTIFACT_DIR
    return path


def is_artifact(path) -> bool:
    return (resolve(path) / META_FILE).is_file()


def save(path, *, family: str, params, config: Mapping, env, command: str | None = None, seed: int | None = None,
         extra: Mapping | None = None) -> pathlib.Path:
    """Write the artifact of `params` (a policy of registered `family` acting in `env`) to `path`.

    `config` is what the family's build needs to rebuild the network (JSON-safe). The directory
    is written beside `path` and renamed into place, so a reader never sees half an artifact; an
    earlier artifact at `path` is replaced, anything else there is refused.
    """
    from mjxbench.provenance import provenance, to_json_safe

    fam = _family(family)
    if env.action_space not in ((fam.action_space,) if isinstance(fam.action_space, str) else fam.action_space):
        raise ArtifactError(f"a {family!r} policy acts in {fam.action_space!r}, but the env given to save() uses "
                            f"{env.action_space!r}; pass the env the policy was evaluated in")
    path = pathlib.Path(path)
    leaves = _leaves(params)
    if not leaves:
        raise ArtifactError(f"save({str(path)!r}): params of family {family!r} have no arrays")
    buffer = io.BytesIO()
    np.savez(buffer, **{str(i): np.asarray(leaf) for i, (_, leaf) in enumerate(leaves)})
    blob = buffer.getvalue()
    config = to_json_safe(dict(config), "artifact config")
    meta = {
        "format": FORMAT,
        "family": family,
        "module": fam.build.__module__,
        "scene": env.task.name,
        "action_space": env.action_space,
        "obs_spec": observation_spec(env),
        "config": config,
        "command": command if command is not None else default_command(),
        "provenance": {**provenance(config), "seed": seed},
        "normalizers": _normalizers(params),
        "extra": to_json_safe(dict(extra or {}), "artifact extra"),
        "params": {"file": PARAMS_FILE, "sha256": hashlib.sha256(blob).hexdigest(), "bytes": len(blob),
                   "leaves": _signature(params)},
    }
    if path.exists() and any(path.iterdir()) and not (path / META_FILE).is_file():
        raise ArtifactError(f"{path} exists and is not a policy artifact; choose another path")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}."))
    try:
        (tmp / PARAMS_FILE).write_bytes(blob)
        (tmp / META_FILE).write_text(json.dumps(meta, indent=1, sort_keys=True, allow_nan=False) + "\n")
        os.chmod(tmp, 0o755)
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def read_spec(path) -> ArtifactSpec:
    """The artifact's metadata (no arrays read). Raises ArtifactError if it is missing or unreadable."""
    path = resolve(path)
    meta_file = path / META_FILE
    if not meta_file.is_file():
        what = "does not exist" if not path.exists() else f"has no {META_FILE}"
        raise ArtifactError(
            f"no policy artifact at {path} ({what}); every trainer writes one to <out>/{ARTIFACT_DIR} "
            "(e.g. python experiments/train_dqn.py --out runs/dqn), and a run's training checkpoints "
            "are exported with `python -m mjxbench.policies.export RUN_DIR`"
        )
    try:
        meta = json.loads(meta_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ArtifactError(f"{meta_file} is unreadable or corrupt ({e}); re-export or retrain the policy") from e
    if not isinstance(meta, dict) or meta.get("format") not in _LEAF_RENAMES:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ArtifactError(f"{meta_file} is format {found!r}, this mjxbench reads {sorted(_LEAF_RENAMES)}; "
                            "re-export the policy")
    fields = [f.name for f in dataclasses.fields(ArtifactSpec) if f.name != "path"]
    missing = [f for f in fields if f not in meta]
    if missing:
        raise ArtifactError(f"{meta_file} lacks {missing}; it is corrupt: re-export or retrain the policy")
    return ArtifactSpec(path=path, **{f: meta[f] for f in fields})


def _family(name: str, module: str | None = None) -> Family:
    if name not in _FAMILIES and module is not None:
        importlib.import_module(module)
    if name not in _FAMILIES:
        known = sorted(_FAMILIES)
        raise ArtifactError(f"unknown policy family {name!r} (registered: {known}); import the module that "
                            "calls mjxbench.policies.artifact.register_family for it")
    return _FAMILIES[name]


def family_of(spec: ArtifactSpec) -> Family:
    return _family(spec.family, spec.module)


def env_for(path, env):
    """`env` as the policy of the artifact at `path` observes it (e.g. with its camera images)."""
    spec = read_spec(path)
    fam = family_of(spec)
    return env if fam.wrap_env is None else fam.wrap_env(spec.config, env)


def check_env(spec: ArtifactSpec, env) -> None:
    """Refuse an env of another scene, action space or observation spec than the artifact's."""
    fam = family_of(spec)
    scene, space = env.task.name, env.action_space
    if spec.scene != scene or spec.action_space != space:
        raise ArtifactError(
            f"{spec.path} is a {spec.family!r} policy for scene {spec.scene!r} acting in {spec.action_space!r}; "
            f"the env is scene {scene!r} acting in {space!r}. Evaluate it with "
            f"make({spec.scene!r}, action_space={spec.action_space!r}) (evaluate.py --scene {spec.scene}), "
            f"or train one for {scene!r}: python {fam.trainer} --scene {scene}"
        )
    have = observation_spec(env)
    wrong = []
    for key, want in spec.obs_spec.items():
        got = have.get(key)
        if got != want:
            shown = "absent" if got is None else f"{got['dtype']}{tuple(got['shape'])}"
            wrong.append(f"obs[{key!r}]: artifact {want['dtype']}{tuple(want['shape'])}, env {shown}")
    if wrong:
        hint = (" (build the env with mjxbench.policies.artifact.env_for(path, env))" if fam.wrap_env else "")
        raise ArtifactError(
            f"{spec.path} was trained on other observations than this env gives:\n  " + "\n  ".join(wrong) +
            f"\nEvaluate it on the env it was trained on{hint}, or retrain: python {fam.trainer} --scene {scene}"
        )


def _current_leaves(spec: ArtifactSpec) -> list[list]:
    """The stored leaf signature with its paths as the current format names them (_LEAF_RENAMES)."""
    leaves = []
    for path, shape, dtype in spec.params["leaves"]:
        for old, new in _LEAF_RENAMES[spec.format]:
            if path.endswith(old):
                path = path[: -len(old)] + new
        leaves.append([path, shape, dtype])
    return leaves


def read_params(spec: ArtifactSpec, like):
    """The stored params shaped like the template `like`; ArtifactError when corrupt or of another shape."""
    file = spec.path / spec.params["file"]
    try:
        blob = file.read_bytes()
    except OSError as e:
        raise ArtifactError(f"{file} is missing or unreadable ({e}); re-export or retrain the policy") from e
    if hashlib.sha256(blob).hexdigest() != spec.params["sha256"]:
        raise ArtifactError(f"{file} is corrupt: its sha256 does not match {spec.path / META_FILE} "
                            f"({len(blob)} bytes, expected {spec.params.get('bytes')}); re-export or retrain the policy")
    wanted = _signature(like)
    stored = _current_leaves(spec)
    if stored != wanted:
        diffs = [f"  {w[0]}: stored {s[2]}{tuple(s[1])}{'' if s[0] == w[0] else ' at ' + s[0]}, "
                 f"network needs {w[2]}{tuple(w[1])}" for s, w in zip(stored, wanted, strict=False) if s != w][:6]
        if len(stored) != len(wanted):
            diffs.append(f"  {len(stored)} stored arrays, the network has {len(wanted)}")
        raise ArtifactError(f"{spec.path}'s parameters do not fit the network its config builds:\n" + "\n".join(diffs) +
                            "\nthe artifact and this mjxbench disagree; re-export it with this version")
    with np.load(io.BytesIO(blob)) as arrays:
        leaves = [arrays[str(i)] for i in range(len(stored))]
    treedef = jax.tree_util.tree_structure(like)
    return jax.tree_util.tree_unflatten(treedef, [jax.numpy.asarray(a) for a in leaves])


def build(family: str, config: Mapping, env, module: str | None = None):
    """-> (Policy, params template) of a `family` policy with `config` on `env`, as `load` rebuilds it.

    The family's code and the config (in the JSON form an artifact stores) are everything the
    policy closes over, so they are its identity: a trainer's own evaluation and a later
    `evaluate.py --policy` of its artifact run one stored program (`mjxbench.programs`).
    """
    from mjxbench.provenance import to_json_safe

    fam = _family(family, module)
    config = json.loads(json.dumps(to_json_safe(dict(config), "artifact config")))
    policy, like = fam.build(config, env)
    return policy._replace(identity=identity_of("artifact", env, fam.name, fam.build.__module__, config)), like


def load(path, env):
    """-> (Policy, params) of the artifact at `path` for `env`; the single entry for every family."""
    spec = read_spec(path)
    fam = family_of(spec)
    check_env(spec, env)
    policy, like = build(spec.family, spec.config, env, spec.module)
    params = read_params(spec, like)
    if fam.deploy is not None:
        params = fam.deploy(params, spec.config, env)
    return policy, params
