"""DQN imitation (paper Stage I/III): TD learning on the shaped reward, seeded by demonstrations.

Reward R = -alpha * D, D the env's distance to the current target (cup to grasp point plus
panel to target before the panel is held, panel to target after). Loss per sampled transition:

    TD:      (R + gamma * Q_target(o', argmax_u' Q(o', u')) - Q(o, u))^2     (double-Q switch)
    margin:  max_u [Q(o, u) + m * (u != u_demo)] - Q(o, u_demo)              (demonstrations only)

The margin term (DQfD, Hester et al. 2018) is the "imitation" part: a Q-function fitted by TD
on expert data alone never sees the other actions and ranks them arbitrarily. alpha sets how
strongly the distance shaping competes with that margin, so it is tuned on the demonstrations
as the paper describes: each alpha in `DQNConfig.alphas` is trained in parallel (vmapped with
the seeds) and the one whose greedy actions agree best with held-out demonstrations is kept.

Training is two phases of jitted chunks over one state pytree (params, target params, optimizer,
flashbax replay buffer, vectorised MJX env states, RNG, counters):
- offline: minibatches of demonstration transitions (joint_delta labels, rewards from the
  recorded observations);
- online: epsilon-greedy acting in `num_envs` auto-resetting envs, transitions into the replay
  buffer, updates on batches mixing replay and demonstrations; optional observation noise (what
  the agent sees and stores) and actuation noise (a random action executed in place of the
  chosen one, which the agent does not see), the robustness injection of the paper.
`make_train` composes them as one `lax.scan` program with the runs (seeds x alphas) vmapped,
PureJaxRL style; the CLI runs the same chunks one by one to checkpoint between them.

Several Q-networks can share one trainer (`Encoder.heads`): each transition names the head
that acts on it, each head has its own parameters, loss and optimizer state, and a transition
whose next state belongs to another head bootstraps from that head (the hierarchical agent's
pickup -> installation hand-over). The plain DQN has one head.

With `DQNConfig.agent_image` the Q-network's input also holds the frozen backbone's pooled
features of the agent-view image, as the MLP's `BCConfig.agent_image` (`mjxbench.learn.image_input`):
the demonstrations' from the store's feature cache, the online envs' and the test envs' from their
rendered agent view (issue 12, modality matching).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import flashbax as fbx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mjxbench.agents.networks import QNetwork
from mjxbench.learn import image_input
from mjxbench.learn.demos import DemoSteps
from mjxbench.learn.features import obs_features, object_pose
from mjxbench.learn.normalize import Normalizer
from mjxbench.envs import controllers as ctl
from mjxbench.envs.placements import training_keys
from mjxbench.envs import success
from mjxbench.policies import Policy, stateless
from mjxbench.policies.artifact import Family, register_family
from mjxbench.sharding import check_cpu_batch, devices_for, replicate, split_batch


@dataclasses.dataclass(frozen=True)
class NoiseConfig:
    enabled: bool = False
    obs_std: float = 0.05  # Gaussian observation noise, in units of each feature's demo std
    action_prob: float = 0.05  # probability the env executes a random action instead

    def __post_init__(self):
        if self.obs_std < 0 or not 0 <= self.action_prob <= 1:
            raise ValueError(f"noise obs_std={self.obs_std} must be >= 0 and action_prob={self.action_prob} in [0, 1]")


@dataclasses.dataclass(frozen=True)
class DQNConfig:
    hidden: tuple[int, ...] = (256, 256)  # two hidden layers + output: the paper's 3 layers
    dueling: bool = False
    double_q: bool = True
    learning_rate: float = 5e-4  # the paper's
    gamma: float = 0.97
    alphas: tuple[float, ...] = (1.0, 10.0)  # reward scales tuned on held-out demonstrations
    margin: float = 0.8
    margin_weight: float = 1.0
    batch_size: int = 128
    target_period: int = 250  # gradient updates between hard target-network copies
    max_grad_norm: float = 10.0
    steps_per_chunk: int = 100  # offline updates / online iterations per jitted chunk
    offline_updates: int = 2000
    online_iterations: int = 0  # each: one step of every env, then `updates_per_iteration` updates
    num_envs: int = 8
    # The online envs are split over this many local devices (CPU cores or GPUs); None: the most
    # that divide num_envs. Same numbers as one device, to float rounding (tests/test_agents.py).
    devices: int | None = None
    updates_per_iteration: int = 1
    # Online defaults from a desk-scene comparison (8 demos, 300 iterations, 16 evaluation rollouts):
    # half the batch from demonstrations with epsilon 0.1 -> 0.01 kept 88% pickups, a quarter
    # with epsilon 0.3 -> 0.02 fell from 88% to 0% as exploration data swamped the margin loss.
    demo_fraction: float = 0.5  # share of each online batch drawn from the demonstrations
    buffer_size: int = 20_000
    eps_start: float = 0.1
    eps_end: float = 0.01
    eps_decay: int = 200  # online iterations of linear epsilon decay
    val_fraction: float = 0.2
    noise: NoiseConfig = NoiseConfig()
    # Append the frozen backbone's agent-view features to the Q-network's input (needs demos with images).
    agent_image: bool = False

    def __post_init__(self):
        if not self.alphas or any(not a > 0 for a in self.alphas):
            raise ValueError(f"alphas={self.alphas} must be a non-empty tuple of values > 0 (R = -alpha * D)")
        if not 0 < self.gamma < 1:
            raise ValueError(f"gamma={self.gamma} must be in (0, 1)")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate={self.learning_rate} must be > 0")
        if self.devices is not None and self.devices < 1:
            raise ValueError(f"devices={self.devices} must be >= 1 or None")
        for name in ("batch_size", "target_period", "steps_per_chunk", "num_envs", "updates_per_iteration", "buffer_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        for name in ("offline_updates", "online_iterations"):
            value = getattr(self, name)
            if value < 0 or value % self.steps_per_chunk:
                raise ValueError(f"{name}={value} must be >= 0 and a multiple of steps_per_chunk={self.steps_per_chunk}")
        if not 0 < self.demo_fraction <= 1 or not 0 <= self.eps_end <= self.eps_start <= 1:
            raise ValueError(
                f"need 0 < demo_fraction <= 1 (got {self.demo_fraction}) and 0 <= eps_end <= eps_start <= 1 "
                f"(got {self.eps_end}, {self.eps_start})"
            )
        if self.online_iterations and self.online_rows < 1:
            raise ValueError(f"demo_fraction={self.demo_fraction} leaves no room for replay samples in a batch of {self.batch_size}")

    @property
    def demo_rows(self) -> int:
        return max(1, int(round(self.batch_size * self.demo_fraction)))

    @property
    def online_rows(self) -> int:
        return self.batch_size - self.demo_rows


# -- rewards from recorded demonstrations ---------------------------------------------------------
def demo_distance(env, steps: DemoSteps) -> np.ndarray:
    """(N,) the env's D after each demonstrated step: its own rule (mjxbench.envs.success.shaped_distance)
    on the recorded observations.

    The episodes record whether the panel is held and where the target is after each step, so
    this holds for perturbed targets too; `test_agents` checks it against the env's D. Rows of its
    `transitions()` (a terminal step has no recorded state after it).
    """
    steps = steps.transitions()
    obj = object_pose(steps.next_obs, steps.q.shape[1])
    distance = success.shaped_distance(steps.next_ee[:, :3], obj[:, :3], obj[:, 3:], steps.target[:, :3],
                                       steps.attached > 0.5, env.task.piece.size)
    return np.asarray(distance, np.float32)


# -- inputs: what each Q-network sees -------------------------------------------------------------
class Encoder(NamedTuple):
    """How observations become Q-network inputs: encode(consts, features) -> (head, inputs (heads, size))."""

    heads: int
    size: int
    encode: Callable[[Any, jax.Array], tuple[jax.Array, jax.Array]]


def flat_encoder(n_features: int) -> Encoder:
    """The plain DQN's: one head, standardised observation features (consts: a Normalizer)."""
    return Encoder(1, n_features, lambda norm, feat: (jnp.zeros((), jnp.int32), norm.normalize(feat)[None]))


