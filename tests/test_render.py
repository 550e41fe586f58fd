"""The JAX ray-cast renderer against MuJoCo's own C ray caster and scene builder."""

import mjxbench  # noqa: F401  (sets XLA flags before JAX starts)

import io
import operator
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjxbench.envs.render import Lighting, make_renderer


def _xyaxes_looking_at(pos, target):
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    forward = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return " ".join(f"{v:.6f}" for v in (*right, *np.cross(right, forward)))


# Every primitive type, a bounded and an infinite plane, a material colour, a collision-only
# (group 3) and an alpha-0 geom that must stay hidden, a thin upright panel the floor's colour,
# and two free bodies. Contacts are off: only kinematics matter here.
SCENE = f"""
<mujoco model="render_test">
  <default><geom contype="0" conaffinity="0"/></default>
  <asset><material name="blue" rgba="0.15 0.3 0.9 1"/></asset>
  <worldbody>
    <camera name="front" pos="1.3 -1.0 1.1" xyaxes="{_xyaxes_looking_at([1.3, -1.0, 1.1], [0, 0, 0.4])}" fovy="50"/>
    <camera name="top" pos="0 0 2.0" xyaxes="1 0 0 0 1 0" fovy="60"/>
    <geom name="floor" type="plane" size="0 0 0.05" rgba="0.55 0.55 0.5 1"/>
    <geom name="wall" type="plane" size="0.8 0.5 0.05" pos="-0.7 0 0.5" zaxis="1 0 0" rgba="0.7 0.6 0.5 1"/>
    <geom name="table" type="box" size="0.35 0.3 0.02" pos="0 0 0.4" material="blue"/>
    <geom name="leg" type="cylinder" size="0.02 0.19" pos="0.3 -0.25 0.19"/>
    <geom name="ball" type="sphere" size="0.07" pos="0.15 -0.15 0.49" rgba="0.9 0.2 0.2 1"/>
    <geom name="rod" type="capsule" fromto="-0.25 -0.2 0.45 -0.1 0.05 0.5" size="0.03" rgba="0.9 0.8 0.2 1"/>
    <geom name="drum" type="cylinder" size="0.05 0.06" pos="-0.15 0.18 0.48" euler="0.5 0.3 0" rgba="0.3 0.8 0.8 1"/>
    <geom name="collision_only" type="box" size="0.1 0.1 0.1" pos="0.15 -0.15 0.5" group="3"/>
    <geom name="invisible" type="sphere" size="0.1" pos="-0.1 -0.1 0.55" rgba="1 1 1 0"/>
    <geom name="upright" type="box" size="0.2 0.005 0.15" pos="0.45 0.4 0.15" rgba="0.55 0.55 0.5 1"/>
    <body name="cube" pos="0.05 0.0 0.5">
      <freejoint/>
      <geom name="cube" type="box" size="0.04 0.04 0.04" rgba="0.2 0.8 0.3 1"/>
    </body>
    <body name="panel" pos="0.5 -0.35 0.03" euler="0 0.2 0.3">
      <freejoint/>
      <geom name="panel" type="box" size="0.2 0.12 0.005" rgba="0.8 0.8 0.85 1"/>
    </body>
  </worldbody>
</mujoco>
"""
H, W = 24, 32


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_string(SCENE)


def _forward(model, cube_pos=(0.05, 0.0, 0.5), cube_quat=(0.9, 0.2, 0.3, 0.1)):
    data = mujoco.MjData(model)
    data.qpos[:3] = cube_pos
    data.qpos[3:7] = np.asarray(cube_quat) / np.linalg.norm(cube_quat)
    mujoco.mj_forward(model, data)
    return data


def _gid(model, name):
    return model.geom(name).id


@pytest.fixture(scope="module")
def data(model):
    return _forward(model)


@pytest.fixture(scope="module")
def render_front(model):
    return jax.jit(make_renderer(model, "front", W, H, segmentation=True))


