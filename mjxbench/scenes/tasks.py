"""The paper's two workplaces, as registrations of the installation-task template.

desk:   a Franka Panda on a desk picks a thin panel (0.4 x 0.3 x 0.02 m gypsum-like board) off the
        desk top and places it on a raised stand with a back lip.
ground: a UR5e on a pedestal lifts a panel (0.5 x 0.4 x 0.02 m) off the ground and inserts it edge
        first into a frame whose channel leans 15 degrees from vertical.
World frame: the desk top / the ground is z = 0, the arm base is at the origin facing +x.
"""

import math

from mjxbench.scenes.arms import PANDA, UR5E
from mjxbench.scenes.template import (
    Box,
    Camera,
    Fixture,
    InstallationTask,
    Piece,
)

WOOD = (0.55, 0.42, 0.3, 1.0)
STEEL = (0.45, 0.5, 0.55, 1.0)

DESK = InstallationTask(
    name="desk",
    arm=PANDA,
    base_pos=(0.0, 0.0, 0.0),
    base_yaw=0.0,
    # ~700 kg/m^3 board: 0.4 * 0.3 * 0.02 m -> 1.7 kg, inside the Panda's 3 kg payload.
    piece=Piece(size=(0.2, 0.15, 0.01), mass=1.7),
    source=Fixture(
        name="desk",
        pos=(0.45, 0.0, 0.0),
        boxes=(Box("top", pos=(0.0, 0.0, -0.02), size=(0.6, 0.7, 0.02), rgba=WOOD),),
        piece_pos=(0.05, -0.3, 0.01),
    ),
    target=Fixture(
        name="stand",
        pos=(0.45, 0.33, 0.0),
        boxes=(
            Box("platform", pos=(0.0, 0.0, 0.07), size=(0.21, 0.16, 0.07), rgba=STEEL),
            Box("lip", pos=(0.235, 0.0, 0.09), size=(0.015, 0.16, 0.09), rgba=STEEL),
        ),
        piece_pos=(0.0, 0.0, 0.15),
    ),
    cameras=(
        Camera("agentview", pos=(1.45, 0.0, 0.85), lookat=(0.45, 0.05, 0.05), fovy=50.0),
    ),
    instruction="pick up the panel from the desk and place it on the stand",
    home_qpos=(0.0, -0.35, 0.0, -2.3, 0.0, 1.95, 0.785),
    extra_xml=(
        '<geom name="floor_visual" type="plane" pos="0 0 -0.76" size="3 3 0.05" '
        'material="grid" rgba="1 1 1 1"/>'
        '<geom name="desk_leg" type="box" pos="0.45 0 -0.4" size="0.5 0.6 0.36" rgba="0.4 0.3 0.22 1"/>'
    ),
)

TILT = math.radians(15.0)

GROUND = InstallationTask(
    name="ground",
    arm=UR5E,
    base_pos=(0.0, 0.0, 0.3),
    # UR's DH frame has the arm reaching along -x at zero angles; turn the base to face +x.
    base_yaw=math.pi,
    piece=Piece(size=(0.25, 0.2, 0.01), mass=2.5),
    source=Fixture(name="ground", pos=(0.0, 0.0, 0.0), boxes=(), piece_pos=(0.5, -0.32, 0.01), floor=True),
    # The frame's axis leans away from the robot (+y); the panel stands in the channel with its long
    # edge horizontal and the face the cup holds towards the robot.
    target=Fixture(
        name="frame",
        pos=(0.5, 0.42, 0.0),
        euler=(-TILT, 0.0, 0.0),
        boxes=(
            Box("sill", pos=(0.0, 0.0, 0.01), size=(0.3, 0.05, 0.01), rgba=STEEL),
            Box("front_lip", pos=(0.0, -0.03, 0.05), size=(0.3, 0.005, 0.03), rgba=STEEL),
            Box("back_lip", pos=(0.0, 0.03, 0.05), size=(0.3, 0.005, 0.03), rgba=STEEL),
            Box("back_rail", pos=(0.0, 0.03, 0.36), size=(0.3, 0.005, 0.02), rgba=STEEL),
            Box("post_left", pos=(-0.31, 0.03, 0.2), size=(0.01, 0.01, 0.2), rgba=STEEL, collide=False),
            Box("post_right", pos=(0.31, 0.03, 0.2), size=(0.01, 0.01, 0.2), rgba=STEEL, collide=False),
        ),
        piece_pos=(0.0, 0.0, 0.22),
        piece_euler=(math.pi / 2, 0.0, 0.0),
    ),
    cameras=(
        Camera("agentview", pos=(1.6, 0.0, 1.1), lookat=(0.45, 0.05, 0.15), fovy=50.0),
    ),
    instruction="lift the panel from the ground and insert it into the tilted frame",
    home_qpos=(0.0, -1.9, 1.9, -1.571, -1.571, 0.0),
    extra_xml='<geom name="pedestal" type="box" pos="0 0 0.15" size="0.1 0.1 0.15" rgba="0.3 0.3 0.32 1"/>',
)

BUILTIN_TASKS = (DESK, GROUND)  # registered by mjxbench.scenes.registry
