"""`smojax tune`: gradients through the scan against finite differences, the results folder, and
bad [tune] tables refused before anything is written."""
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from smojax import SCHEMES, ButcherTableau, ConfigError, Experiment, Scheme, load_config
from smojax.cli import main
from smojax.config.study import parse_study
from smojax.report.dispatch import make_report
from smojax.study.tune import Objective, parse_tune, tune

EX61 = "experiments/paper/ex61_fault1.toml"
SHORT = {"solver.t_final": 0.6, "metrics.t_eval": 0.3, "metrics.t_end": 0.6, "fault.t0": 0.1,
         "noise.kind": "uniform", "noise.amplitude": 1e-3, "noise.sample_period": 1e-3, "name": "t"}
TUNE = {"train": 4, "validate": 4, "steps": 3, "learning_rate": 0.2,
        "params": {"observer.delta3": {"bounds": [1e-3, 1.0], "start": 0.01},
                   "observer.rho1": {"bounds": [2.0, 40.0], "scale": "log", "start": [10.0, 4.0]}}}
RANDOM = {"disturbance.phase[0,1]": {"uniform": [0.0, 6.283185307179586]}}


def _cfg(tune_table=None, **over):
    cfg = load_config(EX61, {**SHORT, **over})
    return dict(cfg, tune=TUNE if tune_table is None else tune_table, sweep={"random": RANDOM})


def test_gradient_matches_central_differences():
    cfg = _cfg({**TUNE, "chatter_limit": 20.0})  # the penalty term enters the gradient too
    exp = Experiment(cfg)
    spec = parse_tune(cfg, exp.base_params())
    study = parse_study(dict(cfg, sweep={"random": RANDOM, "n_per_point": 8}), exp.base_params())
    obj = Objective(exp, study, spec)
    idx = jnp.arange(4)
    loss = jax.jit(obj._loss)
    for x in ([0.05, 10.0], [0.3, 4.0]):
        u = jnp.asarray([p.to_u(v) for p, v in zip(spec.params, x)])
        j, g = obj.loss_and_grad(u, idx)
        h = 1e-4
        fd = [(loss(u.at[k].add(h), idx) - loss(u.at[k].add(-h), idx)) / (2 * h) for k in range(2)]
        np.testing.assert_allclose(np.asarray(g), np.asarray(fd), rtol=2e-3, atol=1e-9)
        assert np.all(np.asarray(g) != 0)


def test_tune_writes_its_folder_and_descends(tmp_path, capsys):
    t0 = time.perf_counter()
    res = tune(_cfg(), tmp_path / "t", progress=False, finish=make_report)
    wall = time.perf_counter() - t0
    path = pd.read_parquet(tmp_path / "t" / "tune.parquet")
    assert sorted(path["run"].unique()) == [0, 1] and path["step"].max() == 3
    for _, p in path.groupby("run"):
        assert p["train_objective"].iloc[-1] < p["train_objective"].iloc[0]
    saved = json.loads((tmp_path / "t" / "tune.json").read_text())
    assert set(saved["tuned"]) == {"observer.delta3", "observer.rho1"} and len(saved["runs"]) == 2
    assert all(1e-3 < r["tuned"]["observer.delta3"] < 1.0 for r in saved["runs"])
    md = (tmp_path / "t" / "report.md").read_text()
    assert "```toml\n[observer]\ndelta3 = " in md and (tmp_path / "t" / "tune_descent.png").is_file()
    assert res["tuned"] == saved["tuned"]
    meta = json.loads((tmp_path / "t" / "meta.json").read_text())
    assert meta["steps"] == 600 == round(SHORT["solver.t_final"] / 1e-3)  # 0.6 s at dt = 1e-3
    # compiling and the descent are parts of the call's wall time; no map here, so the run is the descent
    assert 0 < meta["compile_seconds"] and 0 < meta["run_seconds"]
    assert meta["compile_seconds"] + meta["run_seconds"] <= wall
    assert meta["run_seconds"] == pytest.approx(max(res["tune_seconds"] - res["compile_seconds"], 0.0), rel=1e-12)

    # `smojax report` redraws a tune folder as a tune report (its kind is recorded), never as a run's
    out = tmp_path / "t"
    (out / "report.md").unlink()
    assert main(["report", str(out)]) == 0
    again = (out / "report.md").read_text()
    assert again.startswith("# Tune") and "```toml\n[observer]\ndelta3 = " in again and "(not recorded)" not in again
    # a damaged tune.json: refused with exit 2, the report left byte for byte as it was
    before = {f.name: f.read_bytes() for f in out.iterdir() if f.is_file()}
    (out / "tune.json").write_text('{"tuned": ')
    assert main(["report", str(out)]) == 2
    assert "tune.json or tune.parquet cannot be read" in capsys.readouterr().err
    assert {f.name: f.read_bytes() for f in out.iterdir() if f.is_file() and f.name != "tune.json"} == \
        {k: v for k, v in before.items() if k != "tune.json"}


def test_lbfgs_descends_too(tmp_path):
    res = tune(_cfg({**TUNE, "optimiser": "lbfgs", "steps": 2}), tmp_path / "t", progress=False)
    path = pd.read_parquet(tmp_path / "t" / "tune.parquet")
    for _, p in path.groupby("run"):
        assert p["validation_objective"].iloc[-1] < 0.8 * p["validation_objective"].iloc[0]
    assert res["optimiser"].startswith("optax.lbfgs")


@pytest.mark.parametrize("table,message", [
    ({**TUNE, "params": {"observer.L1": {"bounds": [0.0, 1.0]}}}, "'observer.L1' cannot be tuned"),
    ({**TUNE, "params": {"solver.dt": {"bounds": [1e-4, 1e-3]}}}, "'solver.dt' cannot be tuned"),
    ({**TUNE, "params": {"observer.delta3": {"bounds": [0.02, 1.0], "start": 0.01}}}, "outside its bounds"),
    ({**TUNE, "params": {"observer.delta3": {"bounds": [1.0, 0.1]}}}, "low < high"),
    ({**TUNE, "params": {"observer.k1": {"bounds": [1.0, 10.0], "start": 2.0}}}, "tune its elements"),
    ({**TUNE, "objective": "max_error"}, "is not one of rms_error, state_rms_error"),
    ({**TUNE, "stpes": 3}, "did you mean 'tune.steps'"),
])
def test_bad_tune_tables_are_refused(tmp_path, table, message):
    with pytest.raises(ConfigError) as exc:
        tune(_cfg(table), tmp_path / "t", progress=False)
    assert message in str(exc.value)
    assert not (tmp_path / "t").exists()


def test_a_scheme_without_gradients_is_refused(tmp_path, capsys):
    SCHEMES.register(Scheme("test_nograd", ButcherTableau(c=(0.0,), a=((),), b=(1.0,)), order=1, differentiable=False))
    try:
        f = tmp_path / "t.toml"
        f.write_text('[solver]\nscheme = "test_nograd"\ndt = 1e-4\nt_final = 0.2\n[tune.params."observer.delta3"]\n'
                     'bounds = [1e-3, 1.0]\n')
        assert main(["tune", str(f), "--out", str(tmp_path / "o")]) == 2
        assert "has no differentiable step" in capsys.readouterr().err and not (tmp_path / "o").exists()
    finally:
        SCHEMES.unregister("test_nograd")
