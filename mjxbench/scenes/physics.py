"""A scene's MuJoCo physics settings (solver, integrator, cone, step size), as named presets.

`make(scene, physics="fast")` builds the same scene with cheaper settings; `"reference"` (the
field defaults) is the physics every shipped policy in checkpoints/ was trained on, so it stays
every task's default until those are retrained. The trade each preset makes (steps/s, expert
success, agreement with C MuJoCo) is measured by `benchmarks/physics_trades.py` and recorded in
benchmarks/RESULTS.md.
"""

from __future__ import annotations

import dataclasses

import mujoco

INTEGRATORS = ("Euler", "implicitfast", "RK4")  # what MJX's JAX backend steps
CONES = ("pyramidal", "elliptic")
SOLVERS = ("Newton", "CG")  # MJX has no PGS
# MJCF <flag> names (mjtDisableBit), e.g. "eulerdamp", "warmstart", "limit", "frictionloss".
DISABLE_FLAGS = tuple(
    name.removeprefix("mjDSBL_").lower() for name in mujoco.mjtDisableBit.__members__ if name.startswith("mjDSBL_")
)


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    sim_dt: float = 0.005  # s per physics step; the task's ctrl_dt must be a whole multiple
    iterations: int = 5  # constraint-solver iterations (upper bound; MJX stops at convergence)
    ls_iterations: int = 8  # line-search iterations per solver iteration
    integrator: str = "implicitfast"
    cone: str = "pyramidal"
    solver: str = "Newton"
    disable: tuple[str, ...] = ()  # MJCF <flag NAME="disable"/> entries
    # MJX keeps only this many contacts, the deepest ones (None: every contact the pairs can make).
    max_contact_points: int | None = None

    def __post_init__(self):
        if not self.sim_dt > 0:
            raise ValueError(f"PhysicsConfig.sim_dt={self.sim_dt} must be > 0 (seconds).")
        for key in ("iterations", "ls_iterations"):
            if getattr(self, key) < 1:
                raise ValueError(f"PhysicsConfig.{key}={getattr(self, key)} must be >= 1.")
        for key, allowed in (("integrator", INTEGRATORS), ("cone", CONES), ("solver", SOLVERS)):
            if getattr(self, key) not in allowed:
                raise ValueError(f"PhysicsConfig.{key}={getattr(self, key)!r}; use one of {allowed}.")
        unknown = sorted(set(self.disable) - set(DISABLE_FLAGS))
        if unknown:
            raise ValueError(f"PhysicsConfig.disable has unknown flag(s) {unknown}; use names from {DISABLE_FLAGS}.")
        if self.max_contact_points is not None and self.max_contact_points < 1:
            raise ValueError(f"PhysicsConfig.max_contact_points={self.max_contact_points} must be >= 1 or None.")


PHYSICS = {
    "reference": PhysicsConfig(),  # 10 substeps of 5 ms per 50 ms control step
    # Half the substeps (5 of 10 ms): a control step costs ~0.5x the reference's CPU time; the
    # expert keeps 100 % on desk's 100 test placements, 98 % place/align on ground's
    # (benchmarks/RESULTS.md, "Physics trades"). Line-search iterations 8 -> 4 bought nothing.
    "fast": PhysicsConfig(sim_dt=0.01),
}


def as_physics(value) -> PhysicsConfig:
    """A preset name, a dict of PhysicsConfig fields or a PhysicsConfig -> PhysicsConfig."""
    if isinstance(value, PhysicsConfig):
        return value
    if isinstance(value, str):
        if value not in PHYSICS:
            raise ValueError(f"unknown physics preset {value!r}; use one of {sorted(PHYSICS)} or a PhysicsConfig.")
        return PHYSICS[value]
    if isinstance(value, dict):
        return PhysicsConfig(**value)
    raise TypeError(f"physics={value!r} must be a preset name, a dict or a PhysicsConfig.")
