"""Robot arms built from their published Denavit-Hartenberg tables, with primitive geoms only.

MJX handles meshes slowly (Menagerie's Panda: 90-140 s compile, 0.7 s/step on CPU), so each link is
a capsule between consecutive joint origins. The body tree is generated from the DH table itself,
so MuJoCo's forward kinematics is the published kinematics by construction; tests check it against
an independent DH computation.
"""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET

import numpy as np


@dataclasses.dataclass(frozen=True)
class DHRow:
    a: float
    d: float
    alpha: float
    theta_offset: float = 0.0


@dataclasses.dataclass(frozen=True)
class ArmSpec:
    """An arm: DH table, limits, servo gains and the link masses used for its inertia."""

    name: str
    convention: str  # "modified" (Craig, Franka's docs) or "standard" (Universal Robots' docs)
    dh: tuple[DHRow, ...]
    flange: DHRow  # fixed transform from the last joint frame to the tool flange
    joint_limits: tuple[tuple[float, float], ...]
    home_qpos: tuple[float, ...]
    kp: tuple[float, ...]
    link_masses: tuple[float, ...]
    link_radius: float = 0.05
    rgba: tuple[float, float, float, float] = (0.9, 0.9, 0.92, 1.0)
    payload_kg: float = 3.0

    def __post_init__(self):
        n = len(self.dh)
        for field in ("joint_limits", "home_qpos", "kp", "link_masses"):
            if len(getattr(self, field)) != n:
                raise ValueError(
                    f"ArmSpec {self.name!r}: {field} has {len(getattr(self, field))} entries but "
                    f"the DH table has {n} joints; give one per joint."
                )
        if self.convention not in ("modified", "standard"):
            raise ValueError(
                f"ArmSpec {self.name!r}: convention={self.convention!r}; use 'modified' or 'standard'."
            )
        for i, (q, (lo, hi)) in enumerate(zip(self.home_qpos, self.joint_limits, strict=False)):
            if not lo <= q <= hi:
                raise ValueError(
                    f"ArmSpec {self.name!r}: home_qpos[{i}]={q} is outside its limits [{lo}, {hi}]."
                )

    @property
    def n_joints(self) -> int:
        return len(self.dh)


def _rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _transform(rot: np.ndarray, pos) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = pos
    return t


def joint_frames(arm: ArmSpec) -> tuple[list[np.ndarray], np.ndarray]:
    """Fixed transforms of a chain 'pre_i, then a hinge about local z' equivalent to the DH table.

    Returns the transform from each joint's parent frame to that joint's frame (the hinge turns
    about its local z), and the transform from the last joint frame to the flange.
    """
    pre = []
    if arm.convention == "modified":
        # T_i = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta_i) TransZ(d_i); RotZ and TransZ commute.
        for row in arm.dh:
            rot = _rot_x(row.alpha)
            pre.append(
                _transform(rot @ _rot_z(row.theta_offset), rot @ np.array([row.a, 0.0, row.d]))
            )
        f = arm.flange
        rot = _rot_x(f.alpha)
        flange = _transform(rot @ _rot_z(f.theta_offset), rot @ np.array([f.a, 0.0, f.d]))
    else:
        # T_i = RotZ(theta_i) TransZ(d_i) TransX(a_i) RotX(alpha_i): joint i turns about the z of
        # frame i-1, so the fixed part of row i sits between hinge i and hinge i+1.
        def after(row: DHRow) -> np.ndarray:
            rz = _rot_z(row.theta_offset)
            return _transform(rz @ _rot_x(row.alpha), rz @ np.array([row.a, 0.0, 0.0]) + [0, 0, row.d])

        pre.append(np.eye(4))
        for row in arm.dh[:-1]:
            pre.append(after(row))
        f = arm.flange
        flange = after(arm.dh[-1]) @ _transform(
            _rot_z(f.theta_offset) @ _rot_x(f.alpha), [f.a, 0.0, f.d]
        )
    return pre, flange


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def _quat_from_matrix(rot: np.ndarray) -> np.ndarray:
    import mujoco

    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(rot, dtype=np.float64).reshape(-1))
    return quat


