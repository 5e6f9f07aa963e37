"""`smojax tune`: gradients through the scan against finite differences, the results folder, and
bad [tune] tables refused before anything is written."""
import json
import os
import shutil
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
    return cfg.replace(tune=TUNE if tune_table is None else tune_table, sweep={"random": RANDOM})


@pytest.mark.slow
def test_gradient_matches_central_differences():
    cfg = _cfg({**TUNE, "chatter_limit": 20.0})  # the penalty term enters the gradient too
    exp = Experiment(cfg)
    spec = parse_tune(cfg, exp.base_params())
    study = parse_study(cfg.replace(sweep={"random": RANDOM, "n_per_point": 8}), exp.base_params())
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


@pytest.mark.slow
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


LBFGS = {**TUNE, "optimiser": "lbfgs", "steps": 2}


@pytest.fixture(scope="module")
def lbfgs_tuned(tmp_path_factory):
    """(result, folder) of an L-BFGS tuning, shared by the tests that need one."""
    out = tmp_path_factory.mktemp("lbfgs") / "t"
    return tune(_cfg(LBFGS), out, progress=False), out


@pytest.mark.slow
def test_lbfgs_descends_too(lbfgs_tuned):
    res, out = lbfgs_tuned
    path = pd.read_parquet(out / "tune.parquet")
    for _, p in path.groupby("run"):
        assert p["validation_objective"].iloc[-1] < 0.8 * p["validation_objective"].iloc[0]
    assert res["optimiser"].startswith("optax.lbfgs")


def _stop_at(run, step, how=None):
    """on_step: interrupt the tuning once (run, step) is the next to compute, i.e. after it is saved."""
    def on_step(r, k):
        if (r, k) == (run, step):
            if how is None:
                raise KeyboardInterrupt
            os.kill(os.getpid(), how)
            time.sleep(5)  # the handler raises KeyboardInterrupt here
    return on_step


def _same_tuning(a, b):
    pd.testing.assert_frame_equal(pd.read_parquet(a / "tune.parquet"), pd.read_parquet(b / "tune.parquet"),
                                  check_exact=True)
    ja, jb = (json.loads((f / "tune.json").read_text()) for f in (a, b))
    assert ja["runs"] == jb["runs"] and ja["tuned"] == jb["tuned"] and ja["best_run"] == jb["best_run"]


@pytest.mark.slow
def test_an_interrupted_lbfgs_tuning_resumes_to_the_same_result(tmp_path, capsys, lbfgs_tuned):
    """Stopped inside its second run, L-BFGS (its memory and line-search state kept) resumes to the
    bit-identical path of a tuning never stopped."""
    cfg = _cfg(LBFGS)
    with pytest.raises(KeyboardInterrupt):
        tune(cfg, tmp_path / "b", progress=False, on_step=_stop_at(1, 1), resume_command="RESUME")
    assert "before run 2 of 2, step 1 of 2; resume with:\n  RESUME" in capsys.readouterr().err
    assert not (tmp_path / "b" / "tune.json").exists() and (tmp_path / "b" / "tune-progress.npz").is_file()
    seen = []
    tune(cfg, tmp_path / "b", progress=False, resume=True, on_step=lambda r, k: seen.append((r, k)))
    assert seen == [(1, 2), (2, 0)]  # only the steps left
    _same_tuning(lbfgs_tuned[1], tmp_path / "b")


def test_resume_accepts_the_config_it_was_started_with(tmp_path):
    """The resolved config is compared as the folder keeps it: an explicit default of another law's
    parameter (observer.tau for the smooth law, as the shipped tune file has it) is the same config."""
    from smojax.study import tune_state

    cfg = _cfg(**{"observer.tau": 0.01})
    tune_state.start(tmp_path / "t", cfg)
    assert tune_state.check_folder(tmp_path / "t", cfg, resume=True, overwrite=False) is True
    with pytest.raises(ConfigError, match=r"different config \(differs in: seed\)"):
        tune_state.check_folder(tmp_path / "t", cfg.replace(seed=cfg.seed + 1), resume=True, overwrite=False)