class QParams(NamedTuple):
    """A deployed Q-agent: stacked head weights, encoder constants, exploration rate."""

    net: Any
    consts: Any
    epsilon: jax.Array  # 0: greedy; 1: the uniform random policy (same compiled program)


def q_values(net: QNetwork, params, inputs):
    """(heads, A) Q-values of every head from inputs (heads, size); params are stacked per head."""
    return jax.vmap(net.apply)(params, inputs)


def q_policy(env, net: QNetwork, encoder: Encoder, image: dict | None = None) -> Policy:
    """Epsilon-greedy Policy over joint_delta actions (params: QParams; with ``image``, the agent-view
    features' config, {"agent": QParams, "backbone": its variables}: `mjxbench.learn.image_input.reader`)."""
    if env.action_space != ctl.JOINT_DELTA:
        raise ValueError(f"Q-agents act in the discrete joint_delta space; build the env with "
                         f"make(scene, action_space='joint_delta') (got {env.action_space!r})")
    read = image_input.reader(image)

    def act(params, obs, key):
        params, features = read(params, obs)
        head, inputs = encoder.encode(params.consts, features)
        greedy = jnp.argmax(q_values(net, params.net, inputs)[head]).astype(jnp.int32)
        k_explore, k_action = jax.random.split(key)
        random = jax.random.randint(k_action, (), 0, net.num_actions, jnp.int32)
        return jnp.where(jax.random.uniform(k_explore) < params.epsilon, random, greedy)

    return stateless(act)


