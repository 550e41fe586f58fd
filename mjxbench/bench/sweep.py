"""Sample efficiency as one program per learner: success vs the number of demonstrations.

Every (demonstration count, training seed) of a learner is trained by one jitted, vmapped
program on masked data, then evaluated by one vmapped program on the same test placements
(mjxbench.bench.grid), so a whole curve is one compile and one run per learner, not a process
per point. Count c trains on the first c demonstrations of one store: its rows are the prefix of
the store's rows, repeated to the longest count's length so every count has one shape, and the
minibatch sampler draws only from the first rows(c) (Fitter.step's / the DQN's "rows" bound), so
no count sees another's demonstrations. Each count fits its own normalisers on its own rows.

Learners: "mlp" (the Stage I regression MLP acting on the joint lattice), "dqn" (its offline
phase: the margin + TD updates on the demonstrations at the Stage I alpha; the online phase steps
num_envs MJX envs per run and is not swept, see SweepConfig.dqn), both on joint_delta
demonstrations; and "mlp_label" (the label MLP, mlp_bc.LABEL_MLP: Stage I's ground MLP and desk's
extra row mlp_ee, regressing the stored ee_delta label of ee_delta demonstrations and acting in
ee_delta). A learner is named by what it learns, not by the scene's Stage I row, so one name is one
learner on every scene (on ground "mlp" is the lattice MLP, Stage I's row there the label MLP).

Reported per count: pickup / place / align pooled over seeds x rollouts (Wilson interval) and
the per-seed rates; per threshold (80% / 100% pickup, 80% place) the smallest count whose pooled
rate reaches it, with a bootstrap interval over seeds and placements (the placements resampled
jointly across counts, as every count saw the same ones).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from matplotlib.figure import Figure

from mjxbench.agents.dqn import DQNConfig, QParams, make_trainer, transitions
from mjxbench.agents.dqn import artifact_config as dqn_artifact_config
from mjxbench.agents.mlp_bc import (LABEL_MLP, BCConfig, BCParams, FitConfig, bc_loss, make_fit, policy_config,
                                    regression_rows, row_weights, seed_keys)
from mjxbench.agents.networks import MLP
from mjxbench.learn.demos import DemoSteps, demo_steps
from mjxbench.learn.normalize import Normalizer
from mjxbench.bench.grid import grid_outcomes
from mjxbench.commands import train_mlp as mlp_command
from mjxbench.demos.filters import SmoothingConfig
from mjxbench.eval.evaluator import STAGES
from mjxbench.eval.stats import rate_with_ci
from mjxbench.policies import artifact
from mjxbench.provenance import to_json_safe
from mjxbench.sharding import batch_sharding


def prefix_rows(steps: DemoSteps, counts: Sequence[int]) -> np.ndarray:
    """Rows of the first c demonstrations, per count (the rows are ordered by demonstration)."""
    if steps.n_episodes < max(counts):
        raise ValueError(f"the sweep needs {max(counts)} demonstrations, the store holds {steps.n_episodes}; "
                         "collect more or lower the counts")
    if np.any(np.diff(steps.episode) < 0):
        raise ValueError("demonstration rows must be ordered by episode (demo_steps of a store's episodes)")
    return np.array([np.count_nonzero(steps.episode < c) for c in counts])


def _stack(norms: Sequence[Normalizer]) -> Normalizer:
    return Normalizer(jnp.stack([n.center for n in norms]), jnp.stack([n.scale for n in norms]))


def _padded(rows: np.ndarray) -> np.ndarray:
    """(counts, longest) row indices: each count's own rows, repeated to the longest count's length."""
    return np.stack([np.arange(rows.max()) % r for r in rows])


def _sharded(fn, n_counts: int):
    """jit with the counts axis split across the devices that divide it (both cores on CPU)."""
    from mjxbench.sharding import devices_for

    sharding = batch_sharding(devices_for(n_counts))
    return jax.jit(fn, in_shardings=sharding, out_shardings=sharding)


def train_mlp(steps: DemoSteps, bc: BCConfig, config: SweepConfig):
    """-> (BCParams with leading (counts, seeds) axes, the MLP): the regression of `bc.target`
    (mlp_bc.regression_rows: the motion target on the transitions, the label target on every step)
    per count and seed, on all of a count's rows (no validation split: the test placements judge)."""
    steps, motion = regression_rows(steps, bc.target)
    rows = prefix_rows(steps, config.counts)
    n = motion.shape[1]
    obs_norm = _stack([Normalizer.fit(steps.obs[:r]) for r in rows])
    dq_norm = _stack([Normalizer.fit(motion[:r]) for r in rows])
    idx = _padded(rows)
    data = {"x": jax.vmap(lambda nm, i: nm.normalize(jnp.asarray(steps.obs)[i]))(obs_norm, idx),
            "dq": jnp.asarray(motion)[idx], "suction": jnp.asarray(steps.suction)[idx],
            "weight": jnp.asarray(row_weights(steps, bc.release_weight))[idx]}
    model = MLP(bc.hidden, n + 1)
    keys = seed_keys(range(config.seeds))

    def per_count(data, dq_norm, rows):
        fitter = make_fit(model, bc_loss(model, n, dq_norm, bc.suction_weight), data["x"][0], bc.fit)

        def one(key):
            state = fitter.init(key)
            return jax.lax.fori_loop(0, bc.fit.steps, lambda _, s: fitter.step(s, data, rows), state).params

        return jax.vmap(one)(keys)

    net = _sharded(jax.vmap(per_count), len(rows))(data, dq_norm, jnp.asarray(rows))
    per_seed = lambda tree: jax.tree_util.tree_map(lambda a: jnp.repeat(a[:, None], config.seeds, 1), tree)  # noqa: E731
    return BCParams(net, per_seed(obs_norm), per_seed(dq_norm)), model


