"""Both cores: a 4096-sample RK4 study of Example 6.1 on 1 CPU device against 2, interleaved.

    .venv/bin/python benchmarks/devices.py                 # 5 runs of each, interleaved: 1, 1/1 core, 2, ...
    .venv/bin/python benchmarks/devices.py --t-final 2 --runs 3

Each run is a fresh process (the CPU device count is fixed when JAX starts: `--cpu-devices`,
`smojax.study.sweep.use_cpu_devices`) that computes one chunk of all the samples, sharded over its
devices, with the program from a compilation cache that the first run of each count fills; the
time is the chunk's alone (no start-up, no compilation). Example 6.1 (experiments/paper/ex61_fault1.toml)
with RK4 at dt = 1e-4, `solver.batching = "soa"`, a random phase and amplitude of each disturbance
component per sample. Prints each run's sample-steps/s, its process CPU seconds (every thread's)
and the medians.

Three configurations: 2 devices (what a study uses on 2 cores), 1 device as JAX starts it, and 1
device on one core ("1 device, 1 core": the process pinned to one core before JAX starts, so XLA's
thread pool has one thread). XLA:CPU hands the independent parts of one device's scanned step to
the idle threads of its pool; on this 2-core machine that made a 1-device chunk take twice the CPU
and 2.2× the wall time of the same chunk on one core (measured on the sampled demo study, load 4),
so "1 device" is not the one-core baseline that the 2-device speed-up is against: both ratios are
printed.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

BASE = "experiments/paper/ex61_fault1.toml"


def study(n: int, t_final: float) -> dict:
    return {"solver.scheme": "rk4", "solver.dt": 1e-4, "solver.t_final": t_final, "solver.batching": "soa",
            "metrics.t_eval": min(4.0, t_final / 3), "metrics.t_end": t_final,
            "sweep": {"n_per_point": n, "chunk_size": n, "random": {
                "disturbance.amplitude[0,0]": {"uniform": [0.5, 1.5], "relative": True},
                "disturbance.amplitude[0,1]": {"uniform": [0.5, 1.5], "relative": True},
                "disturbance.phase[0,0]": {"uniform": [0.0, 6.283185307179586]},
                "disturbance.phase[0,1]": {"uniform": [0.0, 6.283185307179586]}}}}


def worker(devices: int, n: int, t_final: float, cache: str, one_core: bool = False) -> dict:
    if one_core:  # before JAX starts: its thread pool is sized by the cores the process may use
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    from smojax.study.sweep import use_cpu_devices

    use_cpu_devices(devices)
    import jax

    from smojax.config import load
    from smojax.engine.runner import use_compilation_cache
    from smojax.numerics import float64
    from smojax.study.chunks import Engine
    from smojax.study.plan import plan

    use_compilation_cache(cache)
    over = study(n, t_final)
    sweep = over.pop("sweep")
    cfg = load(BASE, overrides=over).replace(sweep=sweep)
    with float64():
        p = plan(cfg)
        e = Engine(p)
        e.runner.compile()
        t0, c0 = time.perf_counter(), time.process_time()
        e.compute_chunk(0)
        run, cpu = time.perf_counter() - t0, time.process_time() - c0
    return dict(devices=len(jax.devices()), run_s=run, cpu_s=cpu, rate=p.n_samples * p.n_steps / run)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--samples", type=int, default=4096)
    ap.add_argument("--t-final", type=float, default=20.0)
    ap.add_argument("--worker", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--one-core", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--cache", default="", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        print(json.dumps(worker(a.worker, a.samples, a.t_final, a.cache, a.one_core)))
        return
    configs = {"1": (1, False), "1/1 core": (1, True), "2": (2, False)}
    rates, cpus = {k: [] for k in configs}, {k: [] for k in configs}
    with tempfile.TemporaryDirectory() as cache:
        for r in range(a.runs):
            for name, (d, one_core) in configs.items():
                out = subprocess.run([sys.executable, __file__, "--worker", str(d), "--samples", str(a.samples),
                                      "--t-final", str(a.t_final), "--cache", cache]
                                     + (["--one-core"] if one_core else []), check=True,
                                     capture_output=True, text=True, env=dict(os.environ))
                res = json.loads(out.stdout.strip().splitlines()[-1])
                rates[name].append(res["rate"])
                cpus[name].append(res["cpu_s"])
                print(f"run {r + 1}, {res['devices']} device(s){', 1 core' if one_core else ''}: {res['rate']:.3g} "
                      f"sample-steps/s ({res['run_s']:.2f} s, {res['cpu_s']:.2f} s CPU; load "
                      f"{os.getloadavg()[0]:.1f})", flush=True)
    med = {k: statistics.median(v) for k, v in rates.items()}
    print(json.dumps(dict(samples=a.samples, t_final=a.t_final, runs=a.runs, rates=rates, cpu_seconds=cpus,
                          medians=med, ratio=med["2"] / med["1"], ratio_one_core=med["2"] / med["1/1 core"],
                          load_average=os.getloadavg())))
    print(f"median of {a.runs}: 1 device {med['1']:.3g}, 1 device on 1 core {med['1/1 core']:.3g}, 2 devices "
          f"{med['2']:.3g} sample-steps/s: {med['2'] / med['1']:.2f}x 1 device, {med['2'] / med['1/1 core']:.2f}x "
          "1 device on 1 core")


if __name__ == "__main__":
    main()
