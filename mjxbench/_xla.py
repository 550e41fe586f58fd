"""CPU XLA settings that make MJX usable, applied before JAX creates its backend.

XLA:CPU's fusion emitters (default from jax 0.7 on) make MJX programs 100-300x slower
(measured in shared/DESIGN.md: 142 vs 6.9k steps/s at batch 1). Turning them off only changes
how XLA:CPU lowers fusions, so it is safe for every other JAX program and has no effect on GPU.

Override: set ``MJXBENCH_XLA_DEFAULTS=0`` to leave XLA_FLAGS untouched, or put your own
``--xla_cpu_use_fusion_emitters=...`` in XLA_FLAGS (an explicit value always wins).
"""

import os
import sys

CPU_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)
# XLA aborts on flags it does not know, and jaxlib 0.11 (the GPU image's) no longer has this one.
_FLAG_JAXLIB = ((0, 7), (0, 11))


def _jaxlib_knows_flag() -> bool:
    from importlib import metadata

    try:
        version = tuple(int(p) for p in metadata.version("jaxlib").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return False
    return _FLAG_JAXLIB[0] <= version < _FLAG_JAXLIB[1]


def apply_cpu_defaults() -> None:
    if os.environ.get("MJXBENCH_XLA_DEFAULTS", "1") == "0" or not _jaxlib_knows_flag():
        return
    flags = os.environ.get("XLA_FLAGS", "")
    missing = [f for f in CPU_FLAGS if f.split("=")[0] not in flags]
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
