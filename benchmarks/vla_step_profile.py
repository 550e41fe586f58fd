"""Where a shipped VLA head's control step goes: physics, camera rendering, the policy (not in CI).

    python benchmarks/vla_step_profile.py [--policy checkpoints/ground_openvla] [--batch 50] [--out PATH]

The head's artifact env (the VisionEnv it observes) on `--batch` test placements; each piece is
jitted and vmapped alone and timed over `--repeats` calls after one warm-up: the wrapped env's
physics step, rendering each camera the env renders and all of them together, the policy's apply
(backbone features and the head's decode, on a replanning step), and the whole env step. The
pieces are timed apart, so their sum is an upper bound of one rollout step (the rollout fuses them).
"""

import dataclasses
import pathlib
import time

import tyro

import mjxbench  # noqa: F401
import jax
import numpy as np

from mjxbench.bench import robustness
from mjxbench.envs.placements import placement_keys
from mjxbench.policies import artifact
from mjxbench.provenance import provenance, write_result_json
from mjxbench.vla.policy import VisionEnv


@dataclasses.dataclass(frozen=True)
class Args:
    policy: pathlib.Path = pathlib.Path("checkpoints/ground_openvla")
    batch: int = 50
    repeats: int = 20
    out: pathlib.Path | None = None  # JSON of the milliseconds per piece


def per_call_ms(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
    jax.block_until_ready(out)
    return 1e3 * (time.perf_counter() - t0) / repeats


def main(args: Args) -> dict:
    _, env = robustness.policy_env(args.policy, robustness.RobustnessConfig())
    if not isinstance(env, VisionEnv):
        raise ValueError(f"{args.policy} is not a VLA head (its env is a {type(env).__name__}, not a VisionEnv)")
    policy, params = artifact.load(args.policy, env)
    keys = jax.numpy.asarray(placement_keys("test", 0, np.arange(args.batch)))
    state = jax.jit(jax.vmap(env.reset))(keys)
    carry = jax.vmap(lambda obs, key: policy.init(params, obs, key))(state.obs, keys)
    act = jax.jit(jax.vmap(lambda obs, c, key: policy.apply(params, obs, c, key)))
    action, _ = act(state.obs, carry, keys)
    inner_state = jax.jit(jax.vmap(env.env.reset))(keys)
    ms = {"physics": per_call_ms(jax.jit(jax.vmap(env.env.step)), inner_state, action, repeats=args.repeats)}
    for camera in env.cameras:
        alone = VisionEnv(env.env, env.image_size, env.wrist_size, cameras=(camera,))
        ms[f"render {camera}"] = per_call_ms(jax.jit(jax.vmap(alone._images)), inner_state.data, repeats=args.repeats)
    ms["render (the env's cameras)"] = per_call_ms(jax.jit(jax.vmap(env._images)), inner_state.data, repeats=args.repeats)
    ms["policy apply"] = per_call_ms(act, state.obs, carry, keys, repeats=args.repeats)
    ms["env step incl. render"] = per_call_ms(jax.jit(jax.vmap(env.step)), state, action, repeats=args.repeats)
    print(f"{args.policy} ({artifact.read_spec(args.policy).family}), {args.batch} envs, cameras {env.cameras}, "
          f"render every {env.render_every} step(s):")
    for name, value in ms.items():
        print(f"  {name:28s} {value:8.1f} ms per control step")
    result = {"policy": str(args.policy), "batch": args.batch, "cameras": list(env.cameras),
              "render_every": env.render_every, "ms_per_control_step": ms, **provenance(args)}
    if args.out is not None:
        print(f"wrote {write_result_json(args.out, result)}")
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