def train_dqn(env, steps: DemoSteps, config: SweepConfig):
    """-> (QParams with leading (counts, seeds) axes, the trainer): the offline phase per count and seed."""
    rows = prefix_rows(steps, config.counts)
    # The trainer's structure (network, updates); its own data and normaliser are not used.
    trainer = make_trainer(env, config.dqn, steps, steps.select(steps.episode == 0))
    idx = _padded(rows)
    consts = [Normalizer.fit(steps.obs[:r]) for r in rows]
    demos = [{**transitions(env, trainer.encoder, c, steps.select(i)), "rows": jnp.asarray(r)}
             for c, i, r in zip(consts, idx, rows, strict=True)]
    demo = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *demos)
    keys = seed_keys(range(config.seeds))
    alpha = config.dqn.alphas[0]

    def per_count(demo):
        state = jax.vmap(trainer.init, in_axes=(0, None))(keys, alpha)
        offline = jax.vmap(trainer.offline, in_axes=(0, None, None))
        # Only the parameters are kept; the chunk metrics (losses on the padded data) are dropped.
        state, _ = jax.lax.scan(lambda s, _: (offline(s, demo, trainer.val)[0], None), state, None,
                                length=trainer.offline_chunks)
        return state.params

    net = _sharded(jax.vmap(per_count), len(rows))(demo)
    consts = jax.tree_util.tree_map(lambda a: jnp.repeat(a[:, None], config.seeds, 1), _stack(consts))
    return QParams(net, consts, jnp.zeros((len(rows), config.seeds), jnp.float32)), trainer


def fit_mlp(env, episodes, bc: BCConfig, config: SweepConfig):
    """`train_mlp` on `episodes` smoothed as `bc` says, and the policy its artifact builds."""
    steps = demo_steps(episodes, bc.smoothing)
    params, _ = train_mlp(steps, bc, config)
    policy, _ = artifact.build("mlp", policy_config(bc.hidden, steps.obs.shape[1], steps.dq.shape[1],
                                                    env.action_space, DEADBAND, bc.target), env)
    return params, policy


def fit_dqn(env, episodes, dqn: DQNConfig, config: SweepConfig):
    """`train_dqn` on the transitions of `episodes`, and the policy its artifact builds."""
    params, trainer = train_dqn(env, demo_steps(episodes).transitions(), config)
    policy, _ = artifact.build("dqn", dqn_artifact_config(trainer, dqn), env)
    return params, policy


