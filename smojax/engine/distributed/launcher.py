"""Local worker processes of one multi-process run, started and watched by one parent.

    launch(cmd, n)                   n local workers on 127.0.0.1 with a free port, supervised
    launch_cli(command, argv, n, …)  `smojax COMMAND … --processes N` on top of launch
    split_devices, local_gpu_count   each worker's share of this host's GPUs
    free_port                        a TCP port for the coordinator

The workers join the run with smojax/engine/distributed/runtime.py (`initialize`); the translation of a
parsed command line back into the workers' flags is the CLI's (smojax/cli.py, `worker_argv`).
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import Sequence

from smojax.engine.distributed.runtime import DEFAULT_SHUTDOWN_TIMEOUT, EXIT_LOST


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port the OS reports free on `host` (bound and released: free unless someone races us)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - not Linux: the heartbeat timeout still ends orphans
        pass


def _pump(fd: int, prefix: str, out, lock: threading.Lock) -> None:
    """Copy a child's output to `out`, each line (or \\r-terminated progress update) prefixed."""
    buf = b""
    while True:
        try:
            data = os.read(fd, 65536)
        except OSError:
            data = b""
        if not data:
            break
        buf += data
        while True:
            cut = [i for i in (buf.find(b"\n"), buf.find(b"\r")) if i >= 0]
            if not cut:
                break
            i = min(cut)
            piece, end, buf = buf[:i], buf[i:i + 1], buf[i + 1:]
            if not piece and end == b"\r":
                continue  # tqdm's leading \r: the next piece gets the prefix
            with lock:
                out.write(prefix + piece.decode(errors="replace") + end.decode())
                out.flush()
    if buf:
        with lock:
            out.write(prefix + buf.decode(errors="replace") + "\n")
            out.flush()
    os.close(fd)


def _describe(code: int) -> str:
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"was killed by {name}"
    return f"exited with status {code}"


def local_gpu_count() -> int:
    """NVIDIA GPUs this process may use (CUDA_VISIBLE_DEVICES, else `nvidia-smi -L`), without starting JAX."""
    vis = os.environ.get("CUDA_VISIBLE_DEVICES")
    if vis is not None:
        return len([v for v in vis.split(",") if v.strip() not in ("", "-1")])
    import shutil

    if not shutil.which("nvidia-smi"):
        return 0
    try:
        r = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return 0
    return sum(line.startswith("GPU ") for line in r.stdout.splitlines()) if r.returncode == 0 else 0


def split_devices(n_devices: int, n_processes: int) -> list[list[int]] | None:
    """Local device ids of each of n_processes workers on one host: contiguous, equal shares
    (the remainder unused); None when there are fewer devices than processes (nothing to split)."""
    if n_devices < n_processes or n_processes < 1:
        return None
    k = n_devices // n_processes
    return [list(range(i * k, (i + 1) * k)) for i in range(n_processes)]