def build_arm(parent: ET.Element, arm: ArmSpec, tool: ET.Element | None = None) -> ET.Element:
    """Append the arm's body chain under `parent`; returns the flange body (tool attaches there).

    Joint i is named f"joint{i+1}", its body f"link{i+1}"; the flange body is "flange".
    """
    pre, flange = joint_frames(arm)
    next_offsets = [p[:3, 3] for p in pre[1:]] + [flange[:3, 3]]
    body = parent
    for i, (frame, offset, (lo, hi), mass) in enumerate(
        zip(pre, next_offsets, arm.joint_limits, arm.link_masses, strict=False)
    ):
        body = ET.SubElement(
            body,
            "body",
            name=f"link{i + 1}",
            pos=_fmt(frame[:3, 3]),
            quat=_fmt(_quat_from_matrix(frame[:3, :3])),
            gravcomp="1",
        )
        ET.SubElement(body, "joint", name=f"joint{i + 1}", range=_fmt((lo, hi)))
        length = float(np.linalg.norm(offset))
        radius = arm.link_radius * (1.0 if i < arm.n_joints - 2 else 0.8)
        com = offset / 2
        # A solid cylinder's inertia about its centre, so links have realistic rotational inertia.
        ixx = mass * (3 * radius**2 + max(length, radius) ** 2) / 12
        ET.SubElement(
            body,
            "inertial",
            pos=_fmt(com),
            mass=f"{mass}",
            diaginertia=_fmt((ixx, ixx, ixx)),
        )
        ET.SubElement(
            body,
            "geom",
            name=f"link{i + 1}_joint",
            type="cylinder",
            size=_fmt((radius * 1.1, radius * 1.1)),
            rgba=_fmt((0.25, 0.25, 0.28, 1)),
            group="2",
        )
        if length > 1e-6:
            ET.SubElement(
                body,
                "geom",
                name=f"link{i + 1}_geom",
                type="capsule",
                fromto=_fmt((0, 0, 0, *offset)),
                size=f"{radius}",
                rgba=_fmt(arm.rgba),
                group="2",
            )
    flange_body = ET.SubElement(
        body,
        "body",
        name="flange",
        pos=_fmt(flange[:3, 3]),
        quat=_fmt(_quat_from_matrix(flange[:3, :3])),
        gravcomp="1",
    )
    ET.SubElement(flange_body, "site", name="flange", size="0.01", rgba="1 0 0 0")
    return flange_body


def actuator_elements(root: ET.Element, arm: ArmSpec) -> None:
    """Position servos on every joint; kv = 0.04 kp gives a ~40 ms tracking lag, under one 20 Hz step."""
    actuators = ET.SubElement(root, "actuator")
    for i, ((lo, hi), kp) in enumerate(zip(arm.joint_limits, arm.kp, strict=False)):
        ET.SubElement(
            actuators,
            "position",
            name=f"servo{i + 1}",
            joint=f"joint{i + 1}",
            kp=f"{kp}",
            kv=f"{0.04 * kp}",
            ctrlrange=_fmt((lo, hi)),
            ctrllimited="true",
        )


PI = math.pi

# Franka Emika Panda: modified DH and limits from Franka's "Robot and interface specifications".
PANDA = ArmSpec(
    name="panda",
    convention="modified",
    dh=(
        DHRow(0.0, 0.333, 0.0),
        DHRow(0.0, 0.0, -PI / 2),
        DHRow(0.0, 0.316, PI / 2),
        DHRow(0.0825, 0.0, PI / 2),
        DHRow(-0.0825, 0.384, -PI / 2),
        DHRow(0.0, 0.0, PI / 2),
        DHRow(0.088, 0.0, PI / 2),
    ),
    flange=DHRow(0.0, 0.107, 0.0),
    joint_limits=(
        (-2.8973, 2.8973),
        (-1.7628, 1.7628),
        (-2.8973, 2.8973),
        (-3.0718, -0.0698),
        (-2.8973, 2.8973),
        (-0.0175, 3.7525),
        (-2.8973, 2.8973),
    ),
    home_qpos=(0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785),
    kp=(4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0),
    # Per-link masses from Franka's published dynamic parameters (Gaz et al. 2019).
    link_masses=(4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74),
    link_radius=0.06,
    payload_kg=3.0,
)

# Universal Robots UR5e: standard DH from UR's "DH parameters for calculations of kinematics".
UR5E = ArmSpec(
    name="ur5e",
    convention="standard",
    dh=(
        DHRow(0.0, 0.1625, PI / 2),
        DHRow(-0.425, 0.0, 0.0),
        DHRow(-0.3922, 0.0, 0.0),
        DHRow(0.0, 0.1333, PI / 2),
        DHRow(0.0, 0.0997, -PI / 2),
        DHRow(0.0, 0.0996, 0.0),
    ),
    flange=DHRow(0.0, 0.0, 0.0),
    joint_limits=(
        (-2 * PI, 2 * PI),
        (-2 * PI, 2 * PI),
        (-PI, PI),
        (-2 * PI, 2 * PI),
        (-2 * PI, 2 * PI),
        (-2 * PI, 2 * PI),
    ),
    home_qpos=(0.0, -1.9, 1.9, -1.571, -1.571, 0.0),
    kp=(2000.0, 2000.0, 2000.0, 500.0, 500.0, 500.0),
    link_masses=(3.761, 8.058, 2.846, 1.37, 1.3, 0.365),
    link_radius=0.055,
    payload_kg=5.0,
)

ARMS = {"panda": PANDA, "ur5e": UR5E}
