"""The installation-task template: a scene assembled from parts and registered by name.

A task is an arm on a base, a material piece (a box) resting on a source fixture, a target fixture
the piece is installed on or into, cameras, perturbation ranges and success tolerances. Desk and
ground are two registrations of this template; users register their own from outside the package
(`mjxbench.scenes.register_task(InstallationTask(...))`, see `registry.py`) and `mjxbench.envs.make(name)` builds it.

Contacts are restricted to explicit pairs (cup-piece, piece-source, piece-target): everything else
is visual, which keeps MJX's collision work small.
"""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from mjxbench.scenes.arms import ArmSpec, _fmt, actuator_elements, build_arm
from mjxbench.scenes.physics import PhysicsConfig

Vec3 = tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class Box:
    """A box in its fixture's frame. `size` is half-extents, as in MJCF."""

    name: str
    pos: Vec3
    size: Vec3
    euler: Vec3 = (0.0, 0.0, 0.0)  # radians, MJCF's default xyz convention
    rgba: tuple[float, float, float, float] = (0.55, 0.45, 0.35, 1.0)
    collide: bool = True  # in a contact pair with the piece


@dataclasses.dataclass(frozen=True)
class Fixture:
    """Static geometry with a frame; `piece_pos`/`piece_euler` is the piece's pose on it, in that frame."""

    name: str
    pos: Vec3
    boxes: tuple[Box, ...]
    piece_pos: Vec3
    euler: Vec3 = (0.0, 0.0, 0.0)
    piece_euler: Vec3 = (0.0, 0.0, 0.0)
    floor: bool = False  # an infinite ground plane at z=0 is part of this fixture


@dataclasses.dataclass(frozen=True)
class Piece:
    """The material: a thin box picked by its +z face."""

    size: Vec3  # half-extents
    mass: float
    rgba: tuple[float, float, float, float] = (0.85, 0.85, 0.8, 1.0)
    friction: float = 0.8

    def __post_init__(self):
        if min(self.size) <= 0 or self.mass <= 0:
            raise ValueError(
                f"Piece size={self.size} and mass={self.mass} must be positive (half-extents in m, kg)."
            )


@dataclasses.dataclass(frozen=True)
class Camera:
    name: str
    pos: Vec3
    lookat: Vec3
    fovy: float = 45.0


@dataclasses.dataclass(frozen=True)
class PerturbationConfig:
    """Uniform half-ranges of the per-episode randomisation; all zero is the paper's fixed placement."""

    piece_xy: tuple[float, float] = (0.03, 0.03)  # m
    piece_yaw: float = 0.1  # rad
    target_xy: tuple[float, float] = (0.0, 0.0)  # m
    target_yaw: float = 0.0  # rad
    friction_scale: float = 0.0  # friction *= 1 + U(-s, s)
    mass_scale: float = 0.0  # piece mass *= 1 + U(-s, s)

    def __post_init__(self):
        values = {
            "piece_xy": self.piece_xy,
            "piece_yaw": (self.piece_yaw,),
            "target_xy": self.target_xy,
            "target_yaw": (self.target_yaw,),
            "friction_scale": (self.friction_scale,),
            "mass_scale": (self.mass_scale,),
        }
        for key, vals in values.items():
            if any((not math.isfinite(v)) or v < 0 for v in vals):
                raise ValueError(f"PerturbationConfig.{key}={vals} must be finite and >= 0.")
        for key in ("friction_scale", "mass_scale"):
            if getattr(self, key) >= 1:
                raise ValueError(
                    f"PerturbationConfig.{key}={getattr(self, key)} must be < 1 (a scale of 1+U(-s,s) "
                    "must stay positive)."
                )

    @classmethod
    def none(cls) -> PerturbationConfig:
        return cls(piece_xy=(0.0, 0.0), piece_yaw=0.0)