def launch(base_cmd: Sequence[str], n: int, *, host: str = "127.0.0.1", port: int | None = None,
           grace: float = 10.0, finish_timeout: float = DEFAULT_SHUTDOWN_TIMEOUT + 30,
           fail_hint: str = "", env: dict | None = None, out=None, poll: float = 0.05,
           local_device_ids: Sequence[Sequence[int]] | None = None) -> int:
    """Run `base_cmd` as n local worker processes of one jax.distributed run; return its exit status.

    Worker i runs `base_cmd --distributed --coordinator host:port --num-processes n --process-id i`
    (worker 0 is the coordinator). Their stdout and stderr are streamed to `out`, prefixed "[i] ".
    The launcher watches them: as soon as one fails, the others get SIGTERM, then SIGKILL after
    `grace` seconds, and the failing worker's status is returned (128 + signal for a signal) with a
    clear message; once one has finished cleanly, the rest must follow within `finish_timeout`.
    Ctrl-C stops all of them and returns 130. `local_device_ids[i]`: the accelerator ids worker i
    may use (JAX_LOCAL_DEVICE_IDS, read by jax.distributed.initialize), e.g. one GPU per worker.
    """
    if n < 1:
        raise ValueError(f"--processes must be at least 1, got {n}")
    out = out or sys.stdout
    port = port or free_port(host)
    coord = f"{host}:{port}"
    env = dict(os.environ if env is None else env, PYTHONUNBUFFERED="1")
    lock = threading.Lock()
    procs: list[subprocess.Popen] = []
    pumps: list[threading.Thread] = []
    with lock:
        print(f"[launcher] {n} worker processes, coordinator {coord}", file=out, flush=True)
    try:
        for i in range(n):
            cmd = [*base_cmd, "--distributed", "--coordinator", coord, "--num-processes", str(n),
                   "--process-id", str(i)]
            env_i = dict(env)
            if local_device_ids is not None:
                env_i["JAX_LOCAL_DEVICE_IDS"] = ",".join(map(str, local_device_ids[i]))
            p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env_i,
                                 preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
            procs.append(p)
            t = threading.Thread(target=_pump, args=(os.dup(p.stdout.fileno()), f"[{i}] ", out, lock),
                                 daemon=True)
            p.stdout.close()
            t.start()
            pumps.append(t)
        first_done = None
        while True:
            codes = [p.poll() for p in procs]
            bad = [(i, c) for i, c in enumerate(codes) if c not in (None, 0)]
            if bad:
                i, c = bad[0]
                alive = [j for j, cj in enumerate(codes) if cj is None]
                _stop(procs, grace)
                _join(pumps)
                with lock:
                    print(f"error: worker {i} of {n} {_describe(c)}; stopped the other "
                          f"{len(alive)} running worker(s)." + (f" {fail_hint}" if fail_hint else ""),
                          file=out, flush=True)
                return c if c > 0 else 128 - c
            if all(c == 0 for c in codes):
                _join(pumps)
                return 0
            if first_done is None and any(c == 0 for c in codes):
                first_done = time.monotonic()
            if first_done is not None and time.monotonic() - first_done > finish_timeout:
                late = [j for j, c in enumerate(codes) if c is None]
                _stop(procs, grace)
                _join(pumps)
                with lock:
                    print(f"error: worker(s) {late} did not finish within {finish_timeout:g} s of the "
                          f"others; stopped them." + (f" {fail_hint}" if fail_hint else ""),
                          file=out, flush=True)
                return EXIT_LOST
            time.sleep(poll)
    except KeyboardInterrupt:
        _stop(procs, grace, first=signal.SIGINT)
        _join(pumps)
        with lock:
            print("interrupted: stopped all workers." + (f" {fail_hint}" if fail_hint else ""),
                  file=out, flush=True)
        return 130
    finally:
        _stop(procs, 0.0)


def _stop(procs: Sequence[subprocess.Popen], grace: float, first=signal.SIGTERM) -> None:
    """Signal every live child with `first`, wait up to `grace` s, then SIGKILL the rest."""
    for p in procs:
        if p.poll() is None:
            try:
                p.send_signal(first)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + grace
    for p in procs:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()


def _join(threads: Sequence[threading.Thread], timeout: float = 5.0) -> None:
    for t in threads:
        t.join(timeout)


def launch_cli(command: str, argv: Sequence[str], n: int, out_dir, *, share_cores: bool = True,
               cores: int | None = None) -> int:
    """`smojax COMMAND ARGV --processes N`: the same command as n local workers of one distributed run.

    argv: the flags of `command` every worker gets (the user's, without the launcher's own flags
    --processes, --distributed, --coordinator, --num-processes, --process-id); out_dir: the results
    folder, named in the --resume hint printed on a failure. With `share_cores` (the user gave no
    --cpu-devices), each worker also gets `--cpu-devices` with an even share of `cores` (default: the
    cores this process may run on), so that n processes do not oversubscribe them; on a host with at
    least n NVIDIA GPUs, each gets an even share of the GPUs (otherwise every worker would claim all).
    """
    import shlex

    if n < 1:
        raise ValueError(f"--processes must be at least 1, got {n}")
    argv = list(argv)
    if share_cores:
        cores = cores or len(os.sched_getaffinity(0))
        argv += ["--cpu-devices", str(max(1, cores // n))]
    again = [a for a in argv if a != "--resume"] + ["--processes", str(n), "--resume"]
    hint = (f"Chunks finished so far are kept in {out_dir}/chunks; finish the study with:\n  "
            + " ".join(["smojax", command, *(shlex.quote(a) for a in again)]))
    gpus = split_devices(local_gpu_count(), n) if "JAX_LOCAL_DEVICE_IDS" not in os.environ else None
    return launch([sys.executable, "-m", "smojax.cli", command, *argv], n, fail_hint=hint, local_device_ids=gpus)
