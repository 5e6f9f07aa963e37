"""Per-step cost of the scanned simulation (run by hand): sample-steps/s and what the compiled step does.

Workload: Example 6.1, first fault (experiments/paper/ex61_fault1.toml) acting from t = 0 (so that
a short run is in the regime most steps of a study are in), noise-free (--noise: with sensor
noise), each sample
with its own disturbance amplitudes (× U(0.5, 1.5)) and phases (U(0, 2π)), run the way a study runs
it (`smojax.engine.runner.ChunkRunner`: the sample's parameters drawn inside the compiled program, the
chunk sharded over every CPU device). "per cpu-s" is the work per second of process CPU time, which
another load on the machine disturbs less than the wall time. One chunk of N samples × S steps per configuration
(scheme × dtype), each timed R times, the configurations interleaved so that a machine shared with
other work slows them alike; the best and the median run are reported.

    .venv/bin/python benchmarks/step_profile.py                       # 4096 × 1000, rk4, semi, imex3; f64, f32
    .venv/bin/python benchmarks/step_profile.py --hlo                 # and op counts of the compiled step
    .venv/bin/python benchmarks/step_profile.py --schemes rk4 --dtypes float32 --dump-hlo /tmp/hlo

`--hlo` counts, in the optimised HLO of each program, the transcendental ops (sine, cosine, exp,
log, sqrt, divide, power, tanh), dot ops, and for float32 any f64 value or conversion. The counts
are of the while loop's body and what it calls, i.e. of one step (one sample-batch's worth). The last
line is JSON.
"""
from __future__ import annotations

import argparse
import json
import math
import re
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / "experiments" / "paper" / "ex61_fault1.toml"
TWO_PI = 2 * math.pi
NOISE, SENSOR = 1e-3, 1e-3  # --noise: uniform ±1e-3 on y from a 1 kHz sensor
# Both schemes at the same step by default, so that "cost per step" compares the same work on the
# same trajectory (XLA's sin is slower on larger arguments, so a step's cost depends a little on where
# in the run it is); --dt semi_implicit=3e-3 gives the step the semi-implicit scheme converges at.
DT = {"rk4": 1e-4, "semi_implicit": 1e-4, "imex3": 1e-4}


def overrides(scheme: str, dt: float, steps: int, n: int, shared_phase: bool, noise: bool) -> dict:
    rnd = {"disturbance.amplitude[0,0]": {"uniform": [0.5, 1.5], "relative": True},
           "disturbance.amplitude[0,1]": {"uniform": [0.5, 1.5], "relative": True}}
    if not shared_phase:
        rnd.update({"disturbance.phase[0,0]": {"uniform": [0.0, TWO_PI]},
                    "disturbance.phase[0,1]": {"uniform": [0.0, TWO_PI]}})
    t_final = steps * dt
    return {"solver.scheme": scheme, "solver.dt": dt, "solver.t_final": t_final, "fault.t0": 0.0,
            "metrics.t_eval": t_final / 2, "metrics.t_end": t_final,
            "noise.kind": "uniform" if noise else "none", "noise.amplitude": NOISE if noise else 0.0,
            "noise.sample_period": SENSOR, "sweep.n_per_point": n, "sweep.random": rnd}


# ------------------------------------------------------------------ HLO inspection

OPS = ("sine", "cosine", "exponential", "log", "sqrt", "rsqrt", "divide", "power", "tanh", "dot", "convert")


def _computations(text: str) -> dict[str, str]:
    """{name: body} of every computation of an HLO module's text."""
    comps, name, lines = {}, None, []
    for line in text.splitlines():
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$", line)
        if m and not line.startswith(" "):
            name, lines = m.group(1), []
            continue
        if line.startswith("}") and name is not None:
            comps[name] = "\n".join(lines)
            name = None
            continue
        if name is not None:
            lines.append(line)
    return comps


def _called(body: str) -> set[str]:
    names = set()
    for key in ("calls", "to_apply", "body", "condition", "branch_computations", "called_computations"):
        for m in re.finditer(key + r"=\{?([^,}\s]+(?:,\s*%?[\w.\-]+)*)\}?", body):
            names.update(n.strip().lstrip("%") for n in m.group(1).split(","))
    return names


def _frames(text: str) -> dict[int, str]:
    """{stack_frame_id: "file.py:line"} of the op metadata (the innermost frame of each op)."""
    sec, files, locs, frames = None, {}, {}, {}
    for line in text.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            sec = line
            continue
        m = re.match(r"^(\d+) (.*)$", line)
        if not m or sec is None:
            if line and not line[0].isdigit():
                sec = None
            continue
        i, rest = int(m.group(1)), m.group(2)
        if sec == "FileNames":
            files[i] = Path(rest.strip('"')).name
        elif sec == "FileLocations":
            f = re.search(r"file_name_id=(\d+).*? line=(\d+)", rest)
            locs[i] = f"{files.get(int(f.group(1)), '?')}:{f.group(2)}"
        elif sec == "StackFrames":
            f = re.search(r"file_location_id=(\d+)", rest)
            frames[i] = locs.get(int(f.group(1)), "?")
    return frames


