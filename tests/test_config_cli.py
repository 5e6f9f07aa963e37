"""Experiment files, --set overrides, `smojax run` end to end, and bad input that writes nothing."""
import json
import time
import tomllib

import numpy as np
import pandas as pd
import pytest

from smojax import ConfigError, load_config
from smojax.dynamics import metrics
from smojax.cli import main

EX61 = "experiments/paper/ex61_fault1.toml"
FAST = ["--set", "solver.t_final=1.0", "--set", "metrics.t_eval=0.5", "--set", "metrics.t_end=1.0"]


def test_set_overrides_dotted_keys():
    cfg = load_config(EX61, ["observer.delta3=0.1", "solver.scheme=\"rk4\"", "solver.dt=1e-4",
                             "noise.kind=uniform", "disturbance.amplitude=[[2.0, 0.5]]",
                             "system.physical.a=0.3"])
    assert cfg.observer.delta3 == 0.1
    assert cfg.solver.scheme == "rk4" and cfg.solver.dt == 1e-4
    assert cfg.noise.kind == "uniform"  # a bare word is read as a string
    assert cfg.disturbance.amplitude == [[2.0, 0.5]]
    assert cfg.system.physical == {"a": 0.3}
    assert cfg.observer.rho1 == 10.0  # untouched keys keep the file's value


def test_paper_defaults_fill_a_minimal_file(tmp_path):
    f = tmp_path / "mini.toml"
    f.write_text('[system]\nkind = "example_6_2"\n')
    cfg = load_config(f)
    assert cfg.name == "mini"
    assert cfg.observer.rho2 == 25.0 and cfg.plant.x0 == [-5.0, -8.5, 3.0, 6.0]


@pytest.mark.parametrize("override, message", [
    ("observer.delta_3=0.1", "did you mean 'observer.delta3'"),
    ("solver.shceme=\"rk4\"", "did you mean 'solver.scheme'"),
    ("obsrver.rho1=3", "did you mean 'observer.rho1'"),
    ("observer.rho1=\"big\"", "'observer.rho1' must be a float"),
    ("solver.dt=0", "'solver.dt' = 0.0 must be > 0"),
    ("solver.dt=-1e-3", "must be > 0"),
    ("observer.delta3=0", "'observer.delta3' = 0.0 must be > 0"),
    ("observer.delta4=-0.1", "'observer.delta4' = -0.1 must be > 0"),
    ("solver.scheme=\"leapfrog\"", "is not one of 'semi_implicit', 'imex3', 'rk4', 'heun', 'euler'"),
    ("plant.x0=[1, 2]", None),  # caught when the system is built (n = 3)
])
def test_bad_values_are_named(override, message):
    if message is None:
        from smojax import Experiment

        with pytest.raises(ConfigError, match="plant.x0 must have n = 3 entries"):
            Experiment(load_config(EX61, [override])).design
        return
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_config(EX61, [override])


def _custom(tmp_path, D, C, A=None):
    A = A or [[-1, 1, 0], [0, -2, 1], [1, 0, -3]]
    f = tmp_path / "bad.toml"
    f.write_text(f"""
[system]
kind = "custom"
A = {A}
B = [[1], [0], [0]]
C = {C}
D = {D}
E = [1, 1, 1]
[plant]
x0 = [0, 0, 0]
[observer]
L1 = [[1], [1]]
L2 = [[1]]
F1 = [[1]]
F2 = [[1]]
xhat0 = [0, 0, 0]
[solver]
t_final = 1.0
""")
    return f


