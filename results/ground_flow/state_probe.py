"""Scratch probe of issue 13's ground placement (session 7): a pi0 flow head on the proprio state alone.

The image tokens are zeroed, so the head has only what the state tells it. Trains on a state-only
ground store, then (1) the first predicted action on the held-out transport frames against the
label, (2) its sensitivity to the state: rotate the cup 10 deg about x / y / z, or move it 2 cm
along x / y / z, and report the mean change of that axis's action (the expert's P-controller
label would change by -0.349 / -0.4), (3) rollouts on the test placements, for each replanning
period given. Writes <out>/<tag>.json.

    python results/ground_flow/state_probe.py --store STORE --steps 1000 --batch-size 256 \
        --replan 5 1 --overrides '{"state_path": "expert", "state_octaves": 6}' --tag ff6_256
"""

import argparse
import json
import pathlib
import tempfile
import time

import mjxbench  # noqa: F401  (XLA flags before JAX starts)
import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from mjxbench.demos.dataset import Dataset
from mjxbench.envs import make
from mjxbench.eval.evaluator import make_rollout, rollout_keys
from mjxbench.learn.features import suction_command
from mjxbench.learn.splits import episode_split
from mjxbench.policies import Policy
from mjxbench.provenance import provenance, write_result_json
from mjxbench.vla import data as vdata
from mjxbench.vla.text import embed_instructions
from mjxbench.vla.train import TrainConfig, fit
from mjxbench.vla.variants import make_chunked_policy, make_policy_params, make_variant


def load_arrays(store):
    """Per-frame arrays of a state-only store: cup pose, suction command, label, previous label, phase."""
    ds = Dataset(store)
    parts = {k: [] for k in ("ee", "suc", "action", "prev", "phase")}
    for i in range(len(ds)):
        ep = ds.load(i, ["obs/ee", "obs/suction", "obs/object", "action/ee_delta", "stage/pickup"])
        parts["ee"].append(ep["obs/ee"])
        parts["suc"].append(suction_command(ep))
        parts["action"].append(ep["action/ee_delta"].astype(np.float32))
        parts["prev"].append(vdata.previous_actions(ep["action/ee_delta"]))
        parts["phase"].append(vdata.phase_labels(ep, vdata.DataConfig().place_radius))
    return ds, {k: np.concatenate(v) for k, v in parts.items()}


def held_out_transport(ds, val_eps, phase):
    """Rows of the held-out episodes' transport frames."""
    offsets = np.concatenate([[0], np.cumsum(ds.lengths)])
    rows = np.concatenate([np.arange(offsets[e], offsets[e + 1]) for e in val_eps])
    return rows[phase[rows] == 2]


