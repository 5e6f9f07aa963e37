"""MC-4096: smojax against the strongest baselines on the same workload (run by hand; `pip install -e .[bench]`).

Workload: Example 6.1, first fault (experiments/paper/ex61_fault1.toml: ρ₁ = ρ₂ = 10, δ₃ = 0.01,
δ₄ = 0.1, fault sin(u) from 2 s), 4096 samples, noise-free; each sample scales the two disturbance
components by U(0.5, 1.5) and gives them U(0, 2π) phases (smojax's study draws them; every
implementation runs the same numbers). Accuracy: rms_error over W = [4, 12] s. Noise-free, because
with sensor noise every jump of the held noise kicks the 67 µs boundary-layer mode, and the median
rms_error keeps changing with dt (0.07 at 1e-3, 0.15 at 1e-4 for ±1e-3): no affordable dt resolves
it, so there is no converged value to reach.

    python benchmarks/mc4096.py            # the full benchmark, about 8–10 min on 2 idle cores
    python benchmarks/mc4096.py --quick    # 256 samples, 4 s horizon, 4 samples for diffrax: a smoke test

Implementations, each measurement in a fresh subprocess (its peak RSS from getrusage is its own):
* smojax `run_sweep` (chunks over every device) with `solver.batching = "soa"`, its fast option, rk4,
  semi_implicit and imex3, float64 and float32; rk4 float64 also with the default, "vmap";
* NumPy written by a performance-aware engineer (benchmarks/ex61_soa.py: structure of arrays,
  expanded 3×3 products, sin/cos(ωt) shared by all samples with per-sample phases through the
  angle-addition identity, RK4; no JAX), on one process and split over one process per core;
* diffrax (benchmarks/ex61_diffrax.py) with Kvaerno5 (implicit: the smooth injection is stiff, its
  boundary-layer time constant δ₃/(ρ₁m₁) is 67 µs) and Tsit5, PID step control, vmap over samples.

Measured:
0. check: smojax rk4 and the NumPy RK4 on identical samples (their rms_error must agree to
   round-off), and the draws of smojax's study against the ones handed to NumPy and diffrax.
1. throughput (sample-steps/s), the same 4800 steps at dt = 1e-4 for every scheme and
   implementation (the best of 5 runs of each, interleaved: another load on the machine only ever
   slows a run down, so the fastest run is the closest to the program's own cost), the fault's onset moved to 1/6 of
   that horizon so that the fault is evaluated in the same 5/6 of the steps as in the 12 s workload.
   From it: float32 speedup, the semi-implicit and imex3 per-step costs over rk4's, and the ratio
   against the faster NumPy.
2. time-to-accuracy: the time to MC-4096's median rms_error within 10 % of the converged one.
   Converged: smojax semi_implicit at dt = 1e-4 on the first 64 samples (12 s). Each method's
   accuracy is judged on those 64 samples, against the converged median of the same samples: the
   largest semi-implicit, imex3 and rk4 dt that pass (rk4 is unstable above dt ≈ 1.9e-4 here), the
   loosest diffrax rtol that passes on its first 64 samples (atol = rtol/100).
   Then
   - smojax: compile + run of MC-4096 at that dt, measured (float64 and float32), as a first run
     and run again with its compiled program loaded from the compilation cache the first one
     filled (`smojax.engine.runner.use_compilation_cache`; the *_warm_cache figures);
   - NumPy: its RK4 at the rk4 dt found (its rms_error equals smojax rk4's, step 0), the per-step
     time measured in 1. times the step count: extrapolated, printed as such;
   - diffrax: compile + run at that rtol on its first 256 samples, the run scaled linearly to 4096:
     extrapolated. A vmapped adaptive solve costs the batch's largest step count (more samples, a
     larger maximum: optimistic for diffrax) but amortises its per-iteration work over the batch
     (pessimistic); --diffrax-timing-n 4096 measures instead of extrapolating.
   The ratios take each method's fastest configuration that reaches the accuracy; its times
   include compilation (the *_run_only ratios leave it out), not the import of JAX.
The last line is one JSON object (throughput_ratio_vs_numpy_soa, time_to_accuracy_ratio_vs_numpy_soa,
time_to_accuracy_ratio_vs_diffrax, float32_speedup, semi_implicit_cost_ratio, imex3_cost_ratio, peak_rss_mb,
raw numbers).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
BASE = ROOT / "experiments" / "paper" / "ex61_fault1.toml"
TWO_PI = 2 * math.pi
TOL = 0.1  # "within 10 % of the converged median rms_error"
RANDOM = {
    "disturbance.amplitude[0,0]": {"uniform": [0.5, 1.5], "relative": True},
    "disturbance.amplitude[0,1]": {"uniform": [0.5, 1.5], "relative": True},
    "disturbance.phase[0,0]": {"uniform": [0.0, TWO_PI]},
    "disturbance.phase[0,1]": {"uniform": [0.0, TWO_PI]},
}
DRAW_KEYS = tuple(RANDOM)  # the order of the columns of the draws: a₀, a₁ factors, φ₀, φ₁

FULL = dict(n=4096, t_acc=12.0, t_eval=4.0, t_end=12.0, thr_dt=1e-4, thr_steps=4800, check_n=64, check_dt=1e-4,
            check_t=2.5, ref_n=64, ref_dt=1e-4, semi_dts=(5e-3, 3e-3, 2e-3, 1e-3, 5e-4),
            imex_dts=(1.5e-2, 1.2e-2, 1e-2, 8e-3, 6e-3, 4e-3),
            rk4_dts=(1.8e-4, 1.5e-4, 1e-4), diffrax_n=64, diffrax_timing_n=256, thr_repeats=5,
            rtols={"Kvaerno5": (1e-1, 3e-2, 1e-2, 3e-3, 1e-3, 1e-4, 1e-5), "Tsit5": (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8)})
# a smoke test: W = [3, 4] s keeps the fault's onset at 2 s (a spike of f̂_a − f_a as short as the
# boundary layer's 67 µs, which no affordable dt resolves) out of the window
QUICK = dict(n=256, t_acc=4.0, t_eval=3.0, t_end=4.0, thr_dt=1e-4, thr_steps=300, check_n=16, check_dt=1.5e-4,
             check_t=2.2, ref_n=16, ref_dt=1e-4, semi_dts=(3e-3, 1e-3), imex_dts=(1e-2, 5e-3), rk4_dts=(1.5e-4,),
             diffrax_n=4, diffrax_timing_n=8, thr_repeats=1,
             rtols={"Kvaerno5": (1e-2, 1e-3), "Tsit5": (1e-4, 1e-6)})
ATOL_RATIO = 1e-2
SMOJAX_SCHEMES = ("rk4", "semi_implicit", "imex3")


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def median(xs) -> float:
    s = sorted(xs)
    m = len(s) // 2
    return float(s[m]) if len(s) % 2 else 0.5 * (s[m - 1] + s[m])


def rel_err(rms, ref) -> float:
    """|median(rms) − median(ref)| / median(ref) over the same samples (`ref` cut to len(rms))."""
    r = median(ref[:len(rms)])
    return abs(median(rms) - r) / r


# ---------------------------------------------------------------- smojax worker


def study_overrides(s: dict) -> dict:
    o = {"solver.scheme": s["scheme"], "solver.dt": s["dt"], "solver.t_final": s["t_final"],
         "metrics.t_eval": s["t_eval"], "metrics.t_end": s["t_end"], "noise.kind": "none", "noise.amplitude": 0.0,
         "sweep.n_per_point": s["n"], "sweep.random": RANDOM, "solver.batching": s.get("batching", "soa")}
    if s.get("t0") is not None:
        o["fault.t0"] = s["t0"]
    return o


def smojax_worker(s: dict) -> dict:
    import io

    from smojax.study.sweep import run_sweep, use_cpu_devices

    use_cpu_devices()
    import jax

    from smojax.config import load
    from smojax.engine.runner import use_compilation_cache

    use_compilation_cache(s.get("xla_cache", "off"))  # a first run (cold) unless a cache folder is given

    t_start = time.perf_counter()
    cfg = load(BASE, study_overrides(s))
    with tempfile.TemporaryDirectory() as tmp:
        res = run_sweep(cfg, Path(tmp) / "out", chunk_size=min(s["n"], 4096), dtype=s["dtype"], progress=False,
                        stream=io.StringIO())
    smp, m = res.samples, res.meta
    out = dict(steps=m["steps"], compile_s=m["compile_seconds"], run_s=m["run_seconds"],
               wall_s=time.perf_counter() - t_start, devices=[str(d) for d in jax.devices()],
               sample_steps_per_s=s["n"] * m["steps"] / m["run_seconds"], peak_rss_mb=_peak_mb(),
               median_rms=float(smp["rms_error"].median()), diverged=int(smp["diverged"].sum()))
    if s.get("dump"):
        out.update(rms=smp["rms_error"].tolist(), draws=smp[list(DRAW_KEYS)].to_numpy().tolist())
    return out


# ---------------------------------------------------------------- NumPy worker (never imports JAX)


def _numpy_slice(M, draws, dt, t_final, t_eval, t_end):
    from ex61_soa import run_rk4

    rms, ok, loop, steps = run_rk4(M, draws, dt, t_final, t_eval, t_end)
    return rms.tolist(), ok.tolist(), loop, steps, _peak_mb()


def numpy_worker(s: dict) -> dict:
    import multiprocessing as mp

    import numpy as np

    W = json.loads(Path(s["workload"]).read_text())
    draws = np.asarray(W["draws"][:s["n"]])
    args = (W["matrices"], s["dt"], s["t_final"], s["t_eval"], s["t_end"])
    procs = s["procs"]
    if procs == 1:
        t0 = time.perf_counter()
        parts = [_numpy_slice(args[0], draws, *args[1:])]
        wall = time.perf_counter() - t0
        peak = _peak_mb()
    else:
        # one process per core, each its share of the samples (fork: the children start warm)
        with mp.get_context("fork").Pool(procs) as pool:
            pool.map(abs, range(procs))  # the children exist before the clock starts
            t0 = time.perf_counter()
            parts = pool.starmap(_numpy_slice, [(args[0], d, *args[1:]) for d in np.array_split(draws, procs)])
            wall = time.perf_counter() - t0
        peak = _peak_mb() + sum(p[4] for p in parts)  # an upper bound: shared pages count in each
    assert "jax" not in sys.modules, "the NumPy baseline must not import JAX"
    rms = np.concatenate([p[0] for p in parts])
    ok = np.concatenate([p[1] for p in parts])
    steps = parts[0][3]
    out = dict(steps=steps, run_s=wall, compile_s=0.0, wall_s=wall, procs=procs, step_s=wall / steps,
               sample_steps_per_s=s["n"] * steps / wall, peak_rss_mb=peak,
               median_rms=float(np.median(rms[ok])), diverged=int((~ok).sum()))
    if s.get("dump"):
        out["rms"] = rms.tolist()
    return out


# ---------------------------------------------------------------- diffrax worker


def _diffrax_part(spec: dict, draws, conn) -> None:
    """One process of the diffrax baseline: compile its share of the samples, then solve it at each
    tolerance the parent sends (None: done)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_num_cpu_devices", 1)  # one core per process (GPUs are unaffected)
    from ex61_diffrax import Batch

    W = json.loads(Path(spec["workload"]).read_text())
    b = Batch(W["matrices"], draws, spec["solver"], spec["t_eval"], spec["t_end"])
    conn.send(dict(compile_s=b.compile_s, devices=[str(d) for d in jax.devices()]))
    while (rtol := conn.recv()) is not None:
        conn.send(b.solve(rtol, rtol * ATOL_RATIO))
    conn.send(_peak_mb())


