"""A shipped VLA head's test rollouts with one execution setting changed, the same parameters,
placements and episode length, so the difference is that setting alone:

- executing k actions of each predicted chunk before it replans (session 16): its own replan_every
  against k = 1 (closed loop, as the label MLP acts);
- ``--sample-noise S``: the flow's sampling noise scaled by S (session 17; 0 integrates from the
  zero chunk, one deterministic chunk per observation, as the label MLP's one action; FlowHeadConfig.sample_noise).

    python results/ground_gate/replan_every.py checkpoints/ground_pi05 [K ...] [--sample-noise S ...] [--rollouts 50]
"""

import argparse
import json

import mjxbench  # noqa: F401  (XLA flags before JAX starts)
from mjxbench.bench.robustness import episode_steps
from mjxbench.envs import make
from mjxbench.eval.evaluator import EvalConfig, Evaluator
from mjxbench.policies import artifact
from mjxbench.provenance import provenance


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("path")
    parser.add_argument("ks", nargs="*", type=int, default=[])
    parser.add_argument("--sample-noise", nargs="*", type=float, default=[])
    parser.add_argument("--rollouts", type=int, default=50)
    parser.add_argument("--out", default=None, help="JSON of the per-k results")
    args = parser.parse_args()
    spec = artifact.read_spec(args.path)
    # The artifact's scene, ending episodes at the length its replay was checked with.
    base = make(spec.scene, action_space=spec.action_space, episode_steps=episode_steps(args.path))
    fam = artifact.family_of(spec)
    rows = {}
    own = int(spec.config["replan_every"])
    settings = {own: spec.config} | {k: {**spec.config, "replan_every": k} for k in args.ks}
    for noise in args.sample_noise:
        variant = spec.config["variant"]
        settings[f"sample_noise={noise:g}"] = {**spec.config, "variant": {**variant, "config": {**variant["config"], "sample_noise": noise}}}
    for k, config in settings.items():
        env = fam.wrap_env(config, base)  # renders the cameras at every step it replans
        policy, like = artifact.build(spec.family, config, env, spec.module)
        params = fam.deploy(artifact.read_params(spec, like), config, env)
        result = Evaluator(env, policy, EvalConfig(n_rollouts=args.rollouts, max_steps=int(env.episode_steps))).evaluate(params)
        rows[k] = {s: result[s] for s in ("pickup", "place", "align")} | {"per_rollout": result["per_rollout"]}
        print(f"{k if isinstance(k, str) else f'replan_every {k}'}: " + "  ".join(f"{s} {100 * result[s]['rate']:.0f}% "
                                                 f"[{100 * result[s]['ci'][0]:.0f}, {100 * result[s]['ci'][1]:.0f}]"
                                                 for s in ("pickup", "place", "align")), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"artifact": args.path, "rollouts": args.rollouts, "rows": rows, **provenance(vars(args))}, f,
                      indent=1, default=str)


if __name__ == "__main__":
    main()