def _mj_ray_image(model, data, camera, width, height, groups=(1, 1, 1, 0, 0, 0)):
    """Per-pixel C `mj_ray` with the renderer's camera model: depth (-1 = miss), geom ids,
    outward normals and unit view directions, all (H, W, ...)."""
    cam = model.camera(camera).id
    half_h = np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    half_w = half_h * width / height
    xmat = data.cam_xmat[cam].reshape(3, 3)
    depth = np.empty((height, width))
    ids = np.empty((height, width), dtype=int)
    normals, views = np.zeros((height, width, 3)), np.zeros((height, width, 3))
    geomid = np.zeros(1, dtype=np.int32)
    groups = np.array(groups, dtype=np.uint8)
    for r in range(height):
        for c in range(width):
            # z = -1 in the camera frame, so the ray parameter is depth along the optical axis.
            ray = xmat @ [((c + 0.5) / width * 2 - 1) * half_w, (1 - (r + 0.5) / height * 2) * half_h, -1]
            depth[r, c] = mujoco.mj_ray(model, data, data.cam_xpos[cam], ray, groups, 1, -1, geomid, normals[r, c])
            ids[r, c] = geomid[0]
            views[r, c] = ray / np.linalg.norm(ray)
    return depth, ids, normals, views


@pytest.mark.parametrize("camera", ["front", "top"])
def test_depth_and_ids_match_mj_ray(model, data, camera, render_front):
    render = render_front if camera == "front" else jax.jit(make_renderer(model, camera, W, H, segmentation=True))
    _, depth, seg = (np.asarray(x) for x in render(mjx.put_data(model, data)))
    ref_depth, ref_ids, _, _ = _mj_ray_image(model, data, camera, W, H)
    far = model.vis.map.zfar * model.stat.extent
    ref_hit = (ref_depth >= 0) & (ref_depth < far)
    hit = seg >= 0
    assert np.mean(hit == ref_hit) >= 0.99
    assert hit.mean() > 0.5  # the comparison covers most of the image
    both = hit & ref_hit
    np.testing.assert_allclose(depth[both], ref_depth[both], atol=1e-4, rtol=0)
    assert np.mean(seg[both] == ref_ids[both]) >= 0.99
    np.testing.assert_array_equal(depth[~hit], np.float32(far))
    # Every drawable primitive type is exercised by at least one camera.
    if camera == "front":
        seen = {int(model.geom_type[g]) for g in np.unique(seg[hit])}
        assert seen == {
            int(t)
            for t in (
                mujoco.mjtGeom.mjGEOM_PLANE,
                mujoco.mjtGeom.mjGEOM_SPHERE,
                mujoco.mjtGeom.mjGEOM_CAPSULE,
                mujoco.mjtGeom.mjGEOM_CYLINDER,
                mujoco.mjtGeom.mjGEOM_BOX,
            )
        }


def _closeup_scene():
    """One rotated geom per primitive type, far apart, each filling the view of its own camera."""
    shapes = {
        "plane": 'type="plane" size="0.2 0.12 0.05" euler="0.3 -0.4 0.2"',
        "sphere": 'type="sphere" size="0.12"',
        "capsule": 'type="capsule" size="0.06 0.1" zaxis="1 1 -0.4"',
        "cylinder": 'type="cylinder" size="0.09 0.08" euler="0.9 0.5 0.1"',
        "box": 'type="box" size="0.12 0.08 0.05" euler="0.4 0.7 -0.3"',
    }
    bodies = []
    for i, (name, attrs) in enumerate(shapes.items()):
        centre = np.array([10.0 * i, 0.0, 1.0])
        eye = centre + [0.2, -0.17, 0.17]
        bodies.append(
            f'<camera name="{name}" pos="{" ".join(map(str, eye))}" '
            f'xyaxes="{_xyaxes_looking_at(eye, centre)}" fovy="60"/>'
            f'<geom name="{name}" pos="{" ".join(map(str, centre))}" {attrs} rgba="0.8 0.6 0.4 1"/>'
        )
    return f"<mujoco><worldbody>{''.join(bodies)}</worldbody></mujoco>"


