"""Batched camera renderer for primitive-geom scenes, in pure JAX (runs inside jit and vmap).

Every pixel casts one ray from a model camera; each ray is intersected analytically with every
visible geom (plane, sphere, capsule, cylinder, box) at once, as a (rays x geoms) array, and the
nearest hit is shaded with ambient + headlight + one directional "sun" light (with an optional
hard shadow ray). MuJoCo's OpenGL renderer (EGL/OSMesa on llvmpipe) managed 4-28 frames/s on this
project's CPU and cannot run inside jit, so datasets and the evaluator render with this one;
`mujoco.Renderer` stays the tool for videos and the reference for tests (DESIGN.md, "Rendering on
CPU"; numbers from benchmarks/render_throughput.py).

Conventions follow MuJoCo: the camera looks along its frame's -z with +y up and a vertical field
of view of `cam_fovy` degrees; depth is the distance along the optical axis (as in
`mujoco.Renderer`'s depth), and rays that hit nothing, or hit beyond the model's far clip
(`vis.map.zfar * stat.extent`), get that far distance. Geom colour is the geom's rgba, or its
material's when the geom keeps the default rgba (MuJoCo's rule); textures, specular highlights
and transparency are not modelled (alpha > 0 renders opaque), and alpha-0 geoms are skipped.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
# MuJoCo uses the material's colour only where the geom's rgba is left at this default.
_DEFAULT_GEOM_RGBA = np.array([0.5, 0.5, 0.5, 1.0])
# Groups MuJoCo draws by default (mjv_defaultOption); higher groups usually hold collision geoms.
DEFAULT_GROUPS = (0, 1, 2)


@dataclasses.dataclass(frozen=True)
class Lighting:
    """Shading terms; a pixel's colour is rgb * (ambient + headlight + sun), clipped to [0, 1].

    ambient: light every surface gets. headlight: diffuse light from the camera (MuJoCo's
    headlight), so faces turned away from the camera darken. sun: diffuse light from a fixed
    directional light travelling along `sun_dir` (world frame), which separates horizontal from
    vertical faces so a thin panel stands out from the surface under it. shadows: cast a second
    ray per pixel toward the sun (2-3x the cost on CPU), so a lifted panel's shadow shows its
    height. background: rgb in [0, 1] for rays that hit nothing.
    """

    ambient: float = 0.3
    headlight: float = 0.35
    sun: float = 0.5
    sun_dir: tuple[float, float, float] = (0.4, 0.25, -1.0)
    shadows: bool = True
    background: tuple[float, float, float] = (0.12, 0.14, 0.18)

    def __post_init__(self):
        for name in ("ambient", "headlight", "sun"):
            value = getattr(self, name)
            if not value >= 0.0:
                raise ValueError(f"Lighting.{name}={value!r} must be >= 0.")
        if len(self.sun_dir) != 3 or not np.linalg.norm(self.sun_dir) > 0.0:
            raise ValueError(f"Lighting.sun_dir={self.sun_dir!r} must be a non-zero 3-vector.")
        if len(self.background) != 3 or not all(0.0 <= c <= 1.0 for c in self.background):
            raise ValueError(f"Lighting.background={self.background!r} must be 3 values in [0, 1].")


# --- ray-geom intersections, in the geom's frame -------------------------------------------------
# Vectors are component-first, (3, ...): XLA:CPU vectorises the per-component arithmetic several
# times better than reductions over a trailing axis of 3. Each function takes size (3, G) and ray
# origins p / directions v broadcastable to (3, ..., G), and returns the smallest t >= 0 with
# p + t v on the surface, or inf where the ray misses.


def _dot(a, b):
    return sum(ai * bi for ai, bi in zip(a, b, strict=True))


def _ray_ball(p, v, radius):
    """First t >= 0 where |p + t v| = radius (a sphere for 3 components, a circle for 2). Solved
    from the ray's closest approach to the centre rather than the textbook discriminant, which
    loses most float32 digits when the centre is far from the ray's origin."""
    vv = jnp.maximum(_dot(v, v), 1e-30)
    tc = -_dot(p, v) / vv
    closest = [pi + tc * vi for pi, vi in zip(p, v, strict=True)]
    h2 = radius * radius - _dot(closest, closest)
    half = jnp.sqrt(jnp.maximum(h2, 0.0) / vv)
    t = jnp.where(tc - half >= 0.0, tc - half, tc + half)
    return jnp.where((h2 >= 0.0) & (t >= 0.0), t, jnp.inf)


