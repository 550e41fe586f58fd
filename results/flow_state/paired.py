"""Paired comparison of two evaluations on the same test placements (this directory's tables).

    python results/flow_state/paired.py A.json B.json            # finetune_flow_head result.json files
    python results/flow_state/paired.py CMP.json:1 CMP.json:2    # rows of a pretrain_flow_head comparison
    python results/flow_state/paired.py R.json:5 R.json:sample_noise=0   # named rows (ground_gate/replan_every.py)
    python results/flow_state/paired.py R.json@2 R2.json@2       # robustness curves at magnitude 2x

Two heads on the same placements are not independent Bernoulli samples, so beside each rate's Wilson
interval it prints, per stage, the placements only A / only B succeeded on and the exact two-sided
McNemar p-value (binomial test on those discordant pairs): the rates can overlap in their
intervals while the pairs still separate the heads.
"""

import json
import sys

import numpy as np
from mjxbench.eval.stats import paired_test, wilson_interval

STAGES = ("pickup", "place", "align")


def load(spec: str) -> tuple[str, dict]:
    spec, _, magnitude = spec.partition("@")
    path, _, row = spec.partition(":")
    payload = json.loads(open(path).read())
    if magnitude:
        # A robustness curve holds a list of rollouts per magnitude.
        m = [float(x) for x in payload["magnitudes"]].index(float(magnitude))
        return f"{path} at {magnitude}x", {stage: payload["per_rollout"][stage][m] for stage in STAGES}
    if row:
        rows = payload["rows"]
        # A list of comparison rows by index, or rows by name (results/ground_gate/replan_every.py's).
        r = rows[row] if isinstance(rows, dict) else rows[int(row)]
        label = f" ({r['method']}, {r['n_demos']} demos)" if "method" in r else ""
        return f"{path}:{row}{label}", r["per_rollout"]
    return path, payload["per_rollout"]


def main(a_spec: str, b_spec: str) -> None:
    (a_name, a), (b_name, b) = load(a_spec), load(b_spec)
    print(f"A = {a_name}\nB = {b_name}")
    for stage in STAGES:
        x, y = np.asarray(a[stage], bool), np.asarray(b[stage], bool)
        test = paired_test(x, y)  # refuses evaluations over different placements
        only_a, only_b, p = test["only_a"], test["only_b"], test["p"]
        rates = []
        for v in (x, y):
            lo, hi = wilson_interval(int(v.sum()), v.size)
            rates.append(f"{100 * v.mean():.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]")
        print(f"{stage:6s} A {rates[0]:16s} B {rates[1]:16s} only A {only_a:2d} / only B {only_b:2d}  McNemar p={p:.3f}")
    for v, name in ((a, "A"), (b, "B")):
        if "final_distance" in v:  # finetune_flow_head results record it, comparison rows do not
            print(f"median final distance {name}: {np.median(v['final_distance']):.3f} m")


if __name__ == "__main__":
    main(*sys.argv[1:])
