"""Serve a policy over a websocket for a robot (or simulated) client, with openpi's protocol.

    python experiments/serve_policy.py --policy runs/dqn/policy        # a policy artifact
    python experiments/serve_policy.py --policy expert --scene desk    # a built-in policy
    python experiments/serve_policy.py ... --host 0.0.0.0 --port 8000

A client connects to ws://HOST:PORT, receives the metadata (scene, action space, observation
spec, action shape), then sends one msgpack'd observation dict per control step and gets
{"actions": (1, *action_shape)} back; a request that does not fit the observation spec gets a
text error and the connection keeps serving. `mjxbench.serving.Client` is such a client, and so
is openpi's `openpi_client.websocket_client_policy.WebsocketClientPolicy`. See mjxbench/serving.py.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
from mjxbench.envs import make
from mjxbench.eval.loading import BUILTIN
from mjxbench.serving import PolicyServer, env_obs_spec


@dataclasses.dataclass(frozen=True)
class Args:
    policy: str = "expert"  # a policy artifact directory, or a built-in policy name (expert, random, noop)
    scene: str | None = None  # built-in policies only: the scene they act in (artifacts record theirs)
    action_space: str = "ee_delta"  # built-in policies only
    host: str = "127.0.0.1"  # 0.0.0.0 to accept clients from other machines
    port: int = 8000  # 0: any free port
    seed: int = 0


def build(args: Args) -> PolicyServer:
    if args.policy in BUILTIN:
        if args.scene is None:
            raise SystemExit(f"--policy {args.policy} is a built-in policy: name its scene with --scene (desk, ground)")
        env = make(args.scene, action_space=args.action_space)
        policy, params, spec = BUILTIN[args.policy](env), None, env_obs_spec(env)
        meta = {"scene": args.scene, "action_space": args.action_space, "policy": args.policy}
    else:
        path = pathlib.Path(args.policy)
        if not path.exists():
            raise SystemExit(f"--policy {args.policy!r} is neither a built-in policy {sorted(BUILTIN)} nor an existing "
                             "policy artifact directory")
        # Policy artifacts (mjxbench.policies.load / artifact.read_spec) record their scene, action
        # space and observation spec; imported here so the built-in path needs none of it.
        from mjxbench.policies.artifact import env_for, load, read_spec

        artifact = read_spec(path)
        env = env_for(path, make(artifact.scene, action_space=artifact.action_space))
        policy, params = load(path, env)
        spec = artifact.obs_spec
        meta = {"scene": artifact.scene, "action_space": artifact.action_space, "policy": str(path)}
    return PolicyServer(policy, params, spec, metadata=meta, seed=args.seed, host=args.host, port=args.port)


def main(args: Args) -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    server = build(args)
    print(f"serving {server.metadata['policy']} on {server.metadata['scene']} at ws://{args.host}:{args.port} "
          f"(observation keys {sorted(server.spec)}, actions {server.action_dtype}{list(server.action_shape)}); Ctrl-C stops")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main(tyro.cli(Args))
