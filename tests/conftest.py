"""Shared test setup: `import mjxbench` sets MJX's CPU flags and JAX's persistent compilation cache
(directory from MJXBENCH_CACHE_DIR, as for every command) before JAX starts. Tests always see two
host devices, whatever the machine's core count, so the sharded paths run everywhere."""

import os

os.environ.setdefault("MJXBENCH_TEST", "1")
os.environ.setdefault("MJXBENCH_HOST_DEVICES", "2")
import mjxbench  # noqa: E402,F401