PERTURBATIONS = {
    "none": PerturbationConfig.none(),
    "paper": PerturbationConfig(),  # slight panel-position perturbation (paper, Stage II)
    "wide": PerturbationConfig(piece_xy=(0.06, 0.06), piece_yaw=0.3, target_xy=(0.02, 0.02)),
}


@dataclasses.dataclass(frozen=True)
class Tolerances:
    """What counts as success; printed with every result."""

    lift_height: float = 0.05  # m the piece must rise above its start while attached (pickup)
    place_pos: float = 0.03  # m from the target position, released and at rest (place)
    align_angle: float = 0.1745  # rad (10 deg) from the target orientation (align)
    rest_speed: float = 0.05  # m/s below which the piece counts as resting
    touch_distance: float = 0.012  # m between cup and piece face within which suction can grip


@dataclasses.dataclass(frozen=True)
class InstallationTask:
    name: str
    arm: ArmSpec
    base_pos: Vec3
    base_yaw: float
    piece: Piece
    source: Fixture
    target: Fixture
    cameras: tuple[Camera, ...]
    instruction: str
    home_qpos: tuple[float, ...] | None = None  # defaults to the arm's
    perturbation: PerturbationConfig = PerturbationConfig()
    tolerances: Tolerances = Tolerances()
    cup_length: float = 0.06
    cup_radius: float = 0.03
    # the piece's rectangle looks the same turned 180 deg about its normal
    symmetric_yaw: bool = True
    ctrl_dt: float = 0.05  # 20 Hz, the paper's end-effector teleoperation rate
    episode_steps: int = 300
    physics: PhysicsConfig = PhysicsConfig()
    extra_xml: str = ""  # extra worldbody elements (visual dressing), as an MJCF fragment

    def __post_init__(self):
        if self.sim_dt <= 0 or self.ctrl_dt < self.sim_dt:
            raise ValueError(
                f"task {self.name!r}: need 0 < sim_dt ({self.sim_dt}) <= ctrl_dt ({self.ctrl_dt})."
            )
        ratio = self.ctrl_dt / self.sim_dt
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(
                f"task {self.name!r}: ctrl_dt={self.ctrl_dt} must be a whole multiple of "
                f"sim_dt={self.sim_dt}."
            )
        if self.episode_steps < 1:
            raise ValueError(f"task {self.name!r}: episode_steps={self.episode_steps} must be >= 1.")
        home = self.home_qpos if self.home_qpos is not None else self.arm.home_qpos
        if len(home) != self.arm.n_joints:
            raise ValueError(
                f"task {self.name!r}: home_qpos has {len(home)} entries, arm {self.arm.name!r} "
                f"has {self.arm.n_joints} joints."
            )

    @property
    def n_substeps(self) -> int:
        return int(round(self.ctrl_dt / self.sim_dt))

    @property
    def sim_dt(self) -> float:
        return self.physics.sim_dt

    @property
    def home(self) -> np.ndarray:
        return np.asarray(self.home_qpos if self.home_qpos is not None else self.arm.home_qpos)


