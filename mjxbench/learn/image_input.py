"""Frozen agent-view image features as an extra input of the RL agents (issue 12, modality matching).

An agent trained with them (`BCConfig.agent_image`, `DQNConfig.agent_image`) reads, after its
observation vector [f_t, q_t, s_t], the pooled features of the agent-view image by the VLA
heads' frozen encoder (`mjxbench.vla.backbone`): cached from a demonstration store with images
in training (`demo_features`), computed from the rendered view at test time (`reader`). Its
artifact config holds ``agent_image`` = {"backbone", "image_size"} (`config_entry`); the
backbone's weights are loaded by name (`deploy`), never stored, and `image_env` renders the
agent view the policy reads.
"""

from __future__ import annotations

import pathlib
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np

from mjxbench.learn.features import obs_features

KEY = "agent_image"  # of an artifact config


def backbone(name: str):
    from mjxbench.vla.backbone import get_backbone  # the frozen encoder: only agents with image features load it

    return get_backbone(name)


def config_entry(image: Mapping | None) -> dict:
    """The artifact config's entry for ``image`` ({"backbone", "image_size"}); none without image features,
    so an agent without them keeps the config it had before the option existed."""
    return {KEY: dict(image)} if image else {}


def check_store(enabled: bool, demos, flag: str) -> None:
    if enabled and demos is None:
        raise ValueError(f"{flag} reads the agent-view images of the demonstrations: pass --demos STORE "
                         "collected with images (experiments/collect_demos.py ... --collect.image-size 64)")


def demo_features(store: pathlib.Path, n: int | None, backbone_name: str) -> tuple[list[np.ndarray], dict]:
    """(per-episode (T, D) agent-view features of the first ``n`` episodes of ``store`` (None: all),
    the policy's image config). The features come from the store's cache (`mjxbench.vla.data`), as the VLA heads'."""
    from mjxbench.demos.dataset import Dataset
    from mjxbench.vla import data as vdata

    ds = Dataset(store)
    n = len(ds) if n is None else n
    feats = vdata.cached_features(ds, range(n), vdata.DataConfig(backbone=backbone_name))["agent"]
    per_episode = np.split(feats, np.cumsum(ds.lengths[:n])[:-1])
    size = int(ds.load(0, ["images/agent"])["images/agent"].shape[1])
    return per_episode, {"backbone": backbone_name, "image_size": size}


def reader(image: Mapping | None) -> Callable[[Any, dict], tuple[Any, jax.Array]]:
    """read(params, obs) -> (the agent's own params, its (F,) input vector).

    Without ``image`` the params are the agent's and the vector is `obs_features(obs)`. With it the
    params are {"agent": ..., "backbone": the encoder's variables} (`deploy`) and the vector ends with
    the features of ``obs["images/agent"]``, as `demo_steps(..., images=...)` appends the cached ones.
    """
    if image is None:
        return lambda params, obs: (params, obs_features(obs))
    encoder = backbone(image["backbone"])

    def read(params, obs):
        return params["agent"], obs_features(obs, encoder.features(params["backbone"], obs["images/agent"][None])[0])

    return read


def bound_reader(image: Mapping | None) -> Callable[[dict], jax.Array]:
    """features(obs) -> (F,) of `reader`, with the backbone's variables bound (for a trainer acting online)."""
    read = reader(image)
    if image is None:
        return lambda obs: read(None, obs)[1]
    variables = backbone(image["backbone"]).variables()
    return lambda obs: read({"agent": None, "backbone": variables}, obs)[1]


def deploy(params, config: Mapping, env=None):
    """The params a `reader` policy takes: the stored ones, with the backbone's variables beside them."""
    image = config.get(KEY)
    return params if image is None else {"agent": params, "backbone": backbone(image["backbone"]).variables()}


def image_env(config: Mapping, env):
    """``env`` with the agent view an artifact's agent reads rendered every step (no wrist camera)."""
    image = config.get(KEY)
    if image is None:
        return env
    from mjxbench.vla.policy import VisionEnv

    return env if isinstance(env, VisionEnv) else VisionEnv(env, int(image["image_size"]), cameras=("agent",))
