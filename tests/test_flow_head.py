"""Flow-matching head, the three VLA variants and the receding-horizon policy (CPU, tiny sizes)."""

import dataclasses
import json

import mjxbench  # noqa: F401  (XLA flags before JAX starts)

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mjxbench.learn.normalize import Normalizer
from mjxbench.vla.flow_head import (
    FlowHeadConfig,
    check_cond,
    flow_matching_loss,
    init_flow_head,
    normalize_batch,
    predict_phase,
    sample_actions,
    sample_time,
)
from mjxbench.vla.data import SUBTASKS
from mjxbench.vla.policy import lockstep, variant_from_spec, variant_spec
from mjxbench.vla.reasoning import decode_subtask, predict_subtask, subtask_vocabulary
from mjxbench.vla.text import load_minilm
from mjxbench.vla.variants import (
    VARIANT_NAMES,
    TokenActionHead,
    action_to_tokens,
    make_chunked_policy,
    make_policy_params,
    make_variant,
    tokens_to_action,
    variant_horizons,
)

TINY = dict(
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


def random_cond(rng, cfg, n):
    return {k: rng.normal(size=(n, d)).astype(np.float32) for k, d in cfg.feature_dims.items()}


def zero_cond(cfg, n):
    """Uninformative conditioning that a test then writes its signal into."""
    return {k: np.zeros((n, d), np.float32) for k, d in cfg.feature_dims.items()}


def fit(loss_fn, params, data, steps, lr, key, batch_size=64):
    """Adam (cosine-decayed lr) on minibatches of a fixed in-memory dataset, in one scan.

    The dataset is built in numpy so that the compiled program holds only the training step.
    Returns the params and the per-step loss curve.
    """
    # flatten: one Adam update over a single vector compiles much faster than per-leaf updates.
    opt = optax.flatten(optax.adam(optax.cosine_decay_schedule(lr, steps, alpha=0.1)))
    size = len(data["actions"])

    def run(params, data, keys):
        def step(carry, k):
            p, s = carry
            kb, kl = jax.random.split(k)
            batch = jax.tree.map(lambda x: x[jax.random.randint(kb, (batch_size,), 0, size)], data)
            (loss, _), g = jax.value_and_grad(loss_fn, has_aux=True)(p, batch, kl)
            u, s = opt.update(g, s, p)
            return (optax.apply_updates(p, u), s), loss

        return jax.lax.scan(step, (params, opt.init(params)), keys)

    (params, _), losses = jax.jit(run)(params, data, jax.random.split(key, steps))
    return params, np.asarray(losses)


# --- a 2-mode conditional distribution: bit 0 -> one chunk, bit 1 -> +/-0.6 with equal odds ---
MIX_CFG = FlowHeadConfig(**TINY)
MEAN0 = np.linspace(-0.5, 0.5, MIX_CFG.horizon * MIX_CFG.action_dim).reshape(MIX_CFG.horizon, -1)
MODE = 0.6
NOISE = 0.05


def mixture_cond(bit):
    cond = zero_cond(MIX_CFG, len(bit))
    cond["instruction"][:, 0] = 2.0 * bit - 1.0
    return cond


def mixture_data(rng, n):
    bit = rng.integers(0, 2, n)
    sign = rng.choice([-1.0, 1.0], n)
    mean = np.where(bit[:, None, None] > 0, sign[:, None, None] * MODE, MEAN0)
    actions = (mean + NOISE * rng.normal(size=(n, *MEAN0.shape))).astype(np.float32)
    return {"cond": mixture_cond(bit), "actions": actions}


@pytest.fixture(scope="module")
def mixture_model():
    params = init_flow_head(MIX_CFG, jax.random.key(0))
    loss = lambda p, b, k: flow_matching_loss(p, MIX_CFG, b, k)  # noqa: E731
    return fit(loss, params, mixture_data(np.random.default_rng(0), 4096), 1000, 3e-3, jax.random.key(1))


def test_default_head_is_about_one_million_params():
    cfg = FlowHeadConfig()
    shapes = jax.eval_shape(lambda k: init_flow_head(cfg, k), jax.random.key(0))
    count = sum(x.size for x in jax.tree.leaves(shapes))
    assert 0.7e6 < count < 1.3e6, count
    assert (cfg.horizon, cfg.action_dim, cfg.num_steps) == (50, 7, 10)


def test_bad_config_and_cond_raise_clear_errors():
    with pytest.raises(ValueError, match="width=30"):
        FlowHeadConfig(width=30, num_heads=4)
    with pytest.raises(ValueError, match="num_phases=1"):
        FlowHeadConfig(num_phases=1)
    cond = random_cond(np.random.default_rng(2), MIX_CFG, 2)
    with pytest.raises(ValueError, match="wrist_image"):
        check_cond(MIX_CFG, {k: v for k, v in cond.items() if k != "wrist_image"})
    with pytest.raises(ValueError, match=r"conditioning\['state'\].*expected \(2, 3\)"):
        check_cond(MIX_CFG, {**cond, "state": jnp.zeros((2, 5))})
    assert check_cond(MIX_CFG, cond) == (2,)


def test_flow_matching_loss_falls_in_200_adam_steps(mixture_model):
    _, losses = mixture_model
    assert np.all(np.isfinite(losses))
    assert losses[180:200].mean() < 0.5 * losses[:20].mean(), (losses[:20].mean(), losses[180:200].mean())


def test_ten_euler_steps_reproduce_the_conditional_distribution(mixture_model):
    params, _ = mixture_model
    n = 512
    sample = jax.jit(lambda c, k: sample_actions(params, MIX_CFG, c, k))
    a0 = np.asarray(sample(mixture_cond(np.zeros(n)), jax.random.key(3)))
    a1 = np.asarray(sample(mixture_cond(np.ones(n)), jax.random.key(5)))
    assert a0.shape == (n, MIX_CFG.horizon, MIX_CFG.action_dim)
    # Unimodal case: the chunk's mean and a spread near the data's 0.05.
    np.testing.assert_allclose(a0.mean(0), MEAN0, atol=0.06)
    assert a0.std(0).max() < 0.15
    # Bimodal case: both modes, in equal measure, and few samples stranded between them.
    chunk_mean = a1.mean((1, 2))
    assert 0.35 < np.mean(chunk_mean > 0) < 0.65
    dist = np.abs(a1 - np.sign(chunk_mean)[:, None, None] * MODE).mean((1, 2))
    assert np.mean(dist < 0.15) > 0.9
    assert np.mean(np.abs(chunk_mean) < 0.3) < 0.05


def test_zero_sample_noise_gives_one_chunk_per_observation(mixture_model):
    """FlowHeadConfig.sample_noise = 0 integrates from the zero chunk: every key gives the same chunk,
    where the trained distribution (sample_noise = 1) spreads over the data's noise."""
    params, _ = mixture_model
    cond = mixture_cond(np.zeros(64))
    still = dataclasses.replace(MIX_CFG, sample_noise=0.0)
    draw = lambda cfg, seed: np.asarray(sample_actions(params, cfg, cond, jax.random.key(seed)))  # noqa: E731
    np.testing.assert_array_equal(draw(still, 3), draw(still, 4))
    assert draw(MIX_CFG, 3).std(0).max() > 10 * draw(still, 3).std(0).max()
    np.testing.assert_allclose(draw(still, 3).mean(0), MEAN0, atol=0.06)
    with pytest.raises(ValueError, match="sample_noise=-0.5"):
        FlowHeadConfig(sample_noise=-0.5)


def test_sample_shapes_and_num_steps():
    params = jax.eval_shape(lambda k: init_flow_head(MIX_CFG, k), jax.random.key(0))
    cond = random_cond(np.random.default_rng(3), MIX_CFG, 3)
    single = {k: v[0] for k, v in cond.items()}
    shape = lambda c, n=None: (
        jax.eval_shape(  # noqa: E731
            lambda p, k: sample_actions(p, MIX_CFG, c, k, n), params, jax.random.key(2)
        ).shape
    )
    assert shape(single) == (4, 2)
    assert shape(cond, 3) == (3, 4, 2)
    with pytest.raises(ValueError, match="num_steps=0"):
        shape(cond, 0)


def test_time_follows_beta_1p5_1():
    t = np.asarray(sample_time(jax.random.key(0), (200_000,)))
    assert t.min() >= 0.001 and t.max() <= 1.0
    s = np.sort((t - 0.001) / 0.999)
    # Kolmogorov-Smirnov distance to the Beta(1.5, 1) CDF s^1.5 (5-sigma bound ~ 0.004).
    ks = np.max(np.abs(s**1.5 - np.arange(1, s.size + 1) / s.size))
    assert ks < 0.004, ks


def test_normalizer_quantile_and_mean_std():
    x = np.random.default_rng(0).normal([1.0, -2.0, 0.0], [2.0, 0.5, 0.0], size=(10_000, 3))
    q = Normalizer.fit(x, "quantile")
    lo, hi = np.quantile(x, [0.01, 0.99], axis=0)
    np.testing.assert_allclose(q.normalize(lo)[:2], -1.0, atol=1e-5)
    np.testing.assert_allclose(q.normalize(hi)[:2], 1.0, atol=1e-5)
    assert np.all(np.isfinite(q.normalize(x)))  # the constant third dimension
    m = Normalizer.fit(x, "mean_std")
    z = np.asarray(m.normalize(x))
    np.testing.assert_allclose(z[:, :2].mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(z[:, :2].std(0), 1.0, atol=1e-4)
    np.testing.assert_allclose(m.unnormalize(z), x, atol=1e-4)
    with pytest.raises(ValueError, match="stat='minmax'"):
        Normalizer.fit(x, "minmax")
    raw = {"cond": {"state": jnp.asarray(x[:5]), "prev_action": jnp.asarray(x[:5])}, "actions": jnp.asarray(x[:5])}
    out = normalize_batch(raw, m, q)
    np.testing.assert_allclose(out["cond"]["state"], m.normalize(x[:5]), rtol=1e-6)
    np.testing.assert_allclose(out["actions"], q.normalize(x[:5]), rtol=1e-6)


# --- variants ---


def test_make_variant_names_and_overrides():
    with pytest.raises(ValueError, match=r"'pi1'.*\['pi0', 'pi05', 'openvla'\]"):
        make_variant("pi1")
    with pytest.raises(ValueError, match="unknown overrides \\['widht'\\]"):
        make_variant("pi0", widht=64)
    with pytest.raises(ValueError, match="num_phases=3"):
        make_variant("pi0", num_phases=3)
    with pytest.raises(ValueError, match="horizon=5"):
        make_variant("openvla", horizon=5)
    with pytest.raises(ValueError, match="num_phases >= 2"):
        make_variant("pi05", num_phases=0)
    assert "wrist_image" not in make_variant("openvla").config.feature_dims
    assert make_variant("pi05").config.num_phases == 5
    assert make_variant("openvla", num_bins=64).num_bins == 64
    # Every setting a sweep asks for must build: openvla's fixed horizon is not swept.
    settings = variant_horizons(VARIANT_NAMES, (10, 50))
    assert settings == [("pi0", 10), ("pi0", 50), ("pi05", 10), ("pi05", 50), ("openvla", 1)]
    assert all(make_variant(name, horizon=horizon).config.horizon == horizon for name, horizon in settings)


@pytest.mark.parametrize("name", ["pi0", "pi05", "openvla"])
def test_every_variant_has_the_common_interface(name):
    # Shapes only (abstract evaluation): the training tests below exercise the numbers.
    v = make_variant(name, **{k: val for k, val in TINY.items() if not (name == "openvla" and k == "horizon")})
    params = jax.eval_shape(v.init, jax.random.key(0))
    cond = random_cond(np.random.default_rng(4), v.config, 2)
    if v.config.num_phases:
        cond["phase"] = np.array([0, 3])
    batch = {"cond": cond, "actions": np.zeros((2, v.config.horizon, v.config.action_dim), np.float32)}
    loss, metrics = jax.eval_shape(v.loss, params, batch, jax.random.key(2))
    assert loss.shape == () and "loss" in metrics
    single = {k: x[0] for k, x in cond.items() if k != "phase"}
    chunk = jax.eval_shape(v.predict_chunk, params, single, jax.random.key(3))
    assert chunk.shape == (v.config.horizon, v.config.action_dim)


def test_openvla_bins_round_trip():
    bins = 256
    x = jnp.linspace(-1.0, 1.0, 10_001)
    tokens = action_to_tokens(x, bins)
    assert int(tokens.min()) == 0 and int(tokens.max()) == bins - 1
    assert float(jnp.max(jnp.abs(tokens_to_action(tokens, bins) - x))) <= 1.0 / bins + 1e-6
    centres = tokens_to_action(jnp.arange(bins), bins)
    np.testing.assert_array_equal(action_to_tokens(centres, bins), np.arange(bins))
    np.testing.assert_array_equal(action_to_tokens(jnp.array([-3.0, 3.0]), bins), [0, bins - 1])


def test_openvla_decoder_is_causal_over_dimensions():
    v = make_variant("openvla", **{k: val for k, val in TINY.items() if k != "horizon"})
    params = v.init(jax.random.key(0))
    cond = random_cond(np.random.default_rng(5), v.config, 1)
    module = TokenActionHead(v.config, v.num_bins)
    logits_a = module.apply({"params": params}, cond, jnp.array([[256, 7]]))
    logits_b = module.apply({"params": params}, cond, jnp.array([[256, 200]]))
    np.testing.assert_array_equal(logits_a[:, 0], logits_b[:, 0])
    assert not np.allclose(logits_a[:, 1], logits_b[:, 1])


def test_openvla_learns_a_deterministic_action_and_argmax_decodes_it():
    v = make_variant("openvla", **{k: val for k, val in TINY.items() if k != "horizon"})
    targets = np.array([[-0.7, 0.2], [0.5, -0.33]], np.float32)

    def data(rng, n):
        bit = rng.integers(0, 2, n)
        cond = zero_cond(v.config, n)
        cond["instruction"][:, 0] = 2.0 * bit - 1.0
        return {"cond": cond, "actions": targets[bit][:, None, :]}

    train = data(np.random.default_rng(6), 1024)
    params, losses = fit(v.loss, v.init(jax.random.key(0)), train, 300, 3e-3, jax.random.key(1))
    assert losses[-10:].mean() < 0.2 * losses[:10].mean()
    test = data(np.random.default_rng(7), 256)
    chunk = jax.jit(v.predict_chunk)(params, test["cond"], None)
    np.testing.assert_allclose(chunk, test["actions"], atol=1.0 / v.num_bins + 1e-6)


PHASE_VALUE = np.array([-0.5, 0.0, 0.5], np.float32)


def separable_phase_data(cfg, rng, n):
    """Three phases readable from proprioception only (e.g. "is the panel attached"), each with its
    own constant chunk."""
    phase = rng.integers(0, 3, n)
    cond = zero_cond(cfg, n)
    cond["state"][:, 0] = phase - 1.0 + 0.1 * rng.normal(size=n)
    cond["phase"] = phase.astype(np.int32)
    noise = 0.02 * rng.normal(size=(n, 4, 2))
    return {"cond": cond, "actions": (PHASE_VALUE[phase][:, None, None] + noise).astype(np.float32)}


def assert_chunks_follow_the_phase(v, params, test):
    """The chunk follows the phase the head itself inferred ("phase" is withheld)."""
    phase = test["cond"]["phase"]
    infer_cond = {k: x for k, x in test["cond"].items() if k != "phase"}
    chunk_mean = np.asarray(jax.jit(v.predict_chunk)(params, infer_cond, jax.random.key(8)).mean((1, 2)))
    assert np.mean(np.abs(chunk_mean - PHASE_VALUE[phase]) < 0.1) > 0.95
    for p in range(3):
        assert abs(chunk_mean[phase == p].mean() - PHASE_VALUE[p]) < 0.05


def test_pi05_phase_classifier_head_learns_a_separable_phase_and_acts_on_it():
    v = make_variant("pi05", num_phases=3, subtasks=(), knowledge_insulation=False, **TINY)  # the stored form
    assert not v.config.subtasks and "phase_out" in jax.eval_shape(v.init, jax.random.key(0))
    train = separable_phase_data(v.config, np.random.default_rng(8), 2048)
    params, losses = fit(v.loss, v.init(jax.random.key(0)), train, 400, 3e-3, jax.random.key(1))
    assert losses[-20:].mean() < 0.3 * losses[:20].mean()
    test = separable_phase_data(v.config, np.random.default_rng(9), 256)
    logits = jax.jit(predict_phase, static_argnums=1)(params, v.config, test["cond"])
    assert np.mean(np.argmax(logits, -1) == test["cond"]["phase"]) > 0.95
    assert_chunks_follow_the_phase(v, params, test)


SUBTASKS3 = SUBTASKS[:3]


def test_subtask_texts_are_spelled_in_the_minilm_vocabulary():
    vocab = subtask_vocabulary(SUBTASKS3)
    tokenizer = load_minilm().tokenizer
    for row, text in enumerate(SUBTASKS3):
        spelled = tokenizer.encode(text).ids  # [CLS] words [SEP]
        full = np.concatenate([vocab["inputs"][row, :1], vocab["targets"][row]])
        assert vocab["ids"][full][: len(spelled)].tolist() == spelled
        assert not vocab["ids"][full][len(spelled):].any()  # [PAD] after [SEP]
        np.testing.assert_array_equal(vocab["inputs"][row, 1:], vocab["targets"][row, :-1])  # shifted by one
    words = np.asarray(load_minilm().variables["params"]["word"]["embedding"])
    np.testing.assert_array_equal(vocab["embed"], words[vocab["ids"]])
    cfg = make_variant("pi05", num_phases=3, subtasks=SUBTASKS3, **TINY).config
    assert decode_subtask(cfg, vocab["inputs"]) == list(SUBTASKS3)


@pytest.fixture(scope="module")
def pi05_batch():
    v = make_variant("pi05", num_phases=3, subtasks=SUBTASKS3, **TINY)
    return v, separable_phase_data(v.config, np.random.default_rng(10), 16)


@pytest.mark.parametrize("insulated", [True, False])
def test_pi05_knowledge_insulation_keeps_the_flow_gradient_out_of_the_trunk(pi05_batch, insulated):
    base, batch = pi05_batch
    v = make_variant("pi05", num_phases=3, subtasks=SUBTASKS3, knowledge_insulation=insulated, **TINY)
    assert v.config.subtasks == SUBTASKS3 and v.config.knowledge_insulation == insulated
    params = v.init(jax.random.key(0))
    norms = {}
    for term in ("flow_mse", "subtask_ce"):
        grads = jax.grad(lambda p, t=term: v.loss(p, batch, jax.random.key(1))[1][t])(params)
        norms[term] = {name: float(optax.tree.norm(g)) for name, g in grads.items()}
    # The shared trunk: the observation encoder, the subtask token embedding and the transformer.
    trunk = ("encoder", "subtask_in", "subtask_pos", "trunk")
    expert = ("action_in", "action_time_in", "action_time_out", "action_pos", "expert", "action_out")
    assert set(trunk + expert + ("subtask_out", "subtask_bias")) == set(params)
    assert all(norms["subtask_ce"][name] > 0 for name in trunk)
    assert all(norms["subtask_ce"][name] == 0 for name in expert)  # the trunk never reads the expert
    assert all(norms["flow_mse"][name] > 0 for name in expert)
    if insulated:
        assert all(norms["flow_mse"][name] == 0 for name in trunk), norms["flow_mse"]
    else:  # without insulation the same gradient does reach the trunk: the assertion above can fail
        assert all(norms["flow_mse"][name] > 0 for name in trunk)


def test_pi05_reasons_in_text_then_acts_on_it():
    v = make_variant("pi05", num_phases=3, subtasks=SUBTASKS3, **TINY)
    train = separable_phase_data(v.config, np.random.default_rng(8), 2048)
    params, losses = fit(v.loss, v.init(jax.random.key(0)), train, 400, 3e-3, jax.random.key(1))
    assert losses[-20:].mean() < 0.3 * losses[:20].mean()
    test = separable_phase_data(v.config, np.random.default_rng(9), 256)
    phase = test["cond"]["phase"]
    infer_cond = {k: x for k, x in test["cond"].items() if k != "phase"}
    tokens, decoded_phase = jax.jit(predict_subtask, static_argnums=1)(params, v.config, infer_cond)
    assert np.mean(np.asarray(decoded_phase) == phase) > 0.95
    texts = decode_subtask(v.config, tokens)
    assert np.mean([t == SUBTASKS3[p] for t, p in zip(texts, phase, strict=True)]) > 0.95
    assert_chunks_follow_the_phase(v, params, test)


def test_stored_configs_without_the_new_fields_restore_as_they_were_trained():
    # A pi05 written before subtask text existed: its config has no subtasks / knowledge_insulation.
    old = {k: val for k, val in dataclasses.asdict(make_variant("pi05", subtasks=(), knowledge_insulation=False).config)
           .items() if k not in ("subtasks", "knowledge_insulation")}
    restored = variant_from_spec({"name": "pi05", "config": old})
    assert restored.config.num_phases == 5 and not restored.config.subtasks and not restored.config.knowledge_insulation
    assert "phase_out" in jax.eval_shape(restored.init, jax.random.key(0))  # the phase classifier it was trained with
    # Today's pi05 round-trips through JSON (its subtask texts come back as a list).
    for name in VARIANT_NAMES:
        v = make_variant(name)
        again = variant_from_spec(json.loads(json.dumps(variant_spec(v))))
        assert type(again) is type(v) and again.config == v.config
    assert make_variant("pi05").config.subtasks == SUBTASKS and make_variant("pi05").config.knowledge_insulation
    with pytest.raises(ValueError, match="subtasks has 5 texts but num_phases=3"):
        make_variant("pi05", num_phases=3)
    with pytest.raises(ValueError, match="knowledge_insulation needs subtasks"):
        make_variant("pi05", subtasks=())
    with pytest.raises(ValueError, match="subtasks=.*changes what the variant is"):
        make_variant("pi0", subtasks=SUBTASKS)
    # A policy stored before lockstep replanning existed replays the program it was recorded with.
    assert not lockstep({"replan_every": 5}) and lockstep({"replan_every": 5, "lockstep": True})


def test_chunked_policy_replans_exactly_every_k_steps_under_scan():
    v = make_variant("pi0", **TINY)
    norm_s = Normalizer(center=jnp.array([1.0, 2.0, 3.0]), scale=jnp.array([2.0, 2.0, 2.0]))
    norm_a = Normalizer(center=jnp.array([0.0, 0.5]), scale=jnp.array([2.0, 0.5]))  # quantiles [-2, 0] .. [2, 1]
    pp = make_policy_params(v, v.init(jax.random.key(0)), norm_s, norm_a)
    k, steps = 3, 10
    policy_fn, init_carry = make_chunked_policy(v, replan_every=k)
    obs = {key: x[0] for key, x in random_cond(np.random.default_rng(5), v.config, 1).items()}

    def step(carry, key):
        action, new = policy_fn(pp, obs, carry, key)
        return new, (action, new["chunk"], carry["prev_action"])

    keys = jax.random.split(jax.random.key(2), steps)
    _, (actions, chunks, prev) = jax.jit(lambda c: jax.lax.scan(step, c, keys))(init_carry())
    changed = [not np.array_equal(chunks[t], chunks[t - 1]) for t in range(1, steps)]
    assert changed == [t % k == 0 for t in range(1, steps)]
    offsets = np.arange(steps) % k
    np.testing.assert_allclose(actions, norm_a.unnormalize(chunks[np.arange(steps), offsets]), rtol=1e-6)
    np.testing.assert_array_equal(prev[1:], actions[:-1])  # the previous action is fed back
    # A lockstep batch (one real branch) and vmap over environments both trace.
    batched = {key: np.stack([x, x]) for key, x in obs.items()}
    a, c = jax.eval_shape(policy_fn, pp, batched, init_carry((2,)), keys[0])
    assert a.shape == (2, 2) and c["chunk"].shape == (2, 4, 2) and c["step"].shape == ()
    carries = jax.vmap(lambda _: init_carry())(jnp.arange(2))
    vmapped = jax.vmap(policy_fn, in_axes=(None, 0, 0, None))
    a, c = jax.eval_shape(vmapped, pp, batched, carries, keys[0])
    assert a.shape == (2, 2) and c["step"].shape == (2,)
    with pytest.raises(ValueError, match="replan_every=5"):
        make_chunked_policy(v, replan_every=5)
    with pytest.raises(ValueError, match="wrist_image"):
        policy_fn(pp, {key: x for key, x in obs.items() if key != "wrist_image"}, init_carry(), keys[0])


# --- the action expert's state path: a chunk that is a steep function of a small state change ---
STATE_GAIN = 4.0  # normalised action per normalised state: a cm of cup motion against a metre-wide range


def state_driven_data(cfg, rng, n):
    """Actions = +/- STATE_GAIN x state[0 / 1] over the whole chunk; every other input is noise."""
    cond = random_cond(rng, cfg, n)
    cond["state"] = rng.uniform(-0.15, 0.15, (n, cfg.state_dim)).astype(np.float32)
    first = np.stack([STATE_GAIN * cond["state"][:, 0], -STATE_GAIN * cond["state"][:, 1]], -1)
    return {"cond": cond, "actions": np.repeat(first[:, None, :], cfg.horizon, 1).astype(np.float32)}


@pytest.mark.parametrize("octaves", [0, 4])
def test_expert_state_path_head_follows_its_state_input(octaves):
    v = make_variant("pi0", **TINY, state_path="expert", state_octaves=octaves)
    assert {"state_in", "state_out"} <= set(v.init(jax.random.key(0)))
    rng = np.random.default_rng(7)
    params, _ = fit(v.loss, v.init(jax.random.key(0)), state_driven_data(v.config, rng, 4096), 600, 3e-3,
                    jax.random.key(1))
    # Move only the state of fixed distractor inputs: the predicted first action must follow its slope.
    cond = random_cond(rng, v.config, 64)
    s = np.linspace(-0.1, 0.1, 64).astype(np.float32)
    cond["state"] = np.stack([s, -s, np.zeros_like(s)], -1)
    first = np.mean([np.asarray(v.predict_chunk(params, cond, jax.random.key(k))[:, 0]) for k in range(4)], 0)
    slopes = np.polyfit(s, first, 1)[0]
    np.testing.assert_allclose(slopes, [STATE_GAIN, STATE_GAIN], rtol=0.25)



def test_image_grid_head_reads_which_cell_holds_what():
    """image_grid=2: a camera is 4 tokens, one shared projection plus an embedding per cell, so moving
    features between cells changes the chunk; without the cell embeddings attention over the prefix is
    blind to the order. A pooled (one-vector) image is refused with the setting that expects it."""
    cfg = FlowHeadConfig(**TINY, image_grid=2)
    assert cfg.feature_shapes["agent_image"] == (4, 8) and cfg.feature_shapes["state"] == (3,)
    params = init_flow_head(cfg, jax.random.PRNGKey(0))
    assert params["encoder"]["cells_agent_image"].shape == (4, 32)
    assert not any(k.startswith("cells_") for k in init_flow_head(FlowHeadConfig(**TINY), jax.random.PRNGKey(0))["encoder"])
    rng = np.random.default_rng(0)
    cond = {k: rng.normal(size=(2, *shape)).astype(np.float32) for k, shape in cfg.feature_shapes.items()}
    swapped = {**cond, "agent_image": cond["agent_image"][:, ::-1]}
    key = jax.random.PRNGKey(1)
    chunk = sample_actions(params, cfg, cond, key)
    assert chunk.shape == (2, 4, 2)
    assert np.abs(chunk - sample_actions(params, cfg, swapped, key)).max() > 1e-3
    blind = {**params, "encoder": {k: jnp.zeros_like(v) if k.startswith("cells_") else v
                                   for k, v in params["encoder"].items()}}
    np.testing.assert_allclose(sample_actions(blind, cfg, cond, key), sample_actions(blind, cfg, swapped, key), atol=1e-5)
    with pytest.raises(ValueError, match=r"conditioning\['agent_image'\].*expected \(2, 4, 8\).*image_grid=2"):
        check_cond(cfg, {**cond, "agent_image": cond["agent_image"].mean(1)})
    with pytest.raises(ValueError, match="image_grid=0"):
        FlowHeadConfig(image_grid=0)


def test_state_path_config_is_checked_and_old_heads_keep_their_parameters():
    with pytest.raises(ValueError, match="state_path='wrist'"):
        FlowHeadConfig(state_path="wrist")
    with pytest.raises(ValueError, match="state_octaves=4 .*set state_path='expert'"):
        FlowHeadConfig(state_octaves=4)
    with pytest.raises(ValueError, match="state_path=.*changes what the variant is"):
        make_variant("openvla", state_path="expert")
    # A config stored without the fields is the prefix-token head it was trained as: no new weights.
    old = {k: val for k, val in dataclasses.asdict(make_variant("pi05").config).items()
           if k not in ("state_path", "state_octaves")}
    restored = variant_from_spec({"name": "pi05", "config": old})
    assert restored.config.state_path == "prefix"
    assert "state_in" not in jax.eval_shape(restored.init, jax.random.key(0))
