"""Conditional flow-matching action head (pi0-style) over precomputed backbone features.

The head sees a *conditioning* dict of per-sample arrays (any leading batch shape):

===============  =========================  ==========================================
key              shape                      meaning
===============  =========================  ==========================================
``agent_image``  (..., image_dim)           pooled agent-view image features, or
                 (..., cells, image_dim)    with ``image_grid`` > 1, one row per cell
``wrist_image``  (..., image_dim)           the same of the wrist camera (``use_wrist``)
``instruction``  (..., text_dim)            sentence embedding of the instruction
``state``        (..., state_dim)           proprioception, normalised
``prev_action``  (..., action_dim)          action executed at the previous step
                                            (zeros at episode start), normalised
``phase``        (...,) int                 subtask label (only when ``num_phases``;
                                            optional at inference, predicted if absent)
===============  =========================  ==========================================

and produces an action chunk ``(..., horizon, action_dim)`` in normalised units.

Flow-matching conventions are openpi's pi0: ``t ~ Beta(1.5, 1) * 0.999 + 0.001``,
``x_t = t * noise + (1 - t) * actions``, the network regresses ``u = noise - actions``, and
sampling integrates from pure noise at t=1 to t=0 with Euler steps ``dt = -1/N``.

Architecture: every conditioning input becomes one token (its own projection, so no type
embedding is needed), an image on an ``image_grid`` one token per cell (a shared projection plus
a learned embedding of the cell); the H noisy action tokens are fused with a sin/cos time embedding (pi0's
action-time MLP) and a transformer runs over ``[cond tokens | action tokens]`` with a prefix mask:
cond tokens attend only to each other, action tokens attend to everything (pi0's block mask).
With ``state_path="expert"`` the state also enters every action token through its own MLP (after
an optional sin/cos encoding, ``state_octaves``), beside the prefix token.
Attention uses plain 2-D Dense kernels so that ``lora.py`` can adapt every projection.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mjxbench.learn.normalize import Normalizer

Params = Any

# openpi pi0 (pi0.py: sample_time / posemb_sincos).
TIME_BETA_A = 1.5  # t ~ Beta(1.5, 1): biased towards t=1 (noisier inputs)
TIME_MIN = 0.001
TIME_MIN_PERIOD = 4e-3
TIME_MAX_PERIOD = 4.0
STATE_PATHS = ("prefix", "expert")
IMAGE_KEYS = ("agent_image", "wrist_image")


@dataclasses.dataclass(frozen=True)
class FlowHeadConfig:
    """Sizes of the head. Defaults: ~1M parameters, openpi's horizon 50 and 10 Euler steps."""

    action_dim: int = 7  # [dx, dy, dz, drx, dry, drz, suction] (ee_delta action space)
    horizon: int = 50
    image_dim: int = 1280  # EfficientNet-Lite0 pooled features
    # Tokens per camera side: the backbone's feature map averaged over image_grid x image_grid blocks,
    # each block one token, as pi0 reads its images as patch tokens. 1: the global average, one token
    # per camera (what heads stored before this field had). A 64 px image's map is 2 x 2.
    image_grid: int = 1
    text_dim: int = 384  # all-MiniLM-L6-v2 sentence embedding
    state_dim: int = 9  # proprioception: panel_env obs "ee" (7) + "suction" (2)
    use_wrist: bool = True
    num_phases: int = 0  # > 0: phase classifier + phase-conditioned chunk (pi0.5 style)
    phase_loss_weight: float = 1.0  # weight of the phase (or subtask-token) cross-entropy
    # One text per phase: pi0.5's "reason then act" as text (``mjxbench.vla.reasoning``): the trunk
    # decodes the subtask as text-encoder vocabulary tokens, a separate action expert reads it.
    # Empty (the default, and what configs stored before it existed mean): the phase classifier.
    subtasks: tuple[str, ...] = ()
    # With subtasks: the action expert's gradient is stopped at the trunk's features (pi0.5's
    # knowledge insulation), so only the subtask-token loss trains the trunk.
    knowledge_insulation: bool = False
    # Where the proprio state reaches the action chunk. "prefix": one linear token among the
    # observation tokens (what heads stored before this field had). "expert": also an MLP
    # embedding of it added to every noisy action token, so the action expert reads the state
    # directly, not only through attention over the prefix (or, with knowledge insulation,
    # through trunk features the flow loss cannot shape). Off by default: on desk at the default
    # run's budget (10 demos, 1000 x 32) it memorises the demos' states and places less (28 vs 50%,
    # paired p=0.03); with 20 demos x batch 128 it places more (66 vs 50%, not separated):
    # results/flow_state.
    state_path: str = "prefix"
    # With state_path "expert": octaves of a sin/cos encoding of the normalised state fed to that
    # MLP (frequencies pi * 2^k, k < state_octaves; 0: the state alone). A cm of cup motion is a
    # few hundredths of the normalised range, too fine a change for a network's low-frequency
    # bias to resolve in a short CPU training (Tancik et al. 2020, Fourier features).
    state_octaves: int = 0
    width: int = 128
    depth: int = 4
    num_heads: int = 4
    mlp_dim: int = 256
    num_steps: int = 10
    # Scale of the noise sampling starts from at t=1: 1 samples the learned distribution; 0 integrates
    # the flow from the zero chunk, one deterministic chunk per observation (an inference setting, like
    # num_steps: training never reads it).
    sample_noise: float = 1.0

    def __post_init__(self):
        for name in (
            "action_dim",
            "horizon",
            "image_dim",
            "image_grid",
            "text_dim",
            "state_dim",
            "width",
            "depth",
            "num_heads",
            "mlp_dim",
            "num_steps",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"FlowHeadConfig.{name}={value!r}: must be a positive int.")
        if self.width % (2 * self.num_heads):
            raise ValueError(
                f"FlowHeadConfig.width={self.width} must be divisible by 2 * num_heads="
                f"{2 * self.num_heads} (even head size for attention, even sin/cos split)."
            )
        if self.num_phases < 0 or self.num_phases == 1:
            raise ValueError(f"FlowHeadConfig.num_phases={self.num_phases}: use 0 (no phase head) or >= 2.")
        if self.phase_loss_weight < 0:
            raise ValueError(f"FlowHeadConfig.phase_loss_weight={self.phase_loss_weight}: must be >= 0.")
        if not self.sample_noise >= 0:
            raise ValueError(f"FlowHeadConfig.sample_noise={self.sample_noise}: must be >= 0 (1: as trained, 0: no noise).")
        # A stored config comes back from JSON with a list; the frozen config compares as a tuple.
        object.__setattr__(self, "subtasks", tuple(self.subtasks))
        if self.subtasks and len(self.subtasks) != self.num_phases:
            raise ValueError(
                f"FlowHeadConfig.subtasks has {len(self.subtasks)} texts but num_phases={self.num_phases}: "
                "give one subtask text per phase."
            )
        bad = [t for t in self.subtasks if not isinstance(t, str) or not t.strip()]
        if bad:
            raise ValueError(f"FlowHeadConfig.subtasks must be non-empty strings, got {bad!r}.")
        if self.state_path not in STATE_PATHS:
            raise ValueError(f"FlowHeadConfig.state_path={self.state_path!r}: use one of {STATE_PATHS}.")
        if not isinstance(self.state_octaves, int) or self.state_octaves < 0:
            raise ValueError(f"FlowHeadConfig.state_octaves={self.state_octaves!r}: must be an int >= 0.")
        if self.state_octaves and self.state_path != "expert":
            raise ValueError(
                f"FlowHeadConfig.state_octaves={self.state_octaves} encodes the action expert's state input: "
                "set state_path='expert' too, or state_octaves=0."
            )
        if self.knowledge_insulation and not self.subtasks:
            raise ValueError(
                "FlowHeadConfig.knowledge_insulation needs subtasks: without the subtask-token loss "
                "nothing would train the insulated trunk."
            )

    @property
    def feature_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-sample shape of each float conditioning input, in token order."""
        cells = (self.image_grid**2,) if self.image_grid > 1 else ()
        return {k: (*cells, d) if k in IMAGE_KEYS else (d,) for k, d in self.feature_dims.items()}

    @property
    def feature_dims(self) -> dict[str, int]:
        """Expected last-axis size of each float conditioning input, in token order."""
        dims = {"agent_image": self.image_dim}
        if self.use_wrist:
            dims["wrist_image"] = self.image_dim
        dims.update(instruction=self.text_dim, state=self.state_dim, prev_action=self.action_dim)
        return dims


def check_cond(cfg: FlowHeadConfig, cond: Mapping[str, jax.Array]) -> tuple[int, ...]:
    """Validates the conditioning dict (at trace time) and returns its batch shape."""
    missing = [k for k in cfg.feature_dims if k not in cond]
    if missing:
        raise ValueError(
            f"conditioning is missing {missing}; got keys {sorted(cond)}. The head "
            f"(use_wrist={cfg.use_wrist}) needs {list(cfg.feature_dims)}."
        )
    batch_shape = tuple(cond["state"].shape[:-1])
    for key, sample in cfg.feature_shapes.items():
        shape = tuple(cond[key].shape)
        if shape != (*batch_shape, *sample):
            raise ValueError(
                f"conditioning[{key!r}] has shape {shape}; expected {(*batch_shape, *sample)} "
                f"(batch shape taken from 'state', the rest from FlowHeadConfig: image_grid={cfg.image_grid})."
            )
    if "phase" in cond and tuple(cond["phase"].shape) != batch_shape:
        raise ValueError(f"conditioning['phase'] has shape {tuple(cond['phase'].shape)}; expected {batch_shape}.")
    return batch_shape


def posemb_sincos(t: jax.Array, dim: int) -> jax.Array:
    """openpi's sin/cos embedding of a scalar in [0, 1]: periods from 4e-3 to 4."""
    fraction = jnp.linspace(0.0, 1.0, dim // 2)
    period = TIME_MIN_PERIOD * (TIME_MAX_PERIOD / TIME_MIN_PERIOD) ** fraction
    angle = t[..., None] / period * (2 * jnp.pi)
    return jnp.concatenate([jnp.sin(angle), jnp.cos(angle)], axis=-1)


def fourier_features(x: jax.Array, octaves: int) -> jax.Array:
    """``[x, sin(pi 2^k x), cos(pi 2^k x)]`` for k < octaves, along the last axis."""
    if not octaves:
        return x
    angle = (x[..., None] * (jnp.pi * 2.0 ** jnp.arange(octaves))).reshape(*x.shape[:-1], -1)
    return jnp.concatenate([x, jnp.sin(angle), jnp.cos(angle)], axis=-1)


def prefix_mask(num_prefix: int, num_suffix: int, causal_suffix: bool) -> jax.Array:
    """Boolean (N, N) attention mask, True = may attend.

    The prefix (conditioning) is bidirectional and blind to the suffix, so its activations do
    not depend on the actions; the suffix sees the prefix and either all of itself (flow head)
    or only earlier positions (autoregressive tokens).
    """
    n = num_prefix + num_suffix
    q = np.arange(n)[:, None]
    k = np.arange(n)[None, :]
    suffix_sees = (k <= q) if causal_suffix else np.ones((n, n), bool)
    return jnp.asarray(np.where(q < num_prefix, k < num_prefix, (k < num_prefix) | suffix_sees))


class Attention(nn.Module):
    width: int
    num_heads: int

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        head_dim = self.width // self.num_heads
        qkv = nn.Dense(3 * self.width, name="qkv")(x)
        q, k, v = jnp.split(qkv.reshape(*x.shape[:-1], 3 * self.num_heads, head_dim), 3, axis=-2)
        logits = jnp.einsum("...qhd,...khd->...hqk", q, k) / math.sqrt(head_dim)
        logits = jnp.where(mask, logits, jnp.finfo(logits.dtype).min)
        out = jnp.einsum("...hqk,...khd->...qhd", jax.nn.softmax(logits, axis=-1), v)
        return nn.Dense(self.width, name="out")(out.reshape(*x.shape[:-1], self.width))


class Transformer(nn.Module):
    """Pre-LayerNorm transformer over a token sequence with an explicit attention mask."""

    width: int
    depth: int
    num_heads: int
    mlp_dim: int

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        for i in range(self.depth):
            x = x + Attention(self.width, self.num_heads, name=f"attn_{i}")(nn.LayerNorm(name=f"ln_attn_{i}")(x), mask)
            h = nn.Dense(self.mlp_dim, name=f"mlp_in_{i}")(nn.LayerNorm(name=f"ln_mlp_{i}")(x))
            x = x + nn.Dense(self.width, name=f"mlp_out_{i}")(nn.gelu(h))
        return nn.LayerNorm(name="ln_final")(x)


class ObservationEncoder(nn.Module):
    """One width-sized token per conditioning input: (..., num_inputs, width)."""

    cfg: FlowHeadConfig

    @nn.compact
    def __call__(self, cond: Mapping[str, jax.Array]) -> jax.Array:
        tokens = []
        for key, shape in self.cfg.feature_shapes.items():
            x = cond[key].astype(jnp.float32)
            if key in (*IMAGE_KEYS, "instruction"):
                # Backbone features are unnormalised (pooled ReLU6 maps, unit-norm sentences);
                # LayerNorm puts them on the scale the projection expects.
                x = nn.LayerNorm(name=f"ln_{key}")(x)
            token = nn.Dense(self.cfg.width, name=f"proj_{key}")(x)
            if len(shape) == 2:  # grid cells: which cell a token is comes from its embedding alone
                tokens.append(token + self.param(f"cells_{key}", nn.initializers.normal(0.02), (shape[0], self.cfg.width)))
            else:
                tokens.append(token[..., None, :])
        return jnp.concatenate(tokens, axis=-2)


def dummy_cond(cfg: FlowHeadConfig) -> dict[str, jax.Array]:
    """A one-sample conditioning dict of zeros (what a head's ``init`` traces)."""
    return {k: jnp.zeros((1, *shape)) for k, shape in cfg.feature_shapes.items()}


def setup_action_side(head: nn.Module) -> None:
    """Creates, from ``head.setup``, the submodules and parameter :func:`action_velocity` reads."""
    c = head.cfg
    head.action_in = nn.Dense(c.width)
    head.action_time_in = nn.Dense(c.width)
    head.action_time_out = nn.Dense(c.width)
    head.action_pos = head.param("action_pos", nn.initializers.normal(0.02), (c.horizon, c.width))
    head.action_out = nn.Dense(c.action_dim)
    if c.state_path == "expert":
        head.state_in = nn.Dense(c.mlp_dim)
        head.state_out = nn.Dense(c.width)


def action_velocity(head: nn.Module, transformer: Transformer, ctx, x_t, t, state):
    """pi0's action side: noisy chunk + time through an MLP, then ``transformer`` over ``[ctx | chunk]``.

    ``head`` owns what :func:`setup_action_side` creates (FlowHead runs this on its one trunk, the
    reasoning head on its expert); ``state`` (..., state_dim) normalised is read only with
    ``state_path="expert"``.
    """
    c = head.cfg
    time_emb = jnp.broadcast_to(posemb_sincos(t, c.width)[..., None, :], (*x_t.shape[:-1], c.width))
    a = head.action_in(x_t)
    a = head.action_time_out(nn.swish(head.action_time_in(jnp.concatenate([a, time_emb], -1))))
    a = a + head.action_pos
    if c.state_path == "expert":
        a = a + head.state_out(nn.gelu(head.state_in(fourier_features(state.astype(jnp.float32), c.state_octaves))))[
            ..., None, :]
    num_ctx = ctx.shape[-2]
    out = transformer(jnp.concatenate([ctx, a], axis=-2), prefix_mask(num_ctx, c.horizon, False))
    return head.action_out(out[..., num_ctx:, :])


class FlowHead(nn.Module):
    """Velocity field v(x_t, t | cond) and, with ``num_phases``, a phase classifier."""

    cfg: FlowHeadConfig

    def setup(self):
        c = self.cfg
        self.encoder = ObservationEncoder(c)
        setup_action_side(self)
        self.trunk = Transformer(c.width, c.depth, c.num_heads, c.mlp_dim)
        if c.num_phases:
            self.phase_hidden = nn.Dense(c.width)
            self.phase_out = nn.Dense(c.num_phases)
            self.phase_embed = nn.Embed(c.num_phases, c.width)

    def encode(self, cond):
        return self.encoder(cond)

    def phase_logits(self, obs_tokens):
        # Reads the observation tokens before any phase token exists: "reason, then act".
        flat = obs_tokens.reshape(*obs_tokens.shape[:-2], -1)
        return self.phase_out(nn.gelu(self.phase_hidden(flat)))

    def context(self, obs_tokens, phase=None):
        if not self.cfg.num_phases:
            return obs_tokens
        return jnp.concatenate([obs_tokens, self.phase_embed(phase)[..., None, :]], axis=-2)

    def velocity(self, ctx, x_t, t, state):
        return action_velocity(self, self.trunk, ctx, x_t, t, state)

    def __call__(self, cond, x_t, t):
        obs = self.encode(cond)
        if self.cfg.num_phases:
            logits = self.phase_logits(obs)
            return self.velocity(self.context(obs, jnp.argmax(logits, -1)), x_t, t, cond["state"]), logits
        return self.velocity(obs, x_t, t, cond["state"]), None


def init_flow_head(cfg: FlowHeadConfig, key: jax.Array) -> Params:
    """Initial parameters (the Flax 'params' collection) of ``FlowHead(cfg)``."""
    cond = dummy_cond(cfg)
    x = jnp.zeros((1, cfg.horizon, cfg.action_dim))
    return FlowHead(cfg).init(key, cond, x, jnp.ones((1,)))["params"]


def sample_time(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Flow time ``Beta(1.5, 1) * 0.999 + 0.001`` (openpi's pi0)."""
    # Beta(a, 1) has CDF t^a, so u^(1/a) samples it exactly without jax.random.beta's gamma
    # rejection loops (which dominated this loss's compile time on CPU).
    u = jax.random.uniform(key, shape)
    return u ** (1.0 / TIME_BETA_A) * (1 - TIME_MIN) + TIME_MIN


def _check_actions(cfg: FlowHeadConfig, actions: jax.Array, batch_shape: tuple[int, ...]):
    expected = (*batch_shape, cfg.horizon, cfg.action_dim)
    if tuple(actions.shape) != expected:
        raise ValueError(
            f"batch['actions'] has shape {tuple(actions.shape)}; expected {expected} "
            "(batch shape of the conditioning, FlowHeadConfig.horizon, action_dim)."
        )


def flow_pair(actions: jax.Array, batch_shape: tuple[int, ...], key: jax.Array):
    """(x_t, t, target velocity) of a flow-matching training example (openpi's pi0 convention)."""
    noise_key, time_key = jax.random.split(key)
    noise = jax.random.normal(noise_key, actions.shape, actions.dtype)
    t = sample_time(time_key, batch_shape)
    x_t = t[..., None, None] * noise + (1 - t[..., None, None]) * actions
    return x_t, t, noise - actions


def flow_matching_loss(
    params: Params, cfg: FlowHeadConfig, batch: Mapping[str, Any], key: jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Flow-matching MSE (+ phase cross-entropy when ``num_phases``) on a normalised batch.

    ``batch = {"cond": conditioning dict, "actions": (..., horizon, action_dim)}``; with phases,
    ``cond["phase"]`` holds the labels and also teacher-forces the phase token.
    """
    cond, actions = batch["cond"], batch["actions"]
    batch_shape = check_cond(cfg, cond)
    _check_actions(cfg, actions, batch_shape)
    if cfg.num_phases and "phase" not in cond:
        raise ValueError(
            f"num_phases={cfg.num_phases}: training needs integer phase labels in "
            "batch['cond']['phase'] (shape = batch shape)."
        )
    x_t, t, target = flow_pair(actions, batch_shape, key)

    model = FlowHead(cfg)
    variables = {"params": params}
    obs = model.apply(variables, cond, method=FlowHead.encode)
    metrics = {}
    loss = 0.0
    phase = None
    if cfg.num_phases:
        phase = cond["phase"].astype(jnp.int32)
        logits = model.apply(variables, obs, method=FlowHead.phase_logits)
        ce = -jnp.mean(jnp.take_along_axis(jax.nn.log_softmax(logits), phase[..., None], -1))
        metrics["phase_ce"] = ce
        metrics["phase_acc"] = jnp.mean(jnp.argmax(logits, -1) == phase)
        loss = cfg.phase_loss_weight * ce
    ctx = model.apply(variables, obs, phase, method=FlowHead.context)
    v = model.apply(variables, ctx, x_t, t, cond["state"], method=FlowHead.velocity)
    mse = jnp.mean(jnp.square(v - target))
    metrics["flow_mse"] = mse
    loss = loss + mse
    metrics["loss"] = loss
    return loss, metrics


def predict_phase(params: Params, cfg: FlowHeadConfig, cond: Mapping[str, jax.Array]) -> jax.Array:
    """Phase logits ``(..., num_phases)`` from the conditioning (its 'phase' key is ignored)."""
    if not cfg.num_phases:
        raise ValueError("predict_phase needs FlowHeadConfig.num_phases >= 2 (it is 0).")
    check_cond(cfg, cond)
    model = FlowHead(cfg)
    obs = model.apply({"params": params}, cond, method=FlowHead.encode)
    return model.apply({"params": params}, obs, method=FlowHead.phase_logits)


def euler_steps(cfg: FlowHeadConfig, num_steps: int | None) -> int:
    steps = cfg.num_steps if num_steps is None else num_steps
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"num_steps={steps!r}: must be a positive int.")
    return steps


def sample_actions(
    params: Params,
    cfg: FlowHeadConfig,
    cond: Mapping[str, jax.Array],
    key: jax.Array,
    num_steps: int | None = None,
) -> jax.Array:
    """Euler-integrates the flow from noise (t=1) to an action chunk (t=0).

    Returns ``(*batch_shape, horizon, action_dim)`` normalised actions. With phases, the phase
    token is ``cond["phase"]`` when given, else the classifier's argmax.
    """
    steps = euler_steps(cfg, num_steps)
    batch_shape = check_cond(cfg, cond)
    model = FlowHead(cfg)
    variables = {"params": params}
    obs = model.apply(variables, cond, method=FlowHead.encode)
    phase = None
    if cfg.num_phases:
        if "phase" in cond:
            phase = cond["phase"].astype(jnp.int32)
        else:
            logits = model.apply(variables, obs, method=FlowHead.phase_logits)
            phase = jnp.argmax(logits, -1)
    ctx = model.apply(variables, obs, phase, method=FlowHead.context)
    return integrate(lambda x, t: model.apply(variables, ctx, x, t, cond["state"], method=FlowHead.velocity), cfg,
                     batch_shape, key, steps)


def integrate(velocity, cfg: FlowHeadConfig, batch_shape: tuple[int, ...], key: jax.Array, steps: int) -> jax.Array:
    """Euler steps ``dt = -1/steps`` of ``velocity(x, t)`` from noise at t=1 (scaled by
    ``cfg.sample_noise``) to a chunk at t=0."""
    dt = -1.0 / steps

    def euler(i, x):
        t = jnp.full(batch_shape, 1.0 + i * dt)
        return x + dt * velocity(x, t)

    noise = jax.random.normal(key, (*batch_shape, cfg.horizon, cfg.action_dim))
    if cfg.sample_noise != 1.0:  # at 1 the program stays the one the shipped heads' replays recorded
        noise = cfg.sample_noise * noise
    return jax.lax.fori_loop(0, steps, euler, noise)


def normalize_batch(batch: Mapping[str, Any], state_norm: Normalizer, action_norm: Normalizer) -> dict[str, Any]:
    """Puts a raw training batch in the units the heads train on (state, prev_action, actions)."""
    cond = dict(batch["cond"])
    cond["state"] = state_norm.normalize(cond["state"])
    cond["prev_action"] = action_norm.normalize(cond["prev_action"])
    return {**batch, "cond": cond, "actions": action_norm.normalize(batch["actions"])}