def step_ops(text: str, batch: int) -> dict:
    """Op counts of the largest while body (the time loop) and everything it calls: ops, and for
    the transcendental ones also their evaluations per sample (an op on a (batch, k) array counts k,
    a scalar shared by the batch 1/batch; inside a loop fusion an op is evaluated at every element
    of the fusion's output, so one feeding a broadcast counts as often), by source line. An estimate
    from the HLO text: XLA:CPU duplicates cheap-looking producers (sine among them) into each
    consumer fusion, and this is where that shows."""
    comps = _computations(text)
    bodies = set()
    for b in comps.values():
        for m in re.finditer(r"while\(.*?body=%?([\w.\-]+)", b):
            bodies.add(m.group(1))
    if not bodies:
        return {}

    def closure(root):
        seen, todo = set(), [root]
        while todo:
            c = todo.pop()
            if c in seen or c not in comps:
                continue
            seen.add(c)
            todo.extend(_called(comps[c]))
        return seen

    best = max((closure(b) for b in bodies), key=lambda s: sum(len(comps[c]) for c in s))
    body = "\n".join(comps[c] for c in best)
    frames = _frames(text)
    counts = {op: len(re.findall(r"= [\w\[\]{},:\d ]*? " + op + r"\(", body)) for op in OPS}
    per_sample, where = {}, {}
    for c in best:
        root = re.search(r"ROOT \S+ = (\(?[^ ]*) (\w[\w-]*)\(", comps[c])
        root_n = max((math.prod(int(d) for d in m.split(",") if d)
                      for m in re.findall(r"\w+\[([\d,]*)\]", root.group(1))), default=1) if root else 1
        reuse = bool(root) and root.group(2) not in ("concatenate", "tuple") and "fused" in c
        for m in re.finditer(r"= (\w+)\[([\d,]*)\][^ ]* (sine|cosine|exponential|log|sqrt|rsqrt|divide|power|tanh)\("
                             r"[^\n]*", comps[c]):
            n = math.prod(int(d) for d in m.group(2).split(",") if d)
            n = (max(n, root_n) if reuse else n) / batch  # a loop fusion evaluates it at every output element
            per_sample[m.group(3)] = per_sample.get(m.group(3), 0.0) + n
            f = re.search(r"stack_frame_id=(\d+)", m.group(0))
            key = f"{m.group(3)} {frames.get(int(f.group(1)), '?') if f else '?'}"
            where[key] = where.get(key, 0.0) + n
    counts["per_sample"] = {k: round(v, 2) for k, v in per_sample.items()}
    counts["by_line"] = {k: round(v, 2) for k, v in sorted(where.items(), key=lambda kv: -kv[1])}
    counts["f64_values"] = len(re.findall(r"= f64\[", body))
    counts["instructions"] = len(re.findall(r"^\s+%?[\w.\-]+ = ", body, re.M))
    counts["fusions"] = len(re.findall(r" fusion\(", body))
    return counts


# ------------------------------------------------------------------ one configuration


def _setting(text: str):
    import tomllib

    k, _, v = text.partition("=")
    return k, tomllib.loads(f"v = {v}")["v"]


def _option(text: str):
    k, _, v = text.partition("=")
    low = v.lower()
    return k, True if low == "true" else False if low == "false" else int(v) if v.lstrip("-").isdigit() else v


