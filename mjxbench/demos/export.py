"""Exports of an episode store: LeRobotDataset v3.0 (parquet + mp4) and RLDS (a TFDS dataset).

LeRobot v3.0 (what current LeRobot and openpi read), written with pyarrow and imageio-ffmpeg
only, so no lerobot/torch install is needed::

    meta/info.json        codebase_version "v3.0", fps, features, totals, path templates
    meta/stats.json       per feature: min max mean std count q01 q10 q50 q90 q99
    meta/tasks.parquet    task_index, indexed by the task string (pandas index "task")
    meta/episodes/chunk-000/file-000.parquet
                          one row per episode: length, dataset_{from,to}_index, data/ and
                          videos/<key>/ chunk, file and timestamps, per-episode stats/
    data/chunk-000/file-000.parquet
                          one row per frame: observation.state, observation.suction
                          ([command, attached]), observation.target (target pose), action,
                          timestamp, frame_index, episode_index, index, task_index
    videos/observation.images.<cam>/chunk-000/file-000.mp4   all episodes back to back

Everything goes in file 000 of chunk 000: LeRobot's file-size limits (100 MB data, 500 MB video)
only steer its own writer and are not checked by its reader. Episodes are renumbered 0..N-1 in
the order of the given Dataset view. Camera ``images/<cam>`` becomes ``observation.images.<cam>``;
videos are H.264 (yuv420p, GOP 2 like LeRobot's encoder, so frames seek fast), which needs even
image sizes.

RLDS: episodes of ``steps`` (observation dict, action, reward, discount, is_first, is_last,
is_terminal, language_instruction, stage flags) plus ``episode_metadata``, written with
``tensorflow_datasets`` (an optional extra) and read back by ``tfds.builder_from_directory``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mjxbench.demos.dataset import FIELDS, Dataset, Episode

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
# Per-frame columns that every LeRobot dataset has.
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
_POSE = ["x", "y", "z", "qw", "qx", "qy", "qz"]
_NAMES = {
    "obs/force": ["fx", "fy", "fz", "tx", "ty", "tz"],
    "obs/object": [f"object_{n}" for n in _POSE],
    "obs/ee": [f"ee_{n}" for n in _POSE],
    "obs/suction": ["suction_cmd", "attached"],
    "obs/target": [f"target_{n}" for n in _POSE],
    "action/ee_delta": ["dx", "dy", "dz", "drx", "dry", "drz", "suction"],
}
# Recorded states that learners must not have to derive: their own columns beside the state.
_OWN_COLUMNS = {"obs/suction": "observation.suction", "obs/target": "observation.target"}


def _check_action_key(key: str) -> None:
    if not key.startswith("action/") or key not in FIELDS:
        options = sorted(k for k in FIELDS if k.startswith("action/"))
        raise ValueError(f"action_key must be one of {options}, got {key!r}")


@dataclasses.dataclass(frozen=True)
class LeRobotExportConfig:
    """What goes into observation.state and action, and the video quality."""

    fps: int = 20  # the env's control rate (ctrl_dt 0.05 s)
    state_keys: tuple[str, ...] = ("obs/joints", "obs/ee")
    action_key: str = "action/ee_delta"
    robot_type: str | None = None
    crf: int = 23  # libx264 constant rate factor: lower is better quality, 17 ~ visually lossless

    def __post_init__(self):
        if not isinstance(self.fps, int) or self.fps < 1:
            raise ValueError(f"fps must be a positive int, got {self.fps!r}")
        obs_keys = sorted(k for k in FIELDS if k.startswith("obs/"))
        if not self.state_keys or any(k not in obs_keys for k in self.state_keys):
            raise ValueError(
                f"state_keys must be obs/* fields from {obs_keys}, got {self.state_keys}"
            )
        _check_action_key(self.action_key)
        if not 0 <= self.crf <= 51:
            raise ValueError(f"crf must be in [0, 51] (libx264), got {self.crf}")


def _names(key: str, n_joints: int) -> list[str]:
    if key == "obs/joints":
        return [f"q{i}" for i in range(n_joints)] + [f"qd{i}" for i in range(n_joints)]
    return _NAMES[key]


def _stats(values: np.ndarray, image: bool = False) -> dict:
    """LeRobot's stats of (N, ...) frames: per dimension, or per channel as (3, 1, 1) in [0, 1]."""
    if image:
        v = values.astype(np.float64) / 255.0
        axes, keep = (0, 1, 2), lambda s: s.reshape(3, 1, 1)
    else:
        v = values.reshape(len(values), -1).astype(np.float64)
        axes, keep = (0,), lambda s: s
    out = {
        "min": keep(v.min(axis=axes)),
        "max": keep(v.max(axis=axes)),
        "mean": keep(v.mean(axis=axes)),
        "std": keep(v.std(axis=axes)),
        "count": np.array([len(values)]),
    }
    for q, s in zip(QUANTILES, np.quantile(v, QUANTILES, axis=axes), strict=True):
        out[f"q{round(q * 100):02d}"] = keep(s)
    return {k: a.tolist() for k, a in out.items()}