def _ray_plane(size, p, v):
    facing = v[2] < 0.0  # planes are one-sided: seen only from +z, as in MuJoCo
    t = -p[2] / jnp.where(facing, v[2], -1.0)
    inside = facing & (t >= 0.0)
    for pi, vi, half in zip(p[:2], v[:2], size[:2], strict=True):
        inside &= (half <= 0.0) | (jnp.abs(pi + t * vi) <= half)  # size 0 = infinite
    return jnp.where(inside, t, jnp.inf)


def _ray_sphere(size, p, v):
    return _ray_ball(p, v, size[0])


def _ray_round_side(size, p, v):
    """Hit on the round side of a z-aligned cylinder of radius size[0], half-length size[1]."""
    t = _ray_ball(p[:2], v[:2], size[0])
    return jnp.where(jnp.abs(p[2] + t * v[2]) <= size[1], t, jnp.inf)


def _ray_capsule(size, p, v):
    # A capsule is the union of its cylinder side and two end spheres; from outside, the first
    # entry into a union of convex parts is the nearest entry into any part.
    top = _ray_ball((p[0], p[1], p[2] - size[1]), v, size[0])
    bottom = _ray_ball((p[0], p[1], p[2] + size[1]), v, size[0])
    return jnp.minimum(_ray_round_side(size, p, v), jnp.minimum(top, bottom))


def _ray_cylinder(size, p, v):
    t = _ray_round_side(size, p, v)
    vz = jnp.where(jnp.abs(v[2]) > 1e-30, v[2], 1e-30)
    for side in (1.0, -1.0):
        t_cap = (side * size[1] - p[2]) / vz
        x, y = p[0] + t_cap * v[0], p[1] + t_cap * v[1]
        on_disc = (x * x + y * y <= size[0] * size[0]) & (t_cap >= 0.0)
        t = jnp.minimum(t, jnp.where(on_disc, t_cap, jnp.inf))
    return t


def _ray_box(size, p, v):
    # Slab method; a zero direction component becomes tiny so the division stays NaN-free.
    t_near, t_far = -jnp.inf, jnp.inf
    for pi, vi, si in zip(p, v, size, strict=True):
        vi = jnp.where(jnp.abs(vi) > 1e-30, vi, 1e-30)
        lo, hi = (-si - pi) / vi, (si - pi) / vi
        t_near = jnp.maximum(t_near, jnp.minimum(lo, hi))
        t_far = jnp.minimum(t_far, jnp.maximum(lo, hi))
    t = jnp.where(t_near >= 0.0, t_near, t_far)  # origin inside: the exit face, like mj_ray
    return jnp.where((t_near <= t_far) & (t_far >= 0.0), t, jnp.inf)


_RAY_FNS = {
    _PLANE: _ray_plane,
    _SPHERE: _ray_sphere,
    _CAPSULE: _ray_capsule,
    _CYLINDER: _ray_cylinder,
    _BOX: _ray_box,
}


