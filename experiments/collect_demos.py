"""Collect scripted-expert demonstrations into an episode store (resumable).

    python experiments/collect_demos.py --scene desk --n-demos 100 --out data/desk100 [--collect.image-size 64]

Interrupt it at any time: rerunning the same command continues after the last complete episode,
and the store never holds a half-written episode that a reader would accept.
"""

import tyro

from mjxbench.commands.collect_demos import Args, collect_to_store

if __name__ == "__main__":
    collect_to_store(tyro.cli(Args))