@pytest.mark.parametrize("shape", ["plane", "sphere", "capsule", "cylinder", "box"])
def test_each_primitive_matches_mj_ray_depth_and_normal_shading(shape):
    model = mujoco.MjModel.from_xml_string(_closeup_scene())
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    light = Lighting(shadows=False)
    render = jax.jit(make_renderer(model, shape, W, H, lighting=light, segmentation=True))
    rgb, depth, seg = (np.asarray(x) for x in render(mjx.put_data(model, data)))

    ref_depth, _, normal, view = _mj_ray_image(model, data, shape, W, H)
    to_sun = -np.asarray(light.sun_dir) / np.linalg.norm(light.sun_dir)
    shade = (
        light.ambient
        + light.headlight * np.maximum(-np.sum(normal * view, -1), 0)
        + light.sun * np.maximum(normal @ to_sun, 0)
    )
    ref_rgb = np.clip(model.geom_rgba[model.geom(shape).id, :3] * shade[..., None], 0, 1) * 255
    hit, ref_hit = seg >= 0, ref_depth >= 0
    assert 0.2 < ref_hit.mean() < 0.95  # the geom's outline is inside the image
    assert np.mean(hit == ref_hit) >= 0.99
    both = hit & ref_hit
    np.testing.assert_allclose(depth[both], ref_depth[both], atol=1e-4, rtol=0)
    # Shading from the renderer's normals agrees with shading from MuJoCo's (edges may differ).
    close = np.abs(rgb[both].astype(float) - ref_rgb[both]).max(-1) <= 1.5
    assert close.mean() >= 0.98


_GL_DEPTH = """
import sys, numpy as np, mujoco
m = mujoco.MjModel.from_xml_string(sys.stdin.read())
d = mujoco.MjData(m)
d.qpos[:] = np.array(sys.argv[1].split(","), dtype=float)
mujoco.mj_forward(m, d)
with mujoco.Renderer(m, int(sys.argv[3]), int(sys.argv[4])) as r:
    r.enable_depth_rendering()
    r.update_scene(d, sys.argv[2])
    np.save(sys.stdout.buffer, r.render())
"""


def _opengl_depth(model, data, camera, width, height):
    """mujoco.Renderer's depth image, from a subprocess (MUJOCO_GL is read once per process);
    None when neither headless OpenGL backend can make a context here."""
    args = [",".join(str(float(q)) for q in data.qpos), camera, str(height), str(width)]
    for backend in ("egl", "osmesa"):
        proc = subprocess.run(
            [sys.executable, "-c", _GL_DEPTH, *args],
            input=SCENE.encode(),
            capture_output=True,
            env={**os.environ, "MUJOCO_GL": backend},
            timeout=120,
        )
        if proc.returncode == 0:
            return np.load(io.BytesIO(proc.stdout))
    return None


def test_camera_model_matches_mujoco_opengl_renderer(model, data, render_front):
    """Field of view, pixel centres, row order and depth convention, against MuJoCo's own
    rasteriser rather than this file's ray formula."""
    gl_depth = _opengl_depth(model, data, "front", W, H)
    if gl_depth is None:
        pytest.skip("no headless OpenGL (MUJOCO_GL=egl or osmesa) on this machine")
    _, depth, seg = (np.asarray(x) for x in render_front(mjx.put_data(model, data)))
    far = model.vis.map.zfar * model.stat.extent
    gl_hit = gl_depth < 0.999 * far
    assert np.mean(gl_hit == (seg >= 0)) >= 0.98
    both = gl_hit & (seg >= 0)
    assert np.mean(np.abs(depth[both] - gl_depth[both]) < 2e-3) >= 0.98


def test_plain_mjdata_renders_like_mjx_data(model, data, render_front):
    eager = make_renderer(model, "front", W, H, segmentation=True)
    rgb, depth, seg = render_front(mjx.put_data(model, data))
    rgb_c, depth_c, seg_c = eager(data)  # mujoco.MjData: flat (n, 9) rotation matrices
    np.testing.assert_array_equal(seg_c, seg)
    np.testing.assert_allclose(depth_c, depth, atol=1e-5)
    assert np.abs(np.asarray(rgb_c, int) - np.asarray(rgb, int)).max() <= 1