def _column(values: np.ndarray, dtype: pa.DataType) -> pa.Array:
    """(N,) -> scalar column; (N, d) -> fixed_size_list<d> column (HF Sequence(length=d))."""
    if values.ndim == 1:
        return pa.array(values, type=dtype)
    flat = pa.array(values.reshape(-1), type=dtype)
    return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])


def _write_tasks(path: Path, tasks: Sequence[str]) -> None:
    # LeRobot writes a pandas DataFrame indexed by the task string; this "pandas" schema metadata
    # is what makes pd.read_parquet restore "task" as that index, without pandas used here.
    def column(name, pandas_type, numpy_type):
        return {
            "name": name,
            "field_name": name,
            "pandas_type": pandas_type,
            "numpy_type": numpy_type,
            "metadata": None,
        }

    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {**column(None, "unicode", "object"), "metadata": {"encoding": "UTF-8"}}
        ],
        "columns": [column("task_index", "int64", "int64"), column("task", "unicode", "object")],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    schema = pa.schema(
        [("task_index", pa.int64()), ("task", pa.string())],
        metadata={"pandas": json.dumps(pandas_meta)},
    )
    table = pa.table({"task_index": list(range(len(tasks))), "task": list(tasks)}, schema=schema)
    pq.write_table(table, path)


class _VideoWriter:
    """All episodes of one camera, back to back, in one H.264 mp4."""

    def __init__(self, path: Path, height: int, width: int, fps: int, crf: int):
        import imageio_ffmpeg

        if height % 2 or width % 2:
            raise ValueError(
                f"H.264/yuv420p video needs even image sizes, got {height}x{width} for "
                f"{path.parent.parent.name}; render at an even size"
            )
        path.parent.mkdir(parents=True, exist_ok=True)
        self._gen = imageio_ffmpeg.write_frames(
            str(path),
            (width, height),
            fps=fps,
            codec="libx264",
            quality=None,
            macro_block_size=1,
            pix_fmt_out="yuv420p",
            ffmpeg_log_level="error",
            output_params=["-g", "2", "-crf", str(crf)],
        )
        self._gen.send(None)
        self.frames = 0

    def add(self, frames: np.ndarray) -> None:
        for frame in frames:
            self._gen.send(np.ascontiguousarray(frame))
        self.frames += len(frames)

    def close(self) -> None:
        self._gen.close()


def _frame_columns(ep: Episode, ep_index: int, frame0: int, task_index: int, config) -> dict:
    t = ep.length
    return {
        "observation.state": np.concatenate(
            [ep[k].reshape(t, -1) for k in config.state_keys], axis=1
        ).astype(np.float32),
        **{col: ep[k].astype(np.float32) for k, col in _OWN_COLUMNS.items()},
        "action": ep[config.action_key].astype(
            np.int64 if FIELDS[config.action_key].kind == "int" else np.float32
        ),
        "timestamp": (np.arange(t) / config.fps).astype(np.float32),
        "frame_index": np.arange(t),
        "episode_index": np.full(t, ep_index),
        "index": frame0 + np.arange(t),
        "task_index": np.full(t, task_index),
    }


def _features(config: LeRobotExportConfig, n_joints: int, data: dict, image_shapes: dict) -> dict:
    state_names = [n for k in config.state_keys for n in _names(k, n_joints)]
    if data["action"].ndim == 1:  # a discrete action index
        action = {"dtype": "int64", "shape": [1], "names": None}
    else:
        names = _names(config.action_key, n_joints)
        action = {"dtype": "float32", "shape": [len(names)], "names": names}
    features = {
        "observation.state": {
            "dtype": "float32",
            "shape": [len(state_names)],
            "names": state_names,
        },
        **{
            col: {"dtype": "float32", "shape": [len(_NAMES[k])], "names": _NAMES[k]}
            for k, col in _OWN_COLUMNS.items()
        },
        "action": action,
    }
    for vkey, (h, w) in image_shapes.items():
        info = {
            "video.height": h,
            "video.width": w,
            "video.codec": "h264",
            "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False,
            "video.fps": config.fps,
            "video.channels": 3,
            "has_audio": False,
        }
        names = ["height", "width", "channels"]
        features[vkey] = {"dtype": "video", "shape": [h, w, 3], "names": names, "info": info}
    return features | DEFAULT_FEATURES


