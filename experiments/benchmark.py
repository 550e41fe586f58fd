"""The paper's benchmark stages from one command: result JSONs, regenerated tables, shipped policies.

    python experiments/benchmark.py --stage 1                 # Table 1 (desk) and the RL agents on ground
    python experiments/benchmark.py --stage 2                 # Table 2: pi0 / pi05 / openvla per scene
    python experiments/benchmark.py --stage all --quick      # every stage at CI size, under runs/benchmark-quick/
    python experiments/benchmark.py --stage all --checkpoints checkpoints/  # also rebuild every shipped policy
    python experiments/benchmark.py --stage 3 | sweep | robustness      # see mjxbench/bench/stages.py

Stage 1, per scene of --rl-scenes: --n-demos scripted-expert demonstrations driven in joint_delta
(the demonstration placement stream), then on the SAME demonstrations the MLP (regression, acting
on the joint lattice), the DQN and the hierarchical agent, each evaluated on the same --eval-rollouts
perturbed test placements and the fixed placement. Desk is Table 1 as the paper ran it (--mlp: its
MLP), with one extra, labelled row: the MLP on ee_delta demonstrations regressing their ee_delta
label, acting in ee_delta (mlp_ee, desk only; --mlp-ee). The other scenes get their own table with
Table 1's columns, place and align. Ground's DQN and HRL learn from joint_delta demonstrations that
pick up (the joint_delta expert never inserts the ground panel, RL_DEMO_REQUIRE); ground's MLP
(--mlp-ground) from ee_delta demonstrations that align, regressing their label (3 x 256, 6000
steps: the learner that places there, results/ground_place/). Stage 2: the three VLA variants per
scene of --scenes through experiments/finetune_flow_head.py, on one demonstration store with
images per scene (--n-demos-desk / --n-demos-ground). Every trainer's own main runs with its own
defaults except what is set here; each writes its run under <runs>/, and its result JSON (config,
seeds, git revision, versions, placement stream) is copied to <out>/table1/ (desk),
<out>/table1_<scene>/ or <out>/table2/, after which <out>/README.md's tables are regenerated
(python -m mjxbench.eval.report <out>). --reuse keeps a finished run of the same config, and a
sweep learner's curve of the same settings and demonstrations (--stage sweep: one new learner trains alone).

With --checkpoints DIR each trained policy is shipped to DIR/<scene>_<family>/ (Table 1's extra
rows to DIR/<scene>_<row>/, e.g. desk_mlp_ee) by mjxbench.policies.reference.ship: its artifact, and an expected.json
recorded by replaying it on --ci-rollouts test placements exactly as tests/test_cli_smoke.py
does (the hull of that replay's interval and the --eval-rollouts-placement one).
--quick: CI size (few demonstrations, short training, few rollouts); its numbers are no result.
.ci/run runs it and tests/test_benchmark.py checks what it wrote. Its stages share compiled programs
(see quick()): one desk env config, the ee_delta row trained on Stage II's image store, the
robustness curves in the sweep's grid programs (the sweep's label MLP learns from that image store
too, counts 2 and 4, and its grid is desk_mlp_ee's), the ablation's off arm Stage I's DQN run.
"""

import tyro

from mjxbench.learn.loop import run_cli
from mjxbench.commands.benchmark import Args, main

if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))
