"""MC-4096: smojax against a NumPy implementation of the same joint system and scheme (run by hand).

Workload: Example 6.1, first fault (experiments/paper/ex61_fault1.toml: ρ₁ = ρ₂ = 10, δ₃ = 0.01,
δ₄ = 0.1, metrics over [4, 12] s), 20 s, 4096 samples; each sample scales the two disturbance
components by U(0.5, 1.5), gives them U(0, 2π) phases, and adds uniform noise ±1e-3 on y from a
1 kHz sensor.

    .venv/bin/python benchmarks/mc4096.py            # the full benchmark (about 10–15 min on 2 cores)
    .venv/bin/python benchmarks/mc4096.py --quick    # 1024 samples, shorter horizons: a smoke test

Every measurement runs in a fresh subprocess, so that its peak RSS (getrusage) is its own; the NumPy
worker never imports JAX. Measured:
1. throughput, same scheme (RK4), dt = 1e-3, float64: smojax (jit(vmap), chunks over every CPU
   device) against NumPy (vectorised over samples, a Python loop over time). NumPy runs a shorter
   horizon and its 20 s wall time is extrapolated from its per-step time (printed as such).
2. memory: smojax's peak RSS for MC-4096 at 20 s and 40 s (metrics live in the scan carry).
3. time-to-accuracy, on the workload without noise: the converged median rms_error comes from
   smojax semi-implicit at dt = 1e-4 on the first 64 samples (its 12 s horizon covers the metrics
   window); the largest dt of the semi-implicit scheme whose median on those samples is within
   10 % of it is then timed on MC-4096 (compile included), against NumPy RK4 at dt = 1e-4, whose
   MC-4096 time is extrapolated from its measured per-step time at 4096 samples (200 000 steps
   would take about half an hour). Why without noise: every jump of the held sensor noise kicks
   the boundary-layer mode σ̇ ≈ −(ρ₁m₁/δ₃)σ (time constant 67 µs here), and f̂_a spikes by about
   ρ₁·Δy/δ₃ for that long. That is the true response, and no scheme resolves it above dt ≈ 1e-5:
   with noise ±1e-3 the median rms_error keeps changing with dt (0.005 at dt = 2e-2, 0.07 at 1e-3,
   0.15 at 1e-4), so there is no converged value to be within 10 % of at any affordable dt.
   A consistency check first runs both RK4 implementations on identical samples without noise.
The last line is one JSON object (throughput_ratio, time_to_accuracy_ratio, peak_rss_mb, …).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / "experiments" / "paper" / "ex61_fault1.toml"
TWO_PI = 2 * math.pi
NOISE = 1e-3
SENSOR = 1e-3


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ---------------------------------------------------------------- smojax worker


def t_eval_of(t_final: float) -> float:
    """The paper's window [4, 12] s, or the second half of a short check run."""
    return min(4.0, t_final / 2)


def study_overrides(scheme: str, dt: float, t_final: float, n: int, noise: bool = True) -> dict:
    return {"solver.scheme": scheme, "solver.dt": dt, "solver.t_final": t_final,
            "metrics.t_eval": t_eval_of(t_final), "metrics.t_end": min(12.0, t_final),
            "noise.kind": "uniform" if noise else "none", "noise.amplitude": NOISE if noise else 0.0,
            "noise.sample_period": SENSOR,
            "sweep.n_per_point": n,
            "sweep.random": {
                "disturbance.amplitude[0,0]": {"uniform": [0.5, 1.5], "relative": True},
                "disturbance.amplitude[0,1]": {"uniform": [0.5, 1.5], "relative": True},
                "disturbance.phase[0,0]": {"uniform": [0.0, TWO_PI]},
                "disturbance.phase[0,1]": {"uniform": [0.0, TWO_PI]}}}