def diffrax_worker(s: dict) -> dict:
    """Solve the first n samples at each rtol in turn (loosest first), `procs` processes each with its
    share, all compiled before the clock starts; stop at the first rtol whose median rms_error is
    within TOL of the reference's median over the same samples (the first len(reference) of them)."""
    import multiprocessing as mp

    import numpy as np

    W = json.loads(Path(s["workload"]).read_text())
    draws = np.asarray(W["draws"][:s["n"]])
    ctx = mp.get_context("spawn")  # fresh interpreters: JAX must not be forked
    parts = []
    for d in np.array_split(draws, s["procs"]):
        here, there = ctx.Pipe()
        p = ctx.Process(target=_diffrax_part, args=(s, d.tolist(), there))
        p.start()
        parts.append((p, here))
    ready = [c.recv() for _, c in parts]
    rows = []
    for rtol in s["rtols"]:
        t0 = time.perf_counter()
        for _, c in parts:
            c.send(rtol)
        got = [c.recv() for _, c in parts]
        run_s = time.perf_counter() - t0
        cat = {k: [v for g in got for v in g[k]] for k in ("rms", "accepted", "rejected", "ok")}
        med = median(cat["rms"])
        row = dict(rtol=rtol, atol=rtol * ATOL_RATIO, run_s=run_s, part_run_s=[g["run_s"] for g in got],
                   median_rms=med, rel_err=rel_err(cat["rms"][:len(s["reference"])], s["reference"]),
                   failed=cat["ok"].count(False),
                   mean_steps=sum(cat["accepted"]) / len(cat["accepted"]), max_steps=max(cat["accepted"]),
                   mean_rejected=sum(cat["rejected"]) / len(cat["rejected"]))
        rows.append(row)
        print(f"    {s['solver']} rtol={rtol:g}: run {run_s:.2f} s, median rms {med:.4g} ({100 * row['rel_err']:.1f} % off), "
              f"{row['mean_steps']:.0f} steps/sample (max {row['max_steps']}), {row['mean_rejected']:.0f} rejected"
              + (f", {row['failed']} failed" if row["failed"] else ""), file=sys.stderr, flush=True)
        if row["failed"] == 0 and row["rel_err"] <= TOL:
            break
    peaks = []
    for p, c in parts:
        c.send(None)
        peaks.append(c.recv())
        p.join()
    return dict(solver=s["solver"], procs=s["procs"], compile_s=max(r["compile_s"] for r in ready), rows=rows,
                devices=ready[0]["devices"], peak_rss_mb=_peak_mb() + sum(peaks))


