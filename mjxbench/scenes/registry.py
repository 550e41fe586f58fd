"""Tasks by name: the built-in workplaces (desk, ground) and any task a user registers.

The built-ins are loaded into the registry before the first registration or look-up, so a user's
`register_task(task, overwrite=True)` of a built-in name, made before the first `make()`, stays.
"""

from __future__ import annotations

from mjxbench.scenes.template import InstallationTask

_REGISTRY: dict[str, InstallationTask] = {}


def _with_builtins() -> dict[str, InstallationTask]:
    if not _REGISTRY:
        from mjxbench.scenes.tasks import BUILTIN_TASKS

        _REGISTRY.update({task.name: task for task in BUILTIN_TASKS})
    return _REGISTRY


def register_task(task: InstallationTask, *, overwrite: bool = False) -> InstallationTask:
    registry = _with_builtins()
    if task.name in registry and not overwrite:
        raise ValueError(f"a task named {task.name!r} is already registered; pass overwrite=True to replace it.")
    registry[task.name] = task
    return task


def get_task(name: str) -> InstallationTask:
    registry = _with_builtins()
    if name not in registry:
        raise ValueError(
            f"unknown scene {name!r}; registered scenes: {sorted(registry)}. Register your own with "
            "mjxbench.scenes.register_task(InstallationTask(...))."
        )
    return registry[name]


def registered_tasks() -> list[str]:
    return sorted(_with_builtins())