def _local_normal(geom_type: jax.Array, size: jax.Array, h: jax.Array) -> jax.Array:
    """Surface normal (3, P), unnormalised and of either sign (render turns it toward the
    camera), at local hit points h (3, P) on geoms of the given types (P,) and sizes (3, P)."""
    x, y, z = h
    zero, one = jnp.zeros_like(x), jnp.ones_like(x)
    # On a flat face the face's own coordinate is at its bound (|h| - size = 0) while the others
    # are inside it (< 0), so the largest excess picks the face without a tolerance.
    excess = jnp.abs(h) - size
    box = (excess[0] >= jnp.maximum(excess[1], excess[2]), excess[1] >= excess[2])
    box = (box[0], ~box[0] & box[1], ~box[0] & ~box[1])
    on_cap = jnp.abs(z) - size[1] > jnp.sqrt(x * x + y * y) - size[0]
    z_capsule = z - jnp.clip(z, -size[1], size[1])
    cases = {  # type -> (nx, ny, nz)
        _PLANE: (zero, zero, one),
        _SPHERE: (x, y, z),
        _CAPSULE: (x, y, z_capsule),
        _CYLINDER: (jnp.where(on_cap, zero, x), jnp.where(on_cap, zero, y), jnp.where(on_cap, one, zero)),
        _BOX: tuple(jnp.where(face, one, zero) for face in box),
    }
    normal = cases[_BOX]
    for geom, comps in cases.items():
        normal = tuple(jnp.where(geom_type == geom, c, n) for c, n in zip(comps, normal, strict=True))
    return jnp.stack(normal)


# --- build time ----------------------------------------------------------------------------------


def _camera_id(mj_model: mujoco.MjModel, camera: str | int) -> int:
    names = [mj_model.camera(i).name for i in range(mj_model.ncam)]
    if isinstance(camera, str):
        cam_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            raise ValueError(f"camera={camera!r} is not in the model; its cameras are {names}.")
        return cam_id
    if isinstance(camera, (int, np.integer)) and not isinstance(camera, bool):
        if not 0 <= camera < mj_model.ncam:
            raise ValueError(
                f"camera={camera} is out of range: the model has {mj_model.ncam} cameras "
                f"{names}; pass an index in [0, {mj_model.ncam}) or a name."
            )
        return int(camera)
    raise TypeError(f"camera={camera!r} must be a camera name (str) or index (int).")


def _material_coloured(mj_model: mujoco.MjModel) -> np.ndarray:
    """(ngeom,) bool: the geom takes its colour from its material."""
    return (np.array(mj_model.geom_matid) >= 0) & np.all(np.array(mj_model.geom_rgba) == _DEFAULT_GEOM_RGBA, axis=1)


def _geom_rgba(mj_model: mujoco.MjModel) -> np.ndarray:
    rgba = np.array(mj_model.geom_rgba, dtype=np.float64)
    use_mat = _material_coloured(mj_model)
    rgba[use_mat] = mj_model.mat_rgba[np.array(mj_model.geom_matid)[use_mat]]
    return rgba


def pixel_directions(fovy_deg: float, width: int, height: int) -> np.ndarray:
    """Camera-frame ray directions (H*W, 3) through pixel centres, row-major from the top-left
    pixel, scaled to z = -1 so that a ray's hit distance is the depth along the optical axis
    (so `depth[..., None] * directions` is the camera-frame point cloud)."""
    half_h = np.tan(np.deg2rad(fovy_deg) / 2.0)
    half_w = half_h * width / height
    x = ((np.arange(width) + 0.5) / width * 2.0 - 1.0) * half_w
    y = (1.0 - (np.arange(height) + 0.5) / height * 2.0) * half_h
    xx, yy = np.meshgrid(x, y)
    return np.stack([xx, yy, -np.ones_like(xx)], axis=-1).reshape(-1, 3)