def build(scheme, dtype, n, steps, shared_phase, noise, xla=None, extra=None, batching="soa"):
    import numpy as np

    from smojax.config import load
    from smojax.engine.runner import ChunkRunner
    from smojax.config.experiment import Experiment
    from smojax.config.study import parse_study

    cfg = load(BASE, {**overrides(scheme, DT[scheme], steps, n, shared_phase, noise), **(extra or {})})
    exp = Experiment(cfg)
    base = exp.base_params()
    study = parse_study(cfg, base)
    jdt = {"float64": np.float64, "float32": np.float32}[dtype]
    import jax.numpy as jnp

    sim = exp.simulator(n_steps=steps, dtype=jnp.float64 if dtype == "float64" else jnp.float32)
    runner = ChunkRunner(sim, study.sample, base, batch=n, dtype=jdt, batching=batching)
    if xla:  # ChunkRunner.compile with these compiler options added to (or replacing) its own
        import jax

        from smojax.engine import runner as engine

        xla = {**getattr(engine, "CPU_COMPILER_OPTIONS", {}), **xla}
        t0 = time.perf_counter()
        idx = jax.ShapeDtypeStruct((runner.batch,), runner.index_dtype, sharding=runner.sharded)
        with jax.enable_x64(runner.x64):
            runner._compiled = runner._fn.lower(idx, runner._shared, runner._one).compile(compiler_options=xla)
        runner.compile_seconds = time.perf_counter() - t0
    else:
        runner.compile()
    return runner


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", "--samples", type=int, default=4096)
    ap.add_argument("-s", "--steps", type=int, default=1000)
    ap.add_argument("-r", "--repeats", type=int, default=3)
    ap.add_argument("--schemes", nargs="+", default=["rk4", "semi_implicit", "imex3"])
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"])
    ap.add_argument("--shared-phase", action="store_true", help="every sample the config's phases")
    ap.add_argument("--noise", action="store_true", help=f"uniform noise ±{NOISE:g} on y, {1 / SENSOR:g} Hz sensor")
    ap.add_argument("--devices", type=int, default=None, help="CPU devices (default: the usable cores)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides (TOML values)")
    ap.add_argument("--dt", nargs="*", default=[], metavar="SCHEME=DT", help="another step for a scheme")
    ap.add_argument("--xla", nargs="*", default=[], metavar="OPTION=VALUE",
                    help="XLA compiler options, e.g. xla_cpu_enable_fast_math=true")
    ap.add_argument("--batching", nargs="+", default=["soa"], choices=("soa", "vmap"),
                    help="solver.batching: soa (structure of arrays, polynomial sines, the fast option) or vmap "
                         "(jax.vmap of the physics as written, the default)")
    ap.add_argument("--hlo", action="store_true", help="op counts of each compiled step")
    ap.add_argument("--dump-hlo", type=Path, default=None, help="write each optimised HLO text here")
    a = ap.parse_args(argv)

    from smojax.study.sweep import use_cpu_devices

    use_cpu_devices(a.devices)
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)  # as the CLI runs (a float32 study is traced with it off)
    DT.update({k: float(v) for k, _, v in (o.partition("=") for o in a.dt)})
    runners, compile_s = {}, {}
    for scheme in a.schemes:
        for dtype in a.dtypes:
            for how in a.batching:
                r = build(scheme, dtype, a.samples, a.steps, a.shared_phase, a.noise,
                          dict(_option(o) for o in a.xla), dict(_setting(o) for o in a.set), how)
                runners[scheme, dtype, how] = r
                compile_s[scheme, dtype, how] = r.compile_seconds
    idx = np.arange(a.samples)
    times = {k: [] for k in runners}
    cpu = {k: [] for k in runners}
    for k, r in runners.items():  # warm-up
        jax.block_until_ready(r.submit(idx)[1])
    for _ in range(a.repeats):
        for k, r in runners.items():
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(r.submit(idx)[1])
            times[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)

    out = {"samples": a.samples, "steps": a.steps, "devices": len(jax.devices()),
           "shared_phase": a.shared_phase, "noise": a.noise, "runs": {}}
    print(f"Example 6.1, {a.samples} samples × {a.steps} steps, {len(jax.devices())} CPU devices, "
          f"{'shared' if a.shared_phase else 'random per-sample'} disturbance phases, "
          f"{'noise' if a.noise else 'noise-free'}")
    print(f"{'scheme':<14} {'dtype':<8} {'batching':<8} {'dt':>7} {'best':>11} {'median':>11} {'per cpu-s':>11}  "
          "(sample-steps/s)  compile s")
    for key, ts in times.items():
        scheme, dtype, how = key
        work = a.samples * a.steps
        best, med = work / min(ts), work / statistics.median(ts)
        per_cpu = work / min(cpu[key])
        row = dict(scheme=scheme, dtype=dtype, batching=how, dt=DT[scheme], best=best, median=med,
                   per_cpu_second=per_cpu, seconds=ts, cpu_seconds=cpu[key], compile_s=compile_s[key])
        print(f"{scheme:<14} {dtype:<8} {how:<8} {DT[scheme]:>7g} {best:>11.3e} {med:>11.3e} {per_cpu:>11.3e}  "
              f"{'':16} {compile_s[key]:8.2f}")
        if a.hlo or a.dump_hlo:
            text = runners[key]._compiled.as_text()
            if a.dump_hlo:
                a.dump_hlo.mkdir(parents=True, exist_ok=True)
                (a.dump_hlo / f"{scheme}_{dtype}_{how}.hlo.txt").write_text(text)
            row["step_ops"] = step_ops(text, a.samples // len(jax.devices()))
            ops = row["step_ops"]
            print("    one step: " + ", ".join(f"{k} {v}" for k, v in ops.items() if v and not isinstance(v, dict)))
            print("    per sample: " + ", ".join(f"{k} {v:g}" for k, v in ops["per_sample"].items()))
            print("    by line: " + ", ".join(f"{k} {v:g}" for k, v in ops["by_line"].items() if v >= 0.5))
        out["runs"][f"{scheme}/{dtype}" + ("" if how == a.batching[0] else f"/{how}")] = row
    get = lambda s, d: out["runs"].get(f"{s}/{d}", {}).get("best")  # noqa: E731  (the first batching)
    if get("rk4", "float64") and get("rk4", "float32"):
        out["float32_speedup"] = get("rk4", "float32") / get("rk4", "float64")
    for d in a.dtypes:
        if get("rk4", d) and get("semi_implicit", d):
            out[f"semi_implicit_cost_ratio_{d}"] = get("rk4", d) / get("semi_implicit", d)
    print({k: round(v, 3) for k, v in out.items() if isinstance(v, float)})
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    sys.exit(main() and 0)