def export_lerobot(
    dataset: Dataset, out_dir, config: LeRobotExportConfig = LeRobotExportConfig()
) -> Path:
    """Write ``dataset`` (a store or a split view) as a LeRobotDataset v3.0 under ``out_dir``.

    ``out_dir`` must not exist or be empty. Returns ``out_dir``. Cameras are the image fields
    present in every episode.
    """
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} is not empty; export into a new directory")
    if len(dataset) == 0:
        raise ValueError(f"{dataset.path} (this view) has no episodes to export")
    missing = [k for k in (*config.state_keys, config.action_key) if k not in dataset.fields]
    if missing:
        raise KeyError(
            f"fields {missing} are not in every episode of {dataset.path}; "
            f"it has {list(dataset.fields)}"
        )
    video_keys = {
        k: "observation.images." + k.split("/", 1)[1]
        for k in dataset.fields
        if k.startswith("images/")
    }
    tasks = list(dict.fromkeys(dataset.instructions))
    columns, episode_rows, image_samples, writers = [], [], {v: [] for v in video_keys.values()}, {}
    frame0 = 0
    try:
        for ep_index, ep in enumerate(dataset):
            t = ep.length
            per_frame = _frame_columns(ep, ep_index, frame0, tasks.index(ep.instruction), config)
            columns.append(per_frame)
            row = {
                "episode_index": ep_index,
                "tasks": [ep.instruction],
                "length": t,
                "data/chunk_index": 0,
                "data/file_index": 0,
                "dataset_from_index": frame0,
                "dataset_to_index": frame0 + t,
            }
            for cam, vkey in video_keys.items():
                frames = ep[cam]
                if vkey not in writers:
                    path = out / VIDEO_PATH.format(video_key=vkey, chunk_index=0, file_index=0)
                    writers[vkey] = _VideoWriter(path, *frames.shape[1:3], config.fps, config.crf)
                start = writers[vkey].frames
                writers[vkey].add(frames)
                row |= {
                    f"videos/{vkey}/chunk_index": 0,
                    f"videos/{vkey}/file_index": 0,
                    f"videos/{vkey}/from_timestamp": start / config.fps,
                    f"videos/{vkey}/to_timestamp": (start + t) / config.fps,
                }
                # Image stats from a strided subsample, as LeRobot does: images dominate the cost.
                sample = frames[:: max(1, t // 20)]
                image_samples[vkey].append(sample)
                row |= {f"stats/{vkey}/{s}": v for s, v in _stats(sample, image=True).items()}
            for k, v in per_frame.items():
                row |= {f"stats/{k}/{s}": val for s, val in _stats(v).items()}
            episode_rows.append(
                row | {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            )
            frame0 += t
    finally:
        for w in writers.values():
            w.close()

    data = {k: np.concatenate([c[k] for c in columns]) for k in columns[0]}
    types = {
        "observation.state": pa.float32(),
        **{col: pa.float32() for col in _OWN_COLUMNS.values()},
        "timestamp": pa.float32(),
        "action": pa.int64() if data["action"].ndim == 1 else pa.float32(),
    }
    table = pa.table({k: _column(v, types.get(k, pa.int64())) for k, v in data.items()})
    for rel, tab in [(DATA_PATH, table), (EPISODES_PATH, pa.Table.from_pylist(episode_rows))]:
        path = out / rel.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(tab, path)
    _write_tasks(out / "meta/tasks.parquet", tasks)

    image_shapes = {v: s[0].shape[1:3] for v, s in image_samples.items()}
    n = len(episode_rows)
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": config.robot_type,
        "total_episodes": n,
        "total_frames": frame0,
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "fps": config.fps,
        "splits": {"train": f"0:{n}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if video_keys else None,
        "features": _features(config, dataset[0].n_joints, data, image_shapes),
    }
    stats = {k: _stats(v) for k, v in data.items()}
    stats |= {v: _stats(np.concatenate(s), image=True) for v, s in image_samples.items()}
    (out / "meta/info.json").write_text(json.dumps(info, indent=4))
    (out / "meta/stats.json").write_text(json.dumps(stats, indent=4))
    return out


def _rlds_name(key: str) -> str:
    return {"images/agent": "image", "images/wrist": "wrist_image"}.get(key, key.split("/", 1)[1])


def _rlds_features(tfds, first: Episode, fields: list[str], action_key: str):
    f = tfds.features
    obs = {}
    for k in fields:
        if k.startswith("images/"):
            obs[_rlds_name(k)] = f.Image(
                shape=first[k].shape[1:], dtype=np.uint8, encoding_format="png"
            )
        elif k.startswith("obs/"):
            obs[_rlds_name(k)] = f.Tensor(shape=first[k].shape[1:], dtype=np.float32)
    flag = f.Scalar(dtype=np.bool_)
    step = {
        "observation": f.FeaturesDict(obs),
        "action": f.Tensor(shape=first[action_key].shape[1:], dtype=FIELDS[action_key].dtype),
        "reward": f.Scalar(dtype=np.float32),
        "discount": f.Scalar(dtype=np.float32),
        "is_first": flag,
        "is_last": flag,
        "is_terminal": flag,
        "language_instruction": f.Text(),
        "stage": f.FeaturesDict({_rlds_name(k): flag for k in fields if k.startswith("stage/")}),
    }
    episode_metadata = {
        "episode_index": f.Scalar(dtype=np.int64),
        "seed": f.Scalar(dtype=np.int64),
        "scene": f.Text(),
        "scene_config": f.Text(),  # JSON
        "success": f.FeaturesDict({k: flag for k in sorted(first.success)}),
    }
    return f.FeaturesDict(
        {"steps": f.Dataset(step), "episode_metadata": f.FeaturesDict(episode_metadata)}
    )


def _rlds_episode(ep: Episode, store_index: int, fields, action_key, success_key) -> dict:
    t = ep.length
    ok = ep.success[success_key] if success_key is not None else all(ep.success.values())
    last = np.arange(t) == t - 1
    steps = {
        "observation": {_rlds_name(k): ep[k] for k in fields if k.startswith(("images/", "obs/"))},
        "action": ep[action_key],
        "reward": (last & ok).astype(np.float32),
        "discount": np.ones(t, np.float32),
        "is_first": np.arange(t) == 0,
        "is_last": last,
        "is_terminal": last & ok,
        "language_instruction": [ep.instruction] * t,
        "stage": {_rlds_name(k): ep[k] for k in fields if k.startswith("stage/")},
    }
    meta = {
        "episode_index": store_index,
        "seed": ep.seed,
        "scene": ep.scene,
        "scene_config": json.dumps(dict(ep.scene_config), sort_keys=True),
        "success": dict(ep.success),
    }
    return {"steps": steps, "episode_metadata": meta}


def export_rlds(
    splits: Dataset | Mapping[str, Dataset],
    data_dir,
    *,
    name: str = "mjxbench_demos",
    version: str = "1.0.0",
    action_key: str = "action/ee_delta",
    success_key: str | None = None,
) -> Path:
    """Write episodes as an RLDS TFDS dataset; returns the builder directory data_dir/name/version.

    ``splits`` is one Dataset (split "train") or {split name: Dataset}, e.g. from
    ``Dataset.split``. Observation: images/agent -> "image", images/wrist -> "wrist_image",
    obs/<x> -> "<x>" (PNG images, so lossless). reward is 1 on the last step of a successful
    episode (``success_key``, or all success flags when None), else 0; is_terminal marks that
    same step; discount is 1. Needs ``tensorflow-datasets`` (with tensorflow), an optional extra.
    """
    try:
        import tensorflow_datasets as tfds
    except ImportError as err:
        raise ImportError(
            "RLDS export needs the optional extra: pip install tensorflow-cpu tensorflow-datasets"
        ) from err
    if isinstance(splits, Dataset):
        splits = {"train": splits}
    _check_action_key(action_key)
    if not splits or any(len(v) == 0 for v in splits.values()):
        sizes = {k: len(v) for k, v in splits.items()}
        raise ValueError(f"every split needs at least one episode, got sizes {sizes}")
    fields = sorted(set.intersection(*(set(v.fields) for v in splits.values())))
    if action_key not in fields:
        raise KeyError(f"{action_key!r} is not in every episode; fields: {fields}")
    first = next(iter(splits.values()))[0]
    if success_key is not None and success_key not in first.success:
        flags = sorted(first.success)
        raise KeyError(f"success_key {success_key!r} is not among the success flags {flags}")

    def examples(view: Dataset):
        for store_index, ep in zip(view.indices, view, strict=True):
            if set(ep.success) != set(first.success):
                raise ValueError(
                    f"episode {store_index} has success flags {sorted(ep.success)}, "
                    f"expected {sorted(first.success)}"
                )
            key = f"episode_{store_index:06d}"
            yield key, _rlds_episode(ep, store_index, fields, action_key, success_key)

    builder = tfds.dataset_builders.store_as_tfds_dataset(
        name=name,
        version=version,
        features=_rlds_features(tfds, first, fields, action_key),
        data_dir=str(data_dir),
        split_datasets={split: examples(view) for split, view in splits.items()},
        description=f"mjxbench demonstrations, RLDS episodes; action = {action_key}",
    )
    return Path(builder.data_dir)
