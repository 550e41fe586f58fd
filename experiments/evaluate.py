"""Evaluate a policy on a scene under the paper's protocol (50 perturbed test placements by default).

    python experiments/evaluate.py --policy expert [--scene desk] [--eval-rollouts 50] [--eval-seed 0]
    python experiments/evaluate.py --policy runs/dqn/artifact          # any trained policy artifact
    python experiments/evaluate.py --policy dqn --checkpoint runs/dqn    # a run (or checkpoint) by family
        [--out results/desk_dqn.json] [--video results/desk_dqn.mp4]

Placements come from the "test" stream (mjxbench.envs.placements), never one a demonstration
or a model selection used; the result JSON records it.
"""

import tyro

from mjxbench.commands.evaluate import Args, main

if __name__ == "__main__":
    main(tyro.cli(Args))