# ---------------------------------------------------------------- orchestration


ENV = dict(os.environ)  # the workers' environment, as this process was started


def _run(kind: str, spec: dict) -> dict:
    """One measurement in a fresh interpreter; its last stdout line is its JSON result."""
    env = dict(ENV, PYTHONPATH=os.pathsep.join([str(ROOT), str(HERE), ENV.get("PYTHONPATH", "")]))
    cmd = [sys.executable, str(Path(__file__).resolve()), "worker", kind, json.dumps(spec)]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=None, text=True, env=env)
    if p.returncode != 0:
        raise RuntimeError(f"the {kind} worker failed (exit {p.returncode}) on {spec}:\n{p.stdout}")
    out = json.loads(p.stdout.strip().splitlines()[-1])
    out.update(kind=kind, process_s=time.perf_counter() - t0, **{k: v for k, v in spec.items() if k != "reference"})
    return out


def _line(r: dict, label: str) -> None:
    print(f"  {label:34s} n={r['n']:<5d} steps={r['steps']:<6d} compile {r['compile_s']:5.1f} s  run {r['run_s']:7.2f} s  "
          f"{r['sample_steps_per_s']:.3e} sample-steps/s  peak {r['peak_rss_mb']:5.0f} MB  "
          f"median rms {r['median_rms']:.4g}", file=sys.stderr, flush=True)


