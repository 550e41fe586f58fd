"""Frames/s of the JAX ray-cast renderer against MuJoCo's renderers, on a ~20-geom scene.

    python benchmarks/render_throughput.py                      # every method, markdown table
    python benchmarks/render_throughput.py --methods jax mjx_ray --sizes 64

Methods: `jax` / `jax_noshadow` (mjxbench.envs.render, rgb + depth, jit(vmap) over the batch),
`mjx_ray` (depth only: `mjx.ray` per pixel, vmapped), `gl_egl` / `gl_osmesa` (`mujoco.Renderer`,
one frame at a time, rgb then depth: two passes), `warp` (`mjx.create_render_context` +
`mjx.render`, MJX's Warp backend; needs `warp-lang`, found through --warp-path so it can stay out
of the project's environment). Each method runs in its own subprocess, because MUJOCO_GL and
XLA_FLAGS are read once per process. Never part of CI.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np
import tyro

CAMERA = "agentview"


def scene_xml() -> str:
    """A desk, stand, frame, thin panel and a 7-link capsule arm: 21 primitive geoms."""
    links = []
    for i in range(7):
        axis = "0 0 1" if i % 2 == 0 else "0 1 0"
        links.append(
            f'<body name="link{i}" pos="0 0 {0.0 if i == 0 else 0.14}">'
            f'<joint name="j{i}" type="hinge" axis="{axis}" range="-2 2"/>'
            f'<geom type="capsule" fromto="0 0 0 0 0 0.14" size="{0.045 - 0.004 * i}" rgba="0.85 0.85 0.88 1"/>'
        )
    arm = (
        "".join(links)
        + (
            '<geom type="cylinder" pos="0 0 0.16" size="0.02 0.02" rgba="0.1 0.1 0.1 1"/>'
            '<geom type="box" pos="0.03 0 0.15" size="0.01 0.02 0.03" rgba="0.3 0.3 0.3 1"/>'
            '<geom type="box" pos="-0.03 0 0.15" size="0.01 0.02 0.03" rgba="0.3 0.3 0.3 1"/>'
        )
        + "</body>" * 7
    )
    return f"""
<mujoco model="render_bench">
  <default><geom contype="0" conaffinity="0"/></default>
  <visual><headlight ambient="0.3 0.3 0.3" diffuse="0.4 0.4 0.4"/></visual>
  <!-- mjx.ray (mujoco-mjx 3.17) fails on a model without materials: it indexes mat_rgba. -->
  <asset><material name="wood" rgba="0.55 0.4 0.25 1"/></asset>
  <worldbody>
    <light pos="0.5 0.3 2.5" dir="-0.4 -0.25 -1" directional="true"/>
    <camera name="{CAMERA}" pos="1.6 -1.1 1.3" xyaxes="0.566 0.824 0 -0.38 0.261 0.887" fovy="55"/>
    <geom name="floor" type="plane" size="0 0 0.05" rgba="0.55 0.55 0.5 1"/>
    <geom name="desk" type="box" pos="0.55 0 0.38" size="0.4 0.5 0.02" material="wood"/>
    <geom type="cylinder" pos="0.9 0.45 0.18" size="0.02 0.18" rgba="0.3 0.3 0.3 1"/>
    <geom type="cylinder" pos="0.9 -0.45 0.18" size="0.02 0.18" rgba="0.3 0.3 0.3 1"/>
    <geom type="cylinder" pos="0.2 0.45 0.18" size="0.02 0.18" rgba="0.3 0.3 0.3 1"/>
    <geom type="cylinder" pos="0.2 -0.45 0.18" size="0.02 0.18" rgba="0.3 0.3 0.3 1"/>
    <geom name="stand" type="box" pos="0.6 -0.3 0.45" size="0.12 0.12 0.05" rgba="0.2 0.5 0.8 1"/>
    <geom name="frame_l" type="box" pos="0.6 0.3 0.55" size="0.02 0.02 0.15" rgba="0.7 0.7 0.2 1"/>
    <geom name="frame_r" type="box" pos="0.6 0.0 0.55" size="0.02 0.02 0.15" rgba="0.7 0.7 0.2 1"/>
    <geom name="frame_b" type="box" pos="0.6 0.15 0.41" size="0.02 0.17 0.01" rgba="0.7 0.7 0.2 1"/>
    <body name="panel" pos="0.6 -0.3 0.51"><freejoint/>
      <geom type="box" size="0.1 0.08 0.005" rgba="0.9 0.9 0.95 1"/></body>
    <body name="base" pos="0 0 0.4"><geom type="cylinder" size="0.08 0.03" rgba="0.2 0.2 0.2 1"/>
      {arm}
    </body>
  </worldbody>