# LEARNERS names the functions above, and SweepConfig's default learners are its keys: both follow them.
@dataclasses.dataclass(frozen=True)
class Learner:
    """A swept learner, keyed in LEARNERS by the name SweepConfig.learners and the results use."""

    title: str  # in tables and legends
    action_space: str  # of its demonstrations, and the one its policy acts in
    config: str  # its own field of SweepConfig, which --reuse compares beside SHARED_CONFIG
    # (env, episodes, its config, the SweepConfig) -> (params with leading (counts, seeds) axes, the policy)
    train: Callable[..., tuple]


LEARNERS = {
    "mlp": Learner("MLP", "joint_delta", "bc", fit_mlp),
    "dqn": Learner("DQN", "joint_delta", "dqn", fit_dqn),
    "mlp_label": Learner("MLP (label)", "ee_delta", "label", fit_mlp),
}
SHARED_CONFIG = ("counts", "seeds", "eval_rollouts", "eval_seed", "bootstrap")  # every learner's
THRESHOLDS = (("pickup", 0.8), ("pickup", 1.0), ("place", 0.8))
DEADBAND = mlp_command.Args.deadband  # the MLP's joint_delta deadband: Stage I's (train_mlp.py's default)


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    counts: tuple[int, ...] = tuple(range(10, 201, 10))  # the paper's increments of 10
    seeds: int = 3  # training seeds per count
    eval_rollouts: int = 20  # test placements per (count, seed); every setting sees the same ones
    eval_seed: int = 0  # seed of the test placement stream
    learners: tuple[str, ...] = tuple(LEARNERS)
    # Stage I's MLP (5-sample single-pass smoothing of the lattice motion) at a sweep budget.
    bc: BCConfig = BCConfig(smoothing=SmoothingConfig(window=5, passes=1), fit=FitConfig(steps=2000, steps_per_chunk=2000))
    # The offline phase at Stage I's selected alpha (results/table1/desk_dqn.json: 1.0).
    dqn: DQNConfig = DQNConfig(offline_updates=1000, online_iterations=0, alphas=(1.0,))
    # Stage I's label MLP at its own budget: 2 x 256 at 3000 steps placed 0% on ground where this
    # placed 46% (results/ground_place), so a cut budget would sweep another learner.
    label: BCConfig = LABEL_MLP
    bootstrap: int = 1000  # replicates of the minimum-count interval

    def __post_init__(self):
        counts = tuple(self.counts)
        if not counts or any(c < 1 for c in counts) or list(counts) != sorted(set(counts)):
            raise ValueError(f"counts={counts} must be increasing positive demonstration counts, e.g. 10 20 ... 200")
        if self.seeds < 1 or self.eval_rollouts < 1:
            raise ValueError(f"seeds={self.seeds} and eval_rollouts={self.eval_rollouts} must be >= 1")
        unknown = set(self.learners) - set(LEARNERS)
        if unknown:
            raise ValueError(f"learners {sorted(unknown)} unknown; choose from {list(LEARNERS)}")
        if self.bc.target != "motion" or self.label.target != "label":
            raise ValueError(f"bc regresses the joint motion (learner mlp) and label the ee_delta label (mlp_label); got "
                             f"bc.target={self.bc.target!r}, label.target={self.label.target!r}")
        if self.dqn.online_iterations:
            raise ValueError("the sweep trains the DQN's offline phase only; set dqn.online_iterations=0")
        if len(self.dqn.alphas) != 1:
            raise ValueError(f"the sweep trains one alpha (Stage I's choice), got dqn.alphas={self.dqn.alphas}")


def evaluate_grid(env, policy, params, config: SweepConfig, timing: dict | None = None) -> dict[str, np.ndarray]:
    """{outcome: (counts, seeds, rollouts)} of every trained setting on the same test placements."""
    c, s = len(config.counts), config.seeds
    flat = jax.tree_util.tree_map(lambda a: np.asarray(a).reshape(c * s, *a.shape[2:]), params)
    # At magnitude 1 (the training range), the setting robustness varies: one grid program for both.
    settings = (flat, np.ones(c * s, np.float32))
    out = grid_outcomes(env, policy, int(env.episode_steps), settings, config.eval_rollouts,
                        seed=config.eval_seed, timing=timing)
    return {k: v.reshape(c, s, config.eval_rollouts) for k, v in out.items()}


