"""Stage I MLP policy: behaviour cloning of the demonstrated joint motion, by regression.

The network (3 Dense layers, ReLU) maps o_t = [f_t, q_t, s_t] to the joint-space action
u_t = (dq_t, suction_t): dq_t is the joint motion of the step in the demonstration after the
paper's filter (25-sample moving average applied twice to the joint trajectory), suction_t the
cup command after the step. dq is regressed (MSE on the standardised motion), suction is a
logistic output (BCE). Demonstrations are split by episode into training and validation sets;
both losses are recorded through training, and the overfit signal is validation loss ending
above the training loss and above its own minimum.

Executing the predicted joint motion, in either action space:
- joint_delta (the paper's Table 1 setting, the DQN's actions): the predicted motion is
  accumulated in the policy's carry and paid out one lattice step at a time (sigma-delta
  modulation): the joint with the largest accumulated motion moves once that reaches
  `deadband` of a step, else a no-op. The smoothed demonstrations move a few hundredths of a
  radian per step spread over several joints, so moving the dominant joint a whole step every
  step (measured: 0% pickup on 50 test placements) overshoots it and starves the others. The
  suction command goes first when the predicted suction differs from the commanded one (the
  expert's priority).
- ee_delta: dq becomes the equivalent Cartesian motion of the cup by forward kinematics,
  pose(q + dq) relative to pose(q), sent as an ee_delta action whose damped least-squares IK
  realises that motion (for the 7-joint Panda, up to the null-space component, which does not
  move the cup).

With `BCConfig.agent_image` the observation vector also holds the frozen backbone's pooled
features of the agent-view image (`mjxbench.vla.backbone`, the VLA heads' encoder), cached from a
demonstration store with images and computed from the rendered view at test time: the VLA heads'
modality given to the MLP (issue 12, modality matching; `mjxbench.learn.image_input`, shared with
the DQN's `DQNConfig.agent_image`).

With `BCConfig.target = "label"` the network regresses the stored ee_delta label's motion instead
and sends it as the ee_delta action: with demonstrations collected under executed-action noise
(carry noise) the recorded motion holds that noise and the label does not (results/ground_place:
0% vs 46% placements on ground). `BCConfig.release_weight` weights the release rows.

The supervised fitter (`make_fit`) is shared with the hierarchical agent's subgoal network.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mjxbench.agents.networks import MLP
from mjxbench.learn import image_input
from mjxbench.learn.demos import DemoSteps
from mjxbench.learn.normalize import Normalizer
from mjxbench.demos.filters import SmoothingConfig
from mjxbench.envs import controllers as ctl
from mjxbench.envs.rotations import quat_conj, quat_mul, quat_to_axis_angle
from mjxbench.policies import Policy, stateless
from mjxbench.policies.artifact import Family, register_family


@dataclasses.dataclass(frozen=True)
class FitConfig:
    learning_rate: float = 1e-3
    batch_size: int = 256
    steps: int = 3000  # gradient steps
    steps_per_chunk: int = 100  # steps per chunk; train/validation losses are recorded after each
    weight_decay: float = 0.0  # AdamW decoupled decay; 0 is plain Adam (the paper's MLP overfits)

    def __post_init__(self):
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate={self.learning_rate} must be > 0")
        for name in ("batch_size", "steps", "steps_per_chunk"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.steps % self.steps_per_chunk:
            raise ValueError(f"steps={self.steps} must be a multiple of steps_per_chunk={self.steps_per_chunk}")
        if self.weight_decay < 0:
            raise ValueError(f"weight_decay={self.weight_decay} must be >= 0")

    @property
    def chunks(self) -> int:
        return self.steps // self.steps_per_chunk


class FitState(NamedTuple):
    params: Any
    opt_state: Any
    key: jax.Array
    step: jax.Array


class Fitter(NamedTuple):
    """init(key) -> FitState; chunk(state, train, val) -> (state, metrics); step(state, train, rows)
    -> state, one update on a minibatch of the first `rows` rows of `train` (None: all; masked data
    whose other rows belong to another setting, as in mjxbench.bench.sweep). Pure; vmap over seeds."""

    init: Callable
    chunk: Callable
    chunks: int  # chunks in a full run
    step: Callable


def make_fit(model, loss: Callable, example_x, config: FitConfig) -> Fitter:
    """Minibatch Adam(W) on `loss(params, batch) -> (scalar, aux dict)`; batches are dicts of arrays.

    Each chunk takes `steps_per_chunk` steps on minibatches drawn with replacement from `train`, then
    evaluates `loss` on all of `train` and `val`: metrics {"train_loss", "val_loss",
    "train_<aux>", "val_<aux>"}.
    """
    tx = optax.adamw(config.learning_rate, weight_decay=config.weight_decay) if config.weight_decay else optax.adam(config.learning_rate)

    def init(key):
        k_init, k_run = jax.random.split(key)
        params = model.init(k_init, jnp.asarray(example_x)[None])
        return FitState(params, tx.init(params), k_run, jnp.zeros((), jnp.int32))

    def sgd_step(state: FitState, train, rows=None):
        key, k_batch = jax.random.split(state.key)
        n = jax.tree_util.tree_leaves(train)[0].shape[0] if rows is None else rows
        idx = jax.random.randint(k_batch, (config.batch_size,), 0, n)
        batch = jax.tree_util.tree_map(lambda a: a[idx], train)
        grads = jax.grad(lambda p: loss(p, batch)[0])(state.params)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        return FitState(optax.apply_updates(state.params, updates), opt_state, key, state.step + 1)

    def chunk(state: FitState, train, val):
        state = jax.lax.fori_loop(0, config.steps_per_chunk, lambda _, s: sgd_step(s, train), state)
        metrics = {}
        for name, data in (("train", train), ("val", val)):
            value, aux = loss(state.params, data)
            metrics[f"{name}_loss"] = value
            metrics.update({f"{name}_{k}": v for k, v in aux.items()})
        return state, metrics

    return Fitter(init, chunk, config.chunks, sgd_step)


def overfit_signal(train_loss, val_loss, tolerance: float = 0.05) -> dict:
    """Overfitting as the paper reads it: validation loss rising above the training loss.

    True when the final validation loss exceeds both the final training loss and the lowest
    validation loss seen by more than `tolerance` (relative). Curves are per-chunk sequences.
    """
    train_loss, val_loss = np.asarray(train_loss, float), np.asarray(val_loss, float)
    if train_loss.shape != val_loss.shape or train_loss.ndim != 1 or len(val_loss) < 2:
        raise ValueError(f"need two equal-length 1-D loss curves of >= 2 points, got {train_loss.shape} and {val_loss.shape}")
    best = int(np.argmin(val_loss))
    final_val, final_train, best_val = val_loss[-1], train_loss[-1], val_loss[best]
    above_train = final_val > (1 + tolerance) * final_train
    rising = final_val > (1 + tolerance) * best_val
    return {
        "overfit": bool(above_train and rising),
        "val_above_train": bool(above_train),
        "val_rising": bool(rising),
        "best_val_chunk": best,
        "final_train_loss": float(final_train),
        "final_val_loss": float(final_val),
        "best_val_loss": float(best_val),
    }


# -- the MLP policy ------------------------------------------------------------------------------
TARGETS = ("motion", "label")
LABEL_MOTION = 6  # the ee_delta label's motion columns (translation, rotation); the 7th is suction


@dataclasses.dataclass(frozen=True)
class BCConfig:
    hidden: tuple[int, ...] = (256, 256)  # two hidden layers + output: the paper's 3 layers
    fit: FitConfig = FitConfig()
    suction_weight: float = 1.0  # weight of the suction BCE against the joint-motion MSE
    val_fraction: float = 0.2  # demonstrations held out (whole episodes)
    smoothing: SmoothingConfig = SmoothingConfig()
    overfit_tolerance: float = 0.05
    # Append the frozen backbone's agent-view features to the observation (needs demos with images).
    agent_image: bool = False
    # Loss weight of the release rows (DemoSteps.release_frames: suction switched off while the
    # panel is held), one per demonstration; 1 weighs every row alike. On ground the MLP picks up
    # but almost never lets go without it (issue 13).
    release_weight: float = 1.0
    # What the network regresses: "motion", the smoothed recorded joint motion (the paper's); or
    # "label", the stored ee_delta label's motion columns, sent as the ee_delta action (ee_delta
    # only). Demonstrations collected with executed-action noise (ExpertConfig.carry_noise) record
    # that noise in the motion but not in the label (issue 13: clean labels).
    target: Literal["motion", "label"] = "motion"

    def __post_init__(self):
        if self.suction_weight < 0:
            raise ValueError(f"suction_weight={self.suction_weight} must be >= 0")
        if self.target not in TARGETS:
            raise ValueError(f"target={self.target!r} must be one of {TARGETS}")
        if not self.release_weight > 0:
            raise ValueError(f"release_weight={self.release_weight} must be > 0 (1: release rows weigh as any other)")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"val_fraction={self.val_fraction} must be in (0, 1)")


# The label MLP: regressing the ee_delta label of ee_delta demonstrations with a third layer and
# 6000 steps places on ground (results/ground_place/: 46% where 2 x 256 at 3000 steps placed 0%),
# and on desk's 100 ee_delta demonstrations (Table 1's mlp_ee) gives 100 / 94 / 94% against the
# joint-motion MLP's 72 / 0 / 0% (50 test placements each). Stage I's ground MLP and desk's extra
# row, and the sweep's "mlp_label" learner.
LABEL_MLP = BCConfig(target="label", hidden=(256, 256, 256), fit=FitConfig(steps=6000))


class BCParams(NamedTuple):
    """Everything the deployed policy needs: network weights and the fixed normalisers."""

    net: Any
    obs_norm: Normalizer
    dq_norm: Normalizer


class BCProblem(NamedTuple):
    """A configured BC problem: model, fitter, and its device-side train/validation data."""

    model: MLP
    fitter: Fitter
    train: dict
    val: dict
    obs_norm: Normalizer
    dq_norm: Normalizer
    n_joints: int
    target: str  # BCConfig.target

    def params(self, fit_state: FitState) -> BCParams:
        return BCParams(fit_state.params, self.obs_norm, self.dq_norm)


def regression_rows(steps: DemoSteps, target: str) -> tuple[DemoSteps, np.ndarray]:
    """(the rows `target` learns from, their regressed motion). The label target learns every step,
    the terminal ones too (often the release); the joint motion needs the next observation, so the
    motion target learns the transitions."""
    if target == "motion":
        steps = steps.transitions()
        return steps, steps.dq
    return steps, steps.label[:, :LABEL_MOTION]


def regression_data(steps: DemoSteps, motion: np.ndarray, obs_norm: Normalizer, release_weight: float) -> dict:
    """The fitter's rows (bc_loss's batch): standardised observations, motion, suction, row weights."""
    return {"x": jnp.asarray(obs_norm.normalize(steps.obs)), "dq": jnp.asarray(motion),
            "suction": jnp.asarray(steps.suction), "weight": jnp.asarray(row_weights(steps, release_weight))}


def make_bc(train: DemoSteps, val: DemoSteps, config: BCConfig = BCConfig()) -> BCProblem:
    (train, y_train), (val, y_val) = regression_rows(train, config.target), regression_rows(val, config.target)
    n = y_train.shape[1]
    obs_norm, dq_norm = Normalizer.fit(train.obs), Normalizer.fit(y_train)
    model = MLP(config.hidden, n + 1)
    fitter = make_fit(model, bc_loss(model, n, dq_norm, config.suction_weight), obs_norm.normalize(train.obs[0]), config.fit)
    return BCProblem(model, fitter, regression_data(train, y_train, obs_norm, config.release_weight),
                     regression_data(val, y_val, obs_norm, config.release_weight), obs_norm, dq_norm,
                     train.dq.shape[1], config.target)


def row_weights(steps: DemoSteps, release_weight: float) -> np.ndarray:
    """(N,) float32 per-row loss weights: `release_weight` on the release rows, 1 elsewhere."""
    return np.where(steps.release_frames(), release_weight, 1.0).astype(np.float32)


def bc_loss(model: MLP, n: int, dq_norm: Normalizer, suction_weight: float) -> Callable:
    """loss(params, batch {"x": standardised obs, "dq", "suction", "weight"}) -> (MSE + weighted BCE, aux).

    Rows weigh by batch["weight"] in both terms, averaged over the rows (not normalised by the
    weights' sum): all-ones weights give exactly the unweighted loss.
    """

    def loss(params, batch):
        out = model.apply(params, batch["x"])
        w = batch["weight"]
        mse = jnp.mean(w[:, None] * (out[:, :n] - dq_norm.normalize(batch["dq"])) ** 2)
        bce = jnp.mean(w * optax.sigmoid_binary_cross_entropy(out[:, n], batch["suction"]))
        aux = {
            "joint_angle_error": jnp.mean(jnp.abs(dq_norm.unnormalize(out[:, :n]) - batch["dq"])),
            "suction_accuracy": jnp.mean((out[:, n] > 0) == (batch["suction"] > 0.5)),
        }
        return mse + suction_weight * bce, aux

    return loss


def joint_motion_action(env, q, dq, suction_on) -> jax.Array:
    """The ee_delta action moving the cup as the joint motion dq would from configuration q."""
    c = env.controller
    pos0, quat0 = env.site_pose_at(q)
    pos1, quat1 = env.site_pose_at(q + dq)
    drot = quat_to_axis_angle(quat_mul(quat1, quat_conj(quat0)))
    action = jnp.concatenate([(pos1 - pos0) / c.max_translation, drot / c.max_rotation, jnp.where(suction_on, 1.0, -1.0)[None]])
    return jnp.clip(action, -1.0, 1.0)


def lattice_action(residual, dq, suction_on, suction_cmd, step: float, deadband: float):
    """-> (joint_delta action, new residual): pay accumulated joint motion out in lattice steps."""
    n = dq.shape[0]
    r = jnp.clip(residual + dq, -2 * step, 2 * step)  # bounded: a joint at its limit cannot wind up
    j = jnp.argmax(jnp.abs(r))
    moves = jnp.abs(r[j]) >= deadband * step
    sign = jnp.where(r[j] < 0, -1.0, 1.0)
    move = jnp.where(moves, 1 + 2 * j + (r[j] < 0), 0)
    suction_action = jnp.where(suction_on, ctl.suction_on_action(n), ctl.suction_off_action(n))
    switch = suction_on != suction_cmd
    paid = r.at[j].add(-jnp.where(moves & ~switch, sign * step, 0.0))
    return jnp.where(switch, suction_action, move).astype(jnp.int32), paid


def bc_policy(env, model: MLP, deadband: float = 0.5, image: dict | None = None, target: str = "motion") -> Policy:
    """Deterministic Policy of a trained BC MLP (params: BCParams) in env's action space.

    ``target`` as BCConfig.target: "label" networks output the ee_delta action's motion itself.

    ``image`` ({"backbone": name, "image_size": S}): the MLP also reads the backbone's features of
    ``obs["images/agent"]``; params are then {"agent": BCParams, "backbone": its variables}
    (`mjxbench.learn.image_input.reader`).
    """
    if env.action_space not in ctl.ACTION_SPACES:
        raise ValueError(f"the MLP policy acts in one of {ctl.ACTION_SPACES}, got action_space={env.action_space!r}")
    if not 0 < deadband <= 1:
        raise ValueError(f"deadband={deadband} must be in (0, 1] (a fraction of the lattice step)")
    if target == "label" and env.action_space != ctl.EE_DELTA:
        raise ValueError(f"an MLP trained with target='label' acts in ee_delta, got action_space={env.action_space!r}")
    n = env.n_joints
    m = LABEL_MOTION if target == "label" else n
    read = image_input.reader(image)

    def predict(params, obs):
        bc, x = read(params, obs)
        out = model.apply(bc.net, bc.obs_norm.normalize(x))
        return bc.dq_norm.unnormalize(out[:m]), out[m] > 0

    if target == "label":
        def act(params: BCParams, obs, key):
            motion, suction_on = predict(params, obs)
            return jnp.concatenate([jnp.clip(motion, -1.0, 1.0), jnp.where(suction_on, 1.0, -1.0)[None]])

        return stateless(act)

    if env.action_space == ctl.EE_DELTA:
        def act(params: BCParams, obs, key):
            dq, suction_on = predict(params, obs)
            return joint_motion_action(env, obs["joints"][:n], dq, suction_on)

        return stateless(act)

    def init(params, obs, key):
        return jnp.zeros((n,), jnp.float32)

    def apply(params: BCParams, obs, residual, key):
        dq, suction_on = predict(params, obs)
        return lattice_action(residual, dq, suction_on, obs["suction"][0] > 0.5, env.controller.joint_step, deadband)

    return Policy(init=init, apply=apply)


def seed_keys(seeds) -> jax.Array:
    return jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, jnp.uint32))


def fit_seeds(fitter: Fitter, train: dict, val: dict, seeds) -> tuple[FitState, dict]:
    """Train one model per seed (vmapped) as one jitted scan over all chunks, no checkpoints.

    -> (states with a leading seed axis, metrics curves {name: (chunks, seeds)}).
    """

    def run(keys):
        state = jax.vmap(fitter.init)(keys)
        step = jax.vmap(fitter.chunk, in_axes=(0, None, None))
        return jax.lax.scan(lambda s, _: step(s, train, val), state, None, length=fitter.chunks)

    return jax.jit(run)(seed_keys(seeds))


# -- the artifact family ---------------------------------------------------------------------------
def artifact_config(problem: BCProblem, hidden, action_space: str = ctl.EE_DELTA, deadband: float = 0.5,
                    image: dict | None = None) -> dict:
    """What `_build_artifact` needs to rebuild the policy of `problem` acting in `action_space`;
    ``image`` as `bc_policy` takes it (absent from the config of an agent without image features)."""
    return policy_config(hidden, int(problem.obs_norm.center.shape[0]), problem.n_joints, action_space, deadband,
                         problem.target, image)


def policy_config(hidden, inputs: int, n_joints: int, action_space: str, deadband: float = 0.5,
                  target: str = "motion", image: dict | None = None) -> dict:
    """artifact_config's dict from its fields (the sweep builds its policies without a BCProblem)."""
    return {"hidden": list(hidden), "inputs": int(inputs), "n_joints": int(n_joints),
            "action_space": action_space, "deadband": float(deadband), **image_input.config_entry(image),
            # absent for the paper's motion target, as artifacts recorded it before labels were a target
            **({"target": target} if target != "motion" else {})}


def _build_artifact(config, env):
    target = config.get("target", "motion")
    n = LABEL_MOTION if target == "label" else int(config["n_joints"])
    f = int(config["inputs"])
    model = MLP(tuple(config["hidden"]), n + 1)
    vec = lambda k: jax.ShapeDtypeStruct((k,), jnp.float32)  # noqa: E731
    like = BCParams(jax.eval_shape(model.init, jax.random.PRNGKey(0), jnp.zeros((1, f))),
                    Normalizer(vec(f), vec(f)), Normalizer(vec(n), vec(n)))
    return bc_policy(env, model, float(config.get("deadband", 0.5)), config.get(image_input.KEY), target), like


register_family(Family("mlp", (ctl.EE_DELTA, ctl.JOINT_DELTA), _build_artifact, trainer="experiments/train_mlp.py",
                       deploy=image_input.deploy, wrap_env=image_input.image_env))
