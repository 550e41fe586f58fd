"""Shared test setup: MJX's CPU flags and JAX's persistent compilation cache, before JAX starts."""

import os

os.environ.setdefault("MJXBENCH_TEST", "1")
import mjxbench  # noqa: E402,F401  (sets XLA_FLAGS before jax initialises)
import jax  # noqa: E402

jax.config.update(
    "jax_compilation_cache_dir",
    os.environ.get("JAX_COMPILATION_CACHE_DIR", os.path.expanduser("~/.cache/mjxbench/jax")),
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
