"""Collect scripted-expert demonstrations into an episode store (resumable).

    python experiments/collect_demos.py --scene desk --n-demos 100 --out data/desk100 [--collect.image-size 64]
    python experiments/collect_demos.py ... --source operator [--operator.delay 6 --operator.pause-prob 0.05]

--source operator drives the expert through the teleoperation interface of --action-space
(ee_delta: keyboard, joint_delta: sliders) with a simulated operator's reaction delay, overshoot,
mistakes and pauses (mjxbench.demos.operator); its episodes record the executed actions.

Interrupt it at any time: rerunning the same command continues after the last complete episode,
and the store never holds a half-written episode that a reader would accept. It may continue with
another --collect.batch-size (or on other devices): meta.json's provenance records each session's
arguments, git revision, versions and devices (mjxbench.demos.dataset).
"""

import tyro

from mjxbench.commands.collect_demos import Args, collect_to_store

if __name__ == "__main__":
    collect_to_store(tyro.cli(Args))
