"""What each cheaper physics setting trades: speed against expert success and agreement with C MuJoCo.

    MJXBENCH_CACHE_DIR=0 python benchmarks/physics_trades.py [--scenes desk ground]
        [--settings reference ls_iterations=4 sim_dt=0.01,iterations=3 fast] [--rollouts 100]
        [--batches 64 256] [--out results/physics_trades.json]

A setting is a preset name of `mjxbench.scenes.PHYSICS` or comma-separated PhysicsConfig fields
over the reference (`disable=eulerdamp+warmstart` for tuples). Per scene and setting, with the
cache off so compile seconds are real:

- the scripted expert on `--rollouts` test placements (the evaluator's rollout function and
  keys, full 300-step scan, recording each step's MJX state): compile seconds, run seconds,
  physics steps/s at that batch, pickup / place / align rates;
- agreement: every recorded control step is replayed in C MuJoCo from the same MJX state with
  the same servo targets and suction weld, (a) with the same settings (does MJX step this model
  as MuJoCo does) and (b) with the reference physics (how far the setting moves the physics);
  errors of the piece position (mm) and the arm joints (mrad) after one control step, median /
  95th percentile / max over the steps;
- `--batches`: env_throughput.py's program (physics steps/s, compile) at those batches.

Wall and process-CPU seconds and the load average are recorded with every row: on a shared
machine, compare only settings measured back to back.
"""

import dataclasses
import os
import pathlib
import time

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
import jax
import mujoco
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from env_throughput import mjx_rate
from mjxbench.demos.expert import make_expert
from mjxbench.envs import make
from mjxbench.eval.evaluator import make_rollout, rollout_keys
from mjxbench.provenance import provenance, write_result_json
from mjxbench.scenes import PHYSICS, PhysicsConfig
from mjxbench.scenes.template import compile_task
from mjxbench.sharding import batch_sharding, devices_for


@dataclasses.dataclass(frozen=True)
class Args:
    scenes: tuple[str, ...] = ("desk", "ground")
    settings: tuple[str, ...] = ("reference",)
    rollouts: int = 100
    batches: tuple[int, ...] = ()
    steps: int = 20  # control steps per timed env_throughput call
    out: pathlib.Path = pathlib.Path("results/physics_trades.json")


def parse_setting(text: str) -> PhysicsConfig:
    """A preset name, or "field=value,field=value" over the reference PhysicsConfig."""
    if text in PHYSICS:
        return PHYSICS[text]
    default = PhysicsConfig()
    fields = {f.name for f in dataclasses.fields(PhysicsConfig)}
    values = {}
    for item in text.split(","):
        key, sep, value = item.partition("=")
        if not sep or key not in fields:
            raise ValueError(f"setting {text!r}: {item!r} is not FIELD=VALUE with FIELD in {sorted(fields)} "
                             f"(or use a preset: {sorted(PHYSICS)}).")
        current = getattr(default, key)
        if isinstance(current, tuple):
            values[key] = tuple(v for v in value.split("+") if v)
        elif key == "max_contact_points":
            values[key] = None if value == "None" else int(value)
        else:
            values[key] = type(current)(value)
    return dataclasses.replace(default, **values)


def _snapshot(state):
    """What C MuJoCo needs to replay the next control step from this state."""
    d = state.data
    return {"qpos": d.qpos, "qvel": d.qvel, "ctrl": d.ctrl, "eq_active": d.eq_active, "eq_data": state.info["eq_data"],
            "qacc_warmstart": d.qacc_warmstart, "mocap_pos": d.mocap_pos, "mocap_quat": d.mocap_quat}


def expert_rollouts(env, n: int) -> tuple[dict, dict, dict]:
    """-> (outcomes, per-step snapshots, timings) of the expert on test placements 0..n-1."""
    rollout = make_rollout(env, make_expert(env), env.episode_steps, record=True, observe=_snapshot)
    sharding = batch_sharding(devices_for(n))
    replicated = NamedSharding(sharding.mesh, PartitionSpec())
    fn = jax.jit(rollout, in_shardings=(replicated, sharding), out_shardings=sharding)
    keys = jax.device_put(rollout_keys(0, np.arange(n)), sharding)
    t0, c0 = time.perf_counter(), time.process_time()
    compiled = fn.lower(None, keys).compile()
    timing = {"compile_s": time.perf_counter() - t0, "compile_cpu_s": time.process_time() - c0}
    t0, c0 = time.perf_counter(), time.process_time()
    outcome, traj = jax.device_get(compiled(None, keys))
    timing.update(run_s=time.perf_counter() - t0, run_cpu_s=time.process_time() - c0)
    timing["physics_steps_per_s"] = n * env.episode_steps * env.task.n_substeps / timing["run_s"]
    return outcome, traj, timing


