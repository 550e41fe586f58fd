"""JAX's persistent compilation cache, on for every command that imports mjxbench.

MJX programs take tens of seconds to compile on CPU; with the cache a second run of the same
command loads them instead (`quickstart.py --eval-rollouts 4` on an idle 2-core machine: 3 min 28 s
cold, 1 min 36 s warm, 15 s per evaluation). One place decides the directory:

- ``MJXBENCH_CACHE_DIR`` unset: ``~/.cache/mjxbench/jax``.
- ``MJXBENCH_CACHE_DIR=/some/dir``: that directory.
- ``MJXBENCH_CACHE_DIR=0`` or empty: no persistent cache (jax's own settings are left alone).

A cache directory configured through jax itself (``JAX_COMPILATION_CACHE_DIR`` or
``jax.config.update``) wins over the default, so wrapping applications keep theirs.

A program is found in the cache only if its HLO is identical, constants included: anything that
varies between runs (seeds, placements, perturbation draws) must reach a jitted function as an
argument, not be closed over.
"""

import os

DEFAULT_DIR = os.path.join("~", ".cache", "mjxbench", "jax")
# Programs cheaper to compile than this are not worth a disk write (jax's default is 1 s too).
MIN_COMPILE_SECONDS = 0.5


def cache_dir() -> str | None:
    """The directory mjxbench's setting asks for, or None when disabled."""
    value = os.environ.get("MJXBENCH_CACHE_DIR")
    if value is None:
        return os.path.expanduser(DEFAULT_DIR)
    if value.strip() in ("", "0"):
        return None
    return os.path.expanduser(value)


def enable_compilation_cache() -> str | None:
    """Point jax's persistent compilation cache at `cache_dir()`; returns the directory in use."""
    import jax

    path = cache_dir()
    if path is None:
        return None
    explicit = "MJXBENCH_CACHE_DIR" in os.environ
    current = jax.config.jax_compilation_cache_dir
    if current and not explicit:
        return current
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    return path