@pytest.mark.parametrize("extra", [
    {"u_nominal": [0.1, "x"]},  # not numbers
    {"u_nominal": [0.1]},  # one value for two parameters
    {"u_nominal": [0.1, 0.2], "cases": [{"noise_seed": 1, "objective": 0.5}], "found": [{}]},  # the box key missing
    {"u_nominal": [0.1, 0.2], "cases": [], "found": []},  # no case where one is due
    {"u_nominal": [0.1, 0.2], "cases": [{"noise_seed": "1", "objective": 0.5, "k": 1.0}], "found": [{}]},
])
def test_a_robust_tunings_record_that_it_did_not_write_is_refused(tmp_path, extra):
    from types import SimpleNamespace

    from smojax.engine.store import ResultsExistError
    from smojax.study.tune import _robust_record
    from smojax.study.tune_state import Progress

    keeper = SimpleNamespace(pr=Progress(run=1, step=1, extra=extra), folder=tmp_path)
    w = SimpleNamespace(boxes=[SimpleNamespace(key="k")])
    with pytest.raises(ResultsExistError, match="tune-progress.npz is damaged .its robust tuning's record"):
        _robust_record(keeper, w, 2, (1, 1))
    good = {"u_nominal": [0.1, 0.2], "cases": [{"noise_seed": 1, "objective": 0.5, "k": 1.0}], "found": [{}]}
    assert _robust_record(SimpleNamespace(pr=Progress(extra=good), folder=tmp_path), w, 2, (1, 1))[1] == good["cases"]


@pytest.mark.slow
def test_tune_resume_through_the_cli(tmp_path, capsys, monkeypatch):
    """SIGTERM mid-tuning prints the resume command; that command, run as printed, ends with the
    uninterrupted tuning's path (Adam, its moments kept); a different config, a damaged progress
    file and a folder that is not a tune are refused in one line, exit 2."""
    import shlex
    import signal
    from functools import partial

    from smojax import cli
    from smojax.config import to_toml
    from smojax.study import tune as tune_module

    cfg = _cfg()
    f = tmp_path / "t.toml"
    f.write_text(to_toml(cfg))
    tune(cfg, tmp_path / "a", progress=False)  # the programs of test_tune_writes_its_folder_and_descends
    out = tmp_path / "b"
    with monkeypatch.context() as m:
        m.setattr(tune_module, "tune", partial(tune, on_step=_stop_at(0, 2, signal.SIGTERM)))
        assert cli.main(["tune", str(f), "--out", str(out), "--no-report"]) == 143
    err = capsys.readouterr().err
    assert err.endswith("terminated\n") and "before run 1 of 2, step 2 of 3; resume with:" in err
    again = shlex.split(err.split("resume with:\n")[1].splitlines()[0])
    assert again[again.index("tune"):] == ["tune", str(f), "--out", str(out), "--resume"]

    def refused(argv, message):
        assert cli.main(argv) == 2
        e = capsys.readouterr().err  # the design checks' warnings, then one line
        assert "Traceback" not in e and e.splitlines()[-1].startswith("error: ") and message in e.splitlines()[-1], e

    refused([*again[again.index("tune"):], "--set", "seed=7"], "was started with a different config (differs in: seed)")
    refused(["tune", str(f), "--out", str(out)], "pass --resume to finish it, --overwrite")
    refused(["report", str(out)], "is a tuning that has not finished (no tune.json yet)")
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    np.savez(bad / "tune-progress.npz", position=np.array([object()]))  # an object array: a pickle
    refused(["tune", str(f), "--out", str(bad), "--resume"], "tune-progress.npz is damaged")
    (bad / "tune-progress.npz").write_bytes(b"PK\x03\x04 not a zip")
    refused(["tune", str(f), "--out", str(bad), "--resume"], "tune-progress.npz is damaged")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    refused(["tune", str(f), "--out", str(tmp_path / "other"), "--resume"],
            "is not a tune results folder that --resume can continue (no tune-state.json)")
    assert cli.main([*again[again.index("tune"):], "--no-report"]) == 0
    _same_tuning(tmp_path / "a", out)
    ledger = [json.loads(line)["path"] for line in (out / ".smojax-files.jsonl").read_text().splitlines()]
    assert {"tune-state.json", "tune-progress.npz", "tune.json", "tune.parquet", "meta.json"} <= set(ledger)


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
