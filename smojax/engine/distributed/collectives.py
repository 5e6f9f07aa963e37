"""The sample axis sharded over all processes' devices, and the collectives a study needs.

    SAMPLE_AXIS              the name of the one mesh axis, "samples"
    sample_sharding(devs)    1-D mesh over jax.devices() (all processes): split on axis 0, or replicated
    shard_samples(f, idx)    global params pytree; each process builds only its addressable rows
    gather(tree)             the whole tree as NumPy on every process (process 0 writes it)
    broadcast(x)             process 0's value on every process; broadcast_chunks, broadcast_json

smojax/engine/runner.py compiles a chunk of a study with these shardings; smojax/study/sweep.py uses the
broadcasts so that every process follows process 0's decisions (what to compute, whether to stop).
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from smojax.engine.distributed.runtime import cluster

SAMPLE_AXIS = "samples"


def sample_sharding(devices=None, *, replicated: bool = False):
    """NamedSharding of a 1-D mesh over `devices` (default all processes' jax.devices()), axis
    SAMPLE_AXIS: split along axis 0, or, with `replicated`, a full copy on every device of the mesh."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devs = np.asarray(jax.devices() if devices is None else devices)
    mesh = Mesh(devs, (SAMPLE_AXIS,))
    return NamedSharding(mesh, PartitionSpec() if replicated else PartitionSpec(SAMPLE_AXIS))


def padded_size(n: int, sharding=None) -> int:
    """n rounded up to a multiple of the number of devices of the sample mesh."""
    k = (sharding or sample_sharding()).mesh.size
    return -(-n // k) * k


def local_rows(n: int, sharding=None) -> list[tuple[int, int]]:
    """The [start, stop) row ranges of a length-n sample axis that live on this process's devices."""
    sharding = sharding or sample_sharding()
    spans = {(s[0].start or 0, n if s[0].stop is None else s[0].stop)
             for s in sharding.addressable_devices_indices_map((n,)).values()}
    return sorted(spans)


def shard_samples(make_rows: Callable[[np.ndarray], dict], indices: np.ndarray, sharding=None):
    """The global params pytree of the samples `indices` (length a multiple of the device count).

    `make_rows(idx)` returns a pytree of NumPy arrays with leading axis len(idx): the parameters of
    the samples idx (global sample indices, so that draws do not depend on the layout). Each process
    calls it only for the rows on its own devices; the result is one jax.Array per leaf, sharded
    along axis 0 over all processes' devices.
    """
    import jax

    sharding = sharding or sample_sharding()
    indices = np.asarray(indices)
    n = len(indices)
    if n % sharding.mesh.size:
        raise ValueError(f"{n} samples do not split over {sharding.mesh.size} devices; pad with padded_size()")
    spans = local_rows(n, sharding)
    built = {span: make_rows(indices[span[0]:span[1]]) for span in spans}
    first = built[spans[0]]
    leaves0, treedef = jax.tree_util.tree_flatten(first)
    per_span = {span: jax.tree_util.tree_leaves(tree) for span, tree in built.items()}
    out = []
    for j, leaf in enumerate(leaves0):
        leaf = np.asarray(leaf)
        shape = (n,) + leaf.shape[1:]

        def cb(index, j=j):
            sl = index[0]
            span = (sl.start or 0, n if sl.stop is None else sl.stop)
            return np.asarray(per_span[span][j])[(slice(None),) + tuple(index[1:])]

        out.append(jax.make_array_from_callback(shape, sharding, cb))
    return jax.tree_util.tree_unflatten(treedef, out)


def gather(tree):
    """Every leaf of a (possibly multi-process sharded) pytree as a full NumPy array, on every process."""
    import jax
    from jax.experimental import multihost_utils

    if cluster().num_processes == 1:
        return jax.tree_util.tree_map(np.asarray, tree)
    return jax.tree_util.tree_map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


def broadcast(x):
    """Process 0's value of the array pytree `x` (same shapes and dtypes on every process), everywhere."""
    import jax
    from jax.experimental import multihost_utils

    if cluster().num_processes == 1:
        return x
    return jax.tree_util.tree_map(np.asarray, multihost_utils.broadcast_one_to_all(x))


def broadcast_chunks(todo: Sequence[int] | None, n_chunks: int) -> list[int]:
    """Process 0's list of chunk numbers (e.g. the missing ones on --resume), on every process.
    Other processes pass anything (None); their value is ignored."""
    mask = np.zeros(n_chunks, np.int32)
    if todo is not None and cluster().is_coordinator:
        mask[np.asarray(list(todo), int)] = 1
    return [int(i) for i in np.flatnonzero(np.asarray(broadcast(mask)))]


def broadcast_json(obj=None):
    """Process 0's JSON-able `obj` on every process (the others pass anything; it is ignored)."""
    import json

    lead = cluster().is_coordinator
    data = np.frombuffer(json.dumps(obj).encode(), np.uint8) if lead else np.zeros(0, np.uint8)
    n = int(np.asarray(broadcast(np.array([len(data)], np.int64)))[0])
    buf = data if lead else np.zeros(n, np.uint8)
    if n:
        buf = np.asarray(broadcast(buf), np.uint8)
    return json.loads(bytes(buf[:n]).decode())


def devices_info(devices=None) -> list[dict]:
    """All processes' devices (jax.devices() is global in a multi-process run), for meta.json."""
    import jax

    return [dict(id=d.id, process=d.process_index, platform=d.platform, kind=d.device_kind)
            for d in (jax.devices() if devices is None else devices)]
