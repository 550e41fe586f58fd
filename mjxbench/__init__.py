"""mjxbench: sample-efficient robot skill learning on construction installation tasks in MJX."""

from mjxbench._xla import apply_cpu_defaults as _apply_cpu_defaults

_apply_cpu_defaults()

__version__ = "0.1.0"
