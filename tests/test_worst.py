"""`smojax worst`: bad [worst] tables refused with nothing written, and a linear plant whose worst
disturbance amplitude and phase follow by hand, found by the gradient search within 1 %."""
from __future__ import annotations

import io
import json
import math

import numpy as np
import pandas as pd
import pytest

from smojax.cli import main
from smojax.config import load
from smojax.report.dispatch import make_report
from smojax.study.worst import worst

# Example 6.1 with a = b = c = 0 (f = 0: the plant is linear), started at rest with the observer on it,
# no fault and no input, and the saturation law with δ far above every |σ| (the injection is the
# linear −ρσ/δ): the estimation error z − ẑ is a linear function of the disturbance
# d = 4f·sin(5t + φ), so that over W
#     state_rms_error(f, φ)² = (4f)²·[cos φ, sin φ] G [cos φ, sin φ]ᵀ
# for one 2 × 2 Gram matrix G of the responses to sin 5t and cos 5t. The worst case is then f at its
# upper bound and φ along G's principal eigenvector (φ* or φ* + π: e and −e have the same RMS),
# worth f_max·4·√λ_max(G).
LINEAR = """
name = "linear_worst"
seed = 0
[system]
kind = "example_6_1"
physical = { a = 0.0, b = 0.0, c = 0.0 }
[plant]
x0 = [0.0, 0.0, 0.0]
[observer]
injection = "saturation"
delta3 = 10.0
delta4 = 10.0
xhat0 = [0.0, 0.0, 0.0]
[input]
amplitude = 0.0
[fault]
kind = "none"
[disturbance]
amplitude = [[4.0, 0.0]]
frequency = [[5.0, 50.0]]
phase = [[0.0, 0.0]]
[solver]
dt = 2e-3
t_final = 0.2
[output]
record_dt = 0.01
[sweep.random]
"disturbance.amplitude[0,0]" = { uniform = [0.5, 1.5], relative = true }
"disturbance.phase[0,0]" = { uniform = [0.0, 6.283185307179586] }
[worst]
metric = "state_rms_error"
budget = 600
starts = 4
seed = 1
restarts = 0
learning_rate = 0.1
"""


def _write(tmp_path, text, name="w.toml"):
    f = tmp_path / name
    f.write_text(text)
    return f


@pytest.fixture(scope="module")
def linear_folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("worst")
    out = d / "out"
    # the workflow itself (the CLI's design checks are the design tests'), then the worst report alone
    worst(load(str(_write(d, LINEAR))), out, progress=False)
    make_report(out)
    return out


@pytest.mark.slow  # compiles the simulation's gradient (tens of seconds of CPU)
def test_worst_case_of_a_linear_plant_is_found_within_one_percent(linear_folder):
    res = json.loads((linear_folder / "worst.json").read_text())
    rows = pd.read_parquet(linear_folder / "worst.parquet")
    rnd = rows[rows["method"] == "random"]
    f, phi = rnd["disturbance.amplitude[0,0]"].to_numpy(), rnd["disturbance.phase[0,0]"].to_numpy()
    # G from the random draws by least squares on the hand-derived form; its residual says the form holds
    X = (4 * f)[:, None] ** 2 * np.stack([np.cos(phi) ** 2, 2 * np.sin(phi) * np.cos(phi), np.sin(phi) ** 2], 1)
    y = rnd["state_rms_error"].to_numpy() ** 2
    (p, q, r), *_ = np.linalg.lstsq(X, y, rcond=None)
    assert np.max(np.abs(X @ [p, q, r] - y)) < 1e-9 * y.max()
    lam, vec = np.linalg.eigh([[p, q], [q, r]])
    best = 1.5 * 4 * math.sqrt(lam[-1])
    phase = math.atan2(vec[1, -1], vec[0, -1]) % math.pi
    w = res["worst"]
    assert w["objective"] == pytest.approx(best, rel=1e-2) and w["objective"] <= best * (1 + 1e-9)
    assert w["values"]["disturbance.amplitude[0,0]"] == pytest.approx(1.5, rel=1e-2)
    assert abs((w["values"]["disturbance.phase[0,0]"] - phase + math.pi / 2) % math.pi - math.pi / 2) < 0.01 * 2 * math.pi
    assert res["random_search"]["simulations"] == 600 and res["simulations"] <= 600 + 1e-9
    assert res["random_search"]["worst"]["objective"] <= w["objective"]


