"""CPU XLA settings that make MJX usable, applied before JAX creates its backend.

XLA:CPU's fusion emitters (default from jax 0.7 on) make MJX programs 100-300x slower
(measured in shared/DESIGN.md: 142 vs 6.9k steps/s at batch 1). Turning them off only changes
how XLA:CPU lowers fusions, so it is safe for every other JAX program and has no effect on GPU.

The host is also split into one XLA device per core (``--xla_force_host_platform_device_count``,
``MJXBENCH_HOST_DEVICES`` overrides the count): an XLA:CPU program runs MJX's small kernels on
one thread, so a batch sharded over two host devices steps ~1.8x faster on two cores. Programs
that are not sharded run on device 0 as before; on a GPU host this only adds CPU devices.

Override: set ``MJXBENCH_XLA_DEFAULTS=0`` to leave XLA_FLAGS untouched, or put your own value of
either flag in XLA_FLAGS (an explicit value always wins).
"""

import os
import sys

FUSION_FLAG = "--xla_cpu_use_fusion_emitters=false"
DEVICES_FLAG = "--xla_force_host_platform_device_count"
# XLA aborts on flags it does not know, and jaxlib 0.11 (the GPU image's) no longer has this one.
_FLAG_JAXLIB = ((0, 7), (0, 11))


def _jaxlib_knows_flag() -> bool:
    from importlib import metadata

    try:
        version = tuple(int(p) for p in metadata.version("jaxlib").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return False
    return _FLAG_JAXLIB[0] <= version < _FLAG_JAXLIB[1]


def host_devices() -> int:
    value = os.environ.get("MJXBENCH_HOST_DEVICES")
    if value is None:
        return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    if not value.isdigit() or int(value) < 1:
        raise ValueError(f"MJXBENCH_HOST_DEVICES={value!r} must be a whole number >= 1 (e.g. 2).")
    return int(value)


def cpu_flags() -> list[str]:
    flags = [f"{DEVICES_FLAG}={host_devices()}"]
    if _jaxlib_knows_flag():
        flags.insert(0, FUSION_FLAG)
    return flags


def apply_cpu_defaults() -> None:
    if os.environ.get("MJXBENCH_XLA_DEFAULTS", "1") == "0":
        return
    flags = os.environ.get("XLA_FLAGS", "")
    missing = [f for f in cpu_flags() if f.split("=")[0] not in flags]
    if not missing:
        return
    if "jax" in sys.modules and _backend_started():
        import warnings

        warnings.warn(
            "mjxbench was imported after JAX started its backend, so XLA_FLAGS "
            f"{' '.join(missing)} could not be applied; MJX may run 100x slower on CPU. "
            "Import mjxbench before running any JAX computation, or export XLA_FLAGS yourself.",
            stacklevel=3,
        )
        return
    os.environ["XLA_FLAGS"] = " ".join([flags, *missing]).strip()


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge._backends)
    except Exception:  # private API moved: assume the worst and warn
        return True