# -- the trainer ----------------------------------------------------------------------------------
class DQNState(NamedTuple):
    params: Any  # stacked over heads
    target_params: Any
    opt_state: Any
    buffer: Any  # flashbax buffer state (None without an online phase)
    env: Any  # batched env State (None without an online phase)
    key: jax.Array
    alpha: jax.Array
    updates: jax.Array
    iterations: jax.Array  # online iterations done
    # The online phase's noise injection, [observation std, action slip probability] (zeros: off).
    # Data, not a constant of the program: both arms of the noise ablation run one compiled program.
    noise: jax.Array


class Trainer(NamedTuple):
    """init(key, alpha) -> DQNState; offline/online(state, demo, val) -> (state, metrics); all pure."""

    init: Callable
    offline: Callable
    online: Callable
    offline_chunks: int
    online_chunks: int
    demo: dict  # device arrays of the training demonstrations
    val: dict  # and of the held-out ones
    net: QNetwork
    encoder: Encoder
    consts: Any
    devices: int  # the online phase's envs are split over this many local devices

    def params(self, state: DQNState, epsilon: float = 0.0) -> QParams:
        return QParams(state.params, self.consts, jnp.asarray(epsilon, jnp.float32))

    def place(self, tree):
        """`tree` (state, demo, val) replicated over the online phase's devices: call before `online`."""
        return replicate(tree, self.devices)


