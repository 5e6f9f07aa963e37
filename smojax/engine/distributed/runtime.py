"""Joining and leaving a JAX multi-process run (`jax.distributed`), and failing clearly.

    initialize(...)      jax.distributed.initialize from flags, env or the cluster (Slurm, Open MPI)
    cluster()            this process's place in the run (a Cluster)
    shutdown()           leave the run at JAX's shutdown barrier
    abort(exc, hint)     clear error and a hard exit, without JAX's shutdown barrier

Failure behaviour. A collective whose peer died fails at once ("Connection closed by peer"); a peer
that hangs or a lost coordinator is detected by the runtime's heartbeat (`heartbeat_timeout`), which
terminates the process; an unreachable coordinator fails `initialize` after `init_timeout`. In each
case the run stops within a bounded time. Finished chunks are written atomically by process 0 as they
complete (smojax/study/sweep.py), so `--resume` carries on from them. The local launcher
(smojax/engine/distributed/launcher.py) also watches its children and stops the rest as soon as one fails.

Environment variables, used where a flag is absent: JAX_COORDINATOR_ADDRESS (read by JAX itself),
JAX_NUM_PROCESSES, JAX_PROCESS_ID; under Slurm or Open MPI, JAX finds all three by itself.
"""
from __future__ import annotations

import os
import socket
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

DEFAULT_INIT_TIMEOUT = 120      # s: how long a process retries to reach the coordinator
DEFAULT_HEARTBEAT_TIMEOUT = 30  # s: a process silent for this long is declared dead
DEFAULT_SHUTDOWN_TIMEOUT = 60   # s: how long a finished process waits for the others
EXIT_LOST = 3                   # exit status of a worker that stopped because the run broke


class DistributedError(RuntimeError):
    """The multi-process runtime could not start or lost a process."""


@dataclass(frozen=True)
class Cluster:
    """What a process knows about the run it belongs to."""

    process_id: int
    num_processes: int
    coordinator: str | None

    @property
    def is_coordinator(self) -> bool:
        return self.process_id == 0


def _env_int(name: str) -> int | None:
    v = os.environ.get(name)
    if v in (None, ""):
        return None
    try:
        return int(v)
    except ValueError:
        raise DistributedError(f"environment variable {name} = {v!r} is not an integer") from None


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, *, init_timeout: float = DEFAULT_INIT_TIMEOUT,
               heartbeat_timeout: float = DEFAULT_HEARTBEAT_TIMEOUT,
               shutdown_timeout: float = DEFAULT_SHUTDOWN_TIMEOUT) -> Cluster:
    """Join the multi-process run; call before any JAX computation.

    Arguments left None come from JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID,
    else from JAX's cluster detection (Slurm, Open MPI, ...). On CPU the cross-process collectives
    use gloo (`jax_cpu_collectives_implementation`, the default in jax ≥ 0.5, set explicitly here).
    On GPU/TPU the platform's own collectives are used; nothing here assumes a CPU.
    Raises DistributedError when the coordinator cannot be reached within `init_timeout` seconds.
    """
    import jax
    from jax._src import xla_bridge

    if jax.distributed.is_initialized():
        return cluster()
    if xla_bridge.backends_are_initialized():
        raise DistributedError("jax.distributed must be initialised before any JAX computation "
                               "(something touched the backend before the sweep started)")
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS") or None
    num_processes = num_processes if num_processes is not None else _env_int("JAX_NUM_PROCESSES")
    process_id = process_id if process_id is not None else _env_int("JAX_PROCESS_ID")
    if num_processes is not None and num_processes < 1:
        raise DistributedError(f"--num-processes must be at least 1, got {num_processes}")
    if process_id is not None and num_processes is not None and not 0 <= process_id < num_processes:
        raise DistributedError(f"--process-id must lie in [0, {num_processes}), got {process_id}")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    t0 = time.monotonic()
    if coordinator and process_id not in (None, 0):
        # JAX's client aborts the process (C++ LOG(FATAL), no Python exception) when it cannot
        # register with the coordinator; probe the port first so that this case is a clear error.
        wait_for_coordinator(coordinator, init_timeout, process_id)
    left = max(1.0, init_timeout - (time.monotonic() - t0))
    # JAX aborts the process when not all processes register in time; a watchdog that fires first
    # (JAX is given a longer timeout) turns that into a clear error and a clean exit status.
    joined = threading.Event()
    who = f"process {process_id}/{num_processes}" if process_id is not None else "this process"

    def watchdog():
        if not joined.wait(left):
            print(f"error: {who}: the distributed run did not assemble within {init_timeout:g} s "
                  f"(coordinator {coordinator or '(auto-detected)'}): some of the {num_processes or '?'} "
                  "processes did not start or cannot reach the coordinator", file=sys.stderr, flush=True)
            os._exit(EXIT_LOST)

    threading.Thread(target=watchdog, daemon=True, name="smojax-init-watchdog").start()
    try:
        jax.distributed.initialize(
            coordinator_address=coordinator, num_processes=num_processes, process_id=process_id,
            initialization_timeout=int(np.ceil(init_timeout)) + 30,
            heartbeat_timeout_seconds=int(np.ceil(heartbeat_timeout)),
            shutdown_timeout_seconds=int(np.ceil(shutdown_timeout)))
    except ValueError as exc:  # JAX's "coordinator_address should be defined" and the like
        raise DistributedError(
            f"cannot start a distributed run: {exc}. Pass --coordinator HOST:PORT, --num-processes N "
            "and --process-id I (or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID), or "
            "run under Slurm / Open MPI; on one machine use --processes N instead") from None
    except Exception as exc:  # noqa: BLE001 - XlaRuntimeError and friends from the C++ client
        waited = time.monotonic() - t0
        raise DistributedError(
            f"process {process_id} could not join the distributed run at coordinator "
            f"{coordinator or '(auto-detected)'} after {waited:.0f} s (init timeout {init_timeout:g} s): "
            f"{_first_line(exc)}") from None
    finally:
        joined.set()
    return cluster()