def smojax_worker(a) -> dict:
    t_start = time.perf_counter()
    import io

    from smojax.sweep import run_sweep, use_cpu_devices

    use_cpu_devices(a.devices)
    import jax

    from smojax.config import load

    cfg = load(BASE, study_overrides(a.scheme, a.dt, a.t_final, a.n, noise=not a.no_noise))
    with tempfile.TemporaryDirectory() as tmp:
        res = run_sweep(cfg, Path(tmp) / "out", chunk_size=a.chunk, progress=False, stream=io.StringIO())
    s, m = res.samples, res.meta
    wall = time.perf_counter() - t_start
    return dict(impl="smojax", scheme=a.scheme, dt=a.dt, t_final=a.t_final, n=a.n, steps=m["steps"],
                devices=len(jax.devices()), compile_s=m["compile_seconds"], run_s=m["run_seconds"], wall_s=wall,
                sample_steps_per_s=a.n * m["steps"] / m["run_seconds"], peak_rss_mb=_peak_mb(),
                median_rms=float(s["rms_error"].median()), diverged=int(s["diverged"].sum()),
                rms=s["rms_error"].tolist() if a.dump else None,
                params=s[[c for c in s.columns if c.startswith("disturbance")]].to_numpy().tolist() if a.dump else None)


# ---------------------------------------------------------------- NumPy worker (no JAX)


def numpy_worker(a) -> dict:
    """The joint system plant (6.1)–(6.3) + observer (6.7) in the z = Tx coordinates, RK4 with the
    noise held over each step, metrics as in smojax.metrics (rms over [t_eval, t_end])."""
    import numpy as np

    t_start = time.perf_counter()
    M = {k: np.asarray(v, np.float64) for k, v in json.loads(Path(a.matrices).read_text()).items()}
    n_s = a.n
    if a.params:
        P = np.asarray(json.loads(Path(a.params).read_text()), np.float64)  # (n, 4): a₀, a₁ factors, φ₀, φ₁
    else:
        rng0 = np.random.default_rng(1)
        P = np.column_stack([rng0.uniform(0.5, 1.5, (n_s, 2)), rng0.uniform(0, TWO_PI, (n_s, 2))])
    amp = P[:, :2] * M["amp"][0]
    ph = P[:, 2:4]
    freq = M["freq"][0]
    A, B, C, D, E = M["A"], M["B"][:, 0], M["C"], M["D"][:, 0], M["E"]
    T, Ti, S = M["T"], M["Tinv"], M["S"]
    A11, A12, A21, A22 = M["A11"], M["A12"][:, 0], M["A21"][0], M["A22"][0, 0]
    B1, B2, E1, E2 = M["B1"][:, 0], M["B2"][0, 0], M["E1"], M["E2"][0]
    C11, L1, L2, F1, F2 = M["C11"][0], M["L1"][:, 0], M["L2"][0, 0], M["F1"][0, 0], M["F2"][0, 0]
    K = M["K"][0]
    rho1, rho2, d3, d4 = (float(M[k]) for k in ("rho1", "rho2", "delta3", "delta4"))
    ca, cb, cc = (float(M[k]) for k in ("a", "b", "c"))
    t0f, t_eval, t_end, dt = float(M["t0"]), t_eval_of(a.t_final), min(12.0, a.t_final), a.dt
    n_steps = int(math.ceil(a.t_final / dt - 1e-9))

    def f(x):  # (6.2)
        s = cc * np.sin(x[:, 2])
        return np.stack([-ca * x[:, 1], cb * np.abs(x[:, 0] + x[:, 1]) + s, s], 1)

    def rhs(t, X, ny):
        x, zh = X[:, :3], X[:, 3:6]
        y = x @ C.T + ny
        u = 0.5 * np.sin(t) - y @ K
        fa = np.sin(u) if t >= t0f else np.zeros(n_s)
        d = np.sum(amp * np.sin(freq * t + ph), 1)
        dx = x @ A.T + f(x) + fa[:, None] * E + d[:, None] * D + u[:, None] * B
        v = y @ S.T
        z1, z2 = zh[:, :2], zh[:, 2]
        s1 = F1 * (z1 @ C11 - v[:, 0])
        s2 = F2 * (z2 - v[:, 1])
        w1 = -rho1 * s1 / (np.abs(s1) + d3)
        w2 = -rho2 * s2 / (np.abs(s2) + d4)
        fb = f(zh @ Ti.T) @ T.T
        e1, e2 = v[:, 0] - z1 @ C11, v[:, 1] - z2
        dz1 = z1 @ A11.T + z2[:, None] * A12 + fb[:, :2] + u[:, None] * B1 + w1[:, None] * E1 + e1[:, None] * L1
        dz2 = z1 @ A21 + A22 * z2 + fb[:, 2] + B2 * u + E2 * w2 + L2 * e2
        return np.concatenate([dx, dz1, dz2[:, None]], 1), fa, w1

    X = np.zeros((n_s, 6))
    X[:, :3] = M["x0"]
    X[:, 3:] = M["xhat0"] @ T.T
    rng = np.random.default_rng(2)
    sse = np.zeros(n_s)
    count = 0
    ny = np.zeros((n_s, 2))
    last = -1
    t_loop = time.perf_counter()
    for k in range(n_steps):
        t = k * dt
        idx = math.floor(k * dt / SENSOR + 1e-9) if SENSOR > dt else k
        if a.noise and idx != last:
            ny = rng.uniform(-NOISE, NOISE, (n_s, 2))
            last = idx
        k1, fa, fh = rhs(t, X, ny)
        k2 = rhs(t + dt / 2, X + dt / 2 * k1, ny)[0]
        k3 = rhs(t + dt / 2, X + dt / 2 * k2, ny)[0]
        k4 = rhs(t + dt, X + dt * k3, ny)[0]
        if t_eval - 1e-9 * dt <= t <= t_end + 1e-9 * dt:
            e = fh - fa
            sse += e * e
            count += 1
        X = X + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    loop = time.perf_counter() - t_loop
    rms = np.sqrt(sse / max(count, 1))
    ok = np.all(np.isfinite(X), 1)
    return dict(impl="numpy", scheme="rk4", dt=dt, t_final=a.t_final, n=n_s, steps=n_steps, run_s=loop,
                wall_s=time.perf_counter() - t_start, sample_steps_per_s=n_s * n_steps / loop,
                step_s=loop / n_steps, peak_rss_mb=_peak_mb(), median_rms=float(np.median(rms[ok])),
                rms=rms.tolist() if a.dump else None)


