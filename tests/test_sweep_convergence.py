"""`[sweep] convergence`: a seeded subset of a study's samples rerun at dt/2 and dt/4, the verdict per
grid point in summary.csv, hatched in the report's heatmaps. One tiny study (Example 6.1, 0.6 s,
8 samples): RK4 at dt = 1e-3 is past its stability limit (dt·ρ₁m₁/δ₃ = 15 > 2.785: numerical
chattering), at dt = 1e-4 it is well inside it."""
from __future__ import annotations

import io
import shutil
import types

import numpy as np
import pandas as pd
import pytest

from smojax.config import ConfigError, load
from smojax.config.convergence import ConvergenceSpec
from smojax.study.convergence import CHECKED
from smojax.study import convergence
from smojax.engine import store as results
from smojax.study import sweep_convergence as sc
from smojax.study.sweep import run_sweep
from smojax.study.plan import plan
from tables import RTOL

EX61 = "experiments/paper/ex61_fault1.toml"
BASE = {"solver.scheme": "rk4", "solver.t_final": 0.6, "metrics.t_eval": 0.3, "metrics.t_end": 0.6,
        "fault.t0": 0.2, "name": "conv", "seed": 3}
SWEEP = {"sweep.n_per_point": 4, "sweep.convergence": {"fraction": 0.5},
         "sweep.grid": {"solver.dt": [1e-3, 1e-4]},
         "sweep.random": {"disturbance.phase[0,1]": {"uniform": [0.0, 6.283]}}}


def _cfg(**over):
    return load(EX61, {**BASE, **SWEEP, **over})


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("conv") / "out"
    err = io.StringIO()
    res = run_sweep(_cfg(), out, progress=True, stream=err)
    return res, err.getvalue()


@pytest.mark.slow
def test_verdict_per_grid_point(study):
    res, log = study
    s = res.summary
    assert s["solver.dt"].tolist() == [1e-3, 1e-4]
    assert s["converged"].tolist() == [False, True] and s["convergence_samples"].tolist() == [2, 2]
    assert list(s.columns[-len(sc.verdict_columns()):]) == sc.verdict_columns()
    assert (s.loc[0, [m + "_change" for m in CHECKED]] > 0.5).all()    # the integrator's chattering
    assert (s.loc[1, [m + "_change" for m in CHECKED]] < 1e-3).all()   # RK4 well inside its limit
    written = pd.read_csv(res.out / "summary.csv")
    assert written["converged"].tolist() == [False, True]
    pd.testing.assert_frame_equal(written, s, check_exact=False, rtol=1e-12)
    m = res.meta["convergence"]
    assert (m["fraction"], m["tolerance"], m["seed"], m["per_point"], m["n_samples"]) == (0.5, 0.1, 3, 2, 4)
    assert m["steps"] == [1e-3, 5e-4, 2.5e-4] and m["factors"] == [1, 2, 4] and m["checked"] == list(CHECKED)
    assert m["n_converged"] == 1 and m["n_grid_points"] == 2 and m["samples_computed"] == 8
    assert "convergence: 1 of 2 grid points converged" in log and "1 is integrator-limited" in log
    again = plan(load(res.out / "config.toml"))  # the saved config holds the table, options filled in
    assert again.cfg.sweep["convergence"] == {"fraction": 0.5, "tolerance": 0.1, "seed": 3}


