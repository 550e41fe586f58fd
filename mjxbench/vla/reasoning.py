"""pi0.5's "reason then act" as text, with knowledge insulation (the faithful ``pi05`` head).

A shared *trunk* (the VLM's role) reads the observation tokens and then decodes the current
subtask as text: the tokens of ``FlowHeadConfig.subtasks[phase]`` in the frozen MiniLM
tokenizer's vocabulary (``mjxbench.vla.text``), autoregressively, teacher-forced in training and
greedy at inference. A separate *action expert* (pi0's) integrates the flow-matching chunk
reading the trunk's features over ``[observation | subtask tokens]``. With
``knowledge_insulation`` those features enter the expert under ``stop_gradient``: the flow loss
trains only the expert, the subtask-token loss only the trunk (pi0.5 + KI: the backbone is
trained by token prediction, the action expert's gradient does not reach it).

Token embeddings are MiniLM's frozen word embeddings (input: a learned projection of them;
output: logits as the dot product of a learned projection with them, tied and frozen), over the
rows of the tokens the subtask texts use: every subtask is spelled in the text encoder's
vocabulary, and the softmax is taken over that subtask vocabulary rather than all 30522 ids (which
would cost 30522 x 384 multiply-adds per decoded position on a CPU that trains the whole head in
a fraction of that).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mjxbench.vla.flow_head import (
    FlowHeadConfig,
    ObservationEncoder,
    Params,
    Transformer,
    action_velocity,
    check_cond,
    dummy_cond,
    euler_steps,
    flow_pair,
    integrate,
    prefix_mask,
    setup_action_side,
)
from mjxbench.vla.text import EMBED_DIM, load_minilm

CLS_ID = 101  # MiniLM (BERT uncased) [CLS]: the start token every subtask text begins with


@functools.cache
def subtask_vocabulary(subtasks: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Token tables of the subtask texts in MiniLM's vocabulary (host arrays, cached per texts).

    - ``ids`` (K,): the MiniLM token ids the texts use ([PAD], [CLS], [SEP] and their words);
    - ``embed`` (K, 384): their frozen word embeddings;
    - ``inputs`` / ``targets`` (num_phases, S) indices into ``ids``: ``[CLS] w1 .. wn [SEP] [PAD] ..``
      shifted by one position, so position j predicts token j + 1 from tokens 0..j.
    """
    # Often first reached while a head is traced: the encoder's weights (cached for the process) must
    # load as concrete arrays, not as tracers of that trace.
    with jax.ensure_compile_time_eval():
        enc = load_minilm()
    spelled = [e.ids for e in enc.tokenizer.encode_batch(list(subtasks))]  # [CLS] ... [SEP]
    length = max(len(s) for s in spelled)
    padded = np.zeros((len(spelled), length), np.int64)  # [PAD] is id 0
    for row, s in enumerate(spelled):
        padded[row, : len(s)] = s
    ids = np.unique(np.concatenate([padded.ravel(), [0]]))
    local = np.searchsorted(ids, padded)
    table = enc.word_rows(ids)
    return {"ids": ids, "embed": table.astype(np.float32), "inputs": local[:, :-1], "targets": local[:, 1:]}


def decode_subtask(cfg: FlowHeadConfig, tokens) -> list[str]:
    """Text of decoded subtask tokens (indices into the subtask vocabulary), one string per row."""
    vocab = subtask_vocabulary(cfg.subtasks)
    ids = vocab["ids"][np.asarray(tokens).reshape(-1, np.shape(tokens)[-1])]
    tokenizer = load_minilm().tokenizer  # tokenizers 1.x has no decode_batch
    return [tokenizer.decode(row.tolist(), skip_special_tokens=True) for row in ids]


class ReasonActHead(nn.Module):
    """Trunk (observation + subtask tokens -> next-token logits) and action expert (velocity field)."""

    cfg: FlowHeadConfig

    def setup(self):
        c = self.cfg
        vocab = subtask_vocabulary(c.subtasks)
        self.vocab_embed = jnp.asarray(vocab["embed"])  # frozen: a constant, not a parameter
        steps = vocab["inputs"].shape[1]
        self.encoder = ObservationEncoder(c)
        self.subtask_in = nn.Dense(c.width)
        self.subtask_pos = self.param("subtask_pos", nn.initializers.normal(0.02), (steps, c.width))
        self.trunk = Transformer(c.width, c.depth, c.num_heads, c.mlp_dim)
        self.subtask_out = nn.Dense(EMBED_DIM)
        self.subtask_bias = self.param("subtask_bias", nn.initializers.zeros, (len(vocab["ids"]),))
        # The action expert: pi0's action side on its own transformer.
        setup_action_side(self)
        self.expert = Transformer(c.width, c.depth, c.num_heads, c.mlp_dim)

    def encode(self, cond):
        return self.encoder(cond)

    def reason(self, obs, tokens):
        """-> (trunk features over [obs | subtask tokens], next-token logits (..., S, K))."""
        n, steps = obs.shape[-2], tokens.shape[-1]
        x = self.subtask_in(self.vocab_embed[tokens]) + self.subtask_pos
        out = self.trunk(jnp.concatenate([obs, x], -2), prefix_mask(n, steps, True))
        logits = self.subtask_out(out[..., n:, :]) @ self.vocab_embed.T + self.subtask_bias
        return out, logits

    def expert_context(self, features):
        return jax.lax.stop_gradient(features) if self.cfg.knowledge_insulation else features

    def velocity(self, ctx, x_t, t, state):
        return action_velocity(self, self.expert, ctx, x_t, t, state)

    def __call__(self, cond, tokens, x_t, t):
        features, logits = self.reason(self.encode(cond), tokens)
        return self.velocity(self.expert_context(features), x_t, t, cond["state"]), logits