</mujoco>"""


@dataclasses.dataclass(frozen=True)
class Config:
    methods: tuple[str, ...] = ("jax", "jax_noshadow", "mjx_ray", "gl_egl", "gl_osmesa", "warp")
    sizes: tuple[int, ...] = (64, 128)  # square images, pixels per side
    batches: tuple[int, ...] = (1, 16)
    min_seconds: float = 1.0  # each cell is timed for at least this long (after warm-up)
    timeout_s: int = 900  # per method subprocess
    warp_path: str = ""  # a directory holding warp-lang (pip install --target DIR warp-lang==1.18.0)
    worker: str = ""  # internal: run this one method here and print JSON lines


def _batched_data(m, batch: int):
    """`batch` MjData with different arm poses (a fixed seed), forward-computed."""
    import mujoco

    rng = np.random.default_rng(0)
    out = []
    for _ in range(batch):
        d = mujoco.MjData(m)
        d.qpos[7:] = rng.uniform(-0.8, 0.8, size=m.nq - 7)
        d.qpos[:3] = m.qpos0[:3]
        d.qpos[3:7] = [1, 0, 0, 0]
        mujoco.mj_forward(m, d)
        out.append(d)
    return out


def _time(fn, *args, min_seconds: float) -> float:
    """Seconds per call of fn(*args) (already warm), averaged over >= min_seconds and >= 2 calls."""
    n, start = 0, time.perf_counter()
    while n < 2 or time.perf_counter() - start < min_seconds:
        fn(*args)
        n += 1
    return (time.perf_counter() - start) / n


def _blocking(fn):
    """fn, returning only once JAX's asynchronous dispatch has finished computing the result."""
    import jax

    return lambda *args: jax.block_until_ready(fn(*args))


def _check_varied(image, method):
    """Guards the timings against a method that silently renders a blank image."""
    if np.unique(np.asarray(image)).size < 2:
        raise RuntimeError(f"{method} rendered a constant image; its timing would be meaningless.")


def _emit(method, size, batch, seconds_per_call, compile_s=None, note=""):
    row = dict(
        method=method,
        size=size,
        batch=batch,
        fps=batch / seconds_per_call,
        ms_per_call=1e3 * seconds_per_call,
        compile_s=compile_s,
        note=note,
    )
    print(json.dumps(row), flush=True)


def _run_jax(cfg: Config, m, method: str):
    import mjxbench  # noqa: F401  (XLA flags before JAX starts)
    import jax
    from mujoco import mjx

    from mjxbench.envs.render import Lighting, make_renderer

    for size in cfg.sizes:
        for batch in cfg.batches:
            stacked = jax.tree.map(
                lambda *x: jax.numpy.stack(x), *[mjx.put_data(m, d) for d in _batched_data(m, batch)]
            )
            render = make_renderer(m, CAMERA, size, size, lighting=Lighting(shadows=method == "jax"))
            fn = _blocking(jax.jit(jax.vmap(render)))
            start = time.perf_counter()
            _check_varied(fn(stacked)[1], method)
            compile_s = time.perf_counter() - start
            seconds = _time(fn, stacked, min_seconds=cfg.min_seconds)
            _emit(method, size, batch, seconds, compile_s, f"rgb+depth, {jax.devices()[0].platform}")


def _run_mjx_ray(cfg: Config, m):
    import mjxbench  # noqa: F401
    import jax
    from mujoco import mjx

    from mjxbench.envs.render import pixel_directions

    mx = mjx.put_model(m)
    cam = m.camera(CAMERA).id

    def depth(d, dirs):
        rays = dirs @ d.cam_xmat[cam].T
        dist, _ = jax.vmap(lambda v: mjx.ray(mx, d, d.cam_xpos[cam], v, geomgroup=(1, 1, 1, 0, 0, 0)))(rays)
        return dist

    fn = _blocking(jax.jit(jax.vmap(depth, in_axes=(0, None))))
    for size in cfg.sizes:
        dirs = jax.numpy.asarray(pixel_directions(float(m.cam_fovy[cam]), size, size), dtype=jax.numpy.float32)
        for batch in cfg.batches:
            stacked = jax.tree.map(
                lambda *x: jax.numpy.stack(x), *[mjx.put_data(m, d) for d in _batched_data(m, batch)]
            )
            start = time.perf_counter()
            _check_varied(fn(stacked, dirs), "mjx_ray")
            compile_s = time.perf_counter() - start
            seconds = _time(fn, stacked, dirs, min_seconds=cfg.min_seconds)
            _emit("mjx_ray", size, batch, seconds, compile_s, "depth only; mjx.ray skips cylinders")


def _gl_frames(renderer, datas, with_depth: bool):
    """One frame per data, one after another: mujoco.Renderer has no batched mode."""
    for d in datas:
        renderer.update_scene(d, CAMERA)
        renderer.render()
        if with_depth:
            renderer.enable_depth_rendering()
            renderer.render()
            renderer.disable_depth_rendering()


def _run_gl(cfg: Config, m, method: str):
    import mujoco

    for size in cfg.sizes:
        with mujoco.Renderer(m, size, size) as renderer:
            for batch in cfg.batches:
                datas = _batched_data(m, batch)
                _gl_frames(renderer, datas, True)  # warm-up: context and buffers
                _check_varied(renderer.render(), method)
                for with_depth in (True, False):
                    seconds = _time(_gl_frames, renderer, datas, with_depth, min_seconds=cfg.min_seconds)
                    _emit(method, size, batch, seconds, note="rgb+depth" if with_depth else "rgb only")