def replay_errors(env, model: mujoco.MjModel, n_substeps: int, traj: dict, valid: np.ndarray) -> dict:
    """One-control-step errors of C MuJoCo (`model`, `n_substeps`) against the recorded MJX steps."""
    obs = traj["observed"]
    d = mujoco.MjData(model)
    piece, n_joints = env._piece_qpos, env.n_joints
    piece_mm, joint_mrad = [], []
    n_rollouts, n_steps = valid.shape
    for r in range(n_rollouts):
        for t in range(n_steps - 1):
            if not valid[r, t]:
                break
            nxt = {k: v[r, t + 1] for k, v in obs.items()}
            d.qpos[:], d.qvel[:] = obs["qpos"][r, t], obs["qvel"][r, t]
            d.qacc_warmstart[:] = obs["qacc_warmstart"][r, t]
            d.mocap_pos[:], d.mocap_quat[:] = obs["mocap_pos"][r, t], obs["mocap_quat"][r, t]
            # Step t's servo targets and suction state are what the env wrote into the next state.
            d.ctrl[:], d.eq_active[:] = nxt["ctrl"], nxt["eq_active"]
            model.eq_data[:] = nxt["eq_data"]
            mujoco.mj_step(model, d, nstep=n_substeps)
            piece_mm.append(1e3 * np.linalg.norm(d.qpos[piece:piece + 3] - nxt["qpos"][piece:piece + 3]))
            joint_mrad.append(1e3 * np.max(np.abs(d.qpos[:n_joints] - nxt["qpos"][:n_joints])))
    stats = {}
    for name, errors in (("piece_mm", piece_mm), ("joint_mrad", joint_mrad)):
        e = np.asarray(errors)
        stats[name] = {"median": float(np.median(e)), "p95": float(np.percentile(e, 95)), "max": float(e.max()),
                       "n": int(e.size)}
    return stats


def measure(scene: str, setting: str, args: Args) -> dict:
    physics = parse_setting(setting)
    env = make(scene, perturbation="paper", physics=physics)
    load0 = os.getloadavg()[0]
    outcome, traj, timing = expert_rollouts(env, args.rollouts)
    valid = np.asarray(traj["valid"])
    reference = make(scene, perturbation="paper", physics="reference")
    agreement = {
        "same_settings": replay_errors(env, compile_task(env.task), env.task.n_substeps, traj, valid),
        "reference_physics": replay_errors(env, compile_task(reference.task), reference.task.n_substeps, traj, valid),
    }
    throughput = []
    for batch in args.batches:
        t0, c0 = time.perf_counter(), time.process_time()
        rate, compile_s = mjx_rate(env, batch, args.steps, devices_for(batch))
        throughput.append({"batch": batch, "physics_steps_per_s": rate, "compile_s": compile_s,
                           "cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - t0})
    return dict(scene=scene, setting=setting, physics=dataclasses.asdict(physics), n_substeps=env.task.n_substeps,
                rollouts=args.rollouts, **{s: float(np.mean(outcome[s])) for s in ("pickup", "place", "align")},
                unstable=int(np.sum(outcome["unstable"])), mean_steps=float(np.mean(outcome["episode_length"])),
                expert=timing, agreement=agreement, throughput=throughput,
                load_average=(load0, os.getloadavg()[0]))


def _row_text(r: dict) -> str:
    e, a = r["expert"], r["agreement"]
    agree = " | ".join(f"{a[k]['piece_mm']['median']:.2f} / {a[k]['piece_mm']['p95']:.2f} / {a[k]['joint_mrad']['p95']:.2f}"
                       for k in ("same_settings", "reference_physics"))
    tput = ", ".join(f"{t['batch']}: {t['physics_steps_per_s']:,.0f} ({t['compile_s']:.0f} s)" for t in r["throughput"])
    return (f"| {r['scene']} | {r['setting']} | {r['pickup']:.0%} / {r['place']:.0%} / {r['align']:.0%} | {r['unstable']} "
            f"| {e['compile_s']:.0f} ({e['compile_cpu_s']:.0f}) | {e['run_s']:.1f} ({e['run_cpu_s']:.1f}) "
            f"| {e['physics_steps_per_s']:,.0f} | {agree} | {tput or '-'} | {r['load_average'][0]:.1f}-{r['load_average'][1]:.1f} |")


def main(args: Args) -> None:
    for setting in args.settings:
        parse_setting(setting)  # refuse a bad setting before compiling anything
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind} x{jax.local_device_count()}, "
          f"load {os.getloadavg()[0]:.1f}")
    print("| scene | setting | expert pickup / place / align | unstable | compile wall (CPU) s | run wall (CPU) s "
          "| physics steps/s (expert batch) | C same settings: piece mm median / p95, joints mrad p95 "
          "| C reference physics: same | env_throughput batch: steps/s (compile) | load |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for scene in args.scenes:
        for setting in args.settings:
            rows.append(measure(scene, setting, args))
            print(_row_text(rows[-1]), flush=True)
            write_result_json(args.out, {"rows": rows, "device": jax.devices()[0].device_kind,
                                         "devices": jax.local_device_count(), **provenance(args)})


if __name__ == "__main__":
    main(tyro.cli(Args))
