"""Splitting a batch of envs or rollouts across the local devices (CPU cores or GPUs).

`import mjxbench` makes one XLA:CPU device per core (see `mjxbench._xla`), since XLA:CPU runs
MJX's small kernels on one thread per program; a batch split across the devices uses every core.
Each element is computed exactly as under a plain vmap, so results do not depend on the split.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "batch"


def devices_for(batch: int, devices: int | None = None) -> int:
    """The most local devices (at most `devices`) that split `batch` evenly."""
    n = min(devices or jax.local_device_count(), jax.local_device_count(), batch)
    while batch % n:
        n -= 1
    return n


def batch_sharding(n_devices: int) -> NamedSharding:
    """Leading axis split over the first `n_devices` local devices."""
    return NamedSharding(Mesh(np.array(jax.local_devices()[:n_devices]), (AXIS,)), PartitionSpec(AXIS))


def vmap_split(fn: Callable, batch: int) -> Callable:
    """`jax.vmap(fn)` whose batch (every argument's and result's leading axis) is split across
    local devices, for use inside a larger jitted program; the rest of that program is
    replicated on each device."""
    n = devices_for(batch)
    if n == 1:
        return jax.vmap(fn)
    mesh = batch_sharding(n).mesh
    return jax.shard_map(jax.vmap(fn), mesh=mesh, in_specs=PartitionSpec(AXIS), out_specs=PartitionSpec(AXIS),
                         check_vma=False)
