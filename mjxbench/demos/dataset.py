"""Canonical episode store: one compressed .npz per demonstration, an append-only index, resume.

Layout of a store directory::

    meta.json             dataset level: format, schema_version, scene, config, count, provenance
    index.jsonl           one JSON line per *completed* episode (file, sha256, length, shapes, ...)
    episode_000123.npz    np.savez_compressed: the arrays, "__meta__" (JSON str), "__sha256__"
    .lock                 flock'ed by the one EpisodeWriter that may append

Integrity. Every array's sha256 is recorded in the episode's metadata JSON, and the sha256 of
that JSON string is the episode's checksum, stored in the file (``__sha256__``) and in its index
line. Loading recomputes both, so a truncated, corrupted, swapped or hand-edited file raises
`EpisodeFileError` naming the file; loading only some keys checks only those arrays.

Commit protocol (crash-safe). An episode is written to a temporary name, fsync'ed, moved into
place with os.replace, and only then is its index line appended (and fsync'ed). The index is the
commit record: readers look at nothing else, so a leftover temp file, an episode file without
an index line, or a torn last index line are never accepted; a resumed `EpisodeWriter` deletes
them and rewrites those episodes. ``meta.json``'s count is rewritten after each commit; it may
lag the index by the last episode after a crash (the writer repairs it), never lead it.

Config and provenance. ``config`` is what the episodes depend on and the resume key: a writer
with another config refuses the store. ``provenance`` is how they were collected (batch size,
devices, code and library versions: `mjxbench.provenance.provenance`), which may change between
sessions of one store (collected 10 at a time on a CPU, resumed 50 at a time on a GPU), so it is
never compared. It is a list with one entry per writing session that committed episodes, each
entry the session's provenance plus ``first_index``, the store index of its first episode:
episode i was collected by the last entry with ``first_index <= i``. Stores written before
provenance existed, or by writers given none, have no ``provenance`` key.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import os
import re
import tempfile
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

FORMAT = "mjxbench-episodes"
SCHEMA_VERSION = 2
# What each schema version changed, for the error that refuses an older store.
_SCHEMA_CHANGES = {
    2: "obs/suction and obs/target fields; action/ee_delta is the expert's noiseless intention, "
    "no longer the noisy executed action",
}
META_FILE = "meta.json"
INDEX_FILE = "index.jsonl"
LOCK_FILE = ".lock"
_META_KEY = "__meta__"
_SHA_KEY = "__sha256__"
_EPISODE_RE = re.compile(r"^episode_(\d{6,})\.npz$")
_INDEX_KEYS = {"index", "file", "sha256", "length", "n_joints", "shapes", "instruction"}


@dataclasses.dataclass(frozen=True)
class _Field:
    kind: str  # "uint8" | "float" | "int" | "bool"
    dtype: np.dtype
    trailing: tuple  # per-step shape; "J" = 2 * n_joints, None = any size
    required: bool = True


FIELDS: Mapping[str, _Field] = MappingProxyType(
    {
        "images/agent": _Field("uint8", np.dtype(np.uint8), (None, None, 3), required=False),
        "images/wrist": _Field("uint8", np.dtype(np.uint8), (None, None, 3), required=False),
        "obs/force": _Field("float", np.dtype(np.float32), (6,)),
        "obs/joints": _Field("float", np.dtype(np.float32), ("J",)),  # [q, qdot]
        "obs/object": _Field("float", np.dtype(np.float32), (7,)),  # [pos, quat wxyz]
        "obs/ee": _Field("float", np.dtype(np.float32), (7,)),  # [pos, quat wxyz]
        "obs/suction": _Field("float", np.dtype(np.float32), (2,)),  # [command in force, attached], 0/1
        "obs/target": _Field("float", np.dtype(np.float32), (7,)),  # target piece pose [pos, quat wxyz]
        "action/joint_delta": _Field("int", np.dtype(np.int32), ()),  # discrete action index
        "action/ee_delta": _Field("float", np.dtype(np.float32), (7,)),  # the label: intended, not executed
        "stage/pickup": _Field("bool", np.dtype(np.bool_), ()),
        "stage/place": _Field("bool", np.dtype(np.bool_), ()),
        "stage/align": _Field("bool", np.dtype(np.bool_), ()),
    }
)
"""Array fields of an episode: storage dtype and per-step shape. All have leading length T."""


class EpisodeFileError(ValueError):
    """An episode file (or the store's index) is truncated, corrupt or does not match the schema."""


def episode_filename(index: int) -> str:
    return f"episode_{index:06d}.npz"


def _to_json(value: Any, what: str) -> Any:
    """A JSON-clean copy of a dict or dataclass (tuples -> lists); raises naming `what`."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    try:
        return json.loads(json.dumps(value, sort_keys=True, default=_json_default))
    except (TypeError, ValueError) as err:
        raise TypeError(
            f"{what} must be JSON-serialisable (dict of str/num/bool/list): {err}"
        ) from None


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Mapping):  # e.g. an Episode's read-only scene_config
        return dict(o)
    raise TypeError(f"{type(o).__name__} {o!r} is not JSON-serialisable")


def _coerce(key: str, value, spec: _Field) -> np.ndarray:
    a = np.asarray(value)
    ok = {
        "uint8": a.dtype == np.uint8,
        "float": np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer),
        "int": np.issubdtype(a.dtype, np.integer),
        "bool": a.dtype == np.bool_,
    }[spec.kind]
    if not ok:
        raise TypeError(f"episode field {key!r} must have a {spec.kind} dtype, got {a.dtype}")
    if (
        spec.kind == "int"
        and a.size
        and (a.min() < np.iinfo(np.int32).min or a.max() > np.iinfo(np.int32).max)
    ):
        raise ValueError(f"episode field {key!r} has values outside int32: [{a.min()}, {a.max()}]")
    return np.ascontiguousarray(a, dtype=spec.dtype)


def _int(value, name: str, minimum: int | None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {value!r}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def _check_arrays(arrays: Mapping[str, Any], n_joints: int) -> dict[str, np.ndarray]:
    """Episode arrays coerced to their storage dtypes, after checking fields, length and shapes."""
    unknown = sorted(set(arrays) - set(FIELDS))
    if unknown:
        raise ValueError(f"unknown episode fields {unknown}; known fields: {sorted(FIELDS)}")
    missing = sorted(k for k, f in FIELDS.items() if f.required and k not in arrays)
    if missing:
        raise ValueError(f"episode is missing required fields {missing}")
    out = {k: _coerce(k, arrays[k], FIELDS[k]) for k in sorted(arrays)}
    lengths = {k: (a.shape[0] if a.ndim else None) for k, a in out.items()}
    t = lengths["obs/force"]
    if not t:
        raise ValueError(
            "episode arrays need a leading time axis of length >= 1, "
            f"got obs/force of shape {out['obs/force'].shape}"
        )
    bad = {k: n for k, n in lengths.items() if n != t}
    if bad:
        raise ValueError(f"all episode arrays must have length T={t} (from obs/force); got {bad}")
    for k, a in out.items():
        want = tuple(2 * n_joints if d == "J" else d for d in FIELDS[k].trailing)
        got = a.shape[1:]
        if len(got) != len(want) or any(w not in (None, g) for w, g in zip(want, got, strict=True)):
            shown = ", ".join("*" if w is None else str(w) for w in want)
            hint = f" (n_joints={n_joints})" if k == "obs/joints" else ""
            raise ValueError(
                f"episode field {k!r} must have shape (T, {shown}), got {a.shape}{hint}"
            )
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class Episode:
    """One demonstration: arrays of common length T (see `FIELDS`) plus metadata.

    Arrays are coerced to the storage dtypes (floats -> float32, discrete actions -> int32);
    uint8 images and bool stage flags must already have those dtypes. Raises TypeError /
    ValueError naming the bad field for a missing, misshapen or mistyped array.
    """

    arrays: Mapping[str, np.ndarray]
    instruction: str
    scene: str
    seed: int
    success: Mapping[str, bool]
    n_joints: int
    scene_config: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        for name in ("instruction", "scene"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise TypeError(f"{name} must be a non-empty str, got {getattr(self, name)!r}")
        object.__setattr__(self, "seed", _int(self.seed, "seed", minimum=None))
        object.__setattr__(self, "n_joints", _int(self.n_joints, "n_joints", minimum=1))
        if not isinstance(self.success, Mapping) or not all(
            isinstance(k, str) and isinstance(v, (bool, np.bool_)) for k, v in self.success.items()
        ):
            raise TypeError(f"success must be a dict of str -> bool, got {self.success!r}")
        success = MappingProxyType({k: bool(v) for k, v in self.success.items()})
        object.__setattr__(self, "success", success)
        scene_config = MappingProxyType(_to_json(self.scene_config, "scene_config"))
        object.__setattr__(self, "scene_config", scene_config)
        object.__setattr__(
            self, "arrays", MappingProxyType(_check_arrays(self.arrays, self.n_joints))
        )

    @property
    def length(self) -> int:
        return self.arrays["obs/force"].shape[0]

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]

    def metadata(self) -> dict:
        return {
            "instruction": self.instruction,
            "scene": self.scene,
            "seed": self.seed,
            "success": dict(self.success),
            "n_joints": self.n_joints,
            "scene_config": _to_json(dict(self.scene_config), "scene_config"),
        }


def _array_sha256(a: np.ndarray) -> str:
    h = hashlib.sha256(f"{a.dtype.str}|{a.shape}|".encode())
    h.update(np.ascontiguousarray(a).reshape(-1).view(np.uint8).data)
    return h.hexdigest()


def _encode(episode: Episode) -> tuple[dict[str, np.ndarray], str]:
    """The npz members and the episode checksum."""
    meta = {
        "schema_version": SCHEMA_VERSION,
        **episode.metadata(),
        "length": episode.length,
        "array_sha256": {k: _array_sha256(a) for k, a in episode.arrays.items()},
    }
    meta_json = json.dumps(meta, sort_keys=True)
    sha = hashlib.sha256(meta_json.encode()).hexdigest()
    return {**episode.arrays, _META_KEY: np.array(meta_json), _SHA_KEY: np.array(sha)}, sha


def load_episode(
    path, keys: Sequence[str] | None = None, *, expected_sha256: str | None = None
) -> Episode:
    """Load and verify one episode file; ``keys`` limits which arrays are read (and checked).

    The required fields are always loaded, so a partial load is still a valid Episode.
    ``expected_sha256`` (the index's record) also catches a file swapped for another one.
    Raises FileNotFoundError if missing, `EpisodeFileError` naming the file if truncated,
    corrupt, checksum-mismatched, of another schema version, or not an episode file.
    """
    path = Path(path)
    if keys is not None and set(keys) - set(FIELDS):
        unknown = sorted(set(keys) - set(FIELDS))
        raise KeyError(f"unknown fields {unknown}; known fields: {sorted(FIELDS)}")
    if not path.is_file():
        raise FileNotFoundError(f"episode file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = _verified_meta(path, z, expected_sha256)
            hashes = meta["array_sha256"]
            required = {k for k, f in FIELDS.items() if f.required}
            wanted = sorted(hashes) if keys is None else sorted(set(keys) | required)
            absent = [k for k in wanted if k not in hashes]
            if set(absent) & required:
                raise EpisodeFileError(
                    f"{path} does not match the episode schema: no fields {absent}; "
                    f"it has {sorted(hashes)}"
                )
            if absent:
                raise KeyError(f"{path} has no optional fields {absent}; it has {sorted(hashes)}")
            arrays = {}
            for k in wanted:
                if k not in z.files:
                    raise EpisodeFileError(
                        f"{path}: field {k!r} of its metadata is not in the file"
                    )
                arrays[k] = z[k]
                if _array_sha256(arrays[k]) != hashes[k]:
                    raise EpisodeFileError(
                        f"{path}: checksum mismatch for field {k!r}; the file is corrupt, "
                        "re-collect the episode"
                    )
    except EpisodeFileError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as err:
        raise EpisodeFileError(
            f"{path} is truncated or not a valid episode file ({type(err).__name__}: {err}); "
            "delete it and re-collect the episode"
        ) from err
    try:
        return Episode(
            arrays=arrays,
            instruction=meta["instruction"],
            scene=meta["scene"],
            seed=meta["seed"],
            success=meta["success"],
            n_joints=meta["n_joints"],
            scene_config=meta["scene_config"],
        )
    except (KeyError, TypeError, ValueError) as err:
        raise EpisodeFileError(f"{path} does not match the episode schema: {err}") from err


def _verified_meta(path: Path, z, expected_sha256: str | None) -> dict:
    """The episode's metadata, after checking its checksum against the file and the index."""
    if _META_KEY not in z.files or _SHA_KEY not in z.files:
        raise EpisodeFileError(
            f"{path} is not an mjxbench episode file (no {_META_KEY}/{_SHA_KEY} entries)"
        )
    meta_json = str(z[_META_KEY][()])
    stored = str(z[_SHA_KEY][()])
    sha = hashlib.sha256(meta_json.encode()).hexdigest()
    if sha != stored:
        raise EpisodeFileError(
            f"{path}: checksum mismatch in metadata (file says {stored[:12]}, content is "
            f"{sha[:12]}); the file is corrupt, re-collect the episode"
        )
    if expected_sha256 is not None and sha != expected_sha256:
        raise EpisodeFileError(
            f"{path}: checksum {sha[:12]} does not match the index ({expected_sha256[:12]}); "
            "the file was replaced after it was committed"
        )
    meta = json.loads(meta_json)
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise EpisodeFileError(f"{path} {_version_mismatch(meta.get('schema_version'))}")
    if not isinstance(meta.get("array_sha256"), dict):
        raise EpisodeFileError(f"{path} does not match the episode schema: no array_sha256 table")
    return meta


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _read_index(root: Path) -> tuple[list[dict], int]:
    """Committed index entries, and the byte length of the committed part (a torn tail excluded)."""
    path = root / INDEX_FILE
    if not path.exists():
        return [], 0
    data = path.read_bytes()
    committed = data.rfind(b"\n") + 1  # a last line without "\n" is an append a crash cut short
    entries = []
    for lineno, line in enumerate(data[:committed].splitlines(), 1):
        try:
            entry = json.loads(line)
            missing = _INDEX_KEYS - set(entry)
        except (ValueError, TypeError) as err:
            missing = f"{type(err).__name__}: {err}"
        if missing:
            raise EpisodeFileError(f"{path} line {lineno} is corrupt ({missing}): {line[:80]!r}")
        entries.append(entry)
    seen = [e["index"] for e in entries]
    if len(set(seen)) != len(seen):
        dup = sorted({i for i in seen if seen.count(i) > 1})
        raise EpisodeFileError(f"{path} lists episodes {dup} more than once")
    return sorted(entries, key=lambda e: e["index"]), committed


def setup_differences(meta: Mapping[str, Any], scene: str, config: Mapping[str, Any]) -> list[str]:
    """What differs between a store's meta and a collection's scene and JSON config (empty: the same)."""
    diffs = []
    if meta["scene"] != scene:
        diffs.append(f"scene: store has {meta['scene']!r}, writer got {scene!r}")
    if meta["config"] != config:
        old, new = meta["config"], config
        changed = [
            f"{k}: {old.get(k, '<absent>')!r} -> {new.get(k, '<absent>')!r}"
            for k in sorted(set(old) | set(new))
            if old.get(k, "<absent>") != new.get(k, "<absent>")
        ]
        diffs.append("config differs in " + ", ".join(changed))
    return diffs


def same_setup(root: Path, scene: str, config: Mapping[str, Any] | Any) -> bool:
    """Whether the store at `root` was collected with this scene and config (so it resumes with them)."""
    return not setup_differences(_read_meta(Path(root)), scene, _to_json(config, "config"))


def _read_meta(root: Path) -> dict:
    path = root / META_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{root} is not an episode store: {path} does not exist")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise EpisodeFileError(f"{path} is corrupt: {err}") from None
    if meta.get("format") != FORMAT:
        raise EpisodeFileError(f"{path} is not an {FORMAT} store (format={meta.get('format')!r})")
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise EpisodeFileError(f"{path} {_version_mismatch(meta.get('schema_version'))}")
    return meta


def _version_mismatch(version) -> str:
    """The end of the error for a file or store of another schema version: what changed, the fix."""
    changes = [f"v{v}: {c}" for v, c in sorted(_SCHEMA_CHANGES.items()) if isinstance(version, int) and v > version]
    since = f" (since then: {'; '.join(changes)})" if changes else ""
    return (
        f"has schema_version {version!r}, this code reads {SCHEMA_VERSION}{since}; "
        "re-collect it (e.g. experiments/collect_demos.py into a new directory)"
    )


def _shapes(episode: Episode) -> dict[str, list[int]]:
    return {k: list(a.shape[1:]) for k, a in episode.arrays.items()}


class EpisodeWriter:
    """Appends episodes to a store, resuming an interrupted collection.

    ``EpisodeWriter(path, scene, config)`` creates the store or reopens it; reopening with a
    different scene or config raises ValueError listing the differences. ``provenance`` (a
    JSON-able dict, e.g. `mjxbench.provenance.provenance` of the collection's arguments) says how
    this session collects; it is appended to meta.json's provenance list just before the
    session's first episode is committed, and is not part of the resume key. On open it removes
    leftover temp files, episode files without an index line, and a torn last index line, so
    ``completed`` lists exactly the committed episode indices and ``next_index`` the next one.
    One writer per store at a time (an flock on ``.lock``, released when the process dies).
    """

    def __init__(self, path, scene: str, config: Mapping[str, Any] | Any,
                 provenance: Mapping[str, Any] | None = None):
        if not isinstance(scene, str) or not scene:
            raise TypeError(f"scene must be a non-empty str, got {scene!r}")
        self.path = Path(path)
        self.scene = scene
        self.config = _to_json(config, "config")
        if not isinstance(self.config, dict):
            raise TypeError(f"config must be a dict or dataclass, got {type(config).__name__}")
        # Pending until this session's first commit: a session that writes nothing records nothing.
        self._session = None if provenance is None else _to_json(provenance, "provenance")
        if self._session is not None and not isinstance(self._session, dict):
            raise TypeError(f"provenance must be a dict, got {type(provenance).__name__}")
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock = open(self.path / LOCK_FILE, "a")
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise RuntimeError(
                f"another EpisodeWriter is writing to {self.path} "
                f"({self.path / LOCK_FILE} is locked)"
            ) from None
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    def _open(self) -> None:
        meta_path = self.path / META_FILE
        self._provenance = []
        if meta_path.exists():
            meta = _read_meta(self.path)
            self._provenance = list(meta.get("provenance", []))
            diffs = setup_differences(meta, self.scene, self.config)
            if diffs:
                raise ValueError(
                    f"{self.path} was collected with another setup; "
                    + "; ".join(diffs)
                    + ". Use a new directory, or the original scene/config to resume."
                )
        self._entries, committed = _read_index(self.path)
        index_path = self.path / INDEX_FILE
        if index_path.exists() and committed < index_path.stat().st_size:
            with open(index_path, "r+b") as f:
                f.truncate(committed)
                os.fsync(f.fileno())
        done = {e["index"] for e in self._entries}
        for p in self.path.iterdir():
            m = _EPISODE_RE.match(p.name)
            if p.name.endswith(".tmp") or (m and int(m.group(1)) not in done):
                p.unlink()
        self._write_meta()

    def _write_meta(self) -> None:
        meta = {
            "format": FORMAT,
            "schema_version": SCHEMA_VERSION,
            "scene": self.scene,
            "config": self.config,
            "count": len(self._entries),
        }
        if self._provenance:
            meta["provenance"] = self._provenance
        _atomic_write_bytes(
            self.path / META_FILE, (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode()
        )

    @property
    def completed(self) -> list[int]:
        return [e["index"] for e in self._entries]

    @property
    def seeds(self) -> tuple[int, ...]:
        """Rollout seeds of the committed episodes (a resumed collection skips these)."""
        return tuple(e["seed"] for e in self._entries)

    @property
    def next_index(self) -> int:
        return self._entries[-1]["index"] + 1 if self._entries else 0

    def write(self, episode: Episode) -> int:
        """Commit ``episode`` as episode ``next_index`` and return that index."""
        if self._lock.closed:
            raise RuntimeError(f"EpisodeWriter for {self.path} is closed")
        if not isinstance(episode, Episode):
            raise TypeError(f"write() takes an Episode, got {type(episode).__name__}")
        if episode.scene != self.scene:
            raise ValueError(
                f"episode scene {episode.scene!r} does not match the store's scene {self.scene!r}"
            )
        shapes = _shapes(episode)
        if self._entries:
            first = self._entries[0]
            if first["shapes"] != shapes or first["n_joints"] != episode.n_joints:
                raise ValueError(
                    f"episode fields/shapes {shapes} (n_joints={episode.n_joints}) differ from "
                    f"the store's {first['shapes']} (n_joints={first['n_joints']}); "
                    "one store holds one schema"
                )
        index = self.next_index
        if self._session is not None:
            # Recorded before the commit, so a crash cannot credit this session's first episode to
            # the previous entry; an entry whose episode never committed is superseded by the next.
            self._provenance.append({**self._session, "first_index": index})
            self._session = None
            self._write_meta()
        members, sha = _encode(episode)
        final = self.path / episode_filename(index)
        fd, tmp = tempfile.mkstemp(dir=self.path, prefix=final.name + ".", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez_compressed(f, **members)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, final)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        _fsync_dir(self.path)
        entry = {
            "index": index,
            "file": final.name,
            "sha256": sha,
            "length": episode.length,
            "n_joints": episode.n_joints,
            "shapes": shapes,
            "seed": episode.seed,
            "instruction": episode.instruction,
            "success": dict(episode.success),
        }
        self._append_index(entry)
        self._entries.append(entry)
        self._write_meta()
        return index

    def _append_index(self, entry: dict) -> None:
        with open(self.path / INDEX_FILE, "ab") as f:
            f.write((json.dumps(entry, sort_keys=True) + "\n").encode())
            f.flush()
            os.fsync(f.fileno())

    def close(self) -> None:
        if not self._lock.closed:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            self._lock.close()

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Dataset:
    """Read-only view of the committed episodes of a store (optionally a subset of them).

    ``len``, ``ds[i]`` (the i-th committed episode, verified), iteration, ``arrays(key)``
    (one field concatenated over episodes) and ``split(val_fraction, seed)``. Only episodes
    with an index line are visible; any problem with one raises naming its file.
    """

    def __init__(self, path, *, _entries: list[dict] | None = None):
        self.path = Path(path)
        meta = _read_meta(self.path)
        self.scene: str = meta["scene"]
        self.config: dict = meta["config"]
        # How the episodes were collected, one entry per session (module docstring); () if unrecorded.
        self.provenance: tuple[dict, ...] = tuple(meta.get("provenance", ()))
        if _entries is None:
            _entries, _ = _read_index(self.path)
            if meta["count"] > len(_entries):
                raise EpisodeFileError(
                    f"{self.path / INDEX_FILE} lists {len(_entries)} episodes but "
                    f"{self.path / META_FILE} counts {meta['count']}: "
                    "the index lost committed episodes"
                )
        self._entries = list(_entries)

    @property
    def indices(self) -> tuple[int, ...]:
        """Store episode indices of this view, in order."""
        return tuple(e["index"] for e in self._entries)

    @property
    def lengths(self) -> tuple[int, ...]:
        return tuple(e["length"] for e in self._entries)

    @property
    def instructions(self) -> tuple[str, ...]:
        return tuple(e["instruction"] for e in self._entries)

    @property
    def fields(self) -> tuple[str, ...]:
        """Array fields present in every episode of this view."""
        if not self._entries:
            return ()
        return tuple(sorted(set.intersection(*(set(e["shapes"]) for e in self._entries))))

    def __len__(self) -> int:
        return len(self._entries)

    def load(self, i: int, keys: Sequence[str] | None = None) -> Episode:
        """The i-th episode of this view (negative i from the end), verified against the index."""
        if not -len(self) <= i < len(self):
            raise IndexError(
                f"episode position {i} out of range for a dataset of {len(self)} episodes"
            )
        entry = self._entries[i]
        path = self.path / entry["file"]
        if not path.is_file():
            raise FileNotFoundError(
                f"episode {entry['index']} is in {self.path / INDEX_FILE} "
                f"but its file {path} is missing"
            )
        episode = load_episode(path, keys, expected_sha256=entry["sha256"])
        if episode.length != entry["length"]:
            raise EpisodeFileError(
                f"{path} has length {episode.length}, the index says {entry['length']}"
            )
        return episode

    def __getitem__(self, i: int) -> Episode:
        return self.load(i)

    def __iter__(self) -> Iterator[Episode]:
        return (self.load(i) for i in range(len(self)))

    def arrays(self, key: str) -> np.ndarray:
        """Field ``key`` of every episode of this view, concatenated along time: (sum T, ...)."""
        if key not in FIELDS:
            raise KeyError(f"unknown field {key!r}; known fields: {sorted(FIELDS)}")
        if not self._entries:
            raise ValueError(f"dataset view of {self.path} has no episodes")
        lacking = [e["index"] for e in self._entries if key not in e["shapes"]]
        if lacking:
            raise KeyError(f"field {key!r} is absent from episodes {lacking[:10]} of {self.path}")
        return np.concatenate([self.load(i, [key])[key] for i in range(len(self))])

    def split(self, val_fraction: float, seed: int = 0) -> tuple[Dataset, Dataset]:
        """Disjoint (train, val) views by episode; the same seed gives the same split.

        val gets round(val_fraction * len) episodes (at least one when val_fraction > 0).
        """
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        n = len(self)
        n_val = 0 if val_fraction == 0 else max(1, round(val_fraction * n))
        if n_val >= n and n_val > 0:
            raise ValueError(
                f"val_fraction={val_fraction} of {n} episodes leaves no training episode"
            )
        order = np.random.default_rng(seed).permutation(n)
        val = sorted(order[:n_val].tolist())
        train = sorted(order[n_val:].tolist())
        return (
            Dataset(self.path, _entries=[self._entries[i] for i in train]),
            Dataset(self.path, _entries=[self._entries[i] for i in val]),
        )