def wait_for_coordinator(address: str, timeout: float, process_id=None) -> None:
    """Retry a TCP connection to the coordinator HOST:PORT for up to `timeout` s, else DistributedError."""
    host, _, port = address.rpartition(":")
    host = host.strip("[]")
    if not host or not port.isdigit():
        raise DistributedError(f"coordinator address {address!r} is not HOST:PORT")
    deadline = time.monotonic() + timeout
    last = None
    while True:
        try:
            with socket.create_connection((host, int(port)), timeout=min(2.0, max(0.1, timeout))):
                return
        except OSError as exc:
            last = exc
        if time.monotonic() >= deadline:
            raise DistributedError(
                f"process {process_id} cannot reach the coordinator at {address} within {timeout:g} s "
                f"({last}); is process 0 running, and is the address reachable from this host?")
        time.sleep(0.25)


def cluster() -> Cluster:
    """This process's place in the run (a single process when jax.distributed is not initialised)."""
    import jax

    if not jax.distributed.is_initialized():
        return Cluster(0, 1, None)
    from jax._src import distributed as _d

    st = _d.global_state
    return Cluster(st.process_id, st.num_processes, st.coordinator_address)


def shutdown() -> None:
    """Leave the run cleanly (all processes meet at JAX's shutdown barrier)."""
    import jax

    if jax.distributed.is_initialized():
        jax.distributed.shutdown()


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0][:400]


def abort(exc: BaseException, hint: str = "", code: int | None = None, stream=None,
          user_errors: tuple = ()) -> None:
    """Print a clear error for this process and exit at once.

    A normal interpreter exit would enter JAX's shutdown barrier, which waits for the dead peer until
    the heartbeat timeout and then aborts the process with a C++ stack trace; `os._exit` skips it.
    """
    stream = stream or sys.stderr
    c = cluster()
    who = f"process {c.process_id}/{c.num_processes}"
    if isinstance(exc, KeyboardInterrupt):
        msg, code = "interrupted", 130 if code is None else code
    else:
        msg = _first_line(exc)
        lost = any(s in msg for s in ("Connection closed by peer", "Connection reset", "heartbeat", "Gloo"))
        if lost:
            msg = f"lost a peer process of the distributed run ({msg})"
        elif isinstance(exc, user_errors):
            hint = ""  # a bad config or folder: nothing to resume
            code = 2 if code is None else code
        code = EXIT_LOST if code is None else code
    print(f"error: [{who}] {msg}" + (f". {hint}" if hint else ""), file=stream, flush=True)
    sys.stdout.flush()
    os._exit(code)
