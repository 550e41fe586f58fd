"""Provenance of result files: which config, code, libraries and hardware produced a number.

Every result file of the project is written by `write_result_json`, and every result payload
carries `provenance(config)`, so any number in a table can be traced to its config, commit and
library versions and be rerun.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import enum
import json
import math
import numbers
import os
import pathlib
import platform
import re
import subprocess
import tempfile
from collections.abc import Mapping
from importlib import metadata

import jax
import numpy as np

# Distributions whose versions change numbers: physics (mujoco, mjx), numerics (jax, numpy),
# learning (flax, optax) and checkpoint reading (orbax).
VERSIONED_DISTRIBUTIONS = (
    "jax",
    "jaxlib",
    "mujoco",
    "mujoco-mjx",
    "flax",
    "optax",
    "orbax-checkpoint",
    "numpy",
    "mjxbench",
)

_PACKAGE_DIR = pathlib.Path(__file__).resolve().parent


def machine_load() -> dict:
    """The load the timings were taken under (other processes share the cores)."""
    return {"loadavg": list(os.getloadavg()), "cpus": os.cpu_count()}


def provenance(config) -> dict:
    """{"config", "git_rev", "versions", "platform", "created"} for a result payload.

    `config` is a dataclass instance (or a mapping); it is stored JSON-safe (see `to_json_safe`).
    """
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config_dict = dataclasses.asdict(config)
    elif isinstance(config, Mapping):
        config_dict = dict(config)
    else:
        raise TypeError(
            f"config must be a dataclass instance or a mapping; got {type(config).__name__} "
            "(pass the config object itself, not its class)"
        )
    return {
        "config": to_json_safe(config_dict, "config"),
        "git_rev": git_revision(),
        "versions": package_versions(),
        "platform": platform_info(),
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


def git_revision(path: str | os.PathLike | None = None) -> str:
    """`git rev-parse HEAD` of the checkout containing `path` (default: this package).

    "-dirty" is appended when the tree has uncommitted changes, untracked non-ignored files
    included (a new, uncommitted module changes what ran just as much as an edit). "unknown"
    when there is no git, no checkout, or no commit yet.
    """
    cwd = pathlib.Path(path) if path is not None else _PACKAGE_DIR
    try:
        rev = _git(["rev-parse", "--verify", "HEAD"], cwd)
        dirty = bool(_git(["status", "--porcelain"], cwd))
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return rev + ("-dirty" if dirty else "")


def distribution_versions(names) -> dict[str, str | None]:
    """Installed versions of the distributions `names`; None for one that is absent."""
    versions = {}
    for dist in names:
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    return versions


def package_versions() -> dict:
    """Python and `VERSIONED_DISTRIBUTIONS` versions from installed metadata; None if absent."""
    return {"python": platform.python_version(), **distribution_versions(VERSIONED_DISTRIBUTIONS)}


def platform_info() -> dict:
    """JAX backend and device, plus OS, CPU architecture, model and vector ISA; no hostname or user.
    The CPU is recorded because XLA:CPU compiles for the host's instruction set: the same seed
    collects bit-identical demonstrations on one machine, not across CPUs (mjxbench.demos.collect)."""
    devices = jax.devices()
    return {
        "backend": jax.default_backend(),
        "device_kind": devices[0].device_kind,
        "device_count": len(devices),
        "system": platform.system(),
        "machine": platform.machine(),
        **cpu_info(),
    }


def cpu_info() -> dict:
    """{"cpu": model name, "cpu_isa": the widest of AVX-512 / AVX2 / AVX / SSE4.2 it has}, from
    /proc/cpuinfo; {} where that file is absent (not Linux)."""
    try:
        text = pathlib.Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    model = re.search(r"^model name\s*:\s*(.+)$", text, re.M)
    flags = re.search(r"^flags\s*:\s*(.+)$", text, re.M)
    have = set(flags.group(1).split()) if flags else set()
    isa = next((name for flag, name in (("avx512f", "AVX512"), ("avx2", "AVX2"), ("avx", "AVX"), ("sse4_2", "SSE4_2"))
                if flag in have), None)
    return {"cpu": model.group(1).strip() if model else None, "cpu_isa": isa}


def to_json_safe(obj, where: str = "payload"):
    """A copy of `obj` made of dict/list/str/int/float/bool/None only.

    Dataclasses become dicts, tuples and sets lists, numpy/JAX arrays nested lists, enums their
    value, paths strings. Non-finite floats become None, because strict JSON (and most readers
    other than Python's) has no NaN. Anything else raises TypeError naming where it sits.
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, enum.Enum):
        return to_json_safe(obj.value, where)
    if isinstance(obj, numbers.Integral):
        return int(obj)
    if isinstance(obj, numbers.Real):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_json_safe(dataclasses.asdict(obj), where)
    if isinstance(obj, Mapping):
        out = {}
        for key, value in obj.items():
            if isinstance(key, bool) or not isinstance(key, (str, numbers.Integral)):
                raise TypeError(f"{where}: dict key {key!r} is a {type(key).__name__}; JSON keys must be strings")
            out[str(key)] = to_json_safe(value, f"{where}[{key!r}]")
        return out
    if isinstance(obj, (list, tuple)):
        return [to_json_safe(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, (set, frozenset)):
        items = [to_json_safe(v, f"{where}{{...}}") for v in obj]
        return sorted(items, key=lambda v: json.dumps(v, sort_keys=True))
    if isinstance(obj, np.generic) or hasattr(obj, "__array__"):
        arr = np.asarray(obj)
        if arr.dtype.kind not in "biufUO":
            raise TypeError(f"{where}: cannot store an array of dtype {arr.dtype} in JSON")
        return to_json_safe(arr.tolist(), where)
    raise TypeError(
        f"{where}: cannot store type {type(obj).__name__} in a result JSON; convert it to a "
        "number, string, list or dict first"
    )


def write_result_json(path: str | os.PathLike, payload: Mapping) -> pathlib.Path:
    """Write `payload` as JSON with sorted keys, atomically; returns the path.

    The file appears complete or not at all (temporary file in the same directory, then
    os.replace), so an interrupted run never leaves a truncated result for the report to read.
    Parent directories are created.
    """
    if not isinstance(payload, Mapping):
        raise TypeError(f"payload must be a dict; got {type(payload).__name__}")
    text = json.dumps(to_json_safe(payload), sort_keys=True, indent=2, allow_nan=False) + "\n"
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; results are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def _git(args: list[str], cwd: pathlib.Path) -> str:
    # --no-optional-locks: `git status` would otherwise take the index lock and can make a
    # concurrent git command in the same checkout fail.
    result = subprocess.run(
        ["git", "--no-optional-locks", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    )
    return result.stdout.strip()
