"""Train a VLA head (pi0 / pi0.5 / OpenVLA-style) on expert demos with images, evaluate it in MJX.

    python experiments/finetune_flow_head.py                           # CPU default run that learns
    python experiments/finetune_flow_head.py --scene ground --variant pi05 --demos data/ground200         --steps 20000 --eval-rollouts 50 --out runs/pi05_ground           # paper scale (GPU)
    python experiments/finetune_flow_head.py ... --resume               # continue a killed run
    python experiments/finetune_flow_head.py --scene ground --from runs/pi0_desk --lora-rank 16         --n-demos 10 --out runs/pi0_desk2ground                         # adapt to the other scene

Without --demos, --n-demos scripted-expert demonstrations with 64x64 camera images are collected
into <out>/demos (resumable, reused by a rerun). Frames become frozen EfficientNet-Lite0 features
(cached beside the store), the head trains on action chunks (see mjxbench/vla/data.py for the
inputs), and the policy is evaluated on perturbed rollouts that render the cameras inside the
jitted MJX loop. --from a policy checkpoint trained on another scene with --lora-rank R trains only
rank-R adapters on the head's transformer (base frozen); the normalisers are refitted on the new
scene's demos. Writes <out>/result.json (Table 2 row: pickup/place/align with intervals, loss
history, training steps/s, per-chunk latency), <out>/loss.png, train-state checkpoints in
<out>/checkpoints, TensorBoard event files in <out>/tensorboard (--no-tensorboard: none) and the
policy checkpoint <out>/policy (experiments/evaluate.py --policy flow).
"""

import tyro

from mjxbench.learn.loop import run_cli
from mjxbench.commands.finetune_flow_head import Args, main

if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))