@pytest.mark.parametrize("D, C, A, message", [
    ("[[0], [0], [1]]", "[[1, 0, 0], [0, 1, 0]]", None, r"Assumption 2.1 fails: rank\(CD\) = 0 but rank\(D\) = 1"),
    ("[[1, 1], [0, 0], [0, 0]]", "[[1, 0, 0], [0, 1, 0]]", None, "n > p > q"),
    ("[[0], [0], [1]]", "[[0, 1, 0], [0, 0, 1]]", "[[-1, 0, 0], [0, -2, 0], [0, 0, -3]]",
     r"Assumption 4.1 fails: \(Ā11, C̄11\) is not observable"),
])
def test_bad_systems_fail_before_anything_is_written(tmp_path, capsys, D, C, A, message):
    out = tmp_path / "out"
    rc = main(["run", str(_custom(tmp_path, D, C, A)), "--out", str(out), "--force"])
    assert rc == 2
    err = capsys.readouterr().err
    import re

    assert re.search(message, err), err
    assert not out.exists()


def test_rank_deficient_D_names_assumption_2_1(tmp_path, capsys):
    f = tmp_path / "rank.toml"
    f.write_text("""
[system]
kind = "custom"
A = [[-1, 0, 0, 0], [0, -2, 0, 0], [0, 0, -3, 0], [0, 0, 0, -4]]
B = [[1], [0], [0], [0]]
C = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]
D = [[1, 2], [0, 0], [1, 2], [0, 0]]
E = [1, 1, 1, 1]
[plant]
x0 = [0, 0, 0, 0]
[observer]
L1 = [[1], [1]]
L2 = [[1, 0], [0, 1]]
F1 = [[1]]
F2 = [[1, 1]]
xhat0 = [0, 0, 0, 0]
[disturbance]
amplitude = [[0.0], [0.0]]
frequency = [[0.0], [0.0]]
""")
    assert main(["run", str(f), "--out", str(tmp_path / "o"), "--force"]) == 2
    assert "Assumption 2.1 fails: D is not of full column rank" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_unknown_key_in_file_writes_nothing(tmp_path, capsys):
    f = tmp_path / "typo.toml"
    f.write_text(open(EX61).read().replace("[metrics]", "[metrics]\nt_evl = 3.0"))
    assert main(["run", str(f), "--out", str(tmp_path / "o")]) == 2
    assert "unknown config key 'metrics.t_evl'; did you mean 'metrics.t_eval'?" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_run_writes_the_results_folder_and_never_overwrites(tmp_path, capsys):
    out = tmp_path / "run"
    t0 = time.perf_counter()
    assert main(["run", EX61, "--out", str(out), *FAST, "--set", "observer.delta3=0.02"]) == 0
    wall = time.perf_counter() - t0
    for f in ("config.toml", "meta.json", "metrics.json", "trace.parquet", "fault.png", "sigma1.png"):
        assert (out / f).is_file(), f
    cfg = tomllib.loads((out / "config.toml").read_text())
    assert cfg["observer"]["delta3"] == 0.02 and cfg["solver"]["t_final"] == 1.0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["kind"] == "run" and meta["seed"] == 0
    assert meta["steps"] == 1000 == round(cfg["solver"]["t_final"] / cfg["solver"]["dt"])  # 1 s at dt = 1e-3
    # compiling and simulating are parts of the command's wall time
    assert 0 < meta["compile_seconds"] and 0 < meta["run_seconds"]
    assert meta["compile_seconds"] + meta["run_seconds"] <= wall
    df = pd.read_parquet(out / "trace.parquet")
    assert {"t", "fault", "fault_hat", "x1", "x1_hat", "z3", "z3_hat", "sigma1"} <= set(df.columns)
    assert np.isclose(df.t.iloc[-1], 0.99)
    m = json.loads((out / "metrics.json").read_text())
    assert tuple(m) == metrics.NAMES
    # the resolved config reproduces the run
    before = (out / "metrics.json").read_text()
    capsys.readouterr()
    assert main(["run", EX61, "--out", str(out), *FAST]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (out / "metrics.json").read_text() == before
    assert main(["run", str(out / "config.toml"), "--out", str(tmp_path / "again")]) == 0
    assert json.loads((tmp_path / "again" / "metrics.json").read_text()) == m
    assert main(["run", EX61, "--out", str(out), *FAST, "--overwrite"]) == 0