@pytest.mark.slow  # compiles the simulation's gradient (tens of seconds of CPU)
def test_worst_folder_holds_the_contract_and_the_worst_case_as_a_run(linear_folder):
    res = json.loads((linear_folder / "worst.json").read_text())
    assert {"metric", "simulations", "worst", "random_search"} <= set(res)
    assert res["metric"] == "state_rms_error" and set(res["worst"]) >= {"values", "metrics"}
    assert set(res["random_search"]["worst"]) >= {"values", "metrics"}
    assert len(res["paths"]) == 4 and all(len(p["objective"]) >= 2 for p in res["paths"])
    run = json.loads((linear_folder / "worst" / "metrics.json").read_text())
    assert run["state_rms_error"] == pytest.approx(res["worst"]["metrics"]["state_rms_error"], rel=1e-10)
    assert run["convergence"]["state_rms_error"] < 0.1
    assert (linear_folder / "worst" / "trace.parquet").is_file()
    assert (linear_folder / "report.md").read_text().startswith("# Worst case")
    assert res["bounds"]["worst"]["(4.12) ρ1 > γ2"]["status"] == "holds"


@pytest.mark.parametrize("edit, message", [
    (('"disturbance.amplitude[0,0]" = { uniform = [0.5, 1.5], relative = true }',
      '"disturbance.amplitude[0,0]" = { uniform = [1.1, 1.5], relative = true }'), "excludes the factor 1"),
    (('[worst]', '"solver.t_final" = { uniform = [0.1, 0.2] }\n[worst]'), "static"),
    (('[worst]', '"observer.delta3" = { uniform = [5.0, 20.0] }\n[tune.params."observer.delta3"]\n'
                 'bounds = [1.0, 100.0]\n[worst]'), "is searched and 'observer.delta3' is tuned"),
    (("budget = 600", "budget = 0"), "'worst.budget' = 0 must be a positive integer"),
])
def test_bad_worst_tables_are_refused_with_nothing_written(tmp_path, capsys, edit, message):
    out = tmp_path / "out"
    assert main(["worst", str(_write(tmp_path, LINEAR.replace(*edit))), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and "Traceback" not in err, err
    assert not out.exists()


@pytest.mark.slow  # compiles the simulation's gradient (tens of seconds of CPU)
def test_cma_es_finds_the_same_worst_case(linear_folder, tmp_path):
    """The derivative-free fallback (CMA-ES) on the same linear plant reaches the gradient search's worst case."""
    res = worst(load(str(_write(tmp_path, LINEAR)), ["worst.method=cma", "worst.budget=200"]), None, progress=False)
    found = json.loads((linear_folder / "worst.json").read_text())["worst"]["objective"]
    assert res["method"] == "cma" and res["simulations"] <= 200
    assert res["worst"]["objective"] == pytest.approx(found, rel=1e-2)


@pytest.mark.slow  # compiles the search and two tuning objectives
def test_robust_tuning_reports_both_designs_at_their_typical_and_held_out_worst_case(tmp_path):
    from smojax.study.tune import tune

    text = LINEAR.replace("budget = 600", "budget = 64") + """
[tune]
objective = "worst"
worst_rounds = 2
steps = 2
train = 2
validate = 4
[tune.params."observer.rho1"]
bounds = [2.0, 40.0]
start = 10.0
"""
    cfg = load(str(_write(tmp_path, text)), ["worst.method=cma"])  # a fixed budget: two runs agree (below)
    res = tune(cfg, tmp_path / "out", progress=False)
    rb = res["robust"]
    assert len(rb["rounds"]) == 2 and rb["held_out_seed"] != 1
    for d in rb["designs"].values():
        assert 2.0 < d["params"]["observer.rho1"] < 40.0 and d["worst"] > 0 and d["typical"] > 0
    assert res["tuned"] == rb["designs"]["robust"]["params"]
    assert (tmp_path / "out" / "tune.json").is_file()

    # interrupted once round 2's worst case is found (saved), resumed: round 2 is not searched again
    # and the tuning ends bit for bit where the uninterrupted one did (CMA-ES spends a fixed budget; the
    # gradient search's ascent is as long as its measured cost allows, so two runs of it may differ)
    saved = []

    def stop(run, step):
        saved.append((run, step))
        if len(saved) == 9:  # (0, 1…4) the nominal descent, (1, 0) twice, (1, 1), (1, 2), then (1, 2) found
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        tune(cfg, tmp_path / "again", progress=False, on_step=stop, stream=io.StringIO())
    assert saved[-2:] == [(1, 2), (1, 2)]
    saved.clear()
    again = tune(cfg, tmp_path / "again", progress=False, resume=True, on_step=lambda r, k: saved.append((r, k)))
    assert saved == [(1, 3), (1, 4)]
    assert again["robust"] == res["robust"] and again["tuned"] == res["tuned"] and again["runs"] == res["runs"]
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "again" / "tune.parquet"),
                                  pd.read_parquet(tmp_path / "out" / "tune.parquet"), check_exact=True)
