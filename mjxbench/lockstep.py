"""A ``lax.cond`` that stays one real branch when ``vmap`` batches its predicate.

The evaluator vmaps a policy over its rollouts, so a receding-horizon policy's "replan now?"
predicate (from its carried step counter) is batched, and ``vmap`` turns ``lax.cond`` into a
select that runs both branches for every rollout at every step: the backbone and the chunk
sampler ran at every control step although the chunk is replaced only every ``replan_every``.
The rollouts of one batch move in lockstep (they start together and step together), so their
predicates agree; :func:`lockstep_cond` then runs the expensive branch only when some element
needs it, over the whole batch, and selects per element, which is exact for any predicates.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap


def _select(pred, on_true, on_false):
    def pick(a, b):
        return jnp.where(pred.reshape(pred.shape + (1,) * (a.ndim - pred.ndim)), a, b)

    return jax.tree.map(pick, on_true, on_false)


def lockstep_cond(pred, true_fn: Callable, false_fn: Callable, *operands):
    """``lax.cond(pred, true_fn, false_fn, *operands)``; under ``vmap`` with a batched ``pred``,
    ``true_fn`` runs (batched) only when ``any(pred)``, otherwise only ``false_fn``.

    Every array either branch reads must be in ``operands`` (a custom_vmap function cannot close
    over a batched value). Not differentiable (custom_vmap has no reverse mode): for rollouts.
    """

    @custom_vmap
    def run(pred, *operands):
        return jax.lax.cond(pred, true_fn, false_fn, *operands)

    @run.def_vmap
    def rule(axis_size, in_batched, pred, *operands):
        pred_batched, *ops_batched = in_batched
        axes = tuple(jax.tree.map(lambda b: 0 if b else None, ops) for ops in ops_batched)
        batched_true = jax.vmap(true_fn, in_axes=axes, axis_size=axis_size)
        batched_false = jax.vmap(false_fn, in_axes=axes, axis_size=axis_size)
        # The batched branches go through lockstep_cond again, so an outer vmap (e.g. over heads
        # around the rollouts' vmap) keeps a real branch too.
        if pred_batched:

            def mixed(pred, *ops):
                return _select(pred, batched_true(*ops), batched_false(*ops))

            out = lockstep_cond(jnp.any(pred), mixed, lambda pred, *ops: batched_false(*ops), pred, *operands)
        else:
            out = lockstep_cond(pred, batched_true, batched_false, *operands)
        return out, jax.tree.map(lambda _: True, out)

    return run(pred, *operands)
