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
from state_probe import held_out_transport, load_arrays, sensitivity  # this folder's probe

from mjxbench.learn.splits import episode_split
from mjxbench.vla import data as vdata

p = argparse.ArgumentParser()
p.add_argument("--store", required=True)
p.add_argument("--steps", type=int, default=6000)
p.add_argument("--prev-action", action="store_true")
args = p.parse_args()
ds, A = load_arrays(args.store)
offsets = np.concatenate([[0], np.cumsum(ds.lengths)])
train_eps, val_eps = episode_split(len(ds), 0.1, 0)
train_rows = np.concatenate([np.arange(offsets[e], offsets[e + 1]) for e in train_eps])
state = np.asarray(vdata.proprio(A["ee"], A["suc"]))
mu, sd = state[train_rows].mean(0), state[train_rows].std(0) + 1e-3
idx = held_out_transport(ds, val_eps, A["phase"])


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


base, rot_sens, trans_sens = sensitivity(first_action, A, idx)
label = A["action"][idx]
print(f"mlp prev_action={args.prev_action} {args.steps} steps: train mse {float(losses[-100:].mean()):.4f}; val transport "
      f"rmse trans {np.sqrt(((base - label)[:, :3] ** 2).mean()):.3f} rot {np.sqrt(((base - label)[:, 3:6] ** 2).mean()):.3f}")
print("sensitivity rot", np.round(rot_sens, 3).tolist(), "trans", np.round(trans_sens, 3).tolist())
