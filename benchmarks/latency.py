"""Wall time of the CLI's commands, before and after, with a cold and a warm compilation cache.

    python benchmarks/latency.py --before /tmp/base --reps 3 --json latency.json

`--before` is a checkout of the earlier version (e.g. `git worktree add /tmp/base <commit>`); the
after version is this checkout. Every command runs in a fresh interpreter with its own checkout on
PYTHONPATH and as its working directory. A rep is, for every command and both versions in turn
(interleaved, so that a change of the machine's load falls on both): a run with an empty cache
folder (cold), then one with the folder that run filled (warm). Printed: the median wall time of
the reps and the median CPU time (user + system of the command and the processes it waited for;
the figure workers of `SMOJAX_FIGURE_WORKERS`, reaped by their own server, are not counted), the
bare `python -c "import jax; jax.numpy.zeros(1)"` measured among them, and the load average. Results
go to a tmp folder; the report command draws a copy of the shipped demo study, never the original.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
DEMO = "results/ex61_delta3_rho1"

# id -> (what the table calls it, the CLI's arguments); {tmp} is the scratch folder
COMMANDS = {
    "version": ("`--version`", ["--version"]),
    "config-error": ("a config error", ["run", "experiments/paper/ex61_fault1.toml", "--set", "observer.rho11=1"]),
    "design": ("`design` ex61_fault1", ["design", "experiments/paper/ex61_fault1.toml", "--out", "{tmp}/design.json"]),
    "run-ex61": ("`run` ex61_fault1", ["run", "experiments/paper/ex61_fault1.toml", "--out", "{tmp}/run", "--overwrite"]),
    "run-ex61-no-report": ("`run` ex61_fault1 `--no-report`", ["run", "experiments/paper/ex61_fault1.toml", "--out",
                                                            "{tmp}/run", "--overwrite", "--no-report"]),
    "run-ex62": ("`run` ex62", ["run", "experiments/paper/ex62.toml", "--out", "{tmp}/run", "--overwrite"]),
    "sweep64": ("`sweep`, 64 samples (ex61_delta3_rho1, n_per_point = 1)",
                ["sweep", "experiments/sweeps/ex61_delta3_rho1.toml", "--set", "sweep.n_per_point=1",
                 "--out", "{tmp}/sweep", "--overwrite"]),
    "report": ("`report` of the demo study (a copy)", ["report", "{tmp}/demo"]),
    "tune1": ("`tune`, one step (ex61_noise, 3 starts, no map)",
              ["tune", "experiments/tune/ex61_noise.toml", "--set", "tune.steps=1", "--set", "tune.map=0",
               "--out", "{tmp}/tune", "--overwrite"]),
}
BARE_JAX = [sys.executable, "-c", "import jax; jax.numpy.zeros(1)"]


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def timed(argv, cwd, env) -> tuple[float, float, int, str]:
    """(wall seconds, CPU seconds, exit code, what it said: the end of stderr, and a run's
    `(compile … s, run … s)`)."""
    t0, c0 = time.perf_counter(), _children_cpu()
    p = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True)
    phases = re.search(r"\(compile [\d.]+ s, run [\d.]+ s\)", p.stdout)
    return (time.perf_counter() - t0, _children_cpu() - c0, p.returncode,
            (phases[0] if phases else "") + p.stderr[-600:])


def run_once(root: Path, name: str, cache: Path, tmp: Path) -> tuple[float, float, int, str]:
    env = dict(os.environ, PYTHONPATH=str(root), SMOJAX_XLA_CACHE=str(cache))
    tmp.mkdir(parents=True, exist_ok=True)
    if name == "report":  # a fresh copy each time: the report is drawn into it
        shutil.rmtree(tmp / "demo", ignore_errors=True)
        shutil.copytree(root / DEMO, tmp / "demo")
    argv = [a.format(tmp=tmp) for a in COMMANDS[name][1]]
    return timed([sys.executable, "-m", "smojax.cli", *argv], root, env)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", required=True, type=Path, help="checkout of the earlier version")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--only", nargs="*", default=None, choices=list(COMMANDS), help="commands to measure (default all)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    versions = {"before": a.before.resolve(), "after": HERE}
    names = a.only or list(COMMANDS)
    times = {(v, n, c): [] for v in versions for n in names for c in ("cold", "warm")}
    cpu = {k: [] for k in times}
    bare, failures = [], []
    with tempfile.TemporaryDirectory(prefix="smojax-latency-") as scratch:
        scratch = Path(scratch)
        def bare_jax():
            bare.append(timed(BARE_JAX, HERE, dict(os.environ))[:2])
            print(f"bare jax: {bare[-1][0]:.2f} s ({bare[-1][1]:.2f} s CPU) load {os.getloadavg()[0]:.1f}",
                  file=sys.stderr, flush=True)

        for rep in range(a.reps):
            bare_jax()
            for i, n in enumerate(names):
                for v, root in versions.items():
                    cache = scratch / f"cache-{v}-{rep}-{i}"
                    work = scratch / f"work-{v}"
                    for c in ("cold", "warm"):  # the warm run reads the cache the cold one filled
                        s, cs, rc, err = run_once(root, n, cache, work)
                        ok = rc == (2 if n == "config-error" else 0)
                        if not ok:
                            failures.append(f"{v} {n} {c}: exit {rc}: {err}")
                        times[(v, n, c)].append(s)
                        cpu[(v, n, c)].append(cs)
                        said = err[:err.index(")") + 1] if err.startswith("(compile") else ""
                        print(f"rep {rep + 1} {v:6s} {c} {n}: {s:.2f} s ({cs:.2f} s CPU) {said} "
                              f"load {os.getloadavg()[0]:.1f}"
                              + ("" if ok else f" (exit {rc})"), file=sys.stderr, flush=True)
                    shutil.rmtree(cache, ignore_errors=True)
            bare_jax()
    med = {k: statistics.median(v) for k, v in times.items()}
    med_cpu = {k: statistics.median(v) for k, v in cpu.items()}
    jax_s, jax_cpu = (statistics.median(b[i] for b in bare) for i in (0, 1))
    print(f"wall time [s] (CPU time [s] in brackets), median of {a.reps} interleaved reps; bare `import jax; "
          f"jax.numpy.zeros(1)`: {jax_s:.2f} s wall ({jax_cpu:.2f} s CPU), median of {len(bare)}; load average "
          f"at the end {os.getloadavg()[1]:.1f} (5 min), {os.cpu_count()} cores\n")
    print("| command | before, cold | after, cold | before, warm | after, warm | after warm / bare JAX, wall (CPU) |")
    print("|---|---|---|---|---|---|")
    for n in names:
        cells = [f"{med[(v, n, c)]:.2f} ({med_cpu[(v, n, c)]:.2f})" for c in ("cold", "warm") for v in ("before", "after")]
        ratio = f"{med[('after', n, 'warm')] / jax_s:.2f}× ({med_cpu[('after', n, 'warm')] / jax_cpu:.2f}×)"
        print(f"| {COMMANDS[n][0]} | {' | '.join(cells)} | {ratio} |")
    for f in failures:
        print("FAILED:", f)
    if a.json:
        a.json.write_text(json.dumps({"bare_jax": bare, "times": {" | ".join(k): v for k, v in times.items()},
                                      "cpu": {" | ".join(k): v for k, v in cpu.items()},
                                      "failures": failures, "load": os.getloadavg()}, indent=1))


if __name__ == "__main__":
    main()
