"""Where a policy's rollouts end: the panel's offset from the target, in the target frame, at the last
step of each rollout on the first N test placements, and whether it is still held (session 15).

A rollout that picks the panel up and never places it ends where the policy stalled. For the label
MLP on ground, that is the expert's pre-place stand-off, 10 cm up the frame's approach axis
(`ExpertConfig.preplace`; the axis is the target frame's y here), just outside its pre-place gate.

    python results/ground_gate/where_rollouts_end.py checkpoints/ground_mlp [N]
"""

import sys

import mjxbench  # noqa: F401  (XLA flags before JAX starts)
import jax
import jax.numpy as jnp
import numpy as np

from mjxbench import policies
from mjxbench.bench.robustness import RobustnessConfig, policy_env
from mjxbench.envs.rotations import quat_to_mat
from mjxbench.envs.success import orientation_error
from mjxbench.eval.evaluator import make_rollout, rollout_keys


def main(path: str, n: int = 16) -> None:
    _, env = policy_env(path, RobustnessConfig())  # the artifact's scene, episode length and cameras
    policy, params = policies.load(path, env)
    outcomes, traj = jax.jit(make_rollout(env, policy, int(env.episode_steps), record=True))(
        params, rollout_keys(0, np.arange(n)))
    print(f"{path}: {n} test placements (stream test, seed 0), {env.episode_steps} steps")
    for i in range(n):
        last = int(np.asarray(traj["valid"][i]).sum()) - 1
        obs = {k: np.asarray(traj["obs"][k][i, last]) for k in ("object", "target", "suction")}
        target_rot = np.asarray(quat_to_mat(jnp.asarray(obs["target"][3:])))
        offset = target_rot.T @ (obs["object"][:3] - obs["target"][:3])
        # As the align predicate measures it: up to the panel's 180-degree symmetry about its normal.
        angle = np.degrees(float(orientation_error(jnp.asarray(obs["object"][3:]), jnp.asarray(obs["target"][3:]),
                                                   env.task.symmetric_yaw)))
        stages = " ".join(f"{s} {int(np.asarray(outcomes[s])[i])}" for s in ("pickup", "place", "align"))
        print(f"{i:2d} steps {last + 1:3d}  {stages}  offset (cm, target frame) {np.round(100 * offset, 1)}  "
              f"angle {angle:4.1f} deg  held {bool(obs['suction'][1] > 0.5)}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 16)
