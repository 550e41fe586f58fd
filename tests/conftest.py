"""Shared test setup: `import mjxbench` sets MJX's CPU flags and JAX's persistent compilation cache
(directory from MJXBENCH_CACHE_DIR, as for every command) before JAX starts."""

import os

os.environ.setdefault("MJXBENCH_TEST", "1")
import mjxbench  # noqa: E402,F401