def _run_warp(cfg: Config, m):
    import mjxbench  # noqa: F401
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    mx = mjx.put_model(m, impl="warp")

    def render(dx, rc):
        dx = mjx.refit_bvh(mx, dx, rc)
        rgb, depth, _ = mjx.render(mx, dx, rc)
        return rgb, depth

    fn = _blocking(jax.jit(render))
    for size in cfg.sizes:
        for batch in cfg.batches:
            qpos = jnp.stack([jnp.asarray(d.qpos) for d in _batched_data(m, batch)])
            dx = jax.vmap(lambda q: mjx.make_data(m, impl="warp").replace(qpos=q))(qpos)
            dx = jax.jit(jax.vmap(mjx.forward, in_axes=(None, 0)))(mx, dx)
            rc = mjx.create_render_context(
                mjm=m,
                nworld=batch,
                cam_res=(size, size),
                use_textures=False,
                use_shadows=True,
                render_rgb=True,
                render_depth=True,
                enabled_geom_groups=[0, 1, 2],
            )

            start = time.perf_counter()
            _check_varied(fn(dx, rc.pytree())[1], "warp")
            compile_s = time.perf_counter() - start
            seconds = _time(fn, dx, rc.pytree(), min_seconds=cfg.min_seconds)
            _emit("warp", size, batch, seconds, compile_s, f"rgb+depth, shadows, {jax.devices()[0].platform}")


def _worker(cfg: Config):
    import mujoco

    m = mujoco.MjModel.from_xml_string(scene_xml())
    if cfg.worker in ("jax", "jax_noshadow"):
        _run_jax(cfg, m, cfg.worker)
    elif cfg.worker == "mjx_ray":
        _run_mjx_ray(cfg, m)
    elif cfg.worker in ("gl_egl", "gl_osmesa"):
        _run_gl(cfg, m, cfg.worker)
    elif cfg.worker == "warp":
        _run_warp(cfg, m)
    else:
        raise ValueError(f"worker={cfg.worker!r} is not a method; choose from {Config.methods}.")


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.machine()


def main(cfg: Config):
    if cfg.worker:
        return _worker(cfg)
    unknown = [x for x in cfg.methods if x not in Config.methods]
    if unknown:
        raise ValueError(f"methods {unknown} are unknown; choose from {Config.methods}.")
    import mujoco

    m = mujoco.MjModel.from_xml_string(scene_xml())
    print(f"machine: {_cpu_name()}, {os.cpu_count()} cpus; scene: {m.ngeom} geoms; camera {CAMERA}")
    rows, failures = [], {}
    for method in cfg.methods:
        env = dict(os.environ)
        if method.startswith("gl_"):
            env["MUJOCO_GL"] = method.removeprefix("gl_")
        if method == "warp" and cfg.warp_path:
            env["PYTHONPATH"] = os.pathsep.join(filter(None, [cfg.warp_path, env.get("PYTHONPATH")]))
        args = [
            sys.executable,
            __file__,
            "--worker",
            method,
            "--sizes",
            *map(str, cfg.sizes),
            "--batches",
            *map(str, cfg.batches),
            "--min-seconds",
            str(cfg.min_seconds),
        ]
        try:
            proc = subprocess.run(args, env=env, capture_output=True, text=True, timeout=cfg.timeout_s)
            out, err, code = proc.stdout, proc.stderr, proc.returncode
        except subprocess.TimeoutExpired as e:
            out, err, code = e.stdout or "", f"timed out after {cfg.timeout_s} s", -1
            out = out.decode() if isinstance(out, bytes) else out
        got = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
        rows += got
        if code != 0:
            errors = [ln for ln in err.splitlines() if "Error" in ln.split(":")[0] or "timed out" in ln]
            failures[method] = (errors or err.strip().splitlines() or ["(no stderr)"])[-1]
        print(
            f"{method}: {len(got)} cells" + (f", failed: {failures[method]}" if code else ""),
            file=sys.stderr,
            flush=True,
        )

    cells = [(s, b) for s in cfg.sizes for b in cfg.batches]
    print("\n| method | note | " + " | ".join(f"{s}x{s} b{b}" for s, b in cells) + " | compile s |")
    print("|---" * (len(cells) + 3) + "|")
    for key in dict.fromkeys((r["method"], r["note"]) for r in rows):
        mine = {(r["size"], r["batch"]): r for r in rows if (r["method"], r["note"]) == key}
        fps = [f"{mine[c]['fps']:.0f}" if c in mine else "-" for c in cells]
        compiles = [r["compile_s"] for r in mine.values() if r["compile_s"] is not None]
        comp = f"{min(compiles):.1f}-{max(compiles):.1f}" if compiles else "-"
        print(f"| {key[0]} | {key[1]} | " + " | ".join(fps) + f" | {comp} |")
    for method, why in failures.items():
        print(f"| {method} | failed: {why} |" + " |" * (len(cells) + 1))
    print("\nframes/s (batch x calls / s); compile = first call, seconds")


if __name__ == "__main__":
    main(tyro.cli(Config))
