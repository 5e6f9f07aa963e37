"""`python -m smojax.engine.distributed selftest --processes 2`: check that multi-process JAX works on this host.

The launcher (smojax/engine/distributed/launcher.py) starts the workers; each joins the run, computes a
jit(vmap) over a global array sharded over all processes' devices (the rows of its own devices),
and process 0 checks the gathered rows and two broadcasts (smojax/engine/distributed/collectives.py).
"""
from __future__ import annotations

import sys

import numpy as np

from smojax.engine.distributed.collectives import broadcast_chunks, broadcast_json, gather, padded_size, shard_samples
from smojax.engine.distributed.launcher import launch
from smojax.engine.distributed.runtime import EXIT_LOST, abort, initialize, shutdown


def _selftest_worker(ns) -> int:
    """One worker of the self-test: jit(vmap) over a global array sharded over all processes."""
    try:
        c = initialize(ns.coordinator, ns.num_processes, ns.process_id, init_timeout=ns.init_timeout,
                       heartbeat_timeout=ns.heartbeat_timeout)
        import jax
        import jax.numpy as jnp

        n = padded_size(ns.samples)
        idx = np.arange(n)
        rows = lambda i: dict(x=i.astype(np.float64), k=np.stack([i, 2 * i], 1).astype(np.int32))  # noqa: E731
        params = shard_samples(rows, idx)
        f = jax.jit(jax.vmap(lambda p: jnp.sin(p["x"]) + jnp.sum(p["k"]) * p["x"]))
        y = f(params)
        local = [tuple(s.index[0].indices(n)[:2]) for s in y.addressable_shards]
        print(f"process {c.process_id}/{c.num_processes}: devices {[str(d) for d in jax.local_devices()]}, "
              f"computed rows {local}", flush=True)
        full = gather(y)
        todo = broadcast_chunks([1, 3] if c.is_coordinator else None, 4)
        note = broadcast_json({"from": c.process_id, "text": "δ₃"} if c.is_coordinator else None)
        if not (todo == [1, 3] and note == {"from": 0, "text": "δ₃"}):
            print(f"process {c.process_id}: broadcast FAILED: {todo}, {note}", flush=True)
            abort(RuntimeError("self-test broadcast failed"), code=1)
        if c.is_coordinator:
            want = np.sin(idx) + 3 * idx * idx
            err = float(np.max(np.abs(full - want)))
            ok = err < 1e-12
            print(f"gathered {len(full)} rows on process 0 from {jax.device_count()} devices of "
                  f"{jax.process_count()} processes; max error {err:.1e}; broadcasts ok; "
                  + ("OK" if ok else "FAILED"), flush=True)
            if not ok:
                abort(RuntimeError("self-test gather mismatch"), code=1)
        shutdown()
        return 0
    except BaseException as exc:  # noqa: BLE001
        abort(exc)
        return EXIT_LOST


def main(argv=None) -> int:
    """Launch the self-test's workers, or (with --distributed, as the launcher runs it) be one."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m smojax.engine.distributed", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("selftest", help="check jax.distributed on this host with N local processes")
    s.add_argument("--processes", type=int, default=2)
    s.add_argument("--samples", type=int, default=10)
    s.add_argument("--distributed", action="store_true", help=argparse.SUPPRESS)
    s.add_argument("--coordinator", help=argparse.SUPPRESS)
    s.add_argument("--num-processes", type=int, help=argparse.SUPPRESS)
    s.add_argument("--process-id", type=int, help=argparse.SUPPRESS)
    s.add_argument("--init-timeout", type=float, default=30.0)
    s.add_argument("--heartbeat-timeout", type=float, default=10.0)
    ns = p.parse_args(argv)
    if ns.distributed:
        import jax

        jax.config.update("jax_enable_x64", True)  # the float64 check below; set before JAX computes
        return _selftest_worker(ns)
    return launch([sys.executable, "-m", "smojax.engine.distributed", "selftest", "--samples", str(ns.samples),
                   "--init-timeout", str(ns.init_timeout), "--heartbeat-timeout", str(ns.heartbeat_timeout)],
                  ns.processes)