def init_reason_act(cfg: FlowHeadConfig, key: jax.Array) -> Params:
    cond = dummy_cond(cfg)
    tokens = jnp.asarray(subtask_vocabulary(cfg.subtasks)["inputs"][:1])
    x = jnp.zeros((1, cfg.horizon, cfg.action_dim))
    return ReasonActHead(cfg).init(key, cond, tokens, x, jnp.ones((1,)))["params"]


def reason_act_loss(params: Params, cfg: FlowHeadConfig, batch: Mapping, key: jax.Array):
    """Subtask-token cross-entropy (weight ``phase_loss_weight``) + flow-matching MSE.

    ``batch["cond"]["phase"]`` picks each example's subtask text, which is also teacher-forced
    into the trunk; the expert reads the trunk's features of that text.
    """
    cond, actions = batch["cond"], batch["actions"]
    batch_shape = check_cond(cfg, cond)
    expected = (*batch_shape, cfg.horizon, cfg.action_dim)
    if tuple(actions.shape) != expected:
        raise ValueError(f"batch['actions'] has shape {tuple(actions.shape)}; expected {expected}.")
    if "phase" not in cond:
        raise ValueError(f"{len(cfg.subtasks)} subtasks: training needs integer phase labels in batch['cond']['phase'].")
    vocab = subtask_vocabulary(cfg.subtasks)
    phase = cond["phase"].astype(jnp.int32)
    tokens, targets = jnp.asarray(vocab["inputs"])[phase], jnp.asarray(vocab["targets"])[phase]
    model, variables = ReasonActHead(cfg), {"params": params}
    obs = model.apply(variables, cond, method=ReasonActHead.encode)
    features, logits = model.apply(variables, obs, tokens, method=ReasonActHead.reason)
    logp = jnp.take_along_axis(jax.nn.log_softmax(logits), targets[..., None], -1)[..., 0]
    ce = -jnp.mean(logp)
    x_t, t, target = flow_pair(actions, batch_shape, key)
    ctx = model.apply(variables, features, method=ReasonActHead.expert_context)
    mse = jnp.mean(jnp.square(model.apply(variables, ctx, x_t, t, cond["state"], method=ReasonActHead.velocity) - target))
    loss = cfg.phase_loss_weight * ce + mse
    exact = jnp.all(jnp.argmax(logits, -1) == targets, -1)
    return loss, {"loss": loss, "flow_mse": mse, "subtask_ce": ce, "subtask_acc": jnp.mean(exact)}


def _decode(model, variables, obs, batch_shape):
    """Greedy subtask decode: (tokens (..., S) starting with [CLS], trunk features of them)."""
    vocab = subtask_vocabulary(model.cfg.subtasks)
    steps, cls = vocab["inputs"].shape[1], int(np.searchsorted(vocab["ids"], CLS_ID))
    # Causal: position j reads inputs 0..j only, so the entries past j are overwritten before use.
    tokens = jnp.full((*batch_shape, steps), cls, jnp.int32)

    def step(j, tokens):
        _, logits = model.apply(variables, obs, tokens, method=ReasonActHead.reason)
        return tokens.at[..., j + 1].set(jnp.argmax(jnp.take(logits, j, axis=-2), -1).astype(jnp.int32))

    tokens = jax.lax.fori_loop(0, steps - 1, step, tokens)
    return tokens, model.apply(variables, obs, tokens, method=ReasonActHead.reason)[0]


def predict_subtask(params: Params, cfg: FlowHeadConfig, cond: Mapping[str, jax.Array]):
    """-> (decoded subtask tokens (..., S), phase index of the text they spell or -1 when none)."""
    batch_shape = check_cond(cfg, cond)
    model, variables = ReasonActHead(cfg), {"params": params}
    vocab = subtask_vocabulary(cfg.subtasks)
    obs = model.apply(variables, cond, method=ReasonActHead.encode)
    tokens, _ = _decode(model, variables, obs, batch_shape)
    # A text is recognised by its whole input row ([CLS] and the words; the last prediction is not kept).
    match = jnp.all(tokens[..., None, :] == jnp.asarray(vocab["inputs"]), -1)
    phase = jnp.where(jnp.any(match, -1), jnp.argmax(match, -1), -1)
    return tokens, phase


def sample_reason_act(params: Params, cfg: FlowHeadConfig, cond: Mapping[str, jax.Array], key: jax.Array,
                      num_steps: int | None = None) -> jax.Array:
    """Reason (decode the subtask), then act (Euler-integrate the expert's flow): (..., horizon, action_dim)."""
    steps = euler_steps(cfg, num_steps)
    batch_shape = check_cond(cfg, cond)
    model, variables = ReasonActHead(cfg), {"params": params}
    obs = model.apply(variables, cond, method=ReasonActHead.encode)
    _, features = _decode(model, variables, obs, batch_shape)
    ctx = model.apply(variables, features, method=ReasonActHead.expert_context)
    return integrate(lambda x, t: model.apply(variables, ctx, x, t, cond["state"], method=ReasonActHead.velocity), cfg,
                     batch_shape, key, steps)