def write_workload(path: Path, n: int) -> None:
    """The design-time numbers (from smojax's Experiment) and the study's draws of samples 0 … n−1,
    as plain JSON for the NumPy and diffrax workers."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from smojax.config import load
    from smojax.config.experiment import Experiment
    from smojax.config.study import parse_study

    cfg = load(BASE, {"sweep.n_per_point": n, "sweep.random": RANDOM, "noise.kind": "none"})
    e = Experiment(cfg)
    m = e.system.matrices()
    d, g = e.decoupled, e.design
    c = cfg.to_dict()  # the resolved dict, as the workload file records it
    M = dict(A=m["A"], B=m["B"], C=m["C"], D=m["D"], E=m["E"], T=d.T, Tinv=d.Tinv, S=d.S, A11=d.A11, A12=d.A12,
             A21=d.A21, A22=d.A22, B1=d.B1, B2=d.B2, E1=d.E1, E2=d.E2, C11=d.C11, C22=d.C22, L1=g.L1, L2=g.L2,
             F1=g.F1, F2=g.F2, rho1=g.rho1, rho2=g.rho2, delta3=g.delta3, delta4=g.delta4, K=c["input"]["K"],
             u_amplitude=c["input"]["amplitude"], u_frequency=c["input"]["frequency"],
             fault_amplitude=c["fault"]["amplitude"], t0=c["fault"]["t0"], amplitude=c["disturbance"]["amplitude"],
             frequency=c["disturbance"]["frequency"], x0=c["plant"]["x0"], xhat0=c["observer"]["xhat0"])
    assert c["fault"]["kind"] == "sin_u" and g.injection == "smooth" and c["system"]["kind"] == "example_6_1"
    M = {k: np.asarray(v, np.float64).tolist() for k, v in M.items()}
    M["coeffs"] = m["params"]
    M["nominal_coeffs"] = e.system.matrices()["params"]
    with jax.enable_x64(True):
        base = e.base_params()
        study = parse_study(cfg, base)
        cols = jax.vmap(lambda i: study.sample(i, base)[0])(jnp.arange(n))
        draws = np.column_stack([np.asarray(cols[k], np.float64) for k in DRAW_KEYS])
    path.write_text(json.dumps(dict(matrices=M, draws=draws.tolist(), keys=list(DRAW_KEYS))))


def main(quick: bool, procs: int | None = None, diffrax_procs: int | None = None, **sizes) -> dict:
    """The whole benchmark; `procs`, `diffrax_procs`: processes of the NumPy and diffrax baselines
    (default: one per core; give diffrax 1 on a GPU); `sizes` (n, diffrax_n, diffrax_timing_n)
    replace the mode's sample counts."""
    S = dict(QUICK if quick else FULL, **{k: v for k, v in sizes.items() if v})
    tmp = Path(tempfile.mkdtemp(prefix="mc4096_"))
    try:
        return _main(S, quick, procs, diffrax_procs, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _main(S: dict, quick: bool, procs, diffrax_procs, tmp: Path) -> dict:
    n, T, te, tw = S["n"], S["t_acc"], S["t_eval"], S["t_end"]
    wl = tmp / "workload.json"
    write_workload(wl, n)
    draws = json.loads(wl.read_text())["draws"]
    cores = len(os.sched_getaffinity(0))
    nprocs, dprocs = procs or cores, diffrax_procs or cores
    assert S["ref_n"] <= n and S["diffrax_n"] <= n and S["diffrax_timing_n"] <= n, "subsets of the n samples"
    print(f"MC-{n}: Example 6.1 fault 1, noise-free, window [{te:g}, {tw:g}] s; {cores} CPU cores"
          + (" (--quick: a smoke test, not a measurement)" if quick else ""), file=sys.stderr)

    def smo(label, **kw):
        spec = dict(dict(scheme="rk4", dtype="float64", t_eval=te, t_end=tw, t_final=T), **kw)
        r = _run("smojax", spec)
        _line(r, label)
        return r

    def npy(label, **kw):
        spec = dict(dict(workload=str(wl), t_eval=te, t_end=tw, t_final=T, procs=1), **kw)
        r = _run("numpy", spec)
        _line(r, label)
        return r

    # 0. the NumPy implementation against smojax
    cn, cdt, ct = S["check_n"], S["check_dt"], S["check_t"]
    print(f"0. check: rk4, dt = {cdt:g}, {ct:g} s, window [{ct / 2:g}, {ct:g}] s, first {cn} samples", file=sys.stderr)
    a = smo("smojax rk4 float64", dt=cdt, t_final=ct, t_eval=ct / 2, t_end=ct, n=cn, dump=True)
    b = npy("numpy rk4", dt=cdt, t_final=ct, t_eval=ct / 2, t_end=ct, n=cn, dump=True)
    check_rms = max(abs(x - y) for x, y in zip(a["rms"], b["rms"]))
    check_draws = max(abs(x - y) for ra, rb in zip(a["draws"], draws) for x, y in zip(ra, rb))
    print(f"  max |rms_error smojax − numpy| = {check_rms:.2e} (median {a['median_rms']:.4g}); "
          f"max |draw smojax − handed to numpy/diffrax| = {check_draws:.1e}", file=sys.stderr)
    if not check_rms <= 1e-9 * max(1.0, a["median_rms"]) or check_draws > 1e-12:
        raise SystemExit("the NumPy implementation does not reproduce smojax: not timing it")

    # 1. throughput at equal scheme and step
    hdt, hs = S["thr_dt"], S["thr_steps"]
    th = hdt * hs
    thr_kw = dict(dt=hdt, t_final=th, t_eval=th / 2, t_end=th, t0=th / 6, n=n)
    R = S["thr_repeats"]
    print(f"1. throughput: {hs} steps at dt = {hdt:g}, fault from {th / 6:g} s, {n} samples; each configuration "
          f"{R}×, the configurations interleaved, the fastest run kept", file=sys.stderr)
    configs = {f"smojax_{scheme}_{dtype}": (smo, f"smojax {scheme} {dtype}", dict(scheme=scheme, dtype=dtype))
               for scheme in SMOJAX_SCHEMES for dtype in ("float64", "float32")}
    configs["smojax_rk4_float64_vmap"] = (smo, "smojax rk4 float64, solver.batching = vmap",
                                          dict(scheme="rk4", dtype="float64", batching="vmap"))
    configs["numpy_1proc"] = (npy, "numpy rk4, 1 process", {})
    if nprocs > 1:
        configs[f"numpy_{nprocs}proc"] = (npy, f"numpy rk4, {nprocs} processes", dict(procs=nprocs))
    runs = {k: [] for k in configs}
    for _ in range(R):  # interleaved, so that a load on the machine slows every configuration alike
        for k, (fn, label, kw) in configs.items():
            runs[k].append(fn(label, **kw, **thr_kw))
    thr = {}
    for k, rs in runs.items():
        rates = sorted(r["sample_steps_per_s"] for r in rs)
        thr[k] = dict(max(rs, key=lambda r: r["sample_steps_per_s"]), runs_sample_steps_per_s=rates,
                      median_sample_steps_per_s=rates[len(rates) // 2])
    np_best = max((v for k, v in thr.items() if k.startswith("numpy")), key=lambda r: r["sample_steps_per_s"])

    # 2. time-to-accuracy
    rn = S["ref_n"]
    print(f"2. time-to-accuracy, {T:g} s: converged reference smojax semi_implicit dt = {S['ref_dt']:g}, "
          f"first {rn} samples", file=sys.stderr)
    ref = smo("reference semi_implicit float64", scheme="semi_implicit", dt=S["ref_dt"], n=rn, dump=True)
    ref_rms = ref["rms"]
    conv = median(ref_rms)
    print(f"  converged median rms_error: {conv:.5g}", file=sys.stderr)

    def scan(scheme, dts):
        found, rows = None, {}
        for dt in dts:
            r = smo(f"scan {scheme} dt={dt:g}", scheme=scheme, dt=dt, n=rn, dump=True)
            rows[dt] = dict(median_rms=r["median_rms"], rel_err=rel_err(r["rms"], ref_rms), diverged=r["diverged"])
            if r["diverged"] == 0 and rows[dt]["rel_err"] <= TOL:
                found = dt
                break
        return found, rows

    semi_dt, semi_scan = scan("semi_implicit", S["semi_dts"])
    imex_dt, imex_scan = scan("imex3", S["imex_dts"])
    rk4_dt, rk4_scan = scan("rk4", S["rk4_dts"])
    tta = {}
    for scheme, sdt in (("semi_implicit", semi_dt), ("imex3", imex_dt)):
        if sdt is None:
            continue
        for dtype in ("float64", "float32"):
            # the first run fills a fresh compilation cache, a second run of the study loads from it
            cache = str(tmp / f"xla_{scheme}_{dtype}")
            for run, how in (("", "measured"), ("_warm_cache", "measured, its program loaded from the cache")):
                r = smo(f"smojax {scheme} dt={sdt:g} {dtype}{run}", scheme=scheme, dt=sdt, dtype=dtype, n=n,
                        dump=True, xla_cache=cache)
                err = rel_err(r["rms"][:rn], ref_rms)
                tta[f"smojax_{scheme}_{dtype}{run}"] = dict(
                    seconds=r["compile_s"] + r["run_s"], run_s=r["run_s"], compile_s=r["compile_s"], dt=sdt,
                    rel_err=err, accurate=err <= TOL and r["diverged"] == 0, how=how, peak_rss_mb=r["peak_rss_mb"],
                    median_rms_all=r["median_rms"])
    if rk4_dt is not None:
        steps = int(math.ceil(T / rk4_dt - 1e-9))
        for key, src in (("smojax_rk4_float64", thr["smojax_rk4_float64"]), ("numpy_soa", np_best)):
            run_s = src["run_s"] / src["steps"] * steps
            tta[key] = dict(seconds=src["compile_s"] + run_s, run_s=run_s, compile_s=src["compile_s"], dt=rk4_dt,
                            rel_err=rk4_scan[rk4_dt]["rel_err"], accurate=True, peak_rss_mb=src["peak_rss_mb"],
                            how=f"extrapolated from {src['steps']} steps of the throughput run to {steps}")
    if rk4_dt != 1e-4 and not quick:  # the NumPy RK4 at dt = 1e-4 as well, for comparison with earlier figures
        steps = int(math.ceil(T / 1e-4 - 1e-9))
        run_s = np_best["run_s"] / np_best["steps"] * steps
        tta["numpy_soa_dt1e-4"] = dict(seconds=run_s, run_s=run_s, compile_s=0.0, dt=1e-4,
                                       rel_err=rk4_scan.get(1e-4, {}).get("rel_err"), accurate=True,
                                       peak_rss_mb=np_best["peak_rss_mb"],
                                       how=f"extrapolated to {steps} steps (a dt below one that passes)")

    dn, dtn = S["diffrax_n"], S["diffrax_timing_n"]
    diffrax = {}
    for solver, rtols in S["rtols"].items():
        print(f"  diffrax {solver}, first {dn} samples on {dprocs} processes, rtol {', '.join(f'{x:g}' for x in rtols)} "
              f"(atol = rtol·{ATOL_RATIO:g}), stopping at the first within {100 * TOL:.0f} %", file=sys.stderr,
              flush=True)
        spec = dict(workload=str(wl), solver=solver, t_eval=te, t_end=tw, procs=dprocs, reference=ref_rms)
        r = _run("diffrax", dict(spec, rtols=list(rtols), n=dn))
        last = r["rows"][-1]
        ok = last["failed"] == 0 and last["rel_err"] <= TOL
        timed, tn = r, dn
        if dtn > dn:  # a vmapped batch amortises per-iteration work: time the rtol found on a larger one
            print(f"  diffrax {solver} rtol={last['rtol']:g} timed on the first {dtn} samples", file=sys.stderr)
            timed, tn = _run("diffrax", dict(spec, rtols=[last["rtol"]], n=dtn)), dtn
        diffrax[solver] = dict(scan=r, timing=timed)
        t_row = timed["rows"][-1]
        run_s = t_row["run_s"] * n / tn
        if tn > dn and t_row["run_s"] / tn < 0.8 * last["run_s"] / dn:
            print(f"  note: diffrax {solver} costs {1e3 * t_row['run_s'] / tn:.0f} ms/sample on {tn} samples, "
                  f"{1e3 * last['run_s'] / dn:.0f} on {dn}: larger batches may cost less still, so the extrapolation "
                  f"to {n} may overstate its time (--diffrax-timing-n {n} measures it)", file=sys.stderr)
        tta[f"diffrax_{solver}"] = dict(
            seconds=timed["compile_s"] + run_s, run_s=run_s, compile_s=timed["compile_s"], rtol=last["rtol"],
            rel_err=last["rel_err"], accurate=ok, peak_rss_mb=timed["peak_rss_mb"],
            per_sample_s={dn: last["run_s"] / dn, tn: t_row["run_s"] / tn}, timed_n=tn,
            how=f"extrapolated from {tn} samples ({t_row['run_s']:.2f} s) to {n}"
                + ("" if ok else f"; NOT within {100 * TOL:.0f} % at the tightest rtol tried: a lower bound"))

    # the table
    def best(prefix, warm=False):
        c = [(k, v) for k, v in tta.items() if k.startswith(prefix) and v["accurate"] and k.endswith("_warm_cache") == warm]
        return min(c, key=lambda kv: kv[1]["seconds"]) if c else (None, None)

    sj_key, sj = best("smojax")  # a first run, compiling
    sw_key, sw = best("smojax", warm=True)  # a run again, its program from the compilation cache
    np_key, npb = best("numpy")
    dx_key, dx = best("diffrax")
    if dx is None:  # none reached the accuracy: the cheapest lower bound, flagged
        dx_key, dx = min(((k, v) for k, v in tta.items() if k.startswith("diffrax")), key=lambda kv: kv[1]["seconds"])
    r64, r32 = thr["smojax_rk4_float64"], thr["smojax_rk4_float32"]
    s64, s32 = thr["smojax_semi_implicit_float64"], thr["smojax_semi_implicit_float32"]
    i64, i32 = thr["smojax_imex3_float64"], thr["smojax_imex3_float32"]
    ratio = lambda a, b: (a / b) if a and b else None  # noqa: E731

    print(f"\nMC-{n}, Example 6.1 fault 1, noise-free ({cores} CPU cores; smojax on {len(r64['devices'])} devices)")
    print(f"\nthroughput, {hs} steps at dt = {hdt:g}")
    print(f"{'implementation':36s} {'sample-steps/s':>15s} {'vs numpy':>9s} {'peak MB':>8s}  {'runs (sorted)'}")
    for k, v in thr.items():
        print(f"{k:36s} {v['sample_steps_per_s']:15.3e} {v['sample_steps_per_s'] / np_best['sample_steps_per_s']:8.2f}× "
              f"{v['peak_rss_mb']:8.0f}  " + ", ".join(f"{x:.3e}" for x in v["runs_sample_steps_per_s"]))
    print(f"\ntime to the converged median rms_error within {100 * TOL:.0f} % ({conv:.4g}: smojax semi_implicit, "
          f"dt = {S['ref_dt']:g}, first {rn} samples), {n} samples, {T:g} s")
    print(f"{'implementation':40s} {'setting':>12s} {'seconds':>10s} {'off by':>7s} {'peak MB':>8s}  how")
    for k, v in tta.items():
        setting = f"dt={v['dt']:g}" if "dt" in v else f"rtol={v['rtol']:g}"
        off = "     –" if v["rel_err"] is None else f"{100 * v['rel_err']:6.1f}%"
        print(f"{k:40s} {setting:>12s} {v['seconds']:10.1f} {off:>7s} {v['peak_rss_mb']:8.0f}  "
              f"{v['how']}{'' if v['accurate'] else ' (not accurate)'}")
    print("scans (median rms, % off): " + "; ".join(
        name + " " + ", ".join(f"dt={k:g}: {v['median_rms']:.4g} ({100 * v['rel_err']:.1f} %)" for k, v in sc.items())
        for name, sc in (("semi_implicit", semi_scan), ("imex3", imex_scan), ("rk4", rk4_scan))))
    for solver, rr in diffrax.items():
        r = rr["scan"]
        print(f"diffrax {solver} (compile {r['compile_s']:.1f} s): " + ", ".join(
            f"rtol={x['rtol']:g}: {x['median_rms']:.4g} ({100 * x['rel_err']:.1f} %, {x['run_s']:.2f} s, "
            f"{x['mean_steps']:.0f} steps)" for x in r["rows"]))

    fmt = lambda x: "n/a" if x is None else f"{x:.1f}×"  # noqa: E731
    np_thr_key = next(k for k, v in thr.items() if v is np_best)
    print(f"\nratios against the fastest baselines: throughput (rk4 float64) "
          f"{fmt(ratio(r64['sample_steps_per_s'], np_best['sample_steps_per_s']))} {np_thr_key}; time-to-accuracy "
          f"({sj_key}) {fmt(ratio(npb and npb['seconds'], sj and sj['seconds']))} {np_key}, "
          f"{fmt(ratio(dx and dx['seconds'], sj and sj['seconds']))} {dx_key}"
          + ("" if dx and dx["accurate"] else " (diffrax never reached the accuracy: a lower bound)")
          + f"; float32 {fmt(ratio(r32['sample_steps_per_s'], r64['sample_steps_per_s']))}, semi-implicit step cost "
          f"{fmt(ratio(r64['sample_steps_per_s'], s64['sample_steps_per_s']))} rk4's, imex3 step cost "
          f"{fmt(ratio(r64['sample_steps_per_s'], i64['sample_steps_per_s']))} rk4's")
    summary = dict(
        workload=f"MC-{n}", quick=quick, t_final=T, window=[te, tw], cores=cores, devices=r64["devices"],
        throughput_ratio_vs_numpy_soa=ratio(r64["sample_steps_per_s"], np_best["sample_steps_per_s"]),
        throughput_ratio_vs_numpy_soa_1proc=ratio(r64["sample_steps_per_s"], thr["numpy_1proc"]["sample_steps_per_s"]),
        time_to_accuracy_ratio_vs_numpy_soa=ratio(npb and npb["seconds"], sj and sj["seconds"]),
        time_to_accuracy_ratio_vs_diffrax=ratio(dx and dx["seconds"], sj and sj["seconds"]),
        # the same without compilation (diffrax's and smojax's), for targets stated in run time
        time_to_accuracy_ratio_vs_numpy_soa_run_only=ratio(npb and npb["run_s"], sj and sj["run_s"]),
        time_to_accuracy_ratio_vs_diffrax_run_only=ratio(dx and dx["run_s"], sj and sj["run_s"]),
        # a study run again: its compiled program loaded from the cache (`engine.use_compilation_cache`)
        time_to_accuracy_ratio_vs_numpy_soa_warm_cache=ratio(npb and npb["seconds"], sw and sw["seconds"]),
        time_to_accuracy_ratio_vs_diffrax_warm_cache=ratio(dx and dx["seconds"], sw and sw["seconds"]),
        smojax_time_to_accuracy_warm_cache_s=sw and sw["seconds"], smojax_best_warm_cache=sw_key,
        diffrax_reached_accuracy=bool(dx and dx["accurate"]),
        float32_speedup=ratio(r32["sample_steps_per_s"], r64["sample_steps_per_s"]),
        float32_speedup_semi_implicit=ratio(s32["sample_steps_per_s"], s64["sample_steps_per_s"]),
        semi_implicit_cost_ratio=ratio(r64["sample_steps_per_s"], s64["sample_steps_per_s"]),
        semi_implicit_cost_ratio_float32=ratio(r32["sample_steps_per_s"], s32["sample_steps_per_s"]),
        imex3_cost_ratio=ratio(r64["sample_steps_per_s"], i64["sample_steps_per_s"]),
        imex3_cost_ratio_float32=ratio(r32["sample_steps_per_s"], i32["sample_steps_per_s"]),
        float32_speedup_imex3=ratio(i32["sample_steps_per_s"], i64["sample_steps_per_s"]),
        peak_rss_mb=sj and sj.get("peak_rss_mb"),
        smojax_time_to_accuracy_s=sj and sj["seconds"], smojax_time_to_accuracy_run_s=sj and sj["run_s"],
        smojax_best=sj_key, numpy_best=np_key, diffrax_best=dx_key,
        converged_median_rms=conv, reference=dict(scheme="semi_implicit", dt=S["ref_dt"], n=rn, t_final=T),
        semi_implicit_dt=semi_dt, imex3_dt=imex_dt, rk4_dt=rk4_dt,
        sample_steps_per_s={k: v["sample_steps_per_s"] for k, v in thr.items()},
        throughput_peak_rss_mb={k: v["peak_rss_mb"] for k, v in thr.items()},
        time_to_accuracy={k: {kk: vv for kk, vv in v.items()} for k, v in tta.items()},
        scans=dict(semi_implicit={str(k): v for k, v in semi_scan.items()}, imex3={str(k): v for k, v in imex_scan.items()},
                   rk4={str(k): v for k, v in rk4_scan.items()},
                   diffrax={s: {part: dict(n=r["n"], compile_s=r["compile_s"], rows=r["rows"]) for part, r in rr.items()}
                            for s, rr in diffrax.items()}),
        check_max_abs_rms_diff=check_rms, check_max_abs_draw_diff=check_draws)
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "worker":
        kind, spec = sys.argv[2], json.loads(sys.argv[3])
        fn = dict(smojax=smojax_worker, numpy=numpy_worker, diffrax=diffrax_worker)[kind]
        print(json.dumps(dict(fn(spec), n=spec["n"])))
    else:
        ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
        ap.add_argument("--quick", action="store_true", help="256 samples, 4 s, diffrax on 4: a smoke test")
        ap.add_argument("--procs", type=int, help="processes of the NumPy baseline (default: one per core)")
        ap.add_argument("--diffrax-procs", type=int, help="processes of the diffrax baseline (default: one per "
                        "core; 1 on a GPU)")
        ap.add_argument("--n", type=int, help="samples of the workload (default 4096; 256 with --quick)")
        ap.add_argument("--diffrax-n", type=int, help="samples of diffrax's tolerance scan (default 64)")
        ap.add_argument("--diffrax-timing-n", type=int, help="samples diffrax is timed on (default 256)")
        a = ap.parse_args()
        os.environ.setdefault("JAX_PLATFORMS", "cpu")  # this process only draws the samples; workers get ENV
        sys.path.insert(0, str(ROOT))  # the checkout's smojax, as in the workers
        main(a.quick, a.procs, a.diffrax_procs, n=a.n, diffrax_n=a.diffrax_n, diffrax_timing_n=a.diffrax_timing_n)
