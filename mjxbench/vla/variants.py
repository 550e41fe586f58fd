"""The paper's three VLA-style heads behind one interface, and a receding-horizon policy.

- ``pi0``: both cameras, continuous flow-matching chunk (``flow_head.FlowHead``) of openpi's 50 steps
  integrated in 10 Euler steps (the ``FlowHeadConfig`` defaults; the CPU commands pass a shorter
  chunk, e.g. ``finetune_flow_head.HORIZON``).
- ``pi05``: pi0.5's "reason then act" with knowledge insulation (``reasoning.ReasonActHead``): a
  shared trunk decodes the current subtask as text in the MiniLM vocabulary (one text per phase:
  ``data.SUBTASKS``), a separate action expert integrates the chunk from the trunk's features
  under ``stop_gradient``. Heads stored before it existed (no ``subtasks`` in their config) are
  the earlier form: a phase classifier whose argmax phase embedding conditions the chunk
  (``make_variant("pi05", subtasks=(), knowledge_insulation=False)`` builds one). Phases: 0 reach,
  1 pickup/lift, 2 transport, 3 place/insert, 4 release/retreat.
- ``openvla``: agent view only; each action dimension is one of 256 uniform bins over [-1, 1]
  (normalised units) and the 7 tokens of a single step are decoded autoregressively (causal
  over dimensions, as OpenVLA's language model emits them) with cross-entropy / argmax.

Every variant: ``init(key) -> params``, ``loss(params, batch, key) -> (loss, metrics)`` on a
normalised batch (``flow_head.normalize_batch``), ``predict_chunk(params, cond, key) ->
(..., horizon, action_dim)`` normalised actions for any leading batch shape.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from mjxbench.learn.normalize import Normalizer
from mjxbench.lockstep import lockstep_cond
from mjxbench.vla.data import SUBTASKS
from mjxbench.vla.flow_head import (
    FlowHeadConfig,
    ObservationEncoder,
    Params,
    Transformer,
    check_cond,
    dummy_cond,
    flow_matching_loss,
    init_flow_head,
    prefix_mask,
    sample_actions,
)
from mjxbench.vla.reasoning import init_reason_act, reason_act_loss, sample_reason_act


@dataclasses.dataclass(frozen=True)
class FlowVariant:
    """pi0 / pi05: flow-matching chunk head. pi05's phase is a classifier (``config.num_phases``)
    or, with ``config.subtasks``, decoded text read by a separate action expert (``reasoning``)."""

    name: str
    config: FlowHeadConfig

    @property
    def _head(self):
        if self.config.subtasks:
            return init_reason_act, reason_act_loss, sample_reason_act
        return init_flow_head, flow_matching_loss, sample_actions

    def init(self, key: jax.Array) -> Params:
        return self._head[0](self.config, key)

    def loss(self, params, batch, key):
        return self._head[1](params, self.config, batch, key)

    def predict_chunk(self, params, cond, key):
        return self._head[2](params, self.config, cond, key)


def action_to_tokens(x: jax.Array, num_bins: int) -> jax.Array:
    """Uniform bins over [-1, 1]; values outside are clipped (OpenVLA's convention)."""
    idx = jnp.floor((jnp.clip(x, -1.0, 1.0) + 1.0) * (num_bins / 2.0)).astype(jnp.int32)
    return jnp.clip(idx, 0, num_bins - 1)


def tokens_to_action(tokens: jax.Array, num_bins: int) -> jax.Array:
    """Bin centres, so a round trip is off by at most half a bin (1 / num_bins)."""
    return (tokens.astype(jnp.float32) + 0.5) * (2.0 / num_bins) - 1.0


class TokenActionHead(nn.Module):
    """Logits ``(..., action_dim, num_bins)`` of each action token given the earlier ones."""

    cfg: FlowHeadConfig
    num_bins: int

    @nn.compact
    def __call__(self, cond, input_tokens):
        c = self.cfg
        obs = ObservationEncoder(c, name="encoder")(cond)
        # Id num_bins is the start token that precedes the first dimension.
        x = nn.Embed(self.num_bins + 1, c.width, name="token_embed")(input_tokens)
        x = x + self.param("token_pos", nn.initializers.normal(0.02), (c.action_dim, c.width))
        n = obs.shape[-2]
        trunk = Transformer(c.width, c.depth, c.num_heads, c.mlp_dim, name="trunk")
        out = trunk(jnp.concatenate([obs, x], -2), prefix_mask(n, c.action_dim, True))
        return nn.Dense(self.num_bins, name="logits")(out[..., n:, :])


def _shift_right(tokens: jax.Array, start: int) -> jax.Array:
    start_col = jnp.full((*tokens.shape[:-1], 1), start, tokens.dtype)
    return jnp.concatenate([start_col, tokens[..., :-1]], -1)


@dataclasses.dataclass(frozen=True)
class TokenVariant:
    """openvla: one-step (chunk 1) discretised actions, autoregressive over dimensions."""

    name: str
    config: FlowHeadConfig
    num_bins: int = 256

    def __post_init__(self):
        if self.config.horizon != 1:
            raise ValueError(f"{self.name}: horizon={self.config.horizon}; OpenVLA predicts 1 step.")
        if self.num_bins < 2:
            raise ValueError(f"{self.name}: num_bins={self.num_bins}; need >= 2.")

    @property
    def module(self) -> TokenActionHead:
        return TokenActionHead(self.config, self.num_bins)

    def init(self, key: jax.Array) -> Params:
        cond = dummy_cond(self.config)
        tokens = jnp.zeros((1, self.config.action_dim), jnp.int32)
        return self.module.init(key, cond, tokens)["params"]

    def loss(self, params, batch, key):
        # Teacher forcing is deterministic: the key is unused.
        del key
        cond, actions = batch["cond"], batch["actions"]
        batch_shape = check_cond(self.config, cond)
        expected = (*batch_shape, 1, self.config.action_dim)
        if tuple(actions.shape) != expected:
            raise ValueError(f"batch['actions'] has shape {tuple(actions.shape)}; expected {expected}.")
        target = action_to_tokens(actions[..., 0, :], self.num_bins)
        logits = self.module.apply({"params": params}, cond, _shift_right(target, self.num_bins))
        logp = jnp.take_along_axis(jax.nn.log_softmax(logits), target[..., None], -1)
        loss = -jnp.mean(logp)
        acc = jnp.mean(jnp.argmax(logits, -1) == target)
        return loss, {"loss": loss, "token_ce": loss, "token_acc": acc}

    def predict_chunk(self, params, cond, key):
        # Greedy argmax decode is deterministic: the key is unused.
        del key
        batch_shape = check_cond(self.config, cond)
        dims = self.config.action_dim

        def decode(d, tokens):
            logits = self.module.apply({"params": params}, cond, _shift_right(tokens, self.num_bins))
            return tokens.at[..., d].set(jnp.argmax(jnp.take(logits, d, axis=-2), -1))

        tokens = jax.lax.fori_loop(0, dims, decode, jnp.zeros((*batch_shape, dims), jnp.int32))
        return tokens_to_action(tokens, self.num_bins)[..., None, :]


Variant = FlowVariant | TokenVariant

# Per variant: defaults it sets, and fields fixed by what the variant is.
_DEFAULTS: dict[str, dict[str, Any]] = {
    "pi0": {},
    "pi05": {"num_phases": len(SUBTASKS), "subtasks": SUBTASKS, "knowledge_insulation": True},
    "openvla": {"use_wrist": False, "horizon": 1},
}
_FIXED: dict[str, dict[str, Any]] = {
    "pi0": {"num_phases": 0, "subtasks": (), "knowledge_insulation": False},
    "pi05": {},
    "openvla": {"horizon": 1, "num_phases": 0, "subtasks": (), "knowledge_insulation": False,
                "state_path": "prefix", "state_octaves": 0},  # no action expert to read the state
}
VARIANT_NAMES = tuple(_DEFAULTS)


def variant_horizons(names: tuple[str, ...], horizons: tuple[int, ...]) -> list[tuple[str, int]]:
    """The (variant, chunk length) settings a sweep measures: openvla's horizon is fixed at 1."""
    return [(name, horizon) for name in names
            for horizon in ((_FIXED[name]["horizon"],) if "horizon" in _FIXED[name] else horizons)]

def make_variant(name: str, **overrides) -> Variant:
    """Builds a variant; overrides are ``FlowHeadConfig`` fields (and ``num_bins`` for openvla)."""
    if name not in _DEFAULTS:
        raise ValueError(f"unknown VLA variant {name!r}; valid names: {list(VARIANT_NAMES)}.")
    # A stored config comes back from JSON: its tuples are lists.
    overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    extra = {"num_bins"} if name == "openvla" else set()
    valid = {f.name for f in dataclasses.fields(FlowHeadConfig)} | extra
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ValueError(f"make_variant({name!r}): unknown overrides {unknown}; valid: {sorted(valid)}.")
    for key, value in _FIXED[name].items():
        if key in overrides and overrides[key] != value:
            raise ValueError(
                f"make_variant({name!r}): {key}={overrides[key]!r} changes what the variant is "
                f"({name} has {key}={value!r}); pick another variant instead."
            )
    fields = {**_DEFAULTS[name], **overrides}
    if name == "pi05" and fields["num_phases"] < 2:
        raise ValueError(f"pi05 needs num_phases >= 2 (got {fields['num_phases']}); use pi0 for none.")
    head_fields = {k: v for k, v in fields.items() if k not in extra}
    config = FlowHeadConfig(**head_fields)
    if name == "openvla":
        return TokenVariant(name, config, **{k: fields[k] for k in extra & set(fields)})
    return FlowVariant(name, config)


def make_policy_params(
    variant: Variant, model: Params, state_norm: Normalizer, action_norm: Normalizer
) -> dict[str, Any]:
    """The pytree a chunked policy runs on (and a checkpoint stores): weights + normalisers."""
    c = variant.config
    for label, norm, dim in (("state_norm", state_norm, c.state_dim), ("action_norm", action_norm, c.action_dim)):
        if norm.center.shape != (dim,):
            raise ValueError(f"{label} has {norm.center.shape} statistics; the variant expects ({dim},).")
    return {"model": model, "state_norm": state_norm, "action_norm": action_norm}


def make_chunked_policy(
    variant: Variant, replan_every: int, lockstep: bool = True
) -> tuple[Callable[..., tuple[jax.Array, dict]], Callable[..., dict]]:
    """Receding-horizon control: predict a chunk, execute its first ``replan_every`` actions.

    Returns ``(policy_fn, init_carry)``. ``policy_fn(policy_params, obs_features, carry, key) ->
    (action, new_carry)`` takes raw ``state`` plus the image/text features in
    ``obs_features`` and returns a raw (unnormalised) action; ``policy_params`` comes from
    ``make_policy_params``. ``init_carry(batch_shape=())`` gives the episode-start carry: the
    current normalised chunk, a scalar step counter and the previous raw action.

    A leading batch shape in ``obs_features`` runs all environments in lockstep with one real
    ``lax.cond`` branch; under ``vmap`` (the evaluator's) too with ``lockstep`` (``lockstep.lockstep_cond``):
    the chunk is sampled only on the steps where some rollout replans. ``lockstep=False`` is the
    program policies were shipped with (a select that samples at every step): the same actions, but
    XLA compiles the rollout differently, so its float rounding, and a chaotic contact rollout
    with it, differs; replays of recorded rates need it.
    """
    c = variant.config
    if not isinstance(replan_every, int) or not 1 <= replan_every <= c.horizon:
        raise ValueError(
            f"replan_every={replan_every!r}: must be an int in [1, horizon={c.horizon}] "
            f"({variant.name} predicts {c.horizon} steps per chunk)."
        )
    obs_keys = [k for k in c.feature_dims if k != "prev_action"]

    def init_carry(batch_shape: tuple[int, ...] = ()) -> dict:
        return {
            "chunk": jnp.zeros((*batch_shape, c.horizon, c.action_dim)),
            "step": jnp.zeros((), jnp.int32),
            "prev_action": jnp.zeros((*batch_shape, c.action_dim)),
        }

    def policy_fn(policy_params: Mapping[str, Any], obs_features: Mapping[str, jax.Array], carry, key):
        missing = [k for k in obs_keys if k not in obs_features]
        if missing:
            raise ValueError(f"obs_features is missing {missing}; {variant.name} needs {obs_keys}.")
        state_norm, action_norm = policy_params["state_norm"], policy_params["action_norm"]
        cond = {k: obs_features[k] for k in obs_keys}
        cond["state"] = state_norm.normalize(obs_features["state"])
        cond["prev_action"] = action_norm.normalize(carry["prev_action"])
        offset = carry["step"] % replan_every
        chunk = (lockstep_cond if lockstep else jax.lax.cond)(
            offset == 0,
            lambda model, cond, key, old: variant.predict_chunk(model, cond, key),
            lambda model, cond, key, old: old,
            policy_params["model"], cond, key, carry["chunk"],
        )
        action = action_norm.unnormalize(jnp.take(chunk, offset, axis=-2))
        return action, {"chunk": chunk, "step": carry["step"] + 1, "prev_action": action}

    return policy_fn, init_carry
