"""Scratch probe (session 7): does an MSE regressor on the flow heads' own 10-d state learn the label's
state dependence? A 3x256 ReLU MLP from the normalised state (optionally + the previous action) to
the first action, batch 256, Adam with cosine decay; then state_probe.py's sensitivity on the held-out
transport frames.

    python results/ground_flow/mlp_probe.py --store STORE --steps 6000 [--prev-action]
"""

import argparse

import mjxbench  # noqa: F401  (XLA flags before JAX starts)
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from scipy.spatial.transform import Rotation

from mjxbench.demos.dataset import Dataset
from mjxbench.learn.features import suction_command
from mjxbench.learn.splits import episode_split
from mjxbench.vla import data as vdata

p = argparse.ArgumentParser()
p.add_argument("--store", required=True)
p.add_argument("--steps", type=int, default=6000)
p.add_argument("--prev-action", action="store_true")
args = p.parse_args()
ds = Dataset(args.store)
parts = {k: [] for k in ("ee", "suc", "action", "prev", "phase")}
for i in range(len(ds)):
    ep = ds.load(i, ["obs/ee", "obs/suction", "obs/object", "action/ee_delta", "stage/pickup"])
    parts["ee"].append(ep["obs/ee"])
    parts["suc"].append(suction_command(ep))
    parts["action"].append(ep["action/ee_delta"].astype(np.float32))
    parts["prev"].append(vdata.previous_actions(ep["action/ee_delta"]))
    parts["phase"].append(vdata.phase_labels(ep, vdata.DataConfig().place_radius))
A = {k: np.concatenate(v) for k, v in parts.items()}
offsets = np.concatenate([[0], np.cumsum(ds.lengths)])
train_eps, val_eps = episode_split(len(ds), 0.1, 0)


def rows(eps):
    return np.concatenate([np.arange(offsets[e], offsets[e + 1]) for e in eps])


train_rows, val_rows = rows(train_eps), rows(val_eps)
state = np.asarray(vdata.proprio(A["ee"], A["suc"]))
mu, sd = state[train_rows].mean(0), state[train_rows].std(0) + 1e-3
idx = val_rows[A["phase"][val_rows] == 2]  # transport


def inputs(st, prev):
    return np.concatenate([(st - mu) / sd] + ([prev] if args.prev_action else []), -1).astype(np.float32)


class MLP(nn.Module):
    @nn.compact
    def __call__(self, x):
        for width in (256, 256, 256):
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(7)(x)


model = MLP()
x_train = jnp.asarray(inputs(state, A["prev"])[train_rows])
y_train = jnp.asarray(A["action"][train_rows])
params = model.init(jax.random.PRNGKey(0), x_train[:1])
opt = optax.adam(optax.cosine_decay_schedule(1e-3, args.steps, 0.1))


@jax.jit
def train(params, key):
    def step(carry, k):
        p, s = carry
        i = jax.random.randint(k, (256,), 0, len(x_train))
        loss, g = jax.value_and_grad(lambda p: jnp.mean((model.apply(p, x_train[i]) - y_train[i]) ** 2))(p)
        u, s = opt.update(g, s, p)
        return (optax.apply_updates(p, u), s), loss

    return jax.lax.scan(step, (params, opt.init(params)), jax.random.split(key, args.steps))


(params, _), losses = train(params, jax.random.PRNGKey(1))


def first_action(st):
    return np.asarray(model.apply(params, inputs(st, A["prev"][idx])))


base, label = first_action(state[idx]), A["action"][idx]
rot_sens, trans_sens = [], []
for ax in range(3):
    turn = np.zeros(3)
    turn[ax] = np.radians(10)
    q = A["ee"][idx, 3:]
    turned = (Rotation.from_rotvec(turn) * Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], 1))).as_quat()
    ee = A["ee"][idx].copy()
    ee[:, 3:] = np.concatenate([turned[:, 3:], turned[:, :3]], 1)
    rot_sens.append(round(float((first_action(np.asarray(vdata.proprio(ee, A["suc"][idx]))) - base).mean(0)[3 + ax]), 3))
    ee = A["ee"][idx].copy()
    ee[:, ax] += 0.02
    trans_sens.append(round(float((first_action(np.asarray(vdata.proprio(ee, A["suc"][idx]))) - base).mean(0)[ax]), 3))
print(f"mlp prev_action={args.prev_action} {args.steps} steps: train mse {float(losses[-100:].mean()):.4f}; val transport "
      f"rmse trans {np.sqrt(((base - label)[:, :3] ** 2).mean()):.3f} rot {np.sqrt(((base - label)[:, 3:6] ** 2).mean()):.3f}")
print("sensitivity rot", rot_sens, "trans", trans_sens)
