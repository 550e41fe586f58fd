"""Train the Stage I MLP policy by regression on filtered demonstrations, then evaluate it.

    python experiments/train_mlp.py                                  # CPU smoke run, a few minutes
    python experiments/train_mlp.py --scene desk --demos data/desk100 --seeds 4 --out runs/mlp
    python experiments/train_mlp.py ... --resume                     # continue a killed run

Without --demos it collects --n-demos scripted-expert demonstrations, driven in
--demo-action-space: ee_delta (default) gives the smooth joint motion the MLP regresses best
(desk, 100 demos: 62% perturbed pickups from joint_delta demos, see the agents' notes);
joint_delta gives exactly train_dqn.py's dataset. The demonstrated joint motion is smoothed
(25-sample moving average, twice, within suction phases), split by episode into training and
validation, and regressed by a 3-layer ReLU MLP (seeds vmapped); the policy executes its joint
motion as Cartesian ee_delta actions. Writes <out>/result.json, <out>/curves.png, the policy
artifact <out>/artifact (seed 0; `python experiments/evaluate.py --policy <out>/artifact`), orbax
checkpoints in <out>/checkpoints (also on Ctrl-C or SIGTERM) and TensorBoard event files in
<out>/tensorboard (--no-tensorboard: none).
"""

import tyro

from mjxbench.learn.loop import run_cli
from mjxbench.commands.train_mlp import Args, main

if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))