def sensitivity(first_action, A, idx):
    """Mean change of each axis's first action when the cup turns 10 deg about / moves 2 cm along it."""
    base = first_action(np.asarray(vdata.proprio(A["ee"][idx], A["suc"][idx])))
    rot, trans = [], []
    for ax in range(3):
        turn = np.zeros(3)
        turn[ax] = np.radians(10)
        q = A["ee"][idx, 3:]
        turned = (Rotation.from_rotvec(turn) * Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], 1))).as_quat()
        ee = A["ee"][idx].copy()
        ee[:, 3:] = np.concatenate([turned[:, 3:], turned[:, :3]], 1)
        rot.append(float((first_action(np.asarray(vdata.proprio(ee, A["suc"][idx]))) - base).mean(0)[3 + ax]))
        ee = A["ee"][idx].copy()
        ee[:, ax] += 0.02
        trans.append(float((first_action(np.asarray(vdata.proprio(ee, A["suc"][idx]))) - base).mean(0)[ax]))
    return base, rot, trans


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--store", required=True)
    p.add_argument("--variant", default="pi0")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--eval-rollouts", type=int, default=16)
    p.add_argument("--replan", type=int, nargs="+", default=[5])
    p.add_argument("--overrides", default="{}")
    p.add_argument("--tag", required=True)
    p.add_argument("--out", default="results/ground_flow")
    args = p.parse_args()
    over = json.loads(args.overrides)
    ds, A = load_arrays(args.store)
    variant = make_variant(args.variant, horizon=10, state_dim=vdata.STATE_DIM, **over)
    instr = np.asarray(embed_instructions([ds.instructions[0]])[0])
    n = len(A["ee"])
    state = np.asarray(vdata.proprio(A["ee"], A["suc"]))
    frames = vdata.Frames(agent_image=np.zeros((n, 1280), np.float32), wrist_image=np.zeros((n, 1280), np.float32),
                          instruction=np.broadcast_to(instr, (n, 384)).astype(np.float32), state=state,
                          action=A["action"], prev_action=A["prev"], phase=A["phase"], lengths=tuple(ds.lengths))
    train_eps, val_eps = episode_split(frames.n_episodes, 0.1, 0)
    train, val = frames.select(train_eps.tolist()), frames.select(val_eps.tolist())
    sn, an = vdata.fit_normalizers(train)
    t0 = time.time()
    res = fit(variant, vdata.training_batch(train, variant, sn, an), vdata.training_batch(val, variant, sn, an),
              TrainConfig(steps=args.steps, batch_size=args.batch_size), directory=tempfile.mkdtemp(), meta={})
    train_s = time.time() - t0
    last = res.history[-1]
    head = make_policy_params(variant, res.head, sn, an)

    idx = held_out_transport(ds, val_eps, A["phase"])

    def cond_for(st):
        m = len(idx)
        cond = {"agent_image": jnp.zeros((m, 1280)), "wrist_image": jnp.zeros((m, 1280)),
                "instruction": jnp.broadcast_to(jnp.asarray(instr), (m, 384)), "state": sn.normalize(jnp.asarray(st)),
                "prev_action": an.normalize(jnp.asarray(A["prev"][idx]))}
        if variant.config.num_phases and not variant.config.subtasks:
            cond["phase"] = jnp.asarray(A["phase"][idx])
        return cond

    predict = jax.jit(lambda c, k: an.unnormalize(variant.predict_chunk(head["model"], c, k)[..., 0, :]))

    def first_action(st):
        return np.mean([np.asarray(predict(cond_for(st), jax.random.PRNGKey(k))) for k in range(4)], 0)

    base, rot_sens, trans_sens = sensitivity(first_action, A, idx)
    label = A["action"][idx]
    result = {"tag": args.tag, "store": args.store, "variant": args.variant, "steps": args.steps,
              "batch_size": args.batch_size, "overrides": over, "train_s": train_s,
              "train_flow_mse": float(last["train_flow_mse"]), "val_flow_mse": float(last["val_flow_mse"]),
              "val_transport_rmse": {"trans": float(np.sqrt(((base - label)[:, :3] ** 2).mean())),
                                     "rot": float(np.sqrt(((base - label)[:, 3:6] ** 2).mean()))},
              "sensitivity": {"rot_10deg_xyz": rot_sens, "trans_2cm_xyz": trans_sens,
                              "expert_label": {"rot_10deg": -0.349, "trans_2cm": -0.4}},
              "rollouts": {}}
    print(json.dumps({k: v for k, v in result.items() if k != "rollouts"}), flush=True)

    env = make("ground", action_space="ee_delta", perturbation="paper")
    for replan in args.replan:
        policy_fn, init_carry = make_chunked_policy(variant, replan)

        def apply(params, obs, carry, key, policy_fn=policy_fn):
            feats = {"agent_image": jnp.zeros(1280), "wrist_image": jnp.zeros(1280), "instruction": jnp.asarray(instr),
                     "state": vdata.obs_state(obs)}
            return policy_fn(params, feats, carry, key)

        policy = Policy(lambda params, obs, key, init_carry=init_carry: init_carry(()), apply)
        run = jax.jit(make_rollout(env, policy, 300, chunk_steps=25))
        out = jax.device_get(run(head, rollout_keys(0, np.arange(args.eval_rollouts), "test")))
        result["rollouts"][f"replan_{replan}"] = {
            **{k: int(np.sum(out[k])) for k in ("pickup", "place", "align")}, "n": args.eval_rollouts,
            "stream": "test", "seed": 0, "max_steps": 300, "final_distance": np.asarray(out["final_distance"]).tolist()}
        print(args.tag, f"replan {replan}", result["rollouts"][f"replan_{replan}"], flush=True)
    write_result_json(pathlib.Path(args.out) / f"{args.tag}.json", {**result, "provenance": provenance(result)})


if __name__ == "__main__":
    main()