def transitions(env, encoder: Encoder, consts, steps: DemoSteps, heads: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """Device arrays of demonstration transitions; `heads` (default: the encoder's choice) route them."""
    encode = jax.jit(jax.vmap(lambda f: encoder.encode(consts, f)))
    head, inputs = encode(jnp.asarray(steps.obs))
    next_head, next_inputs = encode(jnp.asarray(steps.next_obs))
    if heads is not None:
        head, next_head = jnp.asarray(heads[0], jnp.int32), jnp.asarray(heads[1], jnp.int32)
    return {
        "inputs": inputs,
        "next_inputs": next_inputs,
        "action": jnp.asarray(steps.action, jnp.int32),
        "distance": jnp.asarray(demo_distance(env, steps)),
        "head": head,
        "next_head": next_head,
        "demo": jnp.ones(len(steps.action), bool),
        "dq": jnp.asarray(steps.dq),
    }


def make_trainer(env, config: DQNConfig, train: DemoSteps, val: DemoSteps, encoder: Encoder | None = None,
                 consts=None, heads: Callable[[DemoSteps], tuple[np.ndarray, np.ndarray]] | None = None,
                 features: Callable[[dict], jax.Array] = obs_features) -> Trainer:
    """A DQN (default: one head over standardised features) on `env` (joint_delta) and demonstrations.

    `features(obs)` is the online envs' observation vector, as the demonstrations' rows hold it
    (with image features: `image_input.bound_reader`, and `env` rendering the agent view)."""
    if env.action_space != ctl.JOINT_DELTA:
        raise ValueError(f"DQN acts in joint_delta; build the env with action_space='joint_delta' (got {env.action_space!r})")
    train, val = train.transitions(), val.transitions()  # TD targets need the next observation
    if config.online_iterations:
        online_size = jax.eval_shape(features, jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs).shape
        if online_size != train.obs.shape[1:]:
            raise ValueError(f"the online envs' observation vectors are {online_size} but the demonstrations' rows "
                             f"{train.obs.shape[1:]}: pass the `features` (and env) that built the demonstrations' rows")
    if encoder is None:
        consts = Normalizer.fit(train.obs)
        encoder = flat_encoder(train.obs.shape[1])
    obs_std = getattr(consts, "obs_norm", consts).scale  # encoder constants carry the observation normaliser
    net = QNetwork(env.num_actions, config.hidden, config.dueling)
    H, A = encoder.heads, env.num_actions
    table = jnp.asarray(ctl.joint_delta_table(env.n_joints, env.controller.joint_step))
    demo = transitions(env, encoder, consts, train, None if heads is None else heads(train))
    val_data = transitions(env, encoder, consts, val, None if heads is None else heads(val))
    tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate))
    online = config.online_iterations > 0
    item = {k: v[0] for k, v in demo.items() if k != "dq"}
    buffer = fbx.make_item_buffer(config.buffer_size, max(config.online_rows, 1), max(config.online_rows, 1),
                                  add_batches=True)
    noise = config.noise

    def init(key, alpha) -> DQNState:
        k_net, k_env, k_run = jax.random.split(key, 3)
        params = jax.vmap(net.init)(jax.random.split(k_net, H), jnp.zeros((H, 1, encoder.size)))
        env_state = None
        if online:
            # Placeholder states flagged done: the first online iteration resets them, so init
            # compiles no physics (eval_shape only traces env.reset).
            shapes = jax.eval_shape(jax.vmap(env.reset), jax.random.split(k_env, config.num_envs))
            env_state = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
            env_state = env_state.replace(done=jnp.ones_like(env_state.done))
        return DQNState(
            params=params,
            target_params=params,
            opt_state=jax.vmap(tx.init)(params),
            buffer=buffer.init(item) if online else None,
            env=env_state,
            key=k_run,
            alpha=jnp.asarray(alpha, jnp.float32),
            updates=jnp.zeros((), jnp.int32),
            iterations=jnp.zeros((), jnp.int32),
            noise=jnp.asarray((noise.obs_std, noise.action_prob) if noise.enabled else (0.0, 0.0), jnp.float32),
        )

    def sample_loss(params, target_params, alpha, b):
        """Per-transition TD and margin losses, and Q(o, u)."""
        q_all = q_values(net, params, b["inputs"])[b["head"]]
        q = q_all[b["action"]]
        next_target = q_values(net, target_params, b["next_inputs"])[b["next_head"]]
        if config.double_q:
            next_online = q_values(net, params, b["next_inputs"])[b["next_head"]]
            bootstrap = next_target[jnp.argmax(next_online)]
        else:
            bootstrap = jnp.max(next_target)
        target = jax.lax.stop_gradient(-alpha * b["distance"] + config.gamma * bootstrap)
        td = (target - q) ** 2
        margins = config.margin * (jnp.arange(A) != b["action"])
        margin = jnp.where(b["demo"], jnp.max(q_all + margins) - q, 0.0)
        return td, margin, q

    def loss_fn(params, target_params, alpha, batch, weight):
        td, margin, q = jax.vmap(lambda b: sample_loss(params, target_params, alpha, b))(batch)
        per_head = []
        for h in range(H):  # each head its own loss, normalised by its own share of the batch
            w = weight * (batch["head"] == h)
            n_h, n_demo = jnp.maximum(w.sum(), 1.0), jnp.maximum((w * batch["demo"]).sum(), 1.0)
            per_head.append(((w * td).sum() / n_h, (w * margin).sum() / n_demo))
        td_h, margin_h = (jnp.stack(x) for x in zip(*per_head, strict=True))
        loss = jnp.sum(td_h + config.margin_weight * margin_h)
        return loss, {"td": td_h.mean(), "margin": margin_h.mean(), "q": jnp.mean(q)}

    def update(state: DQNState, batch, weight) -> tuple[DQNState, dict]:
        grads, aux = jax.grad(loss_fn, has_aux=True)(state.params, state.target_params, state.alpha, batch, weight)
        updates, opt_state = jax.vmap(tx.update)(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        n = state.updates + 1
        target = jax.tree_util.tree_map(lambda t, p: jnp.where(n % config.target_period == 0, p, t),
                                        state.target_params, params)
        return state._replace(params=params, target_params=target, opt_state=opt_state, updates=n), aux

    def demo_batch(key, data, rows):
        # Masked data (mjxbench.bench.sweep) draws only from its setting's first data["rows"] rows.
        n = data["rows"] if "rows" in data else data["action"].shape[0]
        idx = jax.random.randint(key, (rows,), 0, n)
        return {k: v[idx] for k, v in data.items() if k not in ("dq", "rows")}

    def evaluate(state: DQNState, data, prefix, limit=4096):
        rows = data["action"].shape[0]
        data = {k: v[np.linspace(0, rows - 1, min(rows, limit)).astype(int)] for k, v in data.items() if k != "rows"}
        # The recorded TD loss is the Bellman residual of the current network (it bootstraps from
        # itself): against the target network it would jump at every copy, and train and
        # validation curves could not be compared across a copy.
        td, margin, _ = jax.vmap(lambda b: sample_loss(state.params, state.params, state.alpha, b))(
            {k: v for k, v in data.items() if k != "dq"})
        q = jax.vmap(lambda x, h: q_values(net, state.params, x)[h])(data["inputs"], data["head"])
        greedy = jnp.argmax(q, axis=-1)
        return {
            f"{prefix}_td": td.mean(),
            f"{prefix}_margin": margin.mean(),
            f"{prefix}_accuracy": jnp.mean(greedy == data["action"]),
            f"{prefix}_joint_angle_error": jnp.mean(jnp.abs(table[greedy] - data["dq"])),
        }

    def chunk_metrics(state, aux, demo, val):
        return {**jax.tree_util.tree_map(jnp.mean, aux), **evaluate(state, demo, "train"), **evaluate(state, val, "val")}

    def offline_chunk(state: DQNState, demo, val):
        def body(state, _):
            key, k_batch = jax.random.split(state.key)
            state = state._replace(key=key)
            return update(state, demo_batch(k_batch, demo, config.batch_size), jnp.ones(config.batch_size))

        state, aux = jax.lax.scan(body, state, None, length=config.steps_per_chunk)
        return state, chunk_metrics(state, aux, demo, val)

    def epsilon(iterations):
        frac = jnp.clip(1.0 - iterations / max(config.eps_decay, 1), 0.0, 1.0)
        return config.eps_end + (config.eps_start - config.eps_end) * frac

    n_devices = devices_for(config.num_envs, config.devices)
    if config.online_iterations:
        check_cpu_batch(config.num_envs, n_devices, "DQNConfig.num_envs")
    reset_envs = split_batch(jax.vmap(env.reset), n_devices)
    step_envs = split_batch(jax.vmap(env.step), n_devices)

    def online_iteration(state: DQNState, demo):
        key, k_obs, k_eps, k_rand, k_act, k_exec, k_reset, k_demo, k_replay = jax.random.split(state.key, 9)
        n_env = config.num_envs
        # Auto-reset at the start of an iteration: envs whose episode ended last time start anew.
        fresh = reset_envs(training_keys(jax.random.split(k_reset, n_env)))
        ended = state.env.done > 0
        current = jax.tree_util.tree_map(
            lambda f, s: jnp.where(jnp.reshape(ended, (-1,) + (1,) * (s.ndim - 1)), f, s), fresh, state.env)
        feats = jax.vmap(features)(current.obs)
        # Without noise (zeros) both lines change nothing: + 0.0, and no draw is below probability 0.
        feats = feats + state.noise[0] * obs_std * jax.random.normal(k_obs, feats.shape)
        head, inputs = jax.vmap(lambda f: encoder.encode(consts, f))(feats)
        q = jax.vmap(lambda x, h: q_values(net, state.params, x)[h])(inputs, head)
        random = jax.random.randint(k_rand, (n_env,), 0, A, jnp.int32)
        eps = epsilon(state.iterations)
        action = jnp.where(jax.random.uniform(k_eps, (n_env,)) < eps, random, jnp.argmax(q, -1).astype(jnp.int32))
        slip = jax.random.uniform(k_act, (n_env,)) < state.noise[1]
        executed = jnp.where(slip, jax.random.randint(k_exec, (n_env,), 0, A, jnp.int32), action)
        nxt = step_envs(current, executed)
        next_feats = jax.vmap(features)(nxt.obs)
        next_head, next_inputs = jax.vmap(lambda f: encoder.encode(consts, f))(next_feats)
        items = {"inputs": inputs, "next_inputs": next_inputs, "action": action, "distance": nxt.metrics["distance"],
                 "head": head, "next_head": next_head, "demo": jnp.zeros(n_env, bool)}
        buf = buffer.add(state.buffer, items)
        done = nxt.done > 0
        state = state._replace(key=key, buffer=buf, env=nxt, iterations=state.iterations + 1)

        def one_update(state, keys):
            k_d, k_r = keys
            replay = buffer.sample(state.buffer, k_r).experience
            batch = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), demo_batch(k_d, demo, config.demo_rows), replay)
            weight = jnp.concatenate([jnp.ones(config.demo_rows), jnp.full(config.online_rows, 1.0) * buffer.can_sample(state.buffer)])
            return update(state, batch, weight)

        keys = (jax.random.split(k_demo, config.updates_per_iteration), jax.random.split(k_replay, config.updates_per_iteration))
        state, aux = jax.lax.scan(one_update, state, keys)
        stats = {
            "episodes": done.sum(),
            "pickups": (done * nxt.metrics["pickup"]).sum(),
            "places": (done * nxt.metrics["place"]).sum(),
            "distance": nxt.metrics["distance"].mean(),
            "epsilon": eps,
        }
        return state, (jax.tree_util.tree_map(jnp.mean, aux), stats)

    def online_chunk(state: DQNState, demo, val):
        state, (aux, stats) = jax.lax.scan(lambda s, _: online_iteration(s, demo), state, None, length=config.steps_per_chunk)
        episodes = stats["episodes"].sum()
        metrics = chunk_metrics(state, aux, demo, val)
        metrics.update(
            episodes=episodes,
            # rates of the episodes that ended in this chunk (NaN when none ended)
            online_pickup=stats["pickups"].sum() / episodes,
            online_place=stats["places"].sum() / episodes,
            online_distance=stats["distance"].mean(),
            epsilon=stats["epsilon"][-1],
        )
        return state, metrics

    return Trainer(init, offline_chunk, online_chunk, config.offline_updates // config.steps_per_chunk,
                   config.online_iterations // config.steps_per_chunk, demo, val_data, net, encoder, consts, n_devices)


def run_keys(config: DQNConfig, seeds) -> tuple[jax.Array, jax.Array]:
    """(keys, alphas) of every run: the seeds x alphas grid, alpha-major."""
    seeds = [int(s) for s in seeds]
    alphas = np.repeat(np.asarray(config.alphas, np.float32), len(seeds))
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds * len(config.alphas), jnp.uint32))
    return keys, jnp.asarray(alphas)