def make_renderer(
    mj_model: mujoco.MjModel,
    camera: str | int,
    width: int,
    height: int,
    *,
    groups: Sequence[int] = DEFAULT_GROUPS,
    geom_filter: Callable[[int], bool] | None = None,
    lighting: Lighting = Lighting(),
    segmentation: bool = False,
) -> Callable:
    """Returns `render(data) -> (rgb uint8 (H, W, 3), depth float32 (H, W))` for one camera.

    `data` is an `mjx.Data` (or anything with `geom_xpos`, `geom_xmat`, `cam_xpos`, `cam_xmat`,
    e.g. a `mujoco.MjData` after `mj_forward`); render is pure, so jit and vmap it freely.
    `render(data, model)` takes geom sizes and colours from `model` (an `mjx.Model` of the same
    structure, possibly traced) instead of `mj_model`'s, so one renderer draws every task of a
    family whose sizes and colours are passed as data (`mjxbench.demos.corpus`).
    Drawn: geoms whose group is in `groups`, whose rgba alpha is non-zero, and, if given, for
    which `geom_filter(geom_id)` is true (called once per geom, here; e.g. to hide the arm from a
    wrist camera). With
    `segmentation=True`, render also returns the hit geom's id per pixel (int32, -1 = no hit).
    """
    cam_id = _camera_id(mj_model, camera)
    for name, value in (("width", width), ("height", height)):
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
            raise ValueError(f"{name}={value!r} must be a positive int (pixels).")
    if mj_model.cam_projection[cam_id] != mujoco.mjtProjection.mjPROJ_PERSPECTIVE:
        raise ValueError(f"camera {camera!r} is orthographic; only perspective cameras are supported.")
    if np.any(mj_model.cam_sensorsize[cam_id] > 0):
        raise ValueError(
            f"camera {camera!r} is defined by sensorsize/focal intrinsics; give it a fovy "
            "instead (only the vertical field of view is supported)."
        )
    bad_groups = [g for g in groups if not 0 <= g < mujoco.mjNGROUP]
    if bad_groups:
        raise ValueError(f"groups={tuple(groups)!r} has {bad_groups}; groups are 0..5.")

    rgba = _geom_rgba(mj_model)
    shown = np.isin(mj_model.geom_group, list(groups)) & (rgba[:, 3] > 0)
    if geom_filter is not None:
        shown &= np.array([bool(geom_filter(i)) for i in range(mj_model.ngeom)], dtype=bool)
    ids = np.flatnonzero(shown)
    unsupported = [i for i in ids if int(mj_model.geom_type[i]) not in _RAY_FNS]
    if unsupported:
        listing = ", ".join(
            f"{mj_model.geom(i).name or f'#{i}'} ({mujoco.mjtGeom(int(mj_model.geom_type[i])).name})"
            for i in unsupported
        )
        raise ValueError(
            f"geoms {listing} are not primitives this renderer can draw (plane, sphere, "
            "capsule, cylinder, box); move them to a group outside `groups` or exclude them "
            "with `geom_filter`."
        )
    if ids.size == 0:
        raise ValueError(
            f"no geom is drawn with groups={tuple(groups)!r} and the given geom_filter; the image would be empty."
        )

    # Geoms sorted by type, so each intersection function reads one static contiguous slice.
    ids = ids[np.argsort(mj_model.geom_type[ids], kind="stable")]
    type_of = np.array(mj_model.geom_type[ids], dtype=np.int32)
    slices = []
    for geom_type in np.unique(type_of):
        members = np.flatnonzero(type_of == geom_type)
        slices.append((_RAY_FNS[int(geom_type)], slice(int(members[0]), int(members[-1]) + 1)))
    static_sizes = jnp.asarray(mj_model.geom_size[ids].T, dtype=jnp.float32)  # (3, G)
    static_colours = jnp.asarray(rgba[ids, :3], dtype=jnp.float32)
    # Geoms coloured by their material keep it whatever model is given (materials are not data).
    from_material = jnp.asarray(_material_coloured(mj_model)[ids])[:, None]
    types = jnp.asarray(type_of)
    seg_ids = jnp.asarray(ids, dtype=jnp.int32)
    directions = jnp.asarray(
        pixel_directions(float(mj_model.cam_fovy[cam_id]), width, height).T, dtype=jnp.float32
    )  # (3, P)
    far = float(mj_model.vis.map.zfar * mj_model.stat.extent)
    shadow_offset = 1e-3 * float(mj_model.stat.extent)  # lifts shadow rays off their own surface
    sun_dir = np.asarray(lighting.sun_dir, dtype=np.float64)
    to_sun = jnp.asarray(-sun_dir / np.linalg.norm(sun_dir), dtype=jnp.float32)
    background = jnp.asarray(lighting.background, dtype=jnp.float32)

    def nearest(sizes: jax.Array, origin_local: jax.Array, dir_local: jax.Array) -> jax.Array:
        """Hit distances (P, G) for rays given in every geom's frame, (3, P or 1, G)."""
        return jnp.concatenate(
            [fn(sizes[:, s], origin_local[..., s], dir_local[..., s]) for fn, s in slices],
            axis=-1,
        )

    def render(data, model=None):
        if model is None:
            sizes, colours = static_sizes, static_colours
        else:
            sizes = jnp.asarray(model.geom_size, jnp.float32)[ids].T
            colours = jnp.where(from_material, static_colours, jnp.asarray(model.geom_rgba, jnp.float32)[ids, :3])
        geom_pos = jnp.asarray(data.geom_xpos)[ids]
        geom_mat = jnp.reshape(jnp.asarray(data.geom_xmat), (-1, 3, 3))[ids]
        cam_pos = jnp.asarray(data.cam_xpos)[cam_id]
        cam_mat = jnp.reshape(jnp.asarray(data.cam_xmat), (-1, 3, 3))[cam_id]

        rays = cam_mat @ directions  # (3, P), world frame
        # Geom g's frame: x_local = R_g^T (x - pos_g).
        to_local = lambda x: jnp.einsum("ip,gij->jpg", x, geom_mat)  # noqa: E731
        cam_local = jnp.einsum("gi,gij->jg", cam_pos - geom_pos, geom_mat)[:, None, :]
        t_all = nearest(sizes, cam_local, to_local(rays))
        k = jnp.argmin(t_all, axis=-1)
        t = jnp.take_along_axis(t_all, k[:, None], axis=-1)[:, 0]
        hit = t < far
        point = cam_pos[:, None] + jnp.where(hit, t, 0.0) * rays

        mat_k = geom_mat[k]
        point_local = jnp.einsum("ip,pij->jp", point - geom_pos[k].T, mat_k)
        normal = jnp.einsum("pij,jp->ip", mat_k, _local_normal(types[k], sizes[:, k], point_local))
        normal = normal / jnp.maximum(jnp.linalg.norm(normal, axis=0), 1e-12)
        view = rays / jnp.linalg.norm(rays, axis=0)
        facing = jnp.sum(normal * view, axis=0)
        # Turn the normal toward the camera: local normals carry no sign, and a camera inside a
        # box sees the inside of its faces.
        normal = normal * -jnp.sign(facing)

        sun = lighting.sun * jnp.maximum(to_sun @ normal, 0.0)
        if lighting.shadows:
            pos_local = jnp.einsum("gi,gij->jg", geom_pos, geom_mat)[:, None, :]
            start = to_local(point + shadow_offset * normal) - pos_local
            to_sun_local = jnp.einsum("i,gij->jg", to_sun, geom_mat)[:, None, :]
            blocked = jnp.any(jnp.isfinite(nearest(sizes, start, to_sun_local)), axis=-1)
            sun = jnp.where(blocked, 0.0, sun)
        light = lighting.ambient + lighting.headlight * jnp.abs(facing) + sun
        colour = jnp.clip(colours[k] * light[:, None], 0.0, 1.0)
        colour = jnp.where(hit[:, None], colour, background)

        rgb = jnp.round(colour * 255.0).astype(jnp.uint8).reshape(height, width, 3)
        depth = jnp.where(hit, t, far).astype(jnp.float32).reshape(height, width)
        if segmentation:
            seg = jnp.where(hit, seg_ids[k], -1).reshape(height, width)
            return rgb, depth, seg
        return rgb, depth

    return render
