"""mjxbench: sample-efficient robot skill learning on construction installation tasks in MJX."""

from mjxbench._cache import enable_compilation_cache
from mjxbench._xla import apply_cpu_defaults as _apply_cpu_defaults

_apply_cpu_defaults()
enable_compilation_cache()

__version__ = "0.1.0"
__all__ = ["enable_compilation_cache"]