def make_train(trainer: Trainer) -> Callable:
    """train(keys, alphas) -> (final states, (offline metrics, online metrics)): one jittable program."""

    def train(keys, alphas):
        state = jax.vmap(trainer.init)(keys, alphas)
        offline = jax.vmap(trainer.offline, in_axes=(0, None, None))
        online = jax.vmap(trainer.online, in_axes=(0, None, None))
        curves = []
        for phase, chunks in ((offline, trainer.offline_chunks), (online, trainer.online_chunks)):
            metrics = None
            if chunks:  # a phase of 0 chunks is not traced: without an online phase there is no env state
                state, metrics = jax.lax.scan(lambda s, _, f=phase: f(s, trainer.demo, trainer.val), state, None, length=chunks)
            curves.append(metrics)
        return state, tuple(curves)

    return train


def select_alpha(config: DQNConfig, final_val_accuracy, n_seeds: int) -> dict:
    """The alpha whose runs' greedy actions agree best (mean over seeds) with held-out demonstrations."""
    acc = np.asarray(final_val_accuracy, float).reshape(len(config.alphas), n_seeds)
    best = int(np.argmax(acc.mean(1)))
    return {
        "alpha": float(config.alphas[best]),
        "index": best,
        "runs": list(range(best * n_seeds, (best + 1) * n_seeds)),
        "val_accuracy": {str(a): acc[i].tolist() for i, a in enumerate(config.alphas)},
    }


