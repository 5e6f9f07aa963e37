"""Multi-process sweeps: two CPU worker processes on 127.0.0.1 via `--processes 2`.

The study is tiny (64 samples, 1 s at dt = 5e-5 with explicit Euler, which compiles fastest; 8 chunks
of 8), but each chunk takes a few tenths of a second, so that a worker can be killed while the
study is under way.

"Identical" means bit for bit, which holds for the same per-device batch: the reference is a
one-process CLI run on 2 CPU devices (2 × 4 samples per chunk), the workers are 2 processes × 1
device (also 2 × 4). With another per-device batch XLA vectorises the vmap differently and the
last bits of a metric may differ (~1e-15 relative; measured here: 1 device × 8 against 2 × 4 gave
one rms_error of 64 off by an ulp). The reference is made just before, from the same source tree
as the workers. The workers share the suite's compilation cache (tests/conftest.py; one in tmp where
it is off), so that later runs skip most of the compile; results do not depend on it.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from smojax.engine import distributed
from smojax.cli import LAUNCHER_DESTS, parser, worker_argv

STUDY = """
name = "tiny_distributed"
seed = 11

[system]
kind = "example_6_1"

[observer]
rho1 = 10.0
rho2 = 10.0
delta3 = 0.01
delta4 = 0.1
injection = "smooth"

[fault]
kind = "sin_u"
t0 = 0.5

[disturbance]
amplitude = [[4.0, 1.0]]
frequency = [[5.0, 50.0]]
phase = [[0.0, 0.0]]

[noise]
kind = "uniform"
amplitude = 0.001
sample_period = 1e-3

[solver]
scheme = "euler"
dt = 5e-5
t_final = 1.0

[metrics]
t_eval = 0.5

[sweep]
n_per_point = 16
chunk_size = 8

[sweep.grid]
"observer.delta3" = [0.01, 0.1]
"observer.rho1" = [5.0, 10.0]

[sweep.random]
"disturbance.phase[0,0]" = { uniform = [0.0, 6.283185307179586] }
"disturbance.amplitude[0,1]" = { uniform = [0.5, 1.5], relative = true }
"noise.amplitude" = { uniform = [0.0, 0.002] }
"""
N_CHUNKS = 8
RUN_TIMEOUT = 240  # s: generous bound for one launcher run on 2 busy cores


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    d = tmp_path_factory.mktemp("dist")
    cfg_path = d / "study.toml"
    cfg_path.write_text(STUDY)
    return d, cfg_path


@pytest.fixture(scope="module")
def reference(study):
    """The single-process run of the study (2 CPU devices, as many as the 2 workers have), by the CLI."""
    d, cfg_path = study
    r = _run([sys.executable, "-m", "smojax.cli", "sweep", str(cfg_path), "--out", str(d / "single"),
              "--cpu-devices", "2"], _env(d))
    assert r.returncode == 0, r.stdout[-4000:]
    return pd.read_parquet(d / "single" / "samples.parquet")


def _env(d: Path) -> dict:
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(d / "jax_cache"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    env.pop("XLA_FLAGS", None)
    return env


def _sweep_cmd(cfg_path, out, *extra):
    return [sys.executable, "-m", "smojax.cli", "sweep", str(cfg_path), "--out", str(out),
            "--processes", "2", "--heartbeat-timeout", "10", "--init-timeout", "60", *extra]


def _run(cmd, env, timeout=RUN_TIMEOUT):
    return subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          timeout=timeout)


def _chunks(out: Path) -> list[Path]:
    return sorted((out / "chunks").glob("chunk_*.parquet"))


def _children(pid: int) -> list[tuple[int, str]]:
    """(pid, command line) of the direct children of `pid` (Linux /proc)."""
    kids = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            stat = (p / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                kids.append((int(p.name), (p / "cmdline").read_bytes().replace(b"\0", b" ").decode()))
        except (OSError, ValueError, IndexError):
            continue
    return kids


def test_worker_argv_round_trip():
    """The launcher hands the workers exactly the user's flags, minus its own."""
    p = parser()
    argv = ["sweep", "s.toml", "--set", "observer.delta3=0.1", "--set", 'solver.scheme="rk4"', "--out", "o",
            "--resume", "--chunk-size", "7", "--dtype", "float32", "--processes", "3", "--heartbeat-timeout", "5"]
    args = p.parse_args(argv)
    sub = args.sweep_parser
    back = worker_argv(sub, args, drop=LAUNCHER_DESTS)
    assert "--processes" not in back and "--distributed" not in back
    again = p.parse_args(["sweep", *back])
    for k in ("config", "set", "out", "resume", "chunk_size", "dtype", "heartbeat_timeout", "overwrite"):
        assert getattr(again, k) == getattr(args, k), k


