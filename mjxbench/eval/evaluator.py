"""Batched evaluation: all rollouts as one jitted program (scan over time of vmapped steps).

Rollout i's initial state and noise come from its placement key (purpose, seed, i) alone
(`mjxbench.envs.placements`; evaluations use the "test" stream): never from how other rollouts
went, never shared between indices or with another purpose's placements, and the same whether
the batch runs whole, in chunks, or sharded across devices.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from mjxbench.envs.placements import check_purpose, placement_keys, stream
from mjxbench.eval.stats import rate_with_ci
from mjxbench import programs
from mjxbench.policies import Policy
from mjxbench.policies.core import env_identity
from mjxbench.scenes.template import PerturbationConfig
from mjxbench.sharding import MAX_CPU_BATCH_PER_DEVICE, batch_sharding, check_cpu_batch

STAGES = ("pickup", "place", "align")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    n_rollouts: int = 50  # the paper's protocol (LIBERO: 50 trials per task)
    seed: int = 0
    max_steps: int | None = None  # defaults to the env's episode length
    chunk_size: int | None = None  # rollouts per program run (memory); None runs all at once
    devices: int | None = None  # shard each chunk over this many devices; None: all local devices
    purpose: str = "test"  # placement stream: "test" for every reported number, "validation" for model selection
    # Steps between checks that every rollout has finished (then the run stops early, with the
    # same outcomes); None steps every rollout for max_steps.
    check_every: int | None = 25
    # Rollouts at the fixed placement (perturbation magnitude 0, placement keys 0, 1, ...) run in the
    # same program as the perturbed ones, the magnitude passed as data: a fixed-placement column
    # costs no second compiled program. Reported under "fixed"; 0: none.
    fixed_rollouts: int = 0

    def __post_init__(self):
        check_purpose(self.purpose)
        if self.n_rollouts < 1:
            raise ValueError(f"n_rollouts={self.n_rollouts} must be >= 1.")
        if self.fixed_rollouts < 0:
            raise ValueError(f"fixed_rollouts={self.fixed_rollouts} must be >= 0 (0: no fixed-placement rollouts).")
        if self.chunk_size is not None and self.chunk_size < 1:
            raise ValueError(f"chunk_size={self.chunk_size} must be >= 1 or None.")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps={self.max_steps} must be >= 1.")
        if self.check_every is not None and self.check_every < 1:
            raise ValueError(f"check_every={self.check_every} must be >= 1 or None.")


def rollout_keys(seed: int, indices: np.ndarray, purpose: str = "test") -> jax.Array:
    return placement_keys(purpose, seed, indices)


def make_rollout(env, policy: Policy, max_steps: int, record: bool = False, observe=None, label=None,
                 chunk_steps=None, settings: bool = False):
    """-> fn(params, keys[B], magnitude=None) -> per-rollout outcome dict of [B] arrays, and with
    `record` the trajectory ([B, max_steps, ...] leaves). `magnitude` ([B], optional) scales each
    rollout's perturbation (`env.reset(key, magnitude)`: 0 is the fixed placement); without it the
    program is exactly the one without the argument.

    The trajectory holds, per step, the observation the policy saw, its action, the metrics after
    the step, `valid` (the episode had not ended before this step) and `observe(state)` if given
    (e.g. camera images rendered from the MJX data) and `label(carry, action)` if given (the
    action label a demonstration records, e.g. the expert's noiseless intention).

    Without `record`, `chunk_steps` runs the episodes in chunks of that many steps inside a
    `lax.while_loop` that stops once every rollout of the batch has finished (an expert finishes
    in ~60 of 300 steps). Step t always uses the t-th of the same per-step keys, so the outcomes
    equal those of the full-length scan.

    With `settings`, one program runs a grid (mjxbench.bench.grid): `params` and `magnitude` (then
    required) carry a leading axis of S settings (e.g. one policy's params per training run, or one
    perturbation magnitude each), every setting runs the same [B] keys, and the outcomes are [S, B].

    The batch (and the settings axis) is vmapped inside the loops (reset, policy and env step
    each), not around them: vmapping a while_loop of scans makes JAX re-batch every nested loop
    body to a fixpoint, which doubled the trace time of this program (desk, 50 rollouts: 10.1 s ->
    4.5 s, same outcomes).
    """
    if record and chunk_steps is not None:
        raise ValueError("record=True needs the full-length scan (fixed-shape trajectories); pass chunk_steps=None.")
    if record and settings:
        raise ValueError("record=True records one batch of rollouts; pass settings=False.")
    chunk = int(chunk_steps or max_steps)
    n_chunks = -(-max_steps // chunk)

    def batched(fn, in_axes=0):
        # Rollouts share the params (in_axes None); settings, the outer axis, each have their own.
        inner = jax.vmap(fn, in_axes=in_axes)
        return jax.vmap(inner) if settings else inner

    step = batched(env.step)
    init = batched(policy.init, (None, 0, 0))
    apply = batched(policy.apply, (None, 0, 0, 0))
    # After an episode ends (or past max_steps, in a padded last chunk) its state is held, so
    # latched metrics stay as they were.
    hold_finished = batched(lambda hold, new, old: jax.tree_util.tree_map(lambda n, o: jnp.where(hold, o, n), new, old))

    def rollout(params, keys, magnitude=None):
        def body(c, xs):
            state, carry, length, finished = c
            k, t = xs
            action, carry = apply(params, state.obs, carry, k)
            hold = finished | (t >= max_steps)
            next_state = hold_finished(hold, step(state, action), state)
            done_now = (next_state.done > 0) | (next_state.metrics["align"] > 0)
            length = jnp.where(hold, length, length + 1)
            out = None
            if record:
                out = {"obs": state.obs, "action": action, "metrics": next_state.metrics, "valid": ~finished}
                if observe is not None:
                    out["observed"] = jax.vmap(observe)(state)
                if label is not None:
                    out["label"] = jax.vmap(label)(carry, action)
            return (next_state, carry, length, finished | done_now), out

        def split(ks, n):  # [B] keys -> [n, B] keys, each rollout's split as it would be alone
            return jnp.moveaxis(jax.vmap(lambda k: jax.random.split(k, n))(ks), 1, 0)

        k_reset, k_init, k_run = split(keys, 3)
        batch = (keys.shape[0],)
        if settings:  # every setting runs the same rollouts' keys
            if magnitude is None:
                raise ValueError("settings=True: pass magnitude, one perturbation scale per setting ([S]; 1: as trained)")
            batch = (jnp.shape(magnitude)[0], *batch)
            k_reset, k_init = (jnp.broadcast_to(k, (batch[0], *k.shape)) for k in (k_reset, k_init))
            magnitude = jnp.broadcast_to(jnp.asarray(magnitude)[:, None], batch)
        state = batched(env.reset)(k_reset) if magnitude is None else batched(env.reset)(k_reset, magnitude)
        carry = init(params, state.obs, k_init)
        # split(k, n)[t] does not depend on n, so padding to whole chunks keeps step t's key.
        step_keys = split(k_run, n_chunks * chunk)
        if settings:
            step_keys = jnp.broadcast_to(step_keys[:, None], (step_keys.shape[0], *batch, *step_keys.shape[2:]))
        steps = jnp.arange(n_chunks * chunk, dtype=jnp.int32)
        init_c = (state, carry, jnp.zeros(batch, jnp.int32), jnp.zeros(batch, bool))
        traj = None
        if n_chunks == 1:
            final, traj = jax.lax.scan(body, init_c, (step_keys, steps))
            traj = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, 1), traj)
        else:
            step_keys = step_keys.reshape(n_chunks, chunk, *step_keys.shape[1:])
            steps = steps.reshape(n_chunks, chunk)

            def run_chunk(wc):
                i, c = wc
                return i + 1, jax.lax.scan(body, c, (step_keys[i], steps[i]))[0]

            _, final = jax.lax.while_loop(
                lambda wc: (wc[0] < n_chunks) & ~jnp.all(wc[1][3]), run_chunk, (jnp.zeros((), jnp.int32), init_c)
            )
        state, _, length, _ = final
        m = state.metrics
        outcome = {
            "pickup": m["pickup"] > 0,
            "place": m["place"] > 0,
            "align": m["align"] > 0,
            "episode_length": length,
            "peak_force": m["peak_force"],
            "unstable": m["unstable"] > 0,
            "final_distance": m["distance"],
        }
        return (outcome, traj) if record else outcome

    return rollout


def per_rollout(run):
    """A batched `make_rollout` function as fn(params, key) for one rollout, for callers that vmap
    over what varies per rollout besides the key (task data, heads)."""
    return lambda params, key: jax.tree_util.tree_map(lambda x: x[0], run(params, key[None]))


class Evaluator:
    """Compiles the batched rollout once per (env, policy, batch shape) and reuses it."""

    def __init__(self, env, policy: Policy, config: EvalConfig = EvalConfig()):
        self.env, self.policy, self.config = env, policy, config
        self.max_steps = int(config.max_steps or env.episode_steps)
        n_dev = config.devices or jax.local_device_count()
        if n_dev > jax.local_device_count():
            raise ValueError(
                f"devices={n_dev} but only {jax.local_device_count()} are visible; on CPU force more "
                "with XLA_FLAGS=--xla_force_host_platform_device_count=N before JAX starts."
            )
        chunk = config.chunk_size or config.n_rollouts + config.fixed_rollouts
        if config.chunk_size is None and jax.default_backend() == "cpu":
            chunk = min(chunk, MAX_CPU_BATCH_PER_DEVICE * n_dev)  # larger batches hang XLA:CPU
        # Each device gets an equal share of a chunk; pad the chunk up to a multiple of devices.
        self.chunk = int(np.ceil(chunk / n_dev) * n_dev)
        check_cpu_batch(self.chunk, n_dev, "EvalConfig.chunk_size")
        batched = make_rollout(env, policy, self.max_steps, chunk_steps=config.check_every)
        sharding = batch_sharding(n_dev)
        self.mesh = sharding.mesh
        self._replicated = NamedSharding(sharding.mesh, PartitionSpec())
        env_id = env_identity(env)
        identity = None if env_id is None or policy.identity is None else (
            env_id, policy.identity, self.max_steps, config.check_every)
        shardings = (self._replicated, sharding) + ((sharding,) if config.fixed_rollouts else ())
        self._run = programs.jit(batched, name="rollout", identity=identity, in_shardings=shardings,
                                 out_shardings=sharding)
        self.compile_seconds: float | None = None

    def _all_outcomes(self, params) -> dict[str, np.ndarray]:
        """Outcomes of the n_rollouts perturbed rollouts, then the fixed_rollouts fixed-placement ones."""
        c = self.config
        idx = np.concatenate([np.arange(c.n_rollouts), np.arange(c.fixed_rollouts)])
        magnitude = np.concatenate([np.ones(c.n_rollouts), np.zeros(c.fixed_rollouts)]).astype(np.float32)
        n = len(idx)
        # Params restored from a checkpoint are committed to one device; every device needs a copy.
        params = jax.device_put(params, self._replicated)
        parts = []
        for start in range(0, n, self.chunk):
            # A last partial chunk is padded with the rollouts after it (dropped below), so every
            # chunk has the compiled shape.
            pad = np.arange(start, start + self.chunk)
            keys = rollout_keys(c.seed, np.where(pad < n, idx[np.minimum(pad, n - 1)], pad), c.purpose)
            args = (params, keys) + ((magnitude[np.minimum(pad, n - 1)],) if c.fixed_rollouts else ())
            t0 = time.perf_counter()
            out = jax.device_get(self._run(*args))
            if self.compile_seconds is None:
                self.compile_seconds = time.perf_counter() - t0
            parts.append(out)
        return {k: np.concatenate([p[k] for p in parts])[:n] for k in parts[0]}

    def outcomes(self, params) -> dict[str, np.ndarray]:
        """{outcome: [n_rollouts]} of the perturbed test rollouts."""
        return {k: v[: self.config.n_rollouts] for k, v in self._all_outcomes(params).items()}

    def _summary(self, out: dict[str, np.ndarray], perturbation) -> dict[str, Any]:
        return {
            "scene": self.env.task.name,
            "action_space": self.env.action_space,
            "n_rollouts": int(len(out["pickup"])),
            "seed": self.config.seed,
            "stream": stream(self.config.purpose, self.config.seed),
            "max_steps": self.max_steps,
            **{stage: rate_with_ci(out[stage]) for stage in STAGES},
            "episode_length": float(np.mean(out["episode_length"])),
            "peak_force": float(np.mean(out["peak_force"])),
            "peak_force_max": float(np.max(out["peak_force"])),
            "unstable": int(np.sum(out["unstable"])),
            "tolerances": dataclasses.asdict(self.env.task.tolerances),
            "perturbation": dataclasses.asdict(perturbation),
            "per_rollout": {k: np.asarray(v).tolist() for k, v in out.items()},
        }

    def evaluate(self, params) -> dict[str, Any]:
        """The perturbed rollouts' rates and outcomes; with fixed_rollouts, theirs under "fixed"."""
        out = self._all_outcomes(params)
        n = self.config.n_rollouts
        result = self._summary({k: v[:n] for k, v in out.items()}, self.env.perturbation)
        if self.config.fixed_rollouts:
            # Magnitude 0 draws the unperturbed placement: the "none" perturbation, exactly.
            result["fixed"] = self._summary({k: v[n:] for k, v in out.items()}, PerturbationConfig.none())
        return result


def evaluate(env, policy: Policy, params=None, **config) -> dict[str, Any]:
    """One-call evaluation; `config` are EvalConfig fields (n_rollouts, seed, max_steps, ...)."""
    return Evaluator(env, policy, EvalConfig(**config)).evaluate(params)


def pool(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Evaluator results of one evaluation per seed, pooled: the first seed's result dict (scene,
    tolerances, perturbation, ...) with "pickup"/"place"/"align" replaced by rates over all seeds'
    rollouts, "per_seed" holding each seed's own rates (and "fixed" pooled the same way)."""
    pooled = {k: v for k, v in results[0].items() if k not in ("per_rollout", "fixed")}
    for stage in STAGES:
        pooled[stage] = rate_with_ci(np.concatenate([np.asarray(r["per_rollout"][stage], bool) for r in results]))
    pooled["per_seed"] = [{s: r[s]["rate"] for s in STAGES} for r in results]
    pooled["n_seeds"] = len(results)
    if "fixed" in results[0]:
        pooled["fixed"] = pool([r["fixed"] for r in results])
    return pooled


def evaluate_pooled(evaluator: Evaluator, params_per_seed: Sequence[Any]) -> dict[str, Any]:
    """Evaluator results of each seed's params, pooled (see `pool`)."""
    return pool([evaluator.evaluate(p) for p in params_per_seed])
