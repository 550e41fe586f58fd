"""Splitting a batch of envs or rollouts across the local devices (CPU cores or GPUs).

`import mjxbench` makes one XLA:CPU device per core (see `mjxbench._xla`), since XLA:CPU runs
MJX's small kernels on one thread per program; a batch split across the devices uses every core.
Each element is computed as under a plain vmap (to float rounding: XLA vectorises a smaller
per-device batch differently), so results do not depend on the split.
"""

from __future__ import annotations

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


# XLA:CPU (jaxlib 0.10.2) never finishes a vmapped MJX step at 512 or more envs per device: after
# compiling, every thread of the process waits on a futex and no CPU time is used (reproduced at
# 1024 envs split over 2 devices, with and without --xla_cpu_multi_thread_eigen=false); 256 runs.
MAX_CPU_BATCH_PER_DEVICE = 256


def check_cpu_batch(batch: int, n_devices: int, what: str) -> None:
    """Refuse a batch that would hang XLA:CPU, naming the value and the fix."""
    per_device = -(-batch // max(n_devices, 1))
    if jax.default_backend() == "cpu" and per_device > MAX_CPU_BATCH_PER_DEVICE:
        raise ValueError(
            f"{what}={batch} puts {per_device} envs on each of {n_devices} CPU device(s); XLA:CPU hangs on MJX "
            f"batches above {MAX_CPU_BATCH_PER_DEVICE} per device. Use at most "
            f"{MAX_CPU_BATCH_PER_DEVICE * n_devices} (e.g. EvalConfig.chunk_size), or a GPU."
        )


def split_batch(fn, n_devices: int):
    """`fn` over arguments with a leading batch axis, run as one shard per local device.

    For use inside a larger jitted program (e.g. a trainer's scan) where only the env work
    should be split; `jax.vmap` of the result splits the same axis of every run. Arguments
    and results must then live on (or be replicated over) those devices: `replicate`.
    """
    if n_devices == 1:
        return fn
    return jax.shard_map(fn, mesh=batch_sharding(n_devices).mesh, in_specs=PartitionSpec(AXIS),
                         out_specs=PartitionSpec(AXIS), check_vma=False)


def replicate(tree, n_devices: int):
    """A full copy of `tree` on each of the first `n_devices` local devices (inputs of a split program).

    Arrays a jitted one-device program returned, or a checkpoint restored, are committed to
    one device, which a program over several refuses."""
    return jax.device_put(tree, NamedSharding(batch_sharding(n_devices).mesh, PartitionSpec()))