# ---------------------------------------------------------------- orchestration


def _run(kind: str, **kw) -> dict:
    cmd = [sys.executable, __file__, "worker", kind]
    for k, v in kw.items():
        if v is True:
            cmd.append(f"--{k.replace('_', '-')}")
        elif v not in (None, False):
            cmd += [f"--{k.replace('_', '-')}", str(v)]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{p.stdout}\n{p.stderr}")
    out = json.loads(p.stdout.strip().splitlines()[-1])
    out["process_s"] = time.perf_counter() - t0
    print(f"  {kind:6s} {out['scheme']:13s} dt={out['dt']:<7g} T={out['t_final']:<4g} n={out['n']:<5d} "
          f"run {out['run_s']:7.2f} s  wall {out['wall_s']:7.2f} s  {out['sample_steps_per_s']:.3e} sample-steps/s  "
          f"peak {out['peak_rss_mb']:6.0f} MB  median rms {out['median_rms']:.4g}", file=sys.stderr, flush=True)
    return out


def _matrices(path: Path) -> None:
    """Design-time matrices of the workload for the NumPy worker (so that it need not import JAX)."""
    import numpy as np

    from smojax.config import load
    from smojax.experiment import Experiment

    cfg = load(BASE)
    e = Experiment(cfg)
    m = e.system.matrices()
    d, g = e.decoupled, e.design
    M = dict(A=m["A"], B=m["B"], C=m["C"], D=m["D"], E=m["E"], T=d.T, Tinv=d.Tinv, S=d.S, A11=d.A11, A12=d.A12,
             A21=d.A21, A22=d.A22, B1=d.B1, B2=d.B2, E1=d.E1, E2=d.E2, C11=d.C11, L1=g.L1, L2=g.L2, F1=g.F1, F2=g.F2,
             K=np.asarray(cfg["input"]["K"]), rho1=g.rho1, rho2=g.rho2, delta3=g.delta3, delta4=g.delta4,
             amp=np.asarray(cfg["disturbance"]["amplitude"]), freq=np.asarray(cfg["disturbance"]["frequency"]),
             x0=np.asarray(cfg["plant"]["x0"]), xhat0=np.asarray(cfg["observer"]["xhat0"]),
             t0=cfg["fault"]["t0"], t_eval=cfg["metrics"]["t_eval"], **m["coeffs"])
    path.write_text(json.dumps({k: np.asarray(v).tolist() for k, v in M.items()}))


