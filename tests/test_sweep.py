"""smojax sweep: determinism over chunk sizes and devices, resume after a kill or Ctrl-C, divergence,
bad study files, summary statistics. Tiny studies (1 s, a dozen samples) to keep the suite fast."""
from __future__ import annotations

import io
import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
from tables import assert_same_table
import pytest

from smojax.config import ConfigError, load
from smojax.engine.store import TIMING_KEYS, ResultsExistError
from smojax.dynamics.metrics import FLOAT_METRICS
from smojax.study.sweep import run_sweep
from smojax.study.plan import plan
from smojax.study.resume import resume_command

STUDY = textwrap.dedent('''
    name = "tiny"
    seed = 7
    [system]
    kind = "example_6_1"
    [fault]
    kind = "sin_u"
    t0 = 0.2
    [noise]
    kind = "uniform"
    amplitude = 0.001
    [solver]
    scheme = "rk4"
    dt = 2e-4
    t_final = 0.6
    [metrics]
    t_eval = 0.3
    [sweep]
    n_per_point = 3
    [sweep.grid]
    "observer.delta3" = { logspace = [0.01, 0.1, 2] }
    "observer.rho1" = [5.0, 10.0]
    [sweep.random]
    "disturbance.amplitude" = { uniform = [0.5, 1.5], relative = true }
    "disturbance.phase[0,1]" = { uniform = [0.0, 6.283] }
    "noise.amplitude" = { log_uniform = [1e-4, 1e-2] }
    "system.physical.c" = { normal = [1.0, 0.1], relative = true }
''')
N = 12  # 2 × 2 grid points × 3 draws


