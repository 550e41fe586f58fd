"""Demonstrations -> cached backbone features -> training chunks for the VLA heads.

An episode store (`mjxbench.demos.dataset`) recorded with camera images becomes, per frame:

- pooled backbone features of the agent-view and wrist images, computed once and cached beside
  the store in ``<store>/features/<backbone>_<H>x<W>/`` (one ``.npy`` per camera plus a
  manifest of the episodes it covers, so a store that grew or a smaller selection reuses it);
  with ``DataConfig.image_grid`` > 1 the whole feature map is cached (``..._map/``) and averaged
  over that grid's blocks, one feature vector per cell;
- the instruction's sentence embedding (``mjxbench.vla.text``);
- the proprio state :func:`proprio` (cup position, orientation, suction command; ``STATE_DIM``),
  followed by the observations ``DataConfig.extra_state`` names (:data:`EXTRA_STATE`);
- the previous action (zeros at the episode start, as the chunked policy's carry);
- a subtask phase label for pi0.5 (:func:`phase_labels`);

and every frame t gets the action chunk ``a[t : t + horizon]``, padded past the episode's end
with "hold still, suction as last commanded" (the demonstration is over: the panel is seated).
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from mjxbench.demos.dataset import Dataset
from mjxbench.envs.rotations import quat_to_mat
from mjxbench.vla.backbone import cache_features, get_backbone, grid_pool, load_cached_features
from mjxbench.learn.features import suction_command
from mjxbench.learn.normalize import Normalizer
from mjxbench.learn.splits import episode_split
from mjxbench.vla.flow_head import normalize_batch
from mjxbench.vla.text import embed_instructions

FEATURES_DIR = "features"
MANIFEST = "manifest.json"
CAMERAS = ("agent", "wrist")
# The heads' conditioning keys of each camera's features.
CAMERA_KEYS = {"agent": "agent_image", "wrist": "wrist_image"}
PHASE_NAMES = ("reach", "lift", "transport", "place", "release")
# What pi0.5 says it is doing in each phase (the text its trunk decodes, FlowHeadConfig.subtasks).
SUBTASKS = (
    "reach for the panel",
    "pick up the panel",
    "carry the panel to the fixture",
    "lower the panel onto the fixture",
    "release the panel and retreat",
)
ACTION_DIM = 7
# Cup position (3), orientation as the first two columns of its rotation matrix (6) and the
# suction command (1). The quaternion is no input: the cup points down, where w ~ 0 and the
# recorded sign flips between q and -q (x spans -1..1 over the desk demos). The arm's joints are
# left out so one head fits both scenes (their arms differ) and a LoRA adapter can carry it from
# one to the other; whether the panel is attached is not recorded in the store (the wrist camera
# shows it).
STATE_DIM = 10
# Observations DataConfig.extra_state may append to the state, with their encoded sizes:
# "force", the wrist force/torque sensor (fx, fy, fz, tx, ty, tz), the modality the RL agents'
# observation has and the heads lack; "object" and "target", the panel's and the fixture's poses
# (position and two rotation columns, as the cup's), which the MLP and DQN read and a head
# otherwise has to find in its images.
EXTRA_STATE = {"force": 6, "object": 9, "target": 9}
_SUCTION = 6  # action column of the suction command


@dataclasses.dataclass(frozen=True)
class DataConfig:
    backbone: str = "efficientnet_lite0"
    # Phase "place" starts when the panel is this close to where the demonstration leaves it:
    # the expert's pre-place stand-off is 0.10 m plus up to 0.01 m of waypoint jitter.
    place_radius: float = 0.11
    # Smallest half-range of a normaliser: a dimension that barely moves in the demos (a quaternion
    # component, an unused rotation axis) would otherwise blow small deviations up at test time.
    min_half_range: float = 0.05
    val_fraction: float = 0.1  # episodes held out for the validation loss (0: none)
    feature_batch: int = 64  # images per backbone call while caching
    # Observations appended to the state, in this order (keys of EXTRA_STATE): the head's
    # state_dim becomes state_dim(extra_state) and the policy reads those obs keys (recorded in its
    # checkpoint and artifact).
    extra_state: tuple[str, ...] = ()
    # Image feature cells per camera side (FlowHeadConfig.image_grid, which the head takes from
    # here): 1 averages the backbone's map into one vector, 2 keeps a 64 px image's 2 x 2 map.
    image_grid: int = 1

    def __post_init__(self):
        if self.place_radius <= 0:
            raise ValueError(f"DataConfig.place_radius={self.place_radius} must be > 0 (metres).")
        if self.min_half_range <= 0:
            raise ValueError(f"DataConfig.min_half_range={self.min_half_range} must be > 0.")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"DataConfig.val_fraction={self.val_fraction} must be in [0, 1).")
        if self.feature_batch < 1:
            raise ValueError(f"DataConfig.feature_batch={self.feature_batch} must be >= 1.")
        check_extra_state(self.extra_state)
        if isinstance(self.image_grid, bool) or not isinstance(self.image_grid, int) or self.image_grid < 1:
            raise ValueError(f"DataConfig.image_grid={self.image_grid!r} must be an int >= 1 (1: one pooled vector).")


def check_extra_state(extra_state: Sequence[str]) -> tuple[str, ...]:
    """``extra_state`` as a tuple; refuses a key EXTRA_STATE lacks or a repeated one."""
    unknown = [k for k in extra_state if k not in EXTRA_STATE]
    if unknown or len(set(extra_state)) != len(extra_state):
        raise ValueError(
            f"DataConfig.extra_state={tuple(extra_state)}: each entry must be one of {tuple(EXTRA_STATE)}, "
            f"at most once (e.g. --data.extra-state force object)"
        )
    return tuple(extra_state)


# --------------------------------------------------------------------------------------------
# Proprio state, previous actions, phases
# --------------------------------------------------------------------------------------------


def state_dim(extra_state: Sequence[str] = ()) -> int:
    """Size of the state :func:`proprio` builds with the observations ``extra_state`` names."""
    return STATE_DIM + sum(EXTRA_STATE[k] for k in check_extra_state(extra_state))


def _pose(pose: jax.Array) -> list[jax.Array]:
    # The quaternion's sign is arbitrary (see STATE_DIM): two rotation columns instead.
    rot = quat_to_mat(jnp.asarray(pose[..., 3:]))
    return [jnp.asarray(pose[..., :3]), rot[..., :, 0], rot[..., :, 1]]


def proprio(ee: jax.Array, suction_cmd: jax.Array, extra: Mapping[str, jax.Array] | None = None) -> jax.Array:
    """(..., state_dim) state from the cup pose ee (..., 7: pos, quat wxyz), suction (...,) and the
    ``extra`` observations in their order (EXTRA_STATE keys: force (..., 6), poses (..., 7))."""
    parts = [*_pose(ee), jnp.asarray(suction_cmd)[..., None]]
    for key, value in (extra or {}).items():
        parts.extend([jnp.asarray(value)] if key == "force" else _pose(value))
    return jnp.concatenate([jnp.asarray(p, jnp.float32) for p in parts], axis=-1)


def obs_state(obs: dict, extra_state: Sequence[str] = ()) -> jax.Array:
    """The state of an env observation (obs["suction"][0] is the command in force)."""
    return proprio(obs["ee"], obs["suction"][..., 0], {k: obs[k] for k in extra_state})


def previous_actions(actions: np.ndarray) -> np.ndarray:
    """(T, 7) the action executed before each step; zeros before the first (the policy's carry)."""
    return np.concatenate([np.zeros_like(actions[:1]), actions[:-1]]).astype(np.float32)


def phase_labels(episode, place_radius: float) -> np.ndarray:
    """(T,) int32 subtask of each step: 0 reach, 1 lift, 2 transport, 3 place, 4 release.

    From the suction command of the step's own action and the latched pickup flag of the state
    it starts from: reach until suction is first commanded; lift while it is on and the panel
    has not yet been lifted clear; then transport, or place once the panel is within
    ``place_radius`` of where the demonstration leaves it; release from the first step after
    the suction is switched off again.
    """
    cmd = episode["action/ee_delta"][:, _SUCTION] > 0
    ever_on = np.maximum.accumulate(cmd)
    # stage/* hold the flags after each step; the step starting at t sees those after step t-1.
    picked = np.concatenate([[False], episode["stage/pickup"][:-1]])
    panel = episode["obs/object"][:, :3]
    near = np.linalg.norm(panel - panel[-1], axis=1) < place_radius
    phase = np.zeros(len(cmd), np.int32)
    phase[cmd & ~picked] = 1
    phase[cmd & picked] = 2
    phase[cmd & picked & near] = 3
    phase[ever_on & ~cmd] = 4
    return phase


# --------------------------------------------------------------------------------------------
# Feature cache
# --------------------------------------------------------------------------------------------


def require_images(ds: Dataset) -> None:
    """Raise a ValueError saying how to recollect when the store has no camera images."""
    missing = [f"images/{c}" for c in CAMERAS if f"images/{c}" not in ds.fields]
    if missing:
        raise ValueError(
            f"demonstrations in {ds.path} have no camera images ({', '.join(missing)} absent; fields: "
            f"{list(ds.fields)}). The VLA heads see images: recollect with images, e.g. "
            f"python experiments/collect_demos.py --scene {ds.scene} --n-demos {len(ds)} --out {ds.path}_img "
            "--collect.image-size 64"
        )


def _image_size(ds: Dataset, camera: str) -> tuple[int, int]:
    shape = ds.load(0, [f"images/{camera}"])[f"images/{camera}"].shape
    return int(shape[1]), int(shape[2])


def feature_cache_dir(ds: Dataset, backbone: str, pooled: bool = True) -> Path:
    h, w = _image_size(ds, "agent")
    return ds.path / FEATURES_DIR / f"{backbone}_{h}x{w}{'' if pooled else '_map'}"


def _read_manifest(directory: Path) -> dict | None:
    try:
        manifest = json.loads((directory / MANIFEST).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    return manifest if isinstance(manifest, dict) and "episodes" in manifest else None


def _write_manifest(directory: Path, manifest: dict) -> None:
    # Written last and atomically: a manifest exists only for complete feature files.
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{MANIFEST}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(manifest, f, indent=1)
    os.replace(tmp, directory / MANIFEST)


def cached_features(ds: Dataset, positions: Sequence[int], cfg: DataConfig = DataConfig()) -> dict[str, np.ndarray]:
    """Per-frame features {"agent", "wrist"}: (sum of lengths, D) for episodes ``positions``, or
    (sum of lengths, image_grid**2, D) with ``cfg.image_grid`` > 1.

    ``positions`` index ``ds`` (0 = its first episode). Features come from the cache beside the
    store when it covers those episodes with the same lengths; otherwise the union of what it held
    and what was asked is computed with the frozen backbone and cached.
    """
    require_images(ds)
    positions = [int(p) for p in positions]
    if not positions:
        raise ValueError("cached_features needs at least one episode position")
    store_idx, lengths = ds.indices, ds.lengths
    pooled = cfg.image_grid == 1
    directory = feature_cache_dir(ds, cfg.backbone, pooled)
    manifest = _read_manifest(directory)
    wanted = {store_idx[p]: lengths[p] for p in positions}
    cached = (
        {} if manifest is None else {int(i): n for i, n in zip(manifest["episodes"], manifest["lengths"], strict=True)}
    )
    if any(cached.get(i) != n for i, n in wanted.items()):
        keep = {i: n for i, n in cached.items() if i in store_idx and lengths[store_idx.index(i)] == n}
        _compute_cache(ds, directory, sorted({**keep, **wanted}), cfg, pooled)
        manifest = _read_manifest(directory)
    episodes, ep_lengths = manifest["episodes"], manifest["lengths"]
    offsets = np.concatenate([[0], np.cumsum(ep_lengths)])
    where = {int(i): k for k, i in enumerate(episodes)}
    rows = np.concatenate([np.arange(offsets[where[i]], offsets[where[i] + 1]) for i in wanted])
    out = {}
    for camera in CAMERAS:
        feats = load_cached_features(
            directory / f"{camera}.npy", backbone=cfg.backbone, count=int(offsets[-1]), pooled=pooled
        )
        out[camera] = np.asarray(feats[rows] if pooled else grid_pool(feats[rows], cfg.image_grid), np.float32)
    return out


def _compute_cache(ds: Dataset, directory: Path, store_indices: list[int], cfg: DataConfig, pooled: bool) -> None:
    position = {i: p for p, i in enumerate(ds.indices)}
    images = {c: [] for c in CAMERAS}
    for i in tqdm(store_indices, desc=f"load images {ds.path.name}", unit="ep", leave=False):
        ep = ds.load(position[i], [f"images/{c}" for c in CAMERAS])
        for c in CAMERAS:
            images[c].append(ep[f"images/{c}"])
    directory.mkdir(parents=True, exist_ok=True)
    (directory / MANIFEST).unlink(missing_ok=True)
    backbone = get_backbone(cfg.backbone)
    for c in tqdm(CAMERAS, desc=f"{cfg.backbone} features", unit="camera", leave=False):
        cache_features(np.concatenate(images[c]), backbone, directory / f"{c}.npy", pooled=pooled,
                       batch_size=cfg.feature_batch)
    lengths = [ds.lengths[position[i]] for i in store_indices]
    _write_manifest(directory, {"episodes": store_indices, "lengths": lengths, "backbone": cfg.backbone})


# --------------------------------------------------------------------------------------------
# Frames and chunks
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Frames:
    """Per-frame arrays of a set of demonstrations, episodes back to back (raw units)."""

    agent_image: np.ndarray  # (N, D), or (N, cells, D) on an image grid
    wrist_image: np.ndarray  # as agent_image
    instruction: np.ndarray  # (N, 384)
    state: np.ndarray  # (N, STATE_DIM)
    action: np.ndarray  # (N, 7)
    prev_action: np.ndarray  # (N, 7)
    phase: np.ndarray  # (N,) int32
    lengths: tuple[int, ...]  # per episode

    @property
    def n_episodes(self) -> int:
        return len(self.lengths)

    def __len__(self) -> int:
        return int(sum(self.lengths))

    def select(self, episodes: Sequence[int]) -> Frames:
        """The frames of the given episode positions, in that order."""
        offsets = np.concatenate([[0], np.cumsum(self.lengths)])
        rows = np.concatenate([np.arange(offsets[e], offsets[e + 1]) for e in episodes]) if len(episodes) else []
        rows = np.asarray(rows, np.int64)
        arrays = {f.name: getattr(self, f.name)[rows] for f in dataclasses.fields(self) if f.name != "lengths"}
        return Frames(**arrays, lengths=tuple(self.lengths[e] for e in episodes))

    def split(self, val_fraction: float, seed: int) -> tuple[Frames, Frames | None]:
        """(train, val) by episode (mjxbench.learn.splits); val is None when ``val_fraction`` leaves it empty."""
        train, val = episode_split(self.n_episodes, val_fraction, seed)
        return self.select(train.tolist()), (self.select(val.tolist()) if len(val) else None)


def load_frames(ds: Dataset, n: int | None = None, cfg: DataConfig = DataConfig()) -> Frames:
    """Frames of the first ``n`` episodes of ``ds`` (all when None), features from the cache."""
    if n is not None and not 1 <= n <= len(ds):
        raise ValueError(f"asked for {n} demonstrations but {ds.path} holds {len(ds)}; collect more or pass fewer")
    positions = list(range(len(ds) if n is None else n))
    feats = cached_features(ds, positions, cfg)
    texts = [ds.instructions[p] for p in positions]
    table = dict(zip(dict.fromkeys(texts), embed_instructions(list(dict.fromkeys(texts))), strict=True))
    extra = cfg.extra_state
    parts = {k: [] for k in ("instruction", "ee", "suction", *extra, "action", "prev_action", "phase")}
    fields = ["obs/ee", "obs/suction", "obs/object", "action/ee_delta", "stage/pickup"]
    fields += [f"obs/{k}" for k in extra if f"obs/{k}" not in fields]
    for p in tqdm(positions, desc=f"load demos {ds.path.name}", unit="ep", leave=False):
        ep = ds.load(p, fields)
        parts["instruction"].append(np.broadcast_to(table[texts[p]], (ep.length, table[texts[p]].shape[-1])))
        parts["ee"].append(ep["obs/ee"])
        parts["suction"].append(suction_command(ep))
        for k in extra:
            parts[k].append(ep[f"obs/{k}"])
        parts["action"].append(ep["action/ee_delta"].astype(np.float32))
        parts["prev_action"].append(previous_actions(ep["action/ee_delta"]))
        parts["phase"].append(phase_labels(ep, cfg.place_radius))
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    # One call over all frames: per-episode calls would compile the jnp ops once per length.
    state = np.asarray(proprio(arrays.pop("ee"), arrays.pop("suction"), {k: arrays.pop(k) for k in extra}))
    return Frames(
        agent_image=feats["agent"],
        wrist_image=feats["wrist"],
        state=state,
        **arrays,
        lengths=tuple(ds.lengths[p] for p in positions),
    )


def action_chunks(frames: Frames, horizon: int) -> np.ndarray:
    """(N, horizon, 7): actions t .. t+horizon-1 of each frame's episode, padded past its end.

    Padding holds the cup still with the episode's last suction command, what a finished
    demonstration would go on doing.
    """
    if horizon < 1:
        raise ValueError(f"horizon={horizon} must be >= 1")
    chunks = []
    start = 0
    for length in frames.lengths:
        actions = frames.action[start : start + length]
        pad = np.zeros((horizon - 1, ACTION_DIM), np.float32)
        pad[:, _SUCTION] = actions[-1, _SUCTION]
        padded = np.concatenate([actions, pad])
        idx = np.arange(length)[:, None] + np.arange(horizon)[None, :]
        chunks.append(padded[idx])
        start += length
    return np.concatenate(chunks).astype(np.float32)


def fit_normalizers(frames: Frames, cfg: DataConfig = DataConfig()) -> tuple[Normalizer, Normalizer]:
    """(state_norm, action_norm) from the training frames: quantile normalisers (1st/99th percentile
    -> -1/+1), each half-range at least cfg.min_half_range."""
    return tuple(Normalizer.fit(x, "quantile", min_scale=cfg.min_half_range) for x in (frames.state, frames.action))


def training_batch(
    frames: Frames, variant, state_norm: Normalizer, action_norm: Normalizer
) -> dict[str, dict[str, jax.Array] | jax.Array]:
    """Every frame as one normalised training example for ``variant``: {"cond", "actions"}.

    The cond dict holds exactly what the variant's head reads (no wrist features for openvla;
    phase labels only where the head predicts phases).
    """
    c = variant.config
    if frames.state.shape[-1] != c.state_dim:
        raise ValueError(
            f"frames carry a {frames.state.shape[-1]}-d state but {variant.name}'s head expects "
            f"state_dim={c.state_dim}; build the variant with state_dim={frames.state.shape[-1]}, or set "
            f"DataConfig.extra_state as the head was trained (sizes: {EXTRA_STATE} beyond {STATE_DIM})"
        )
    if frames.agent_image.shape[1:] != c.feature_shapes["agent_image"]:
        raise ValueError(
            f"image features are {frames.agent_image.shape[1:]} per frame but {variant.name}'s head "
            f"expects {c.feature_shapes['agent_image']} (image_dim={c.image_dim}, image_grid={c.image_grid}); "
            f"load the frames with DataConfig.image_grid={c.image_grid} (--data.image-grid {c.image_grid})"
        )
    available = {
        "agent_image": frames.agent_image,
        "wrist_image": frames.wrist_image,
        "instruction": frames.instruction,
        "state": frames.state,
        "prev_action": frames.prev_action,
    }
    cond = {k: jnp.asarray(available[k]) for k in c.feature_dims}
    if c.num_phases:
        if c.num_phases < len(PHASE_NAMES):
            raise ValueError(
                f"{variant.name} has num_phases={c.num_phases} but the labels use {len(PHASE_NAMES)} "
                f"phases {PHASE_NAMES}; build it with num_phases={len(PHASE_NAMES)}"
            )
        cond["phase"] = jnp.asarray(frames.phase)
    batch = {"cond": cond, "actions": jnp.asarray(action_chunks(frames, c.horizon))}
    return normalize_batch(batch, state_norm, action_norm)
