"""Train the DQN-imitation (or hierarchical) agent on demonstrations, then evaluate it.

    python experiments/train_dqn.py                                  # CPU smoke run, a few minutes
    python experiments/train_dqn.py --scene desk --agent hrl --demos data/desk100 --seeds 4 --out runs/hrl
    python experiments/train_dqn.py ... --resume                     # continue a killed run

Without --demos it collects --n-demos scripted-expert demonstrations in the joint_delta action
space (the actions the agent learns). Then: offline DQN on the demonstrations, online
epsilon-greedy DQN in --dqn.num-envs vectorised MJX envs, seeds x --dqn.alphas runs vmapped; the
alpha whose greedy actions agree best with the held-out demonstrations is kept and its seeds are
evaluated with the batched evaluator on test placements (perturbed and the fixed one). Writes
<out>/result.json, <out>/curves.png, the policy artifact <out>/artifact (the first seed of the
chosen alpha; `python experiments/evaluate.py --policy <out>/artifact`), orbax checkpoints in
<out>/checkpoints (every --checkpoint-every chunks, and on Ctrl-C or SIGTERM) and TensorBoard event
files in <out>/tensorboard (--no-tensorboard: none).
"""

import tyro

from mjxbench.learn.loop import run_cli
from mjxbench.commands.train_dqn import Args, main

if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))
