from mjxbench.scenes.arms import ARMS, PANDA, UR5E, ArmSpec, DHRow
from mjxbench.scenes.physics import PHYSICS, PhysicsConfig
from mjxbench.scenes.template import (
    PERTURBATIONS,
    Box,
    Camera,
    Fixture,
    InstallationTask,
    PerturbationConfig,
    Piece,
    Tolerances,
    build_mjcf,
    compile_task,
)
from mjxbench.scenes.registry import get_task, register_task, registered_tasks
