"""The policy server: an episode driven over the websocket equals the in-process policy; bad requests are refused."""

import jax
import msgpack
import numpy as np
import pytest

from mjxbench.demos.expert import make_expert
from mjxbench.envs import make
from mjxbench.serving import Client, PolicyServer, ServerError, env_obs_spec, packb, unpackb

EPISODE = 12


@pytest.fixture(scope="module")
def setup():
    env = make("desk", episode_steps=EPISODE)
    policy = make_expert(env)  # keeps its phase in the carry: a test of the per-connection state
    server = PolicyServer(policy, None, env_obs_spec(env), metadata={"scene": "desk"}, seed=3, port=0)
    with server.running(timeout=120) as uri:
        yield env, policy, uri


def test_served_episode_equals_in_process_policy(setup):
    env, policy, uri = setup
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    init, apply = jax.jit(policy.init), jax.jit(policy.apply)
    key = jax.random.PRNGKey(3)  # the server's seed: request t uses fold_in(key, t)
    with Client(uri, timeout=120) as client:
        meta = client.metadata
        assert meta["scene"] == "desk" and meta["action_shape"] == [7] and meta["action_chunk"] == 1
        assert meta["obs_spec"]["state"] == {"shape": [list(env.observation_size["state"])[0]], "dtype": "float32"}
        for episode in range(2):  # the second episode must start from a fresh carry
            client.episode_start()
            state = reset(jax.random.PRNGKey(episode))
            carry = init(None, state.obs, key)
            for t in range(EPISODE):
                reply = client.infer(jax.device_get(state.obs))
                expected, carry = apply(None, state.obs, carry, jax.random.fold_in(key, t))
                assert reply["actions"].shape == (1, 7) and reply["actions"].dtype == np.float32
                np.testing.assert_array_equal(reply["actions"][0], np.asarray(expected))
                state = step(state, reply["actions"][0])
            assert bool(state.done)


def test_malformed_requests_get_errors_and_the_server_keeps_serving(setup):
    env, _, uri = setup
    good = jax.device_get(jax.jit(env.reset)(jax.random.PRNGKey(0)).obs)
    bad = {
        "missing keys \\['force'\\]": {k: v for k, v in good.items() if k != "force"},
        "missing keys \\['force'\\] \\(the request has keys \\['forces'\\]": {
            **{k: v for k, v in good.items() if k != "force"}, "forces": good["force"]},
        f"'joints' is float32\\[3\\], expected float32\\[{good['joints'].size}\\]": {**good, "joints": good["joints"][:3]},
        "'ee' is float64\\[7\\], expected float32\\[7\\]": {**good, "ee": good["ee"].astype(np.float64)},
    }
    with Client(uri, timeout=120) as client:
        for message, request in bad.items():
            with pytest.raises(ServerError, match=message):
                client.infer(request)
        client._ws.send(b"\xc1 not msgpack")
        assert client._ws.recv(timeout=60).startswith("bad request: undecodable request")
        assert client.infer(good)["actions"].shape == (1, 7)
        assert client.infer({**good, "prompt": np.str_("install the panel")})["actions"].shape == (1, 7)


def test_wire_format_is_openpi_msgpack_numpy():
    array = np.arange(6, dtype=np.float32).reshape(2, 3)
    raw = msgpack.unpackb(packb({"a": array}), raw=False)
    assert raw["a"] == {b"__ndarray__": True, b"data": array.tobytes(), b"dtype": "<f4", b"shape": [2, 3]}
    back = unpackb(packb({"a": array, "b": np.int32(4)}))
    np.testing.assert_array_equal(back["a"], array)
    assert back["b"] == 4 and back["b"].dtype == np.int32
    with pytest.raises(ValueError, match="refusing an array of dtype object"):
        unpackb(packb({"a": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}}))
