"""The simulated operator: each habit does what it says on constructed inputs; with none, it is the
interface-quantised expert on the real desk scene; it drives the keyboard/slider interfaces' actions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxbench.commands import collect_demos
from mjxbench.demos import operator as op
from mjxbench.demos.collect import CollectConfig
from mjxbench.demos.dataset import Dataset
from mjxbench.demos.expert import intended_action, make_expert
from mjxbench.demos.teleop import DEFAULT_KEYS, KeyboardEEInterface
from mjxbench.envs import controllers as ctl
from mjxbench.envs import make
from mjxbench.envs.placements import placement_keys

AXES = 3


def run_hands(config: op.OperatorConfig, motions, suction=None, hands=None, seed=0):
    """Feed intentions (T, AXES) [+ suction (T,)] through hands_step; -> (commands (T, AXES+1), priorities)."""
    motions = jnp.asarray(motions, jnp.float32)
    suction = jnp.zeros(len(motions)) if suction is None else jnp.asarray(suction, jnp.float32)
    intentions = jnp.concatenate([motions, suction[:, None]], axis=1)
    params = config.params()

    def body(h, xs):
        intention, key = xs
        command, priority, h = op.hands_step(params, h, intention, jnp.zeros(()), jnp.ones(()), key)
        return h, (command, priority)

    hands = op.hands_init(AXES, jnp.zeros(())) if hands is None else hands
    keys = jax.random.split(jax.random.PRNGKey(seed), len(motions))
    return jax.tree_util.tree_map(np.asarray, jax.lax.scan(body, hands, (intentions, keys))[1])


def steps(*values):
    """(T, AXES) intentions moving axis 0 by the given values, the other axes still."""
    return np.stack([[v, 0.0, 0.0] for v in values])


def test_delay_shifts_every_intention_by_that_many_steps():
    motions = np.random.default_rng(0).choice([-1.0, 0.0, 1.0], size=(12, AXES))
    suction = (np.arange(12) >= 5).astype(float)
    for delay in (0, 1, 3):
        commands, _ = run_hands(op.OperatorConfig(delay=delay), motions, suction)
        np.testing.assert_array_equal(commands[delay:, :AXES], motions[: 12 - delay])
        np.testing.assert_array_equal(commands[:delay], 0.0)  # nothing held before the first reaction
        np.testing.assert_array_equal(commands[:, AXES], np.concatenate([np.zeros(delay), suction[: 12 - delay]]))


def test_overshoot_holds_a_released_key_for_that_many_extra_steps():
    motions = steps(1, 1, 0, 0, 0, 0, -1, -1, 0, 0, 0)
    commands, priority = run_hands(op.OperatorConfig(overshoot=2, overshoot_prob=1.0), motions)
    np.testing.assert_array_equal(commands[:, 0], [1, 1, 1, 1, 0, 0, -1, -1, -1, -1, 0])
    np.testing.assert_array_equal(priority[:, 0], [0, 0, 1, 1, 0, 0, 0, 0, 1, 1, 0])
    # A reversal overshoots too: the old direction is held before the new one starts.
    commands, _ = run_hands(op.OperatorConfig(overshoot=1, overshoot_prob=1.0), steps(1, 1, -1, -1, -1))
    np.testing.assert_array_equal(commands[:, 0], [1, 1, 1, -1, -1])
    never, _ = run_hands(op.OperatorConfig(overshoot=3, overshoot_prob=0.0), motions)
    np.testing.assert_array_equal(never[:, :AXES], motions)


def test_pause_lets_go_of_every_key_for_its_length_and_keeps_suction():
    motions = np.ones((8, AXES))
    suction = np.ones(8)
    hands = op.hands_init(AXES, jnp.zeros(()))._replace(pause_left=jnp.asarray(3, jnp.int32))
    commands, _ = run_hands(op.OperatorConfig(pause_steps=3), motions, suction, hands=hands)
    np.testing.assert_array_equal(commands[:3, :AXES], 0.0)
    np.testing.assert_array_equal(commands[3:, :AXES], 1.0)
    np.testing.assert_array_equal(commands[:3, AXES], 0.0)  # no suction toggle during a pause (cup state is off)
    np.testing.assert_array_equal(commands[3:, AXES], 1.0)
    always, _ = run_hands(op.OperatorConfig(pause_prob=1.0, pause_steps=4), motions, suction)
    np.testing.assert_array_equal(always[:, :AXES], 0.0)


def test_mistakes_press_one_wrong_key_for_their_length():
    motions = np.zeros((80, AXES))
    commands, priority = run_hands(op.OperatorConfig(mistake_prob=1.0, mistake_steps=4), motions, seed=3)
    pressed = commands[:, :AXES]
    assert np.all(np.count_nonzero(pressed, axis=1) == 1) and set(np.abs(pressed).ravel()) <= {0.0, 1.0}
    np.testing.assert_array_equal(priority.max(axis=1), 2)
    # Each mistake lasts 4 steps: the wrong key changes only at multiples of 4.
    changes = np.flatnonzero(np.any(pressed[1:] != pressed[:-1], axis=1)) + 1
    assert len(changes) > 0 and np.all(changes % 4 == 0)
    # Across many draws both signs and every axis occur.
    assert {int(np.sign(v)) for v in pressed[pressed != 0]} == {-1, 1}
    assert set(np.nonzero(pressed)[1]) == set(range(AXES))


def test_bad_settings_name_the_value():
    for kwargs, word in (({"delay": op.MAX_DELAY + 1}, "delay"), ({"pause_prob": 1.5}, "pause_prob"),
                         ({"overshoot": -1}, "overshoot"), ({"speed": 0.0}, "speed")):
        with pytest.raises(ValueError, match=word):
            op.OperatorConfig(**kwargs)


@pytest.mark.parametrize("motion, speed", [([0.3, -0.06, 0.26, 0.0, -1.0, 0.251], 0.5),  # far: full keys
                                           ([0.03, -0.06, 0.02, 0.0, 0.2, 0.026], 0.05)])  # near: modifier held
def test_keyboard_motion_is_what_the_keyboard_interface_sends(motion, speed):
    cfg = op.OperatorConfig(speed=0.5, fine_speed=0.05)
    keys = np.asarray(op.quantise_keys(jnp.asarray(motion), jnp.float32(cfg.speed), jnp.float32(cfg.fine_speed)))
    assert np.count_nonzero(keys) == 4
    kb = KeyboardEEInterface(speed=speed)
    for name, binding in DEFAULT_KEYS.items():
        if binding != "suction" and np.sign(keys[binding[0]]) == binding[1]:
            kb.press(name)
    kb.press("space")
    np.testing.assert_allclose(np.concatenate([keys, [1.0]]), kb.action(), atol=1e-7)


def test_pending_motion_is_what_was_pressed_in_the_last_delay_steps():
    hands = op.hands_init(AXES, jnp.zeros(()))
    params = op.OperatorConfig(delay=2).params()
    for motion in ([1.0, 0, 0], [1.0, -1, 0], [0, 0, 1.0]):
        _, _, hands = op.hands_step(params, hands, jnp.asarray([*motion, 0.0]), jnp.zeros(()), jnp.ones(()),
                                    jax.random.PRNGKey(0))
    np.testing.assert_array_equal(op.pending(params, hands), [1.0, -1.0, 1.0])  # the last two, not the first
    np.testing.assert_array_equal(op.pending(op.OperatorConfig().params(), hands), 0.0)


@pytest.fixture(scope="module", params=["ee_delta", "joint_delta"])
def lockstep(request):
    """Per step on desk, driven by the ideal operator: its action, the interface-quantised expert's
    and the raw operator's and the expert's on the same observations (2 placements, 120 steps)."""
    env = make("desk", action_space=request.param, perturbation="paper")
    expert_cfg = collect_demos.Args().expert  # action noise and waypoint jitter, as demonstrations are collected
    operator, expert = op.make_operator(env, expert_cfg), make_expert(env, expert_cfg)
    ideal, raw = op.OperatorConfig().params(), op.OperatorConfig(raw=True).params()

    def episode(key):
        k_reset, k_init, k_run = jax.random.split(key, 3)
        state = env.reset(k_reset)
        carries = (operator.init(ideal, state.obs, k_init), operator.init(raw, state.obs, k_init),
                   expert.init(None, state.obs, k_init))

        def body(c, k):
            state, (c_ideal, c_raw, c_expert) = c
            a_ideal, c_ideal = operator.apply(ideal, state.obs, c_ideal, k)
            a_raw, c_raw = operator.apply(raw, state.obs, c_raw, k)
            # The operator hands its expert the first half of its key.
            a_expert, c_expert = expert.apply(None, state.obs, c_expert, jax.random.split(k)[0])
            if env.action_space == ctl.EE_DELTA:
                quantised = jnp.concatenate([op.quantise_keys(a_expert[:6], ideal.speed, ideal.fine_speed), a_expert[6:]])
            else:
                quantised = a_expert
            return (env.step(state, a_ideal), (c_ideal, c_raw, c_expert)), (a_ideal, quantised, a_raw, a_expert)

        return jax.lax.scan(body, (state, carries), jax.random.split(k_run, 120))[1]

    keys = jax.random.split(jax.random.PRNGKey(7), 2)
    return env, jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(episode))(keys))


def test_zero_setting_operator_is_the_interface_quantised_expert(lockstep):
    env, (ideal, quantised, raw, expert) = lockstep
    np.testing.assert_array_equal(ideal, quantised)
    np.testing.assert_allclose(raw, expert, atol=1e-6)  # raw: no quantisation, the expert itself
    n = env.n_joints
    if env.action_space == ctl.EE_DELTA:
        cfg = op.OperatorConfig()  # held keys at the interface's speeds
        assert set(np.abs(ideal[..., :6]).ravel()) == {0.0, np.float32(cfg.speed), np.float32(cfg.fine_speed)}
        assert (ideal[..., 6] > 0).any()  # the suction key was pressed
    else:
        moves = ideal[(ideal >= 1) & (ideal <= 2 * n)]
        assert len(np.unique(moves)) > 3 and (ideal == ctl.suction_on_action(n)).any()


def test_operator_demos_record_the_executed_actions(tmp_path):
    """collect_demos --source operator: the store records the operator's settings, and replaying the
    operator on each stored observation with the collection's keys gives the stored actions."""
    cfg = CollectConfig(batch_size=2, max_steps=150, require=None)
    args = collect_demos.Args(scene="desk", n_demos=2, out=tmp_path / "op", action_space="joint_delta", collect=cfg,
                              source="operator")
    collect_demos.collect_to_store(args)
    ds = Dataset(tmp_path / "op")
    assert ds.config["source"] == "operator" and ds.config["operator"]["delay"] == op.PRESETS["typical"].delay
    env = make("desk", action_space="joint_delta", perturbation="paper")
    operator = op.make_operator(env, args.expert)
    params = args.operator.params()
    apply = jax.jit(operator.apply)
    for i in range(len(ds)):
        ep = ds.load(i, ())
        obs = lambda t, ep=ep: {k: ep[f"obs/{k}"][t] for k in ("force", "joints", "object", "ee", "target", "suction")}  # noqa: E731
        _, k_init, k_run = jax.random.split(placement_keys("demonstration", cfg.seed, np.array([ep.seed]))[0], 3)
        carry = operator.init(params, obs(0), k_init)
        keys = jax.random.split(k_run, cfg.max_steps)
        executed = []
        for t in range(ep.length):
            action, carry = apply(params, obs(t), carry, keys[t])
            executed.append(int(action))
            assert intended_action(carry, action) is action
        np.testing.assert_array_equal(ep["action/joint_delta"], executed)