def minimum_count(outcomes: dict[str, np.ndarray], counts: Sequence[int], n_boot: int, seed: int = 0) -> dict:
    """Smallest count whose pooled rate reaches each threshold, with a bootstrap interval.

    A replicate resamples seeds and placements with replacement (the same draw for every count,
    which saw the same placements); a replicate that never reaches a threshold counts as "not
    reached" (None), and the interval's upper end is None when that happens in more than 2.5%.
    """
    counts = np.asarray(counts)
    rng = np.random.default_rng(seed)
    c, s, r = outcomes["pickup"].shape
    seeds = rng.integers(0, s, (n_boot, s))
    placements = rng.integers(0, r, (n_boot, r))
    result = {}
    for stage, threshold in THRESHOLDS:
        x = np.asarray(outcomes[stage], float)
        rate = x.mean((1, 2))
        boot = x[:, seeds[:, :, None], placements[:, None, :]].mean((2, 3))  # (counts, n_boot)

        def first(reached):
            return np.where(reached.any(0), counts[np.argmax(reached, 0)], np.inf)

        reached = rate >= threshold - 1e-9
        point = first(reached[:, None])[0]
        draws = first(boot >= threshold - 1e-9)
        # Order statistics, not interpolation: a draw may be inf (not reached).
        lo, hi = np.percentile(draws, 2.5, method="lower"), np.percentile(draws, 97.5, method="higher")
        as_count = lambda v: None if not np.isfinite(v) else int(v)  # noqa: E731
        result[f"{stage}_{round(100 * threshold)}"] = {
            "stage": stage, "threshold": threshold, "count": as_count(point), "ci": [as_count(lo), as_count(hi)],
            "reached_fraction": float(np.isfinite(draws).mean()),
        }
    return result


def summarise(learner: str, outcomes: dict[str, np.ndarray], config: SweepConfig) -> dict:
    """The learner's curve: per count pooled rates with intervals and per-seed rates; minimum counts."""
    per_count = []
    for i, count in enumerate(config.counts):
        row = {"n_demos": int(count)}
        for stage in STAGES:
            x = np.asarray(outcomes[stage][i], bool)
            row[stage] = {**rate_with_ci(x.ravel()), "per_seed": x.mean(1).tolist()}
        row["peak_force"] = float(np.mean(outcomes["peak_force"][i]))
        per_count.append(row)
    return {"learner": learner, "curve": per_count,
            "min_demos": minimum_count(outcomes, config.counts, config.bootstrap)}


def reusable(previous: dict | None, learner: str, config: SweepConfig, demos: dict, episode_steps: int) -> dict | None:
    """`learner`'s entry in `previous` (an earlier sweep result of the scene) if it was computed with
    these settings: its own training config and the shared counts, seeds and evaluation
    (SHARED_CONFIG), the same episode length and the same demonstration store (`demos`' sha256).
    A setting the earlier result does not record must be at its default (the field was added later
    with the behaviour it had before). Returned with "reused_from": the provenance it ran under."""
    entry = (previous or {}).get("learners", {}).get(learner)
    if entry is None:
        return None
    now, default = (to_json_safe(dataclasses.asdict(c)) for c in (config, SweepConfig()))
    # Results before per-learner stores recorded one store for the file, the joint_delta learners'.
    store = entry.get("demos", previous.get("demos", {}))
    keys = (*SHARED_CONFIG, LEARNERS[learner].config)
    same = (all(_same(previous["config"].get(k), now[k], default[k]) for k in keys)
            and previous.get("episode_steps") == episode_steps and store.get("sha256") == demos["sha256"])
    if not same:
        return None
    origin = {k: previous[k] for k in ("git_rev", "created", "versions", "machine") if k in previous}
    return {**entry, "demos": store, "reused_from": entry.get("reused_from", origin)}


def _same(then, now, default) -> bool:
    if isinstance(now, dict):
        return (isinstance(then, dict) and set(then) <= set(now)
                and all(_same(then[k], now[k], default[k]) if k in then else now[k] == default[k] for k in now))
    return then == now


