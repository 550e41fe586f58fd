"""LoRA adapters: exact identity at init, W + (alpha/rank) A@B, frozen base, useful fine-tuning."""

import mjxbench  # noqa: F401  (XLA flags before JAX starts)

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mjxbench.vla.flow_head import FlowHeadConfig, flow_matching_loss, init_flow_head, sample_actions
from mjxbench.vla.lora import lora_init, lora_merge, trunk_targets

CFG = FlowHeadConfig(
    image_dim=8,
    text_dim=4,
    state_dim=3,
    action_dim=2,
    horizon=4,
    width=32,
    depth=1,
    num_heads=2,
    mlp_dim=64,
)
PATTERN = np.linspace(-1.0, 1.0, CFG.horizon * CFG.action_dim).reshape(CFG.horizon, -1)


def task_data(rng, n, shifted):
    """Chunk = c * PATTERN for a scalar cue c; the shifted task flips and offsets it."""
    c = rng.uniform(-1.0, 1.0, n)
    cond = {k: np.zeros((n, d), np.float32) for k, d in CFG.feature_dims.items()}
    cond["instruction"][:, 0] = c
    mean = (-c[:, None, None] * PATTERN + 0.3) if shifted else c[:, None, None] * PATTERN
    actions = (mean + 0.02 * rng.normal(size=mean.shape)).astype(np.float32)
    return {"cond": cond, "actions": actions}


def loss_fn(params, batch, key):
    return flow_matching_loss(params, CFG, batch, key)


def fit(train_loss, params, data, steps, key, lr=3e-3):
    """Adam over ``steps`` minibatches of 64, one scan; ``train_loss(params, batch, key)``."""
    opt = optax.flatten(optax.adam(lr))  # one update over one vector: a small program to compile

    def run(params, data, keys):
        def step(carry, k):
            p, s = carry
            kb, kl = jax.random.split(k)
            batch = jax.tree.map(lambda x: x[jax.random.randint(kb, (64,), 0, len(x))], data)
            (loss, _), g = jax.value_and_grad(train_loss, has_aux=True)(p, batch, kl)
            u, s = opt.update(g, s, p)
            return (optax.apply_updates(p, u), s), loss

        return jax.lax.scan(step, (params, opt.init(params)), keys)

    (params, _), losses = jax.jit(run)(params, data, jax.random.split(key, steps))
    return params, np.asarray(losses)


eval_loss = jax.jit(lambda p, b: loss_fn(p, b, jax.random.key(123))[0])
sample = jax.jit(lambda p, c: sample_actions(p, CFG, c, jax.random.key(7)))


@pytest.fixture(scope="module")
def base():
    params, _ = fit(
        loss_fn,
        init_flow_head(CFG, jax.random.key(0)),
        task_data(np.random.default_rng(0), 2048, False),
        400,
        jax.random.key(1),
    )
    return params


def test_fresh_adapter_and_rank_0_reproduce_the_base_bit_exactly(base):
    cond = task_data(np.random.default_rng(1), 8, False)["cond"]
    reference = np.asarray(sample(base, cond))
    for rank, targets in ((0, trunk_targets), (4, trunk_targets), (2, None)):
        lora = lora_init(base, rank, jax.random.key(2), **({"targets": targets} if targets else {}))
        merged = lora_merge(base, lora)
        for w, m in zip(jax.tree.leaves(base), jax.tree.leaves(merged), strict=True):
            np.testing.assert_array_equal(w, m)
        np.testing.assert_array_equal(sample(merged, cond), reference)


class DenseConv(nn.Module):
    @nn.compact
    def __call__(self, x):
        return nn.Dense(3)(nn.Conv(4, (3, 3))(x))


def test_merge_is_w_plus_scaled_ab_for_dense_and_conv_kernels():
    params = DenseConv().init(jax.random.key(0), jnp.zeros((1, 5, 5, 2)))["params"]
    lora = lora_init(params, 2, jax.random.key(1), alpha=8.0)
    assert set(lora) == {"Conv_0", "Dense_0"} and set(lora["Conv_0"]) == {"kernel"}
    conv = lora["Conv_0"]["kernel"]
    assert conv.a.shape == (3 * 3 * 2, 2) and conv.b.shape == (2, 4) and conv.scale == 4.0
    # Give B values so the update is visible.
    lora = jax.tree.map(lambda x: x + 0.1, lora)
    merged = lora_merge(params, lora)
    for layer in ("Conv_0", "Dense_0"):
        w, ab = params[layer]["kernel"], lora[layer]["kernel"]
        expected = w + 4.0 * (ab.a @ ab.b).reshape(w.shape)
        np.testing.assert_allclose(merged[layer]["kernel"], expected, rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(merged[layer]["bias"], params[layer]["bias"])


def test_bad_rank_and_targets_raise_clear_errors():
    params = DenseConv().init(jax.random.key(0), jnp.zeros((1, 5, 5, 2)))["params"]
    with pytest.raises(ValueError, match=r"rank=5 exceeds layer Conv_0/kernel .*maximum rank there is 4"):
        lora_init(params, 5, jax.random.key(1))
    with pytest.raises(ValueError, match="rank=-1"):
        lora_init(params, -1, jax.random.key(1))
    with pytest.raises(ValueError, match="matched no parameter"):
        lora_init(params, 2, jax.random.key(1), targets=lambda path, leaf: "attn" in path)
    only_dense = lora_init(params, 3, jax.random.key(1), targets=lambda path, leaf: path == ("Dense_0", "kernel"))
    assert set(only_dense) == {"Dense_0"}
    with pytest.raises(ValueError, match="Dense_0/kernel has no matching base"):
        lora_merge({"Conv_0": params["Conv_0"]}, only_dense)


def test_a_training_step_moves_only_the_adapter(base):
    batch = task_data(np.random.default_rng(3), 64, True)
    base_copy = jax.tree.map(np.array, base)
    lora = lora_init(base, 4, jax.random.key(4), trunk_targets)
    # A gradient taken through both trees: lora_merge must still leave the base frozen.
    both = lambda p, lo: loss_fn(lora_merge(p, lo), batch, jax.random.key(5))[0]  # noqa: E731
    g_base, g_lora = jax.jit(jax.grad(both, argnums=(0, 1)))(base, lora)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(g_base))
    opt = optax.adam(1e-2)
    updates, _ = opt.update(g_lora, opt.init(lora))
    lora = optax.apply_updates(lora, updates)
    for w, w0 in zip(jax.tree.leaves(base), jax.tree.leaves(base_copy), strict=True):
        np.testing.assert_array_equal(w, w0)
    adapters = jax.tree.leaves(lora, is_leaf=lambda x: hasattr(x, "b"))
    assert adapters and all(float(jnp.abs(w.b).max()) > 0 for w in adapters)


def test_lora_finetune_fits_a_shifted_task(base):
    rng = np.random.default_rng(6)
    train, test = task_data(rng, 2048, True), task_data(rng, 1024, True)
    lora = lora_init(base, 4, jax.random.key(8), trunk_targets)
    before = float(eval_loss(lora_merge(base, lora), test))
    lora, _ = fit(lambda lo, b, k: loss_fn(lora_merge(base, lo), b, k), lora, train, 300, jax.random.key(9))
    after = float(eval_loss(lora_merge(base, lora), test))
    assert after < 0.4 * before, (before, after)
    n_lora = sum(x.size for x in jax.tree.leaves(lora))
    n_base = sum(x.size for x in jax.tree.leaves(base))
    assert n_lora < 0.5 * n_base
