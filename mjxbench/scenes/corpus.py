"""A pretraining corpus of installation tasks generated from the template, the paper scenes held out.

A *family* is an (arm, fixture kind) pair: a Panda on a desk or a UR5e on a pedestal over the
ground, placing the panel on a stand (flat, against a back lip) or inserting it edge first into a
tilted frame. Every task of a family compiles to the same MuJoCo model structure (same bodies,
geoms, joints, pairs and fixed-frame flags); only numbers differ: panel size and mass, stand
height or frame tilt, where the panel starts and where the fixture stands (either side of the
arm), the agent-view camera pose, and the colours the ray caster draws. So one compiled rollout
serves a whole family with the numbers passed as data (`mjxbench.demos.corpus`).

Each task carries a language instruction naming what differs that a camera can see (colour,
fixture, tilt). The paper's scenes are held out: `generate_tasks` never returns a task equal to
desk or ground up to name and instruction (`paper_scene_like`), nor one whose panel and target
are within a few millimetres of theirs.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mjxbench.scenes.arms import PANDA, UR5E
from mjxbench.scenes.tasks import DESK, GROUND, STEEL
from mjxbench.scenes.template import Box, Camera, Fixture, InstallationTask, Piece

ARM_SETUPS = ("panda", "ur5e")
FIXTURE_KINDS = ("stand", "frame")
FAMILIES = tuple(f"{arm}_{kind}" for arm in ARM_SETUPS for kind in FIXTURE_KINDS)
PAPER_SCENES = (DESK, GROUND)

# Named colours for the panel, so the instruction says which one the camera shows.
PANEL_COLOURS = {
    "white": (0.88, 0.88, 0.85),
    "grey": (0.6, 0.6, 0.62),
    "cream": (0.9, 0.85, 0.7),
    "blue": (0.35, 0.5, 0.85),
    "green": (0.4, 0.72, 0.45),
    "red": (0.8, 0.35, 0.3),
    "yellow": (0.9, 0.8, 0.3),
    "orange": (0.9, 0.55, 0.25),
}
_SOURCE_COLOURS = ((0.55, 0.42, 0.3), (0.45, 0.35, 0.28), (0.62, 0.55, 0.45), (0.35, 0.36, 0.38))
_FIXTURE_COLOURS = (STEEL[:3], (0.3, 0.32, 0.36), (0.55, 0.6, 0.5), (0.5, 0.42, 0.5))
_NOUNS = ("panel", "board", "plate", "sheet")
_STAND_TEMPLATES = (
    "pick up the {colour} {noun} from the {source} and place it on the stand",
    "place the {colour} {noun} lying on the {source} onto the stand",
    "move the {colour} {noun} from the {source} to the stand, flat against its back lip",
)
_FRAME_TEMPLATES = (
    "lift the {colour} {noun} from the {source} and insert it into the frame tilted {tilt} degrees",
    "insert the {colour} {noun} edge first into the frame leaning {tilt} degrees",
    "take the {colour} {noun} off the {source} and slide it into the {tilt} degree frame",
)


@dataclasses.dataclass(frozen=True)
class CorpusConfig:
    """How many tasks per family and the ranges their numbers are drawn from (uniform)."""

    tasks_per_family: int = 4
    seed: int = 0
    families: tuple[str, ...] = FAMILIES
    panel_half_x: tuple[float, float] = (0.14, 0.24)  # m, half-extents
    panel_half_y: tuple[float, float] = (0.10, 0.18)
    panel_half_z: tuple[float, float] = (0.008, 0.012)
    density: tuple[float, float] = (500.0, 900.0)  # kg/m^3 (gypsum board ~700)
    stand_height: tuple[float, float] = (0.08, 0.20)  # m, platform top
    stand_yaw: tuple[float, float] = (-0.25, 0.25)  # rad
    frame_tilt_deg: tuple[float, float] = (5.0, 25.0)
    source_x: tuple[float, float] = (0.42, 0.58)  # m, panel start (world)
    source_abs_y: tuple[float, float] = (0.24, 0.36)
    target_x: tuple[float, float] = (0.40, 0.55)
    stand_abs_y: tuple[float, float] = (0.28, 0.40)
    frame_abs_y: tuple[float, float] = (0.36, 0.46)
    camera_jitter: tuple[float, float, float] = (0.10, 0.15, 0.10)  # m, half-range per axis
    lookat_jitter: float = 0.05  # m
    mirror: bool = True  # half the tasks put the panel left and the fixture right of the arm

    def __post_init__(self):
        if self.tasks_per_family < 1:
            raise ValueError(f"CorpusConfig.tasks_per_family={self.tasks_per_family} must be >= 1.")
        unknown = sorted(set(self.families) - set(FAMILIES))
        if unknown or not self.families:
            raise ValueError(f"CorpusConfig.families={self.families}: unknown {unknown}; choose from {FAMILIES}.")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name != "families" and isinstance(value, tuple) and len(value) == 2 and value[0] > value[1]:
                raise ValueError(f"CorpusConfig.{f.name}={value}: the range's low end exceeds its high end.")


def family_of(task: InstallationTask) -> str:
    """The family a generated task belongs to (its name is corpus_<arm>_<kind>_<index>)."""
    parts = task.name.split("_")
    family = "_".join(parts[1:3])
    if parts[0] != "corpus" or family not in FAMILIES:
        raise ValueError(f"task {task.name!r} is not a generated corpus task (corpus_<family>_<index>).")
    return family


def _core(task: InstallationTask) -> InstallationTask:
    """The task without what does not change the physics or the pictures (its name, its wording)."""
    return dataclasses.replace(task, name="_", instruction="_")


def paper_scene_like(task: InstallationTask, tolerance: float = 0.005) -> str | None:
    """The paper scene (desk / ground) ``task`` equals or nearly duplicates, else None.

    Nearly: the same arm, panel half-extents within ``tolerance`` m and the target fixture
    within ``tolerance`` m of the paper scene's.
    """
    for paper in PAPER_SCENES:
        if _core(task) == _core(paper):
            return paper.name
        same_arm = task.arm == paper.arm
        close_panel = np.allclose(task.piece.size, paper.piece.size, atol=tolerance)
        close_target = np.allclose(task.target.pos, paper.target.pos, atol=tolerance)
        if same_arm and close_panel and close_target:
            return paper.name
    return None


def _u(rng: np.random.Generator, lo_hi) -> float:
    return float(rng.uniform(*lo_hi))


def _camera(rng, cfg: CorpusConfig, base: Camera) -> Camera:
    jitter = rng.uniform(-1, 1, 3) * np.asarray(cfg.camera_jitter)
    look = rng.uniform(-1, 1, 3) * cfg.lookat_jitter
    pos = tuple(float(v) for v in np.asarray(base.pos) + jitter)
    lookat = tuple(float(v) for v in np.asarray(base.lookat) + look)
    return dataclasses.replace(base, pos=pos, lookat=lookat)


def _stand(rng, cfg: CorpusConfig, half, side: float, rgba) -> tuple[Fixture, dict]:
    height = _u(rng, cfg.stand_height)
    hx, hy, hz = half
    lip_h = (height + 0.04) / 2
    fixture = Fixture(
        name="stand",
        pos=(_u(rng, cfg.target_x), side * _u(rng, cfg.stand_abs_y), 0.0),
        euler=(0.0, 0.0, _u(rng, cfg.stand_yaw)),
        boxes=(
            Box("platform", pos=(0.0, 0.0, height / 2), size=(hx + 0.01, hy + 0.01, height / 2), rgba=rgba),
            Box("lip", pos=(hx + 0.025, 0.0, lip_h), size=(0.015, hy + 0.01, lip_h), rgba=rgba),
        ),
        piece_pos=(0.0, 0.0, height + hz),
    )
    return fixture, {}


def _frame(rng, cfg: CorpusConfig, half, side: float, rgba) -> tuple[Fixture, dict]:
    tilt = math.radians(_u(rng, cfg.frame_tilt_deg))
    hx, hy, hz = half
    gap = hz + 0.018  # the channel's half-width: the panel slides in with a few mm to spare
    length = hx + 0.05
    rail_z = 0.02 + 2 * hy - 0.04
    # Leaning away from the arm on either side; the lip facing the arm is the fixture's -y.
    euler = (-tilt, 0.0, 0.0) if side > 0 else (tilt, 0.0, math.pi)
    fixture = Fixture(
        name="frame",
        pos=(_u(rng, cfg.target_x) + 0.03, side * _u(rng, cfg.frame_abs_y), 0.0),
        euler=euler,
        boxes=(
            Box("sill", pos=(0.0, 0.0, 0.01), size=(length, gap + 0.02, 0.01), rgba=rgba),
            Box("front_lip", pos=(0.0, -gap, 0.05), size=(length, 0.005, 0.03), rgba=rgba),
            Box("back_lip", pos=(0.0, gap, 0.05), size=(length, 0.005, 0.03), rgba=rgba),
            Box("back_rail", pos=(0.0, gap, rail_z), size=(length, 0.005, 0.02), rgba=rgba),
            Box("post_left", pos=(-length - 0.01, gap, hy + 0.01), size=(0.01, 0.01, hy + 0.01), rgba=rgba,
                collide=False),
            Box("post_right", pos=(length + 0.01, gap, hy + 0.01), size=(0.01, 0.01, hy + 0.01), rgba=rgba,
                collide=False),
        ),
        piece_pos=(0.0, 0.0, 0.02 + hy),
        piece_euler=(math.pi / 2, 0.0, 0.0),
    )
    return fixture, {"tilt": round(math.degrees(tilt))}


def _sample_task(rng: np.random.Generator, cfg: CorpusConfig, family: str, index: int) -> InstallationTask:
    arm_name, kind = family.split("_")
    paper = DESK if arm_name == "panda" else GROUND
    arm = PANDA if arm_name == "panda" else UR5E
    side = float(rng.choice([-1.0, 1.0])) if cfg.mirror else 1.0
    half = (_u(rng, cfg.panel_half_x), _u(rng, cfg.panel_half_y), _u(rng, cfg.panel_half_z))
    mass = min(_u(rng, cfg.density) * 8 * half[0] * half[1] * half[2], 0.9 * arm.payload_kg)
    colour = str(rng.choice(list(PANEL_COLOURS)))
    piece = Piece(size=half, mass=mass, rgba=(*PANEL_COLOURS[colour], 1.0))
    fixture_rgba = (*_FIXTURE_COLOURS[rng.integers(len(_FIXTURE_COLOURS))], 1.0)
    fixture, words = (_stand if kind == "stand" else _frame)(rng, cfg, half, side, fixture_rgba)
    start = (_u(rng, cfg.source_x), -side * _u(rng, cfg.source_abs_y), half[2])
    if paper.source.floor:
        source = dataclasses.replace(paper.source, piece_pos=start)
        source_word = "ground"
    else:
        top_rgba = (*_SOURCE_COLOURS[rng.integers(len(_SOURCE_COLOURS))], 1.0)
        (top,) = paper.source.boxes
        source = dataclasses.replace(
            paper.source,
            boxes=(dataclasses.replace(top, rgba=top_rgba),),
            piece_pos=(start[0] - paper.source.pos[0], start[1] - paper.source.pos[1], start[2]),
        )
        source_word = "desk"
    templates = _STAND_TEMPLATES if kind == "stand" else _FRAME_TEMPLATES
    instruction = str(rng.choice(templates)).format(
        colour=colour, noun=str(rng.choice(_NOUNS)), source=source_word, **words
    )
    return dataclasses.replace(
        paper,
        name=f"corpus_{family}_{index:03d}",
        piece=piece,
        source=source,
        target=fixture,
        cameras=tuple(_camera(rng, cfg, cam) for cam in paper.cameras),
        instruction=instruction,
    )


def generate_tasks(cfg: CorpusConfig = CorpusConfig()) -> list[InstallationTask]:
    """``cfg.tasks_per_family`` tasks of every family; the same config gives the same tasks."""
    tasks = []
    for family in cfg.families:
        rng = np.random.default_rng([cfg.seed, FAMILIES.index(family)])
        for i in range(cfg.tasks_per_family):
            task = _sample_task(rng, cfg, family, i)
            while paper_scene_like(task) is not None:  # held out: draw again
                task = _sample_task(rng, cfg, family, i)
            tasks.append(task)
    return tasks


def by_family(tasks: list[InstallationTask]) -> dict[str, list[InstallationTask]]:
    out: dict[str, list[InstallationTask]] = {}
    for task in tasks:
        out.setdefault(family_of(task), []).append(task)
    return out