@pytest.mark.slow
def test_unreachable_coordinator_fails_fast_and_writes_nothing(study):
    d, cfg_path = study
    out = d / "unreachable"
    port = distributed.free_port()
    t0 = time.monotonic()
    r = _run([sys.executable, "-m", "smojax.cli", "sweep", str(cfg_path), "--out", str(out), "--distributed",
              "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", "1",
              "--init-timeout", "3"], _env(d), timeout=60)
    assert time.monotonic() - t0 < 45
    assert r.returncode == distributed.EXIT_LOST, r.stdout[-3000:]
    assert f"cannot reach the coordinator at 127.0.0.1:{port} within 3 s" in r.stdout
    assert not out.exists()


@pytest.mark.slow
def test_two_processes_give_the_single_process_table(study, reference):
    d, cfg_path = study
    ref = reference
    out = d / "two"
    r = _run(_sweep_cmd(cfg_path, out), _env(d))
    assert r.returncode == 0, r.stdout[-4000:]
    assert "[launcher] 2 worker processes, coordinator 127.0.0.1:" in r.stdout
    two = pd.read_parquet(out / "samples.parquet")
    pd.testing.assert_frame_equal(two, ref, check_exact=True)  # row for row, bit for bit
    assert len(two) == 64 and len(_chunks(out)) == N_CHUNKS
    pd.testing.assert_frame_equal(pd.read_csv(out / "summary.csv"), pd.read_csv(d / "single" / "summary.csv"),
                                  check_exact=True)
    import json

    meta = json.loads((out / "meta.json").read_text())
    assert meta["processes"] == 2 and meta["complete"]
    assert sorted({dev["process"] for dev in meta["device_info"]}) == [0, 1]
    assert len(meta["devices"]) == len(meta["device_info"]) >= 2
    # only process 0 wrote: one file per chunk, no leftovers of concurrent writers
    assert not [f for f in out.rglob(".*") if f.is_file() and f.name not in (".smojax.json", ".smojax-files.jsonl")]


@pytest.mark.slow
def test_killed_worker_stops_the_run_and_resume_completes_it(study, reference):
    d, cfg_path = study
    ref = reference
    out = d / "killed"
    proc = subprocess.Popen(_sweep_cmd(cfg_path, out), env=_env(d), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + RUN_TIMEOUT
        while not _chunks(out):  # wait until the study is under way
            assert proc.poll() is None, proc.stdout.read()[-4000:]
            assert time.monotonic() < deadline, "no chunk was finished in time"
            time.sleep(0.02)
        victim = [pid for pid, cmd in _children(proc.pid) if "--process-id 1" in cmd]
        assert len(victim) == 1, _children(proc.pid)
        os.kill(victim[0], signal.SIGKILL)
        t_kill = time.monotonic()
        text, _ = proc.communicate(timeout=60)
        stopped_after = time.monotonic() - t_kill
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 128 + signal.SIGKILL, proc.returncode  # the launcher passes on how worker 1 ended
    assert stopped_after < 30, stopped_after  # the launcher stops the survivor at once (SIGTERM, then SIGKILL)
    assert "error: worker 1 of 2 was killed by SIGKILL" in text, text[-4000:]
    assert "--resume" in text
    kept = _chunks(out)
    assert 1 <= len(kept) < N_CHUNKS, f"{len(kept)} chunks: the kill did not land mid-study"
    assert not (out / "samples.parquet").exists()
    before = {f.name: f.read_bytes() for f in kept}

    r = _run(_sweep_cmd(cfg_path, out, "--resume"), _env(d))
    assert r.returncode == 0, r.stdout[-4000:]
    assert f"({N_CHUNKS - len(kept)} chunks)" in r.stdout  # only the missing chunks were computed
    for name, data in before.items():  # the surviving chunks were kept, not recomputed
        assert (out / "chunks" / name).read_bytes() == data
    pd.testing.assert_frame_equal(pd.read_parquet(out / "samples.parquet"), ref, check_exact=True)


def test_gpus_are_split_between_local_workers():
    """--processes N on a host with G ≥ N GPUs gives each worker its own G // N of them."""
    assert distributed.split_devices(4, 2) == [[0, 1], [2, 3]]
    assert distributed.split_devices(8, 3) == [[0, 1], [2, 3], [4, 5]]
    assert distributed.split_devices(1, 2) is None  # fewer GPUs than workers (or a CPU host): no split
    assert distributed.split_devices(0, 2) is None


@pytest.mark.slow
def test_a_refusal_of_process_0_stops_every_worker(study):
    """Only process 0 looks at the results folder; its refusal reaches the others (broadcast)."""
    d, cfg_path = study
    out = d / "occupied"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    r = _run(_sweep_cmd(cfg_path, out), _env(d), timeout=120)
    assert r.returncode == 2, r.stdout[-3000:]
    assert "already exists and is not empty" in r.stdout
    assert "[1] error: [process 1/2] process 0 refused the study" in r.stdout
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
