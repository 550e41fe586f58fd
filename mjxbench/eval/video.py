"""Rollout videos: MuJoCo's OpenGL renderer where a GL context exists, else the JAX ray caster."""

from __future__ import annotations

from pathlib import Path

import jax
import mujoco
import numpy as np

from mjxbench.eval.evaluator import make_rollout, rollout_keys


def _record_states(env, policy, params, n: int, seed: int, max_steps: int):
    observe = lambda s: {"qpos": s.data.qpos, "mocap_pos": s.data.mocap_pos, "mocap_quat": s.data.mocap_quat}  # noqa: E731
    run = jax.jit(make_rollout(env, policy, max_steps, record=True, observe=observe))
    outcome, traj = jax.device_get(run(params, rollout_keys(seed, np.arange(n))))
    return outcome, traj["observed"], traj["valid"]


def _frames_opengl(env, states, valid, camera: str, size: int):
    model = env.mj_model
    data = mujoco.MjData(model)
    frames = []
    with mujoco.Renderer(model, size, size) as renderer:
        for b in range(valid.shape[0]):
            for t in np.flatnonzero(valid[b]):
                data.qpos[:] = states["qpos"][b, t]
                data.mocap_pos[:] = states["mocap_pos"][b, t]
                data.mocap_quat[:] = states["mocap_quat"][b, t]
                mujoco.mj_forward(model, data)
                renderer.update_scene(data, camera=camera)
                frames.append(renderer.render())
    return frames


def _frames_raycast(env, states, valid, camera: str, size: int):
    from mujoco import mjx

    from mjxbench.envs.render import make_renderer

    render = make_renderer(env.mj_model, camera, size, size)
    d0 = env._data0

    @jax.jit
    def frame(qpos, mocap_pos, mocap_quat):
        d = d0.replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat)
        return render(mjx.kinematics(env.mjx_model, d))[0]

    return [
        np.asarray(frame(states["qpos"][b, t], states["mocap_pos"][b, t], states["mocap_quat"][b, t]))
        for b in range(valid.shape[0])
        for t in np.flatnonzero(valid[b])
    ]


def write_rollout_video(env, policy, params, path, *, n: int = 2, seed: int = 0, max_steps: int | None = None,
                        camera: str = "agentview", size: int = 256) -> Path:
    """Render the first `n` evaluation rollouts (same keys as the evaluator) to an mp4."""
    import mediapy

    outcome, states, valid = _record_states(env, policy, params, n, seed, int(max_steps or env.episode_steps))
    try:
        frames = _frames_opengl(env, states, valid, camera, size)
    except Exception as err:  # no GL context on this machine (headless without EGL/OSMesa)
        print(f"MuJoCo's OpenGL renderer is unavailable ({type(err).__name__}: {err}); using the JAX ray caster")
        frames = _frames_raycast(env, states, valid, camera, size)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mediapy.write_video(str(path), np.stack(frames), fps=round(1 / env.task.ctrl_dt))
    return path