def test_hidden_geoms_and_filters(model, data, render_front):
    _, _, seg = render_front(mjx.put_data(model, data))
    shown = set(np.unique(np.asarray(seg)).tolist())
    assert _gid(model, "ball") in shown
    assert _gid(model, "collision_only") not in shown and _gid(model, "invisible") not in shown

    with_collision = make_renderer(model, "front", W, H, groups=(0, 1, 2, 3), segmentation=True)
    _, _, seg = jax.jit(with_collision)(mjx.put_data(model, data))
    assert _gid(model, "collision_only") in set(np.unique(np.asarray(seg)).tolist())

    no_ball = make_renderer(model, "front", W, H, segmentation=True, geom_filter=lambda g: g != _gid(model, "ball"))
    _, _, seg = jax.jit(no_ball)(mjx.put_data(model, data))
    assert _gid(model, "ball") not in set(np.unique(np.asarray(seg)).tolist())


def test_colours_follow_mujoco_scene(model, data, render_front):
    rgb, _, seg = (np.asarray(x) for x in render_front(mjx.put_data(model, data)))
    scene = mujoco.MjvScene(model, maxgeom=100)
    mujoco.mjv_updateScene(model, data, mujoco.MjvOption(), None, mujoco.MjvCamera(), mujoco.mjtCatBit.mjCAT_ALL, scene)
    scene_rgba = {
        g.objid: np.array(g.rgba) for g in scene.geoms[: scene.ngeom] if g.objtype == mujoco.mjtObj.mjOBJ_GEOM
    }
    checked = 0
    for gid in np.unique(seg[seg >= 0]):
        pixels = rgb[seg == gid].astype(float)
        if len(pixels) < 3:
            continue
        # Shading scales a geom's colour, so a pixel's colour points along the base colour.
        base = scene_rgba[gid][:3]
        cosine = pixels @ base / (np.linalg.norm(pixels, axis=1) * np.linalg.norm(base) + 1e-9)
        assert np.median(cosine) > 0.98, model.geom(gid).name
        checked += 1
    assert checked >= 6
    background = np.round(np.array(Lighting().background) * 255)
    np.testing.assert_array_equal(rgb[seg < 0], np.broadcast_to(background, rgb[seg < 0].shape))


def test_thin_upright_panel_stands_out_from_same_colour_floor(model, data):
    render = jax.jit(make_renderer(model, "front", 64, 48, segmentation=True))
    rgb, _, seg = (np.asarray(x) for x in render(mjx.put_data(model, data)))
    panel = rgb[seg == _gid(model, "upright")].astype(float)
    floor = rgb[seg == _gid(model, "floor")].astype(float)
    assert len(panel) >= 10
    assert np.abs(np.median(panel, 0) - np.median(floor, 0)).max() >= 25


def test_shadows_only_darken(model, data):
    dx = mjx.put_data(model, data)
    lit = make_renderer(model, "top", W, H, lighting=Lighting(shadows=False))
    shadowed = make_renderer(model, "top", W, H, lighting=Lighting(shadows=True))
    rgb_lit, depth_lit = jax.jit(lit)(dx)
    rgb_sh, depth_sh = jax.jit(shadowed)(dx)
    np.testing.assert_array_equal(depth_lit, depth_sh)
    darker = np.asarray(rgb_sh, int).sum(-1) < np.asarray(rgb_lit, int).sum(-1)
    assert np.all(np.asarray(rgb_sh) <= np.asarray(rgb_lit))
    assert darker.mean() > 0.03  # the table shades the floor beside it


def _project(model, data, camera, point, width, height):
    cam = model.camera(camera).id
    local = data.cam_xmat[cam].reshape(3, 3).T @ (point - data.cam_xpos[cam])
    half_h = np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    u, v = local[0] / -local[2] / (half_h * width / height), local[1] / -local[2] / half_h
    return np.array([(1 - v) / 2 * height - 0.5, (u + 1) / 2 * width - 0.5])  # (row, col)


