"""lockstep_cond: exact per-element results under vmap, and the expensive branch runs only when needed."""

import mjxbench  # noqa: F401  (XLA flags before JAX starts)

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxbench.lockstep import lockstep_cond


def _branches(seen):
    def expensive(scale, x, step):
        jax.debug.callback(lambda s: seen.append(np.asarray(s).tolist()), step)
        return x * scale + 1.0

    def cheap(scale, x, step):
        return x

    return expensive, cheap


@pytest.mark.parametrize("nested", [False, True])
def test_under_vmap_the_true_branch_runs_only_on_lockstep_steps(nested):
    seen = []
    expensive, cheap = _branches(seen)
    k, steps, batch = 3, 10, 4

    def one(x, step):
        return lockstep_cond(step % k == 0, expensive, cheap, 2.0, x, step)

    def rollouts(x, t):
        return jax.vmap(one)(x, jnp.full((batch,), t))

    def run(x):
        def body(x, t):
            if nested:  # e.g. heads around rollouts: vmap of a program that vmaps inside
                return jax.vmap(rollouts)(x, jnp.full((2,), t)), None
            return rollouts(x, t), None

        return jax.lax.scan(body, x, jnp.arange(steps))[0]

    out = jax.jit(run)(jnp.ones((2, batch, 2) if nested else (batch, 2)))
    jax.effects_barrier()
    ran = sorted({s for row in seen for s in np.ravel(row).tolist()})
    assert ran == [0, 3, 6, 9]  # a select would have run it at every step
    expected = np.ones((2, batch, 2) if nested else (batch, 2))
    for t in range(steps):
        expected = expected * 2.0 + 1.0 if t % k == 0 else expected
    np.testing.assert_allclose(out, expected)


def test_mixed_predicates_are_exact_per_element_and_unbatched_is_a_plain_cond():
    seen = []
    expensive, cheap = _branches(seen)
    x = jnp.arange(8.0).reshape(4, 2)
    step = jnp.array([0, 1, 3, 4])
    pred = step % 3 == 0
    out = jax.jit(jax.vmap(lambda x, s, p: lockstep_cond(p, expensive, cheap, 2.0, x, s)))(x, step, pred)
    np.testing.assert_allclose(out, np.where(np.asarray(pred)[:, None], x * 2.0 + 1.0, x))
    # An unbatched predicate with batched operands, and no vmap at all.
    out = jax.vmap(lambda x: lockstep_cond(jnp.array(False), expensive, cheap, 2.0, x, 0))(x)
    np.testing.assert_array_equal(out, x)
    np.testing.assert_allclose(lockstep_cond(jnp.array(True), expensive, cheap, 2.0, x, 0), x * 2.0 + 1.0)