def main(quick: bool) -> dict:
    import numpy as np

    n = 1024 if quick else 4096
    T = 4.0 if quick else 20.0
    np_T = 0.5 if quick else 2.0
    tmp = Path(tempfile.mkdtemp(prefix="mc4096_"))
    mats = tmp / "matrices.json"
    _matrices(mats)
    print(f"MC-{n}: Example 6.1 fault 1, {T:g} s, {os.cpu_count()} CPU cores", file=sys.stderr)

    print("check: RK4 of smojax and of NumPy on identical samples, no noise, 1 s, dt = 1e-3", file=sys.stderr)
    ref = _run("smojax", scheme="rk4", dt=1e-3, t_final=1.0, n=64, no_noise=True, dump=True)
    (tmp / "params.json").write_text(json.dumps(ref["params"]))
    chk = _run("numpy", dt=1e-3, t_final=1.0, n=64, matrices=mats, params=tmp / "params.json", dump=True)
    check_err = float(np.max(np.abs(np.asarray(ref["rms"]) - np.asarray(chk["rms"]))))
    print(f"  max |rms_error smojax − numpy| = {check_err:.2e}", file=sys.stderr)

    print("1. throughput, RK4, dt = 1e-3, float64", file=sys.stderr)
    sj = _run("smojax", scheme="rk4", dt=1e-3, t_final=T, n=n)
    npy = _run("numpy", dt=1e-3, t_final=np_T, n=n, matrices=mats, noise=True)
    np_wall_T = npy["step_s"] * sj["steps"] + (npy["wall_s"] - npy["run_s"])  # extrapolated to T

    print("2. time-to-accuracy (no noise, see the module docstring): semi-implicit dt scan, first 64 samples, 12 s",
          file=sys.stderr)
    conv = _run("smojax", scheme="semi_implicit", dt=1e-4, t_final=12.0, n=64, no_noise=True)["median_rms"]
    scan = {}
    best = None
    for dt in (5e-3, 3e-3, 2e-3, 1e-3):
        r = _run("smojax", scheme="semi_implicit", dt=dt, t_final=12.0, n=64, no_noise=True)["median_rms"]
        scan[dt] = r
        if abs(r - conv) <= 0.1 * conv:
            best = dt
            break
    best = best or 1e-3
    semi = _run("smojax", scheme="semi_implicit", dt=best, t_final=T, n=n, no_noise=True)
    semi2 = _run("smojax", scheme="semi_implicit", dt=best, t_final=2 * T, n=n, no_noise=True)
    np_rk4_T = npy["step_s"] * int(math.ceil(T / 1e-4)) + (npy["wall_s"] - npy["run_s"])  # extrapolated

    thr = sj["sample_steps_per_s"] / npy["sample_steps_per_s"]
    tta = np_rk4_T / semi["wall_s"]
    rows = [
        ("smojax rk4 dt=1e-3", sj["sample_steps_per_s"], sj["wall_s"], sj["peak_rss_mb"], ""),
        ("numpy  rk4 dt=1e-3", npy["sample_steps_per_s"], np_wall_T, npy["peak_rss_mb"],
         f"wall extrapolated from {np_T:g} s"),
        (f"smojax semi dt={best:g}", semi["sample_steps_per_s"], semi["wall_s"], semi["peak_rss_mb"],
         f"median rms {semi['median_rms']:.4g}"),
        (f"smojax semi dt={best:g} {2 * T:g}s", semi2["sample_steps_per_s"], semi2["wall_s"], semi2["peak_rss_mb"], ""),
        ("numpy  rk4 dt=1e-4", npy["sample_steps_per_s"], np_rk4_T, npy["peak_rss_mb"], "wall extrapolated"),
    ]
    print(f"\nMC-{n}, {T:g} s, float64 ({sj['devices']} CPU devices for smojax)")
    print(f"{'run':28s} {'sample-steps/s':>15s} {'wall s':>9s} {'peak MB':>8s}  note")
    for name, rate, wall, mb, note in rows:
        print(f"{name:28s} {rate:15.3e} {wall:9.1f} {mb:8.0f}  {note}")
    print(f"converged median rms_error (semi-implicit, dt = 1e-4, 64 samples): {conv:.5g}; "
          + ", ".join(f"dt={k:g}: {v:.5g}" for k, v in scan.items()))
    print(f"throughput ratio (rk4, dt=1e-3): {thr:.2f}×   time-to-accuracy ratio: {tta:.1f}×   "
          f"peak RSS {semi['peak_rss_mb']:.0f} MB at {T:g} s, {semi2['peak_rss_mb']:.0f} MB at {2 * T:g} s "
          f"({100 * (semi2['peak_rss_mb'] / semi['peak_rss_mb'] - 1):+.1f} %)")
    summary = dict(workload=f"MC-{n}", t_final=T, throughput_ratio=thr, time_to_accuracy_ratio=tta,
                   peak_rss_mb=max(sj["peak_rss_mb"], semi["peak_rss_mb"]),
                   peak_rss_mb_20s=semi["peak_rss_mb"], peak_rss_mb_40s=semi2["peak_rss_mb"],
                   smojax_rk4_sample_steps_per_s=sj["sample_steps_per_s"],
                   numpy_rk4_sample_steps_per_s=npy["sample_steps_per_s"],
                   smojax_rk4_wall_s=sj["wall_s"], numpy_rk4_wall_s_extrapolated=np_wall_T,
                   semi_implicit_dt=best, semi_implicit_wall_s=semi["wall_s"], semi_implicit_compile_s=semi["compile_s"],
                   numpy_rk4_dt1e4_wall_s_extrapolated=np_rk4_T, converged_median_rms=conv,
                   semi_median_rms=semi["median_rms"], dt_scan={str(k): v for k, v in scan.items()},
                   check_max_abs_rms_diff=check_err, devices=sj["devices"])
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "worker":
        ap = argparse.ArgumentParser()
        ap.add_argument("kind", choices=("smojax", "numpy"))
        ap.add_argument("--scheme", default="rk4")
        ap.add_argument("--dt", type=float, required=True)
        ap.add_argument("--t-final", type=float, required=True)
        ap.add_argument("--n", type=int, required=True)
        ap.add_argument("--chunk", type=int, default=4096)  # 2048 per device: larger batches amortise per-step overhead
        ap.add_argument("--devices", type=int, default=None)
        ap.add_argument("--no-noise", action="store_true")
        ap.add_argument("--noise", action="store_true")
        ap.add_argument("--dump", action="store_true")
        ap.add_argument("--matrices")
        ap.add_argument("--params")
        a = ap.parse_args(sys.argv[2:])
        print(json.dumps(smojax_worker(a) if a.kind == "smojax" else numpy_worker(a)))
    else:
        ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
        ap.add_argument("--quick", action="store_true", help="1024 samples, 4 s: a smoke test of the script")
        main(ap.parse_args().quick)