@pytest.fixture(scope="module")
def study_file(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("study") / "tiny.toml"
    p.write_text(STUDY)
    return p


@pytest.fixture(scope="module")
def reference(study_file, tmp_path_factory):
    """The study in one chunk of 12 (one device): the table every other layout must reproduce."""
    out = tmp_path_factory.mktemp("ref") / "out"
    t0 = time.perf_counter()
    res = run_sweep(load(study_file), out, chunk_size=N, progress=False, stream=io.StringIO())
    WALL["reference"] = time.perf_counter() - t0
    return res


WALL = {}  # seconds measured around the reference study's run_sweep call


@pytest.mark.slow
def test_table_contract(reference):
    s, m = reference.samples, reference.meta
    assert list(s.columns) == ["sample", "grid_point", "observer.delta3", "observer.rho1", "disturbance.amplitude",
                               "disturbance.phase[0,1]", "noise.amplitude", "system.physical.c", *FLOAT_METRICS,
                               "diverged"]
    assert s["sample"].tolist() == list(range(N)) and s["grid_point"].tolist() == [i // 3 for i in range(N)]
    np.testing.assert_allclose(s["observer.delta3"], np.repeat([0.01, 0.01, 0.1, 0.1], 3))
    np.testing.assert_allclose(s["observer.rho1"], np.repeat([5.0, 10.0, 5.0, 10.0], 3))
    assert s["disturbance.amplitude"].between(0.5, 1.5).all() and s["noise.amplitude"].between(1e-4, 1e-2).all()
    assert s["disturbance.amplitude"].nunique() == N  # a fresh draw per sample
    assert not s["diverged"].any() and np.isfinite(s["rms_error"]).all()
    assert m["kind"] == "sweep" and m["complete"] and m["n_samples"] == N and m["n_grid_points"] == 4
    assert m["grid"]["observer.delta3"] == pytest.approx([0.01, 0.1]) and m["grid_scale"] == {
        "observer.delta3": "log", "observer.rho1": "list"}
    assert m["m1"] == pytest.approx(15.0) and m["stability_limit"] == pytest.approx(2.7852935634, rel=1e-9) and m["gamma2"] == 1.0
    assert m["random"]["system.physical.c"] == {"normal": [1.0, 0.1], "relative": True}
    assert m == json.loads((reference.out / "meta.json").read_text())  # what it returns is what it wrote
    # the saved config is valid TOML that loads back to the same study
    again = plan(load(reference.out / "config.toml"))
    assert [d.key for d in again.study.dims] == list(s.columns[2:8])
    assert again.cfg.sweep == json.loads((reference.out / "study.json").read_text())["config"]["sweep"]


@pytest.mark.slow
def test_meta_keeps_the_step_count_and_timings(reference):
    """meta.json on disk, as benchmarks and reports read it: time steps, compile and run seconds."""
    m = json.loads((reference.out / "meta.json").read_text())
    assert set(TIMING_KEYS) <= set(m)
    assert m["steps"] == 3000 == round(m["t_final"] / m["dt"])  # 0.6 s at dt = 2e-4
    # one session computed everything; compiling and running are parts of the call's wall time
    [session] = m["sessions"]
    assert session["chunks"] == 1 and session["samples"] == N == m["samples_computed"]
    assert session["compile_seconds"] == m["compile_seconds"] and session["run_seconds"] == m["run_seconds"]
    assert 0 < m["compile_seconds"] and 0 < m["run_seconds"]
    assert m["compile_seconds"] + m["run_seconds"] <= WALL["reference"]
    assert m["samples_per_second"] == pytest.approx(N / m["run_seconds"], rel=1e-12)
    assert m["sample_steps_per_second"] == pytest.approx(N * 3000 / m["run_seconds"], rel=1e-12)


def _quantile(v, q):
    """The q-quantile by linear interpolation between order statistics (position (n − 1)q, NumPy's
    and pandas' default rule), worked out here from the sorted values."""
    v = np.sort(v)
    h = (len(v) - 1) * q
    lo = int(np.floor(h))
    return v[lo] + (h - lo) * (v[min(lo + 1, len(v) - 1)] - v[lo])


def _summary_by_hand(s: pd.DataFrame) -> dict:
    """{grid_point: {column: value}}: n_samples, diverged_fraction and, over the non-diverged finite
    values of each metric, mean, std (ddof 1), p5, p50, p95."""
    out = {}
    for g, rows in s.groupby("grid_point"):
        r = {"n_samples": len(rows), "diverged_fraction": float(np.count_nonzero(rows["diverged"])) / len(rows)}
        for m in FLOAT_METRICS:
            v = rows.loc[~rows["diverged"], m].to_numpy(np.float64)
            v = v[np.isfinite(v)]
            mean = v.sum() / len(v)
            r.update({f"{m}_mean": mean, f"{m}_std": np.sqrt(((v - mean) ** 2).sum() / (len(v) - 1)),
                      **{f"{m}_p{k}": _quantile(v, k / 100) for k in (5, 50, 95)}})
        out[g] = r
    return out


def _assert_summary_by_hand(summ: pd.DataFrame, samples: pd.DataFrame):
    want = _summary_by_hand(samples)
    assert summ["grid_point"].tolist() == sorted(want)
    for _, r in summ.iterrows():
        w = want[r["grid_point"]]
        assert r["n_samples"] == w["n_samples"] and r["diverged_fraction"] == w["diverged_fraction"]
        for k, v in w.items():
            np.testing.assert_allclose(r[k], v, rtol=1e-12, err_msg=k)


def test_quantile_rule_by_hand():
    v = np.array([3.0, 1.0, 2.0])  # sorted 1, 2, 3: positions 0.1, 1, 1.9
    assert [_quantile(v, q) for q in (0.05, 0.5, 0.95)] == pytest.approx([1.1, 2.0, 2.9], rel=1e-15)


@pytest.mark.slow
def test_summary_matches_samples(reference):
    s, summ = reference.samples, pd.read_csv(reference.out / "summary.csv")
    assert list(summ.columns[:5]) == ["grid_point", "observer.delta3", "observer.rho1", "n_samples",
                                      "diverged_fraction"]
    np.testing.assert_allclose(summ["observer.delta3"], [0.01, 0.01, 0.1, 0.1])
    np.testing.assert_allclose(summ["observer.rho1"], [5.0, 10.0, 5.0, 10.0])
    _assert_summary_by_hand(summ, s)


@pytest.mark.slow
def test_same_rows_whatever_the_chunk_size(study_file, reference, tmp_path):
    res = run_sweep(load(study_file), tmp_path / "c5", chunk_size=5, progress=False, stream=io.StringIO())
    assert res.meta["n_chunks"] == 3 and len(list((tmp_path / "c5" / "chunks").glob("chunk_*.parquet"))) == 3
    assert_same_table(res.samples, reference.samples)


DRIVER = textwrap.dedent('''
    import sys, time
    import jax
    jax.config.update("jax_num_cpu_devices", int(sys.argv[3]))
    from smojax.config import load
    from smojax.study.sweep import run_sweep
    pause = float(sys.argv[4])
    run_sweep(load(sys.argv[1]), sys.argv[2], chunk_size=int(sys.argv[5]), progress=False,
              on_chunk=lambda c: time.sleep(pause))
''')


def _driver(study_file, out, devices, pause, chunk):
    return subprocess.Popen([sys.executable, "-c", DRIVER, str(study_file), str(out), str(devices), str(pause),
                             str(chunk)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


@pytest.mark.slow
def test_same_rows_on_two_devices(study_file, reference, tmp_path):
    proc = _driver(study_file, tmp_path / "d2", devices=2, pause=0, chunk=5)
    log = proc.communicate(timeout=240)[0].decode()
    assert proc.returncode == 0, log
    meta = json.loads((tmp_path / "d2" / "meta.json").read_text())
    assert len(meta["devices"]) == 2
    assert_same_table(pd.read_parquet(tmp_path / "d2" / "samples.parquet"), reference.samples)


@pytest.mark.slow
def test_resume_after_kill(study_file, reference, tmp_path):
    out = tmp_path / "killed"
    proc = _driver(study_file, out, devices=1, pause=30, chunk=4)  # 3 chunks; it sleeps after each
    first = out / "chunks" / "chunk_00000.parquet"
    deadline = time.time() + 240
    while not first.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert first.exists(), proc.stdout.read().decode()
    assert not (out / "samples.parquet").exists()
    done = sorted(p.name for p in (out / "chunks").glob("chunk_*.parquet"))
    assert done == ["chunk_00000.parquet"]
    # a different config is refused; the same one finishes with the identical table
    with pytest.raises(ConfigError, match="different config.*observer.rho2"):
        run_sweep(load(study_file, ["observer.rho2=11.0"]), out, resume=True, progress=False)
    err = io.StringIO()
    res = run_sweep(load(study_file), out, resume=True, progress=False, stream=err)
    assert res.meta["complete"] and res.meta["chunks_done"] == 3 and len(res.meta["sessions"]) == 2
    assert res.meta["sessions"][-1]["chunks"] == 2  # only the missing chunks were computed
    assert_same_table(res.samples, reference.samples)
    assert_same_table(pd.read_parquet(out / "samples.parquet"), reference.samples)


@pytest.mark.slow
def test_ctrl_c_stops_cleanly_and_resumes(study_file, reference, tmp_path):
    out = tmp_path / "ctrl_c"

    def interrupt(c):
        raise KeyboardInterrupt

    err = io.StringIO()
    with pytest.raises(KeyboardInterrupt):
        run_sweep(load(study_file), out, chunk_size=N // 2, progress=False, on_chunk=interrupt, stream=err)
    assert "resume with" in err.getvalue() and "--resume" in err.getvalue()
    meta = json.loads((out / "meta.json").read_text())
    assert meta["complete"] is False and meta["chunks_done"] == 1
    with pytest.raises(ResultsExistError):  # never silently into a non-empty folder
        run_sweep(load(study_file), out, progress=False)
    res = run_sweep(load(study_file), out, resume=True, progress=False, stream=io.StringIO())
    assert res.meta["chunk_size"] == N // 2  # taken from the saved study
    assert_same_table(res.samples, reference.samples)


@pytest.mark.slow
def test_diverging_samples_are_flagged_and_the_rest_finish(tmp_path):
    cfg = load(None, {"system.kind": "example_6_1", "fault.kind": "exp_sin", "fault.frequency": 10.0, "fault.t0": 0.0,
                      "solver.scheme": "euler", "solver.dt": 1e-3, "solver.t_final": 0.5,
                      "observer.delta3": 0.1, "observer.delta4": 1.0,
                      "sweep.grid": {"fault.growth": [0.0, 400.0, 1.0]}})
    res = run_sweep(cfg, tmp_path / "div", progress=False, stream=io.StringIO())
    s = res.samples
    assert s["diverged"].tolist() == [False, True, False]
    assert s.loc[1, list(FLOAT_METRICS)].isna().all() and np.isfinite(s.loc[[0, 2], "rms_error"]).all()
    assert res.summary["diverged_fraction"].tolist() == [0.0, 1.0, 0.0] and res.meta["n_diverged"] == 1
    assert np.isnan(res.summary.loc[1, "rms_error_mean"])
    for g in (0, 2):  # one sample per point: every statistic but the std is its value
        for stat in ("mean", "p5", "p50", "p95"):
            assert res.summary.loc[g, f"rms_error_{stat}"] == s.loc[g, "rms_error"]
    assert res.summary["n_samples"].tolist() == [1, 1, 1] and res.summary["rms_error_std"].isna().all()  # ddof 1


@pytest.mark.slow
def test_report_rebuilds_the_sweeps_summary(reference, tmp_path):
    """The report and the sweep use one summary: rebuilt by the report from the chunk files of a
    folder without samples.parquet and summary.csv, it is the summary.csv the sweep wrote."""
    import shutil

    from smojax.report.folder import read_folder
    from smojax.report.sweep import sweep_tables

    out = tmp_path / "bare"
    shutil.copytree(reference.out, out)
    (out / "summary.csv").unlink()
    (out / "samples.parquet").unlink()
    _, summary, grid_keys = sweep_tables(read_folder(out))
    assert grid_keys == ["observer.delta3", "observer.rho1"]
    pd.testing.assert_frame_equal(summary, reference.summary, check_exact=True)
    _assert_summary_by_hand(summary, reference.samples)
    written = pd.read_csv(reference.out / "summary.csv")
    assert list(written.columns) == list(summary.columns)
    pd.testing.assert_frame_equal(written, summary, check_exact=False, rtol=1e-15, atol=0)


def test_resume_command():
    assert resume_command(Path("results/x")) == "smojax sweep CONFIG --out results/x --resume"
    assert (resume_command(Path("my results"), "s.toml", ["observer.rho1=3", "name=a b"])
            == "smojax sweep s.toml --set observer.rho1=3 --set 'name=a b' --out 'my results' --resume")


BAD = [
    ({"grid": {"observer.delta33": [0.1]}}, "unknown key 'observer.delta33'; did you mean 'observer.delta3'"),
    ({"grid": {"observer.delta3": {"logspace": [0.0, 0.3, 4]}}}, "end values"),
    ({"grid": {"observer.delta3": {"linspace": [-0.1, 0.3, 4]}}}, "must be > 0"),
    ({"grid": {"observer.rho1": {"linspace": [1, 2, 2.5]}}}, "positive integer"),
    ({"random": {"observer.rho1": {"uniform": [5.0, 2.0]}}}, "low < high"),
    ({"random": {"observer.rho1": {"normal": [10.0, 1.0]}}}, "normal distribution cannot"),
    ({"random": {"observer.rho1": {"unifrom": [1.0, 2.0]}}}, "did you mean 'uniform'"),
    ({"grid": {"observer.rho1": {"uniform": [1.0, 2.0]}}}, "belongs in [sweep.random]"),
    ({"grid": {"solver.scheme": ["rk4", "euler"]}}, "is static"),
    ({"grid": {"observer.L1": [1.0]}}, "is static"),
    ({"grid": {"disturbance.amplitude[0,2]": [1.0]}}, "outside 'disturbance.amplitude' of shape [1, 2]"),
    ({"random": {"system.physical.k": {"uniform": [0.9, 1.1]}}}, "unknown physical parameter"),
    ({"random": {"noise.amplitude": {"uniform": [0.0, 0.1]}}}, "noise.kind = 'none'"),
    ({"grid": {"solver.dt": [1e-3, 2.0]}}, "≥ solver.t_final"),
    ({"grid": {"observer.rho1": [1.0]}, "random": {"observer.rho1": {"uniform": [1.0, 2.0]}}}, "both a grid"),
    ({"grid": {"disturbance.phase": [1.0], "disturbance.phase[0,0]": [1.0]}}, "same parameter twice"),
    ({"grid": {"observer.rho1": [1.0]}, "n_per_point": 4}, "[sweep.random] is empty"),
    ({"grid": {"observer.rho1": [1.0]}, "n_per_pont": 4}, "did you mean 'sweep.n_per_point'"),
    ({"grid": {"observer.rho1": [1.0]}, "dtype": "float16"}, "float64, float32"),
    ({}, "no [sweep] section"),
]


@pytest.mark.parametrize("sweep,message", BAD, ids=[m for _, m in BAD])
def test_bad_study_files_are_rejected_clearly(sweep, message):
    cfg = load(None, {"system.kind": "example_6_1", "solver.t_final": 1.0,
                      **{f"sweep.{k}": v for k, v in sweep.items()}})
    with pytest.raises(ConfigError) as exc:
        plan(cfg)
    assert message in str(exc.value)


@pytest.mark.slow
def test_nested_tables_and_float32(tmp_path):
    """`observer.rho1 = [...]` as TOML dotted keys means the same as the quoted key; float32 on request."""
    f = tmp_path / "s.toml"
    f.write_text('[system]\nkind = "example_6_2"\n[solver]\nscheme = "euler"\ndt = 1e-3\nt_final = 0.3\n'
                 '[sweep.grid]\nobserver.rho1 = [8.0]\n[sweep.random]\nsystem.physical.k = '
                 '{ uniform = [0.9, 1.1], relative = true }\n[sweep]\nn_per_point = 2\n')
    res = run_sweep(load(f), tmp_path / "o", dtype="float32", progress=False, stream=io.StringIO())
    assert res.meta["dtype"] == "float32" and list(res.samples.columns[2:4]) == ["observer.rho1", "system.physical.k"]
    assert np.isfinite(res.samples["rms_error"]).all()
    for m in FLOAT_METRICS:  # computed in float32: every metric is a float32 number, reach_time may be NaN
        v = res.samples[m].to_numpy(np.float64)
        np.testing.assert_array_equal(v.astype(np.float32).astype(np.float64), v, err_msg=m)
