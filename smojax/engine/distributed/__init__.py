"""Studies across several processes or hosts with JAX's own multi-process runtime.

No scheduler of our own: `jax.distributed.initialize` connects the processes (the coordinator is
process 0), the global sample axis of a chunk is one `jax.Array` sharded over *all* processes'
devices, each process computes only the rows on its own devices, and process 0 gathers the metrics
and writes the results folder. The other processes write nothing.

    runtime.py       initialize, cluster, shutdown, abort, DistributedError, EXIT_LOST, timeouts
    collectives.py   SAMPLE_AXIS, sample_sharding, shard_samples, gather, broadcast*, devices_info
    launcher.py      launch, launch_cli, split_devices, local_gpu_count, free_port (local workers)
    selftest.py      `python -m smojax.engine.distributed selftest --processes 2` (a check of this host)

The names are re-exported here, so `from smojax import distributed; distributed.gather(...)` works.
"""
from smojax.engine.distributed.collectives import (SAMPLE_AXIS, broadcast, broadcast_chunks, broadcast_json, devices_info, gather,
                          local_rows, padded_size, sample_sharding, shard_samples)
from smojax.engine.distributed.launcher import free_port, launch, launch_cli, local_gpu_count, split_devices
from smojax.engine.distributed.runtime import (DEFAULT_HEARTBEAT_TIMEOUT, DEFAULT_INIT_TIMEOUT, DEFAULT_SHUTDOWN_TIMEOUT, EXIT_LOST,
                      Cluster, DistributedError, abort, cluster, initialize, shutdown, wait_for_coordinator)

__all__ = [
    "SAMPLE_AXIS", "broadcast", "broadcast_chunks", "broadcast_json", "devices_info", "gather", "local_rows",
    "padded_size", "sample_sharding", "shard_samples",
    "free_port", "launch", "launch_cli", "local_gpu_count", "split_devices",
    "DEFAULT_HEARTBEAT_TIMEOUT", "DEFAULT_INIT_TIMEOUT", "DEFAULT_SHUTDOWN_TIMEOUT", "EXIT_LOST", "Cluster",
    "DistributedError", "abort", "cluster", "initialize", "shutdown", "wait_for_coordinator",
]