def _camera_xyaxes(pos, lookat) -> np.ndarray:
    forward = np.asarray(lookat, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    up_hint = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    x = np.cross(forward, up_hint)
    x /= np.linalg.norm(x)
    y = np.cross(x, forward)
    return np.concatenate([x, y])


def _fixture_element(parent: ET.Element, fixture: Fixture, mocap: bool) -> list[str]:
    body = ET.SubElement(
        parent, "body", name=fixture.name, pos=_fmt(fixture.pos), euler=_fmt(fixture.euler)
    )
    if mocap:
        # A mocap body lets each environment move the fixture through data.mocap_pos/quat.
        body.set("mocap", "true")
    names = []
    for box in fixture.boxes:
        name = f"{fixture.name}_{box.name}"
        ET.SubElement(
            body,
            "geom",
            name=name,
            type="box",
            pos=_fmt(box.pos),
            size=_fmt(box.size),
            euler=_fmt(box.euler),
            rgba=_fmt(box.rgba),
        )
        if box.collide:
            names.append(name)
    ET.SubElement(
        body,
        "site",
        name=f"{fixture.name}_piece_site",
        pos=_fmt(fixture.piece_pos),
        euler=_fmt(fixture.piece_euler),
        size="0.01",
        rgba="0 1 0 0",
    )
    return names


def build_mjcf(task: InstallationTask) -> str:
    root = ET.Element("mujoco", model=task.name)
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    physics = task.physics
    option = ET.SubElement(
        root,
        "option",
        timestep=f"{physics.sim_dt}",
        iterations=f"{physics.iterations}",
        ls_iterations=f"{physics.ls_iterations}",
        integrator=physics.integrator,
        cone=physics.cone,
        solver=physics.solver,
    )
    if physics.disable:
        ET.SubElement(option, "flag", {name: "disable" for name in physics.disable})
    if physics.max_contact_points is not None:
        custom = ET.SubElement(root, "custom")
        ET.SubElement(custom, "numeric", name="max_contact_points", data=str(physics.max_contact_points))
    # Collisions only through explicit pairs: contype/conaffinity 0 everywhere by default.
    default = ET.SubElement(root, "default")
    ET.SubElement(default, "geom", contype="0", conaffinity="0", solref="0.005 1")
    ET.SubElement(default, "joint", damping="1.0", armature="0.1")
    visual = ET.SubElement(root, "visual")
    ET.SubElement(visual, "headlight", ambient="0.4 0.4 0.4", diffuse="0.6 0.6 0.6")
    ET.SubElement(visual, "global", offwidth="640", offheight="480")
    asset = ET.SubElement(root, "asset")
    ET.SubElement(
        asset, "texture", name="grid", type="2d", builtin="checker", width="256", height="256",
        rgb1="0.45 0.47 0.5", rgb2="0.4 0.42 0.45",
    )
    ET.SubElement(asset, "material", name="grid", texture="grid", texrepeat="8 8")
    world = ET.SubElement(root, "worldbody")
    ET.SubElement(world, "light", pos="0 0 3", dir="0 0 -1", directional="true", diffuse="0.7 0.7 0.7")

    source_geoms = _fixture_element(world, task.source, mocap=False)
    if task.source.floor or task.target.floor:
        ET.SubElement(
            world, "geom", name="floor", type="plane", size="3 3 0.05", material="grid",
            rgba="1 1 1 1",
        )
        source_geoms.append("floor")
    target_geoms = _fixture_element(world, task.target, mocap=True)

    for cam in task.cameras:
        ET.SubElement(
            world, "camera", name=cam.name, pos=_fmt(cam.pos),
            xyaxes=_fmt(_camera_xyaxes(cam.pos, cam.lookat)), fovy=f"{cam.fovy}",
        )

    base = ET.SubElement(
        world, "body", name="arm_base", pos=_fmt(task.base_pos), euler=_fmt((0, 0, task.base_yaw))
    )
    ET.SubElement(
        base, "geom", name="arm_base_geom", type="cylinder", size="0.08 0.03", pos="0 0 0.03",
        rgba="0.2 0.2 0.22 1",
    )
    flange = build_arm(base, task.arm)
    # The cup is its own body so the wrist force/torque sensor (on its site) reads what the flange
    # carries: cup, piece and contact loads.
    cup = ET.SubElement(flange, "body", name="suction_cup", gravcomp="1")
    ET.SubElement(cup, "site", name="wrist_ft", size="0.01", rgba="0 0 1 0")
    ET.SubElement(
        cup, "geom", name="cup_body", type="cylinder",
        size=_fmt((task.cup_radius * 0.7, task.cup_length / 2)),
        pos=_fmt((0, 0, task.cup_length / 2)), rgba="0.15 0.15 0.15 1", mass="0.2",
    )
    ET.SubElement(
        cup, "geom", name="cup_tip", type="sphere", size=f"{task.cup_radius * 0.5}",
        pos=_fmt((0, 0, task.cup_length - task.cup_radius * 0.5)), rgba="0.1 0.3 0.8 1",
        mass="0.05",
    )
    ET.SubElement(cup, "site", name="cup", pos=_fmt((0, 0, task.cup_length)), size="0.005")
    ET.SubElement(
        cup, "camera", name="wrist", pos=_fmt((0.0, -0.07, 0.0)),
        xyaxes="1 0 0 0 -0.94 0.342", fovy="70",
    )

    source_site_pos, source_site_quat = _site_world_pose(task.source)
    piece = ET.SubElement(
        world, "body", name="piece", pos=_fmt(source_site_pos), quat=_fmt(source_site_quat)
    )
    ET.SubElement(piece, "freejoint", name="piece_free")
    ET.SubElement(
        piece, "geom", name="piece_geom", type="box", size=_fmt(task.piece.size),
        mass=f"{task.piece.mass}", rgba=_fmt(task.piece.rgba),
        friction=_fmt((task.piece.friction, 0.005, 0.0001)),
    )
    ET.SubElement(piece, "site", name="piece_top", pos=_fmt((0, 0, task.piece.size[2])), size="0.005")

    if task.extra_xml:
        for element in ET.fromstring(f"<root>{task.extra_xml}</root>"):
            world.append(element)

    contact = ET.SubElement(root, "contact")
    ET.SubElement(contact, "pair", name="cup_piece", geom1="cup_tip", geom2="piece_geom")
    for g in source_geoms:
        ET.SubElement(contact, "pair", name=f"source_{g}", geom1="piece_geom", geom2=g)
    for g in target_geoms:
        ET.SubElement(contact, "pair", name=f"target_{g}", geom1="piece_geom", geom2=g)
    # The cup cannot pass through the fixtures: these contacts are the robot's collision force.
    for g in source_geoms + target_geoms:
        ET.SubElement(contact, "pair", name=f"cup_{g}", geom1="cup_tip", geom2=g)

    equality = ET.SubElement(root, "equality")
    # Suction: off at start; the env switches it per environment through data.eq_active and sets
    # the relative pose at activation (MJX rejects the <adhesion> actuator).
    ET.SubElement(
        equality, "weld", name="suction", body1="suction_cup", body2="piece", active="false",
        solref="0.01 1",
    )

    actuator_elements(root, task.arm)
    sensors = ET.SubElement(root, "sensor")
    ET.SubElement(sensors, "force", name="wrist_force", site="wrist_ft")
    ET.SubElement(sensors, "torque", name="wrist_torque", site="wrist_ft")

    keyframe = ET.SubElement(root, "keyframe")
    home = task.home
    qpos = np.concatenate([home, source_site_pos, source_site_quat])
    ET.SubElement(keyframe, "key", name="home", qpos=_fmt(qpos), ctrl=_fmt(home))
    ET.indent(root)
    return ET.tostring(root, encoding="unicode")


def _euler_to_quat(euler) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_euler2Quat(quat, np.asarray(euler, dtype=np.float64), "xyz")
    return quat


def _site_world_pose(fixture: Fixture) -> tuple[np.ndarray, np.ndarray]:
    """World pose of the piece's resting pose on a fixture (before any perturbation)."""
    fq = _euler_to_quat(fixture.euler)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, fq)
    pos = np.asarray(fixture.pos) + rot.reshape(3, 3) @ np.asarray(fixture.piece_pos)
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, fq, _euler_to_quat(fixture.piece_euler))
    return pos, quat


def compile_task(task: InstallationTask) -> mujoco.MjModel:
    xml = build_mjcf(task)
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as err:
        raise ValueError(f"task {task.name!r} does not compile as MJCF: {err}") from err