def run(demos: Mapping[str, tuple], config: SweepConfig, reuse: Mapping[str, dict] | None = None) -> dict:
    """Every learner's curve, with wall and CPU times. `demos`: {action space: (env, episodes)} for
    the learners' action spaces (LEARNERS), each env of the episodes' scene acting in that space
    (its episode length is the evaluation's); `reuse`: {learner: entry} kept from an earlier sweep
    (`reusable`) instead of trained."""
    out = {}
    for learner in config.learners:
        if learner in (reuse or {}):
            print(f"sweep {learner}: reusing the curve of {reuse[learner]['reused_from'].get('created')} (same settings)")
            out[learner] = reuse[learner]
            continue
        spec = LEARNERS[learner]
        env, episodes = demos[spec.action_space]
        t0, c0 = time.perf_counter(), time.process_time()
        # The policies as their artifacts build them (the same identity): a shipped policy's
        # robustness curve then runs the grid program this one traced.
        params, policy = spec.train(env, episodes, getattr(config, spec.config), config)
        jax.block_until_ready(params)
        timing = {"train_seconds": time.perf_counter() - t0, "train_cpu_seconds": time.process_time() - c0}
        n = len(config.counts) * config.seeds
        print(f"sweep {learner}: trained {n} settings in {timing['train_seconds']:.0f}s "
              f"({timing['train_cpu_seconds']:.0f} CPU s); evaluating {n} x {config.eval_rollouts} rollouts", flush=True)
        c0 = time.process_time()
        outcomes = evaluate_grid(env, policy, params, config, timing)
        timing["eval_cpu_seconds"] = time.process_time() - c0
        print(f"sweep {learner}: evaluated in {timing['seconds']:.0f}s ({timing['eval_cpu_seconds']:.0f} CPU s)", flush=True)
        out[learner] = {**summarise(learner, outcomes, config), "timing": timing, "action_space": env.action_space,
                        "per_rollout": {k: np.asarray(v).tolist() for k, v in outcomes.items() if k in STAGES}}
    return out


def figure(sweep: dict) -> Figure:
    """Success vs demonstrations per stage, one line per learner, 95% Wilson bands (pooled rollouts)."""
    fig = Figure(figsize=(12, 3.4))
    axes = fig.subplots(1, len(STAGES), sharey=True)
    for ax, stage in zip(axes, STAGES, strict=True):
        for learner, result in sweep["learners"].items():
            counts = [row["n_demos"] for row in result["curve"]]
            rate = np.array([row[stage]["rate"] for row in result["curve"]])
            lo, hi = np.array([row[stage]["ci"] for row in result["curve"]]).T
            line = ax.plot(counts, 100 * rate, marker="o", ms=3, label=LEARNERS[learner].title)[0]
            ax.fill_between(counts, 100 * lo, 100 * hi, color=line.get_color(), alpha=0.2)
        for level in (80, 100):
            ax.axhline(level, color="grey", lw=0.6, ls=":")
        ax.set_title(stage)
        ax.set_xlabel("demonstrations")
    axes[0].set_ylabel("success on test placements (%)")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Sample efficiency on {sweep['scene']} ({sweep['config']['seeds']} seeds x "
                 f"{sweep['config']['eval_rollouts']} placements per count)")
    fig.tight_layout()
    return fig


def table(sweep: dict) -> str:
    """Markdown: the fewest demonstrations reaching each threshold, per learner, with the interval."""
    names = [f"{stage} >= {round(100 * t)}%" for stage, t in THRESHOLDS]
    lines = ["| Learner | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for learner, result in sweep["learners"].items():
        cells = []
        for stage, t in THRESHOLDS:
            m = result["min_demos"][f"{stage}_{round(100 * t)}"]
            lo, hi = ("not reached" if v is None else str(v) for v in m["ci"])
            count = f"> {sweep['config']['counts'][-1]}" if m["count"] is None else str(m["count"])
            cells.append(f"{count} [{lo}, {hi}]")
        lines.append(f"| {LEARNERS[learner].title} | " + " | ".join(cells) + " |")
    return "\n".join(lines)

