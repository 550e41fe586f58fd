"""Stored traced programs (mjxbench.programs): found again only for the same identity and inputs."""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxbench import programs
from mjxbench.demos.expert import ExpertConfig, make_expert
from mjxbench.envs import make
from mjxbench.policies import noop_policy, random_policy, switch_policy


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.setattr(programs, "store_dir", lambda: tmp_path)
    return tmp_path


def affine(x, y):
    return {"sum": x * 2.0 + y, "n": jnp.sum(y > 0)}


def test_fingerprint_follows_content():
    @dataclasses.dataclass(frozen=True)
    class Cfg:
        gain: float = 1.0
        table: tuple = (1, 2)

    assert programs.fingerprint(Cfg()) == programs.fingerprint(Cfg())
    assert programs.fingerprint(Cfg()) != programs.fingerprint(Cfg(gain=1.5))
    a = np.arange(2000.0)
    b = a.copy()
    b[1500] += 1  # past what an array's repr would show
    assert programs.fingerprint(a) != programs.fingerprint(b)
    with pytest.raises(TypeError, match="cannot describe"):
        programs.fingerprint(lambda: 0)


def test_stored_program_is_reused_and_gives_the_same_outputs(store):
    x, y = jnp.ones(3), jnp.arange(3.0)
    first = programs.jit(affine, name="affine", identity="v1")
    out = first(x, y)
    assert first.last_source == "exported" and len(list(store.glob("affine-*.bin"))) == 1
    again = programs.jit(affine, name="affine", identity="v1")
    out2 = again(x, y)
    assert again.last_source == "stored"
    jax.tree_util.tree_map(np.testing.assert_array_equal, out, out2)
    # Another identity or other shapes are other programs.
    programs.jit(affine, name="affine", identity="v2")(x, y)
    programs.jit(affine, name="affine", identity="v1")(jnp.ones(4), jnp.arange(4.0))
    assert len(list(store.glob("affine-*.bin"))) == 3


def test_arguments_of_any_pytree_node(store):
    from mjxbench.learn.normalize import Normalizer

    def scale(norm, x):
        return (x - norm.center) / norm.scale

    norm = Normalizer(jnp.ones(2), jnp.full(2, 2.0))
    out = programs.jit(scale, name="scale", identity="v1")(norm, jnp.arange(2.0))
    again = programs.jit(scale, name="scale", identity="v1")
    np.testing.assert_array_equal(again(norm, jnp.arange(2.0)), out)
    assert again.last_source == "stored"
    np.testing.assert_allclose(out, [-0.5, 0.0])


def test_without_identity_nothing_is_stored(store):
    fn = programs.jit(affine, name="affine", identity=None)
    np.testing.assert_array_equal(fn(jnp.ones(2), jnp.ones(2))["sum"], [3.0, 3.0])
    assert fn.last_source is None and not list(store.iterdir())


def test_corrupt_stored_program_is_traced_again(store):
    programs.jit(affine, name="affine", identity="v1")(jnp.ones(3), jnp.ones(3))
    (path,) = store.glob("affine-*.bin")
    path.write_bytes(b"not a program")
    fn = programs.jit(affine, name="affine", identity="v1")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = fn(jnp.ones(3), jnp.ones(3))
    assert any("could not be read" in str(w.message) for w in caught)
    assert fn.last_source == "exported" and path.stat().st_size > len(b"not a program")
    np.testing.assert_array_equal(out["sum"], [3.0, 3.0, 3.0])


def test_identities_name_env_and_policy_config():
    desk, ground = make("desk"), make("ground")
    assert desk.identity == make("desk").identity
    assert desk.identity != ground.identity
    assert desk.identity != make("desk", perturbation="none").identity
    assert desk.identity != make("desk", action_space="joint_delta").identity
    assert make_expert(desk).identity == make_expert(make("desk")).identity
    assert make_expert(desk).identity != make_expert(desk, dataclasses.replace(ExpertConfig(), action_noise=0.3)).identity
    assert make_expert(desk).identity != make_expert(ground).identity
    both = switch_policy(make_expert(desk), noop_policy(desk))
    assert both.identity is not None and both.identity != switch_policy(noop_policy(desk), make_expert(desk)).identity
    # A policy that cannot say what it closes over makes the whole switch unknown.
    assert switch_policy(random_policy(desk)._replace(identity=None), noop_policy(desk)).identity is None