@pytest.mark.slow
def test_rerun_samples_are_the_studys_samples(study):
    """The per-sample rows: a seeded subset, each grid point's own; at dt they are the study's rows,
    and rerun through the convergence runner at the unrefined step they are computed again."""
    res, _ = study
    conv = pd.read_parquet(res.out / sc.TABLE)
    p = plan(_cfg())
    assert conv["sample"].tolist() == convergence.subset(p.convergence, p.study).tolist()
    assert conv.groupby("grid_point").size().tolist() == [2, 2]
    assert (conv["sample"] // 4 == conv["grid_point"]).all()
    rows = res.samples.set_index("sample").loc[conv["sample"]]
    for m in CHECKED:
        np.testing.assert_array_equal(conv[m + "_dt"], rows[m])
    fine = pd.read_parquet(results.convergence_chunk_path(res.out, 2, 0))  # the same draws, the step halved
    np.testing.assert_array_equal(fine["disturbance.phase[0,1]"], rows["disturbance.phase[0,1]"])
    np.testing.assert_array_equal(fine["solver.dt"], rows["solver.dt"] / 2)
    np.testing.assert_array_equal(conv["rms_error_dt2"], fine["rms_error"])
    from smojax.engine.runner import ChunkRunner
    from smojax.study.chunks import chunk_frame

    rp, run = sc.runner(p, 1, len(conv))
    metrics, cols = ChunkRunner.result(run.submit(conv["sample"].to_numpy()))
    same = chunk_frame(rp.study, conv["sample"].to_numpy(), cols, metrics)
    want = rows.reset_index()[same.columns]
    pd.testing.assert_frame_equal(same[["sample", "grid_point", "solver.dt", "disturbance.phase[0,1]", "diverged"]],
                                  want[["sample", "grid_point", "solver.dt", "disturbance.phase[0,1]", "diverged"]],
                                  check_exact=True)
    pd.testing.assert_frame_equal(same[list(CHECKED)], want[list(CHECKED)], check_exact=False, rtol=RTOL, atol=0)


@pytest.mark.slow
def test_report_hatches_the_integrator_limited_cells(study, tmp_path):
    from matplotlib.patches import Rectangle

    from smojax.report import sweep_plots
    from smojax.report.dispatch import make_report

    res, _ = study
    out = tmp_path / "r"
    shutil.copytree(res.out, out)
    make_report(out)
    md = (out / "report.md").read_text()
    headline = md.split("\n> ", 1)[1].split("\n", 1)[0]
    assert "**Convergence**: 1 of 2 grid points is converged" in headline and "integrator-limited" in headline
    assert "### Convergence check" in md and "does not match" not in md
    pd.testing.assert_frame_equal(pd.read_csv(out / "summary.csv"), pd.read_csv(res.out / "summary.csv"))
    fig, _ = sweep_plots.heatmap_figure(res.summary, "solver.dt", None, "rms_error_p50", scales={"solver.dt": "list"},
                                        converged="converged", tolerance=0.1)
    ax = fig.axes[0]
    cells = [q for q in ax.patches if isinstance(q, Rectangle) and q.get_hatch()]
    assert [q.get_hatch() for q in cells] == ["///"]
    x0, x1 = cells[0].get_x(), cells[0].get_x() + cells[0].get_width()
    assert x0 < 1e-3 < x1 and not x0 < 1e-4 < x1  # the dt = 1e-3 cell, not the other
    labels = [t.get_text() for lg in fig.legends for t in lg.get_texts()]
    assert "integrator-limited (changes > 10 % at dt/2)" in labels
    fig, _ = sweep_plots.heatmap_figure(res.summary, "solver.dt", None, "rms_error_p50", scales={"solver.dt": "list"})
    assert not [q for q in fig.axes[0].patches if q.get_hatch()]  # without the verdict: as before


@pytest.mark.slow
def test_resume_reuses_the_reruns_and_redoes_a_lost_one(study, tmp_path):
    res, _ = study
    out = tmp_path / "resumed"
    shutil.copytree(res.out, out)
    again = run_sweep(_cfg(), out, resume=True, progress=False, stream=io.StringIO())
    assert len(again.meta["sessions"]) == 1  # a finished study: nothing computed, reruns included
    pd.testing.assert_frame_equal(again.summary, res.summary)
    results.convergence_chunk_path(out, 4, 0).unlink()
    (out / sc.TABLE).unlink()
    again = run_sweep(_cfg(), out, resume=True, progress=False, stream=io.StringIO())
    last = again.meta["sessions"][-1]
    assert last["chunks"] == 0 and last["convergence"]["samples"] == 4  # only the lost dt/4 batch
    pd.testing.assert_frame_equal(pd.read_parquet(out / sc.TABLE), pd.read_parquet(res.out / sc.TABLE),
                                  check_exact=False, rtol=RTOL)
    pd.testing.assert_frame_equal(again.summary, res.summary, check_exact=False, rtol=RTOL)
    with pytest.raises(ConfigError, match="different config.*sweep.convergence"):
        run_sweep(_cfg(**{"sweep.convergence": {"fraction": 0.25}}), out, resume=True, progress=False)


def test_subset_is_seeded_per_grid_point():
    study = lambda n_gp, n: types.SimpleNamespace(n_grid_points=n_gp, n_per_point=n)  # noqa: E731
    spec = ConvergenceSpec(fraction=0.05, tolerance=0.1, seed=1)
    s = convergence.subset(spec, study(5, 64))
    assert len(s) == 5 * 4 and np.array_equal(s, np.sort(s))  # ceil(0.05 × 64) = 4 per grid point
    assert (np.bincount(s // 64) == 4).all()
    assert np.array_equal(convergence.subset(spec, study(2, 64)), s[:8])  # a grid point's subset: not the grid's size
    assert not np.array_equal(convergence.subset(ConvergenceSpec(0.05, 0.1, 2), study(5, 64)), s)
    assert len(convergence.subset(ConvergenceSpec(0.01, 0.1, 1), study(3, 7))) == 3  # at least one per grid point
    assert len(convergence.subset(ConvergenceSpec(0.1, 0.1, 1), study(1, 30))) == 3  # 0.1 × 30 is 3, not 4


@pytest.mark.parametrize("conv,message", [
    (0.05, "must be a table"),
    ({"tolerance": 0.1}, "needs fraction"),
    ({"fraction": 0.0}, "in (0, 1]"),
    ({"fraction": 1.5}, "in (0, 1]"),
    ({"fraction": 0.1, "tolerance": 0}, "must be a number > 0"),
    ({"fraction": 0.1, "seed": 1.5}, "must be an integer"),
    ({"fractoin": 0.1}, "did you mean 'sweep.convergence.fraction'"),
])
def test_bad_tables_are_refused(conv, message):
    with pytest.raises(ConfigError) as exc:
        plan(_cfg(**{"sweep.convergence": conv}))
    assert message in str(exc.value)


def test_noise_drawn_every_step_is_refused_before_anything_runs(tmp_path):
    noise = {"noise.kind": "uniform", "noise.amplitude": 1e-3}
    with pytest.raises(ConfigError, match="noise held over a sensor period: noise.sample_period = 0 < dt"):
        run_sweep(_cfg(**noise), tmp_path / "n", progress=False)
    assert not (tmp_path / "n").exists()
    with pytest.raises(ConfigError, match="sample_period = 0.0005 < dt = 0.001"):  # held, but shorter than dt
        plan(_cfg(**noise, **{"noise.sample_period": 5e-4}))
    assert plan(_cfg(**noise, **{"noise.sample_period": 1e-3})).convergence.fraction == 0.5
    assert plan(_cfg(**{"noise.kind": "uniform", "noise.amplitude": 0.0})).convergence is not None


def test_a_study_without_the_key_is_as_before():
    cfg = _cfg()
    cfg = cfg.replace(sweep={k: v for k, v in cfg.sweep.items() if k != "convergence"})
    p = plan(cfg)
    assert p.convergence is None and "convergence" not in p.cfg.sweep


@pytest.mark.slow
def test_law_comparison_checks_each_law(tmp_path):
    """Each law's study reruns its own subset; the comparison's summary and report carry the verdicts."""
    from smojax.config.compare import COMPARE_KEY
    from smojax.study.compare import run_compare
    from smojax.report.dispatch import make_report

    cfg = load(EX61, {**BASE, "solver.dt": 2e-4, "solver.t_final": 0.4, "metrics.t_end": 0.4, "sweep.n_per_point": 2,
                      "sweep.convergence": {"fraction": 0.5},
                      "sweep.compare": {COMPARE_KEY: ["smooth", "saturation"]},
                      "sweep.law": {"smooth": {"grid": {"observer.delta3": [0.01, 1.0]}}},
                      "sweep.random": {"disturbance.phase[0,1]": {"uniform": [0.0, 6.283]}}})
    res = run_compare(cfg, tmp_path / "c", progress=False, stream=io.StringIO())
    s = res.summary
    assert s.groupby(COMPARE_KEY, sort=False)["converged"].apply(list).to_dict() == {
        "smooth": [False, True], "saturation": [False]}  # δ₃ = 0.01 at dt = 2e-4: dt·ρ₁m₁/δ₃ = 3 > 2.785
    assert (tmp_path / "c" / "laws" / "smooth" / sc.TABLE).is_file()
    assert res.meta["laws"]["smooth"]["convergence"]["n_converged"] == 1
    make_report(tmp_path / "c")
    md = (tmp_path / "c" / "report.md").read_text()
    assert "**Convergence**" in md and "1 of 3 grid points converged" in md