def test_moving_a_geom_in_data_moves_it_in_the_image(model):
    hh, ww = 64, 96
    render = jax.jit(make_renderer(model, "top", ww, hh, segmentation=True))
    centroids = []
    for pos in [(0.05, 0.0, 0.5), (0.2, -0.1, 0.5)]:
        data = _forward(model, cube_pos=pos, cube_quat=(1, 0, 0, 0))
        _, _, seg = render(mjx.put_data(model, data))
        rows, cols = np.nonzero(np.asarray(seg) == _gid(model, "cube"))
        assert len(rows) >= 4
        centroids.append(np.array([rows.mean(), cols.mean()]))
        top_face = np.asarray(pos) + [0, 0, 0.04]  # the top camera sees the cube's top face
        np.testing.assert_allclose(centroids[-1], _project(model, data, "top", top_face, ww, hh), atol=1.0)
    shift = centroids[1] - centroids[0]
    assert shift[1] > 4 and shift[0] > 2  # +x is image right, -y is image down for this camera


def test_vmap_matches_per_item_and_compiles_once(model, render_front):
    rng = np.random.default_rng(0)

    def batch():
        items = [
            _forward(
                model, cube_pos=(rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), 0.5), cube_quat=rng.normal(size=4)
            )
            for _ in range(4)
        ]
        return jax.tree.map(lambda *x: jnp.stack(x), *[mjx.put_data(model, d) for d in items])

    render = make_renderer(model, "front", W, H, segmentation=True)
    traces = []

    def counted(d):
        traces.append(None)
        return render(d)

    batched = jax.jit(jax.vmap(counted))
    for _ in range(2):
        stacked = batch()
        rgb, depth, seg = batched(stacked)
        assert rgb.shape == (4, H, W, 3) and rgb.dtype == jnp.uint8
        assert depth.shape == (4, H, W) and depth.dtype == jnp.float32
        for i in range(4):
            rgb_i, depth_i, seg_i = render_front(jax.tree.map(operator.itemgetter(i), stacked))
            np.testing.assert_array_equal(seg[i], seg_i)
            np.testing.assert_allclose(depth[i], depth_i, atol=1e-5)
            assert np.abs(np.asarray(rgb[i], int) - np.asarray(rgb_i, int)).max() <= 1
    assert len(traces) == 1
    assert not np.array_equal(seg[0], seg[1])  # the items really differ


def test_bad_arguments_raise_clear_errors(model):
    with pytest.raises(ValueError, match="'side'.*front"):
        make_renderer(model, "side", W, H)
    with pytest.raises(ValueError, match="camera=5 is out of range"):
        make_renderer(model, 5, W, H)
    with pytest.raises(ValueError, match="width=0"):
        make_renderer(model, "front", 0, H)
    with pytest.raises(ValueError, match=r"groups=\(0, 7\)"):
        make_renderer(model, "front", W, H, groups=(0, 7))
    with pytest.raises(ValueError, match="no geom is drawn"):
        make_renderer(model, "front", W, H, geom_filter=lambda g: False)
    with pytest.raises(ValueError, match="Lighting.ambient=-0.1"):
        Lighting(ambient=-0.1)
    meshy = mujoco.MjModel.from_xml_string("""
      <mujoco><asset><mesh name="tet" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>
      <worldbody><camera name="c"/><geom name="blob" type="mesh" mesh="tet"/>
      <geom name="ellip" type="ellipsoid" size=".1 .2 .3"/><geom name="ground" type="plane" size="1 1 .1"/>
      </worldbody></mujoco>""")
    with pytest.raises(ValueError, match=r"blob \(mjGEOM_MESH\), ellip \(mjGEOM_ELLIPSOID\).*geom_filter"):
        make_renderer(meshy, "c", W, H)
    # Excluding the offending geoms is the fix the message names.
    ground = _gid(meshy, "ground")
    make_renderer(meshy, "c", W, H, geom_filter=lambda g: g == ground)