# -- the artifact family ---------------------------------------------------------------------------
def artifact_config(trainer: Trainer, config: DQNConfig, image: dict | None = None) -> dict:
    """What the dqn / hrl families need to rebuild `trainer`'s Q-network (hrl adds its subgoal net);
    ``image`` as `q_policy` takes it (absent from the config of an agent without image features)."""
    features = getattr(trainer.consts, "obs_norm", trainer.consts).center.shape[0]
    return {"hidden": list(config.hidden), "dueling": bool(config.dueling), "num_actions": int(trainer.net.num_actions),
            "features": int(features), **image_input.config_entry(image)}


def q_network(config, env) -> QNetwork:
    if int(config["num_actions"]) != env.num_actions:
        raise ValueError(f"the Q-network has {config['num_actions']} actions, the env's joint_delta space "
                         f"{env.num_actions}: evaluate it with the arm it was trained on")
    return QNetwork(env.num_actions, tuple(config["hidden"]), bool(config["dueling"]))


def q_params_like(net: QNetwork, encoder: Encoder, consts_like) -> QParams:
    """Template (ShapeDtypeStructs) of a deployed agent's QParams."""
    def init(key):
        return jax.vmap(net.init)(jax.random.split(key, encoder.heads), jnp.zeros((encoder.heads, 1, encoder.size)))

    return QParams(jax.eval_shape(init, jax.random.PRNGKey(0)), consts_like, jax.ShapeDtypeStruct((), jnp.float32))


def normalizer_like(size: int) -> Normalizer:
    vec = jax.ShapeDtypeStruct((int(size),), jnp.float32)
    return Normalizer(vec, vec)


def _build_artifact(config, env):
    net, encoder = q_network(config, env), flat_encoder(int(config["features"]))
    return (q_policy(env, net, encoder, config.get(image_input.KEY)),
            q_params_like(net, encoder, normalizer_like(config["features"])))


register_family(Family("dqn", ctl.JOINT_DELTA, _build_artifact, trainer="experiments/train_dqn.py",
                       deploy=image_input.deploy, wrap_env=image_input.image_env))
