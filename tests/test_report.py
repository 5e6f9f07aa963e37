"""smojax report: sweep and run reports, on synthetic sweep folders and one real short run."""
from __future__ import annotations

import json
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from smojax.config.study import grid_table
from smojax.study.analysis import fmt, best_settings, binned_summary, default_chatter_limit, summarize
from smojax.report.dispatch import make_report
from smojax.report.folder import read_folder
from smojax.report.sweep import SWEEP_FIGURES
from smojax.report.sweep_plots import pareto_mask

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
GRID = {"observer.delta3": [0.001, 0.01, 0.1, 1.0], "observer.rho1": [1.0, 10.0, 100.0],
        "noise.amplitude": [0.0, 0.01]}
SCALE = {"observer.delta3": "log", "observer.rho1": "log", "noise.amplitude": "list"}
N_PER = 5


def _samples(seed=0) -> pd.DataFrame:
    """Synthetic rows that behave like a study: error grows with δ₃ and noise, chatter falls with δ₃,
    small δ₃ with large ρ₁ diverges (the explicit-stability corner), ρ₁ below γ₂ = 2 is imprecise."""
    rng = np.random.default_rng(seed)
    mesh = pd.MultiIndex.from_product(GRID.values(), names=GRID.keys()).to_frame(index=False)
    rows = []
    for gp, p in mesh.iterrows():
        d3, r1, na = p["observer.delta3"], p["observer.rho1"], p["noise.amplitude"]
        for j in range(N_PER):
            s = gp * N_PER + j
            e = (d3 / r1 + 0.02 * (r1 < 2) + 3 * na / d3 ** 0.5) * rng.lognormal(0, 0.3)
            ch = (0.1 / d3 + 50 * na / d3) * rng.lognormal(0, 0.3)
            bad = bool(d3 <= 0.001 and r1 >= 100 and j < 3)
            m = dict(rms_error=e, max_error=3 * e, chatter_tv=ch, fault_tv=rng.uniform(0.9, 1.1), reach_time=rng.uniform(0, 1),
                     state_rms_error=e / 2)
            if bad:
                m = {k: np.nan for k in m}
            rows.append({"sample": s, "grid_point": gp, **p.to_dict(),
                         "disturbance.amplitude[0,0]": rng.uniform(3, 5), **m, "diverged": bad})
    df = pd.DataFrame(rows)
    df["sample"] = df["sample"].astype(int)
    df["grid_point"] = df["grid_point"].astype(int)
    return df


def _meta(n_chunks=6, chunks_done=6, complete=True, **over) -> dict:
    n_gp = int(np.prod([len(v) for v in GRID.values()]))
    meta = dict(kind="sweep", name="synthetic", seed=7, scheme="rk4", dt=1e-4, t_final=5.0, dtype="float64",
                devices=["cpu:0"], n_samples=n_gp * N_PER, n_grid_points=n_gp, n_per_point=N_PER,
                chunk_size=n_gp * N_PER // n_chunks, n_chunks=n_chunks, chunks_done=chunks_done,
                compile_seconds=1.5, run_seconds=3.25, samples_per_second=36.9, grid=GRID, grid_scale=SCALE,
                random={"disturbance.amplitude[0,0]": {"uniform": [3.0, 5.0]}}, m1=15.0, stability_limit=2.785,
                gamma2=2.0, complete=complete, smojax="0.1.0", jax="0.10.2")
    meta.update(over)
    return meta


CONFIG = """name = "synthetic"
description = "a synthetic study for the report tests"
seed = 7
[system]
kind = "example_6_1"
[observer]
rho1 = 10.0
rho2 = 10.0
delta3 = 0.01
delta4 = 0.1
injection = "smooth"
[solver]
scheme = "rk4"
dt = 1e-4
t_final = 5.0
[metrics]
t_eval = 1.0
[sweep]
n_per_point = 5
"""


def _write_sweep(out: Path, *, complete=True, meta=None) -> pd.DataFrame:
    out.mkdir(parents=True)
    samples = _samples()
    (out / "config.toml").write_text(CONFIG)
    if complete:
        samples.to_parquet(out / "samples.parquet", index=False)
        summarize(samples, grid_table(GRID)).to_csv(out / "summary.csv", index=False)
        (out / "meta.json").write_text(json.dumps(meta or _meta()))
    else:  # interrupted after 4 of 6 chunks
        (out / "chunks").mkdir()
        size = len(samples) // 6
        for c in range(4):
            samples.iloc[c * size:(c + 1) * size].to_parquet(out / "chunks" / f"chunk_{c:05d}.parquet", index=False)
        (out / "meta.json").write_text(json.dumps(meta or _meta(chunks_done=4, complete=False)))
    return samples


class _Images(HTMLParser):
    def __init__(self):
        super().__init__()
        self.srcs, self.tags = [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        if tag == "img":
            self.srcs.append(dict(attrs)["src"])


def _check_png(path: Path):
    import matplotlib.image as mpimg

    assert path.read_bytes()[:8] == PNG_SIGNATURE, path
    img = mpimg.imread(path)
    assert img.ndim == 3 and min(img.shape[:2]) > 100, (path, img.shape)
    flat = img[..., :3].reshape(-1, 3)
    assert flat.std(axis=0).max() > 0.02, f"{path.name} is a flat colour"
    assert len(np.unique(flat.round(2), axis=0)) > 8, f"{path.name} has hardly any content"


def _check_html(path: Path, figures: list[str]):
    text = path.read_text()
    p = _Images()
    p.feed(text)
    p.close()
    assert {"html", "head", "body", "h1", "h2", "p", "figure"} <= set(p.tags)
    assert len(p.srcs) == len(figures)
    assert all(s.startswith("data:image/png;base64,") for s in p.srcs)
    assert not re.search(r'src="(?!data:)', text), "html must not link files"


def _md_figures(md: str) -> list[str]:
    return re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", md)


@pytest.mark.slow
def test_sweep_report(tmp_path):
    out = tmp_path / "sweep"
    _write_sweep(out)
    html_path = make_report(out)
    assert html_path == out / "report.html"
    md = (out / "report.md").read_text()
    figs = _md_figures(md)
    assert set(figs) == set(SWEEP_FIGURES)
    for name in figs:
        _check_png(out / name)
    _check_html(html_path, figs)
    # the answer first, then the findings, then the set-up in a collapsible block
    assert md.index("> **Best setting per noise level**") < md.index("## Findings") < md.index("<details>") \
        < md.index("## Study")
    assert "**Where it breaks**" in md
    assert "none qualifies" not in md  # every row meets the limit: the fallback sentence is not printed
    for needle in ("observer.delta3", "120 = 24 grid points × 5", "Seed**: 7", "jax 0.10.2", "compile 1.5 s",
                   "Example 6.1"):
        assert needle in md, needle
    assert "What is missing" not in md
    # the paper's condition and the explicit scheme's limit are drawn and said
    assert "ρ₁ = γ₂ = 2" in md and "rk4 stability limit dt·ρ₁m₁/δ₃ = 2.785" in md
    # the best-setting table matches summary.csv
    summary = pd.read_csv(out / "summary.csv")
    best = pd.read_csv(out / "best_settings.csv")
    assert list(best["noise.amplitude"]) == [0.0, 0.01]
    limit = default_chatter_limit(summary)
    np.testing.assert_allclose(best["chatter_limit"], limit)
    np.testing.assert_allclose(limit, summary["chatter_tv_p50"].median())
    assert best["meets_limit"].all()
    for _, row in best.iterrows():
        cand = summary[(summary["noise.amplitude"] == row["noise.amplitude"])
                       & (summary["chatter_tv_p50"] <= limit) & (summary["diverged_fraction"] == 0)]
        if row["meets_limit"]:
            expect = cand.loc[cand["rms_error_p50"].idxmin()]
            assert int(row["grid_point"]) == int(expect["grid_point"])
            np.testing.assert_allclose(row["rms_error_p50"], expect["rms_error_p50"])
            assert (f"| {row['noise.amplitude']:.3g} | {fmt(row['observer.delta3'])} | "
                    f"{fmt(row['observer.rho1'])} | {fmt(row['rms_error_p50'])} [") in md  # with its interval
        else:
            assert cand.empty


@pytest.mark.slow
def test_chatter_limit_at_report_time(tmp_path, capsys):
    from smojax.cli import main

    out = tmp_path / "sweep"
    _write_sweep(out)
    assert main(["report", str(out), "--chatter-limit", "1e-9"]) == 0
    md = (out / "report.md").read_text()
    assert "chatter_tv ≤ 1e-09 /s" in md and "none qualifies" in md
    assert not pd.read_csv(out / "best_settings.csv")["meets_limit"].any()
    assert main(["report", str(out), "--chatter-limit", "-1"]) == 2
    assert "--chatter-limit -1.0: must be a number > 0" in capsys.readouterr().err


def test_best_settings_limit_and_fallback():
    summary = summarize(_samples(), grid_table(GRID))
    tight = best_settings(summary, list(GRID), chatter_limit=1e-9)
    assert not tight["meets_limit"].any()  # nothing qualifies: the lowest-chatter point per noise level
    for _, row in tight.iterrows():
        part = summary[summary["noise.amplitude"] == row["noise.amplitude"]]
        assert row["chatter_tv_p50"] == part["chatter_tv_p50"].min()
    loose = best_settings(summary, list(GRID), chatter_limit=np.inf)
    ok = summary[summary["diverged_fraction"] == 0]
    assert set(loose["grid_point"]) == {int(ok.loc[g["rms_error_p50"].idxmin(), "grid_point"])
                                        for _, g in ok.groupby("noise.amplitude")}


def test_best_setting_per_random_noise_level():
    """Noise drawn per sample (not a grid dimension): the table has one row per noise tercile."""
    s = _samples().drop(columns="noise.amplitude")
    s["grid_point"] = s["grid_point"] // 2  # fold the noise dimension of the grid away
    s["noise.amplitude"] = np.random.default_rng(1).uniform(0, 0.01, len(s))
    grid = ["observer.delta3", "observer.rho1"]
    levels = binned_summary(s, grid_table({k: GRID[k] for k in grid}))
    assert levels["noise.amplitude"].nunique() == 3 and "noise.amplitude range" in levels
    best = best_settings(levels, grid, chatter_limit=np.inf, groups=["noise.amplitude"])
    assert len(best) == 3 and best["meets_limit"].all()
    for _, row in best.iterrows():
        lv = levels[(levels["noise.amplitude"] == row["noise.amplitude"]) & (levels["diverged_fraction"] == 0)]
        assert row["rms_error_p50"] == lv["rms_error_p50"].min()


def test_summarise_and_pareto():
    s = _samples()
    summ = summarize(s, grid_table(GRID))
    assert len(summ) == 24 and (summ["n_samples"] == N_PER).all()
    gp = summ.set_index("grid_point")
    part = s[s["grid_point"] == 5]
    np.testing.assert_allclose(gp.loc[5, "rms_error_p50"], part["rms_error"].median())
    bad = summ[summ["diverged_fraction"] > 0]
    assert len(bad) == 2 and np.allclose(bad["diverged_fraction"], 3 / N_PER)
    m = pareto_mask([1, 2, 3, 2, np.nan], [3, 2, 1, 3, 0])
    assert m.tolist() == [True, True, True, False, False]


def test_one_summary_keeps_every_grid_point(tmp_path):
    """The one summary (the sweep's summary.csv, the report's): every grid point of the study, an
    empty one with n_samples 0 and NaN statistics, std with ddof 1 (NaN for a single sample)."""
    import smojax.report.sweep
    import smojax.study.sweep
    from smojax.study.analysis import INTERVALS, STATS
    from smojax.dynamics.metrics import FLOAT_METRICS

    assert smojax.study.sweep.summarize is smojax.report.sweep.summarize is summarize
    s = _samples()
    s = s[(s["grid_point"] != 3) & ((s["grid_point"] != 7) | (s["sample"] == 7 * N_PER))]
    summ = summarize(s, grid_table(GRID))
    own = ["grid_point", *GRID, "n_samples", "diverged_fraction", *(f"{m}_{k}" for m in FLOAT_METRICS for k in STATS)]
    assert list(summ.columns) == [*own, *(f"{m}_{k}_{e}" for m in FLOAT_METRICS for k in INTERVALS for e in ("lo", "hi")),
                                  "p_diverged", "p_diverged_lo", "p_diverged_hi"]  # the intervals after the statistics
    assert summ["grid_point"].tolist() == list(range(24))
    for k, v in grid_table(GRID).items():
        np.testing.assert_array_equal(summ[k], v)
    empty, single = summ.loc[3], summ.loc[7]
    assert empty["n_samples"] == 0 and summ.loc[3, "diverged_fraction":].isna().all()
    one = s[s["grid_point"] == 7].iloc[0]
    assert single["n_samples"] == 1 and single["diverged_fraction"] == 0
    for m in FLOAT_METRICS:
        assert np.isnan(single[f"{m}_std"])
        assert single[f"{m}_mean"] == single[f"{m}_p5"] == single[f"{m}_p50"] == single[f"{m}_p95"] == one[m]
    for g, rows in s.groupby("grid_point"):  # std with ddof 1 over the non-diverged samples, by hand
        if g != 7:
            v = rows.loc[~rows["diverged"].astype(bool), "rms_error"].to_numpy(np.float64)
            want = np.sqrt(((v - v.mean()) ** 2).sum() / (len(v) - 1))
            assert want > 0 and summ.loc[g, "rms_error_std"] == pytest.approx(want, rel=1e-12), g
    # the report of an interrupted study (rows for 16 of 24 grid points) keeps the other 8, empty
    out = tmp_path / "partial"
    _write_sweep(out, complete=False)
    _, rebuilt, keys = smojax.report.sweep.sweep_tables(read_folder(out))
    assert keys == list(GRID) and len(rebuilt) == 24 and (rebuilt["n_samples"] == 0).sum() == 8


@pytest.mark.slow
def test_partial_sweep_says_what_is_missing(tmp_path):
    out = tmp_path / "partial"
    _write_sweep(out, complete=False, meta={k: v for k, v in _meta(chunks_done=4, complete=False).items()
                                            if k not in ("gamma2", "samples_per_second")})
    make_report(out)
    md = (out / "report.md").read_text()
    assert "incomplete" in md and "4 of 6" in md
    assert "samples.parquet" in md and "summary.csv: computed here" in md
    assert "meta.json lacks: samples_per_second, gamma2" in md
    assert "γ₂ (the fault bound) is not known" in md
    figs = _md_figures(md)
    assert "heatmap_rms_error.png" in figs and "tradeoff.png" in figs
    for name in figs:
        _check_png(out / name)
    _check_html(out / "report.html", figs)


@pytest.mark.slow
def test_sweep_without_meta_or_summary(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    import smojax.report.sweep

    def no_render(fig, path, **kw):  # the drawing itself is tested above; here only what is said
        plt.close(fig)
        Path(path).write_bytes(PNG_SIGNATURE)

    monkeypatch.setattr(smojax.report.sweep, "save_png", no_render)
    out = tmp_path / "bare"
    out.mkdir()
    _samples().to_parquet(out / "samples.parquet", index=False)
    make_report(out)
    md = (out / "report.md").read_text()
    assert "meta.json" in md and "config.toml" in md and "summary.csv: computed here" in md
    assert "heatmap_rms_error.png" in _md_figures(md)  # grid dimensions found from the sample rows


def test_not_a_results_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        make_report(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("hello")
    with pytest.raises(FileNotFoundError, match="not a smojax results folder"):
        make_report(tmp_path / "empty")
    with pytest.raises(ValueError, match="not a results folder"):
        make_report(tmp_path / "empty" / "notes.txt")


def test_a_kind_without_a_renderer_is_refused_and_nothing_written(tmp_path):
    out = tmp_path / "odd"
    out.mkdir()
    (out / ".smojax.json").write_text(json.dumps({"format": 1, "kind": "mystery", "files": ["meta.json"]}))
    (out / "meta.json").write_text(json.dumps({"kind": "mystery", "smojax": "0"}))
    with pytest.raises(ValueError, match="kind 'mystery', which has no report.*known kinds: run, sweep, compare, tune"):
        make_report(out)
    assert sorted(p.name for p in out.iterdir()) == [".smojax.json", "meta.json"]


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    from smojax.config import load
    from smojax.study.run import run

    out = tmp_path_factory.mktemp("run") / "ex61"
    cfg = load(Path(__file__).parents[1] / "experiments/paper/ex61_fault1.toml",
               ["solver.t_final=2", "metrics.t_eval=1", "metrics.t_end=2"])
    run(cfg, out)
    return out


@pytest.mark.slow
def test_run_report(run_folder):
    html_path = make_report(run_folder)
    md = (run_folder / "report.md").read_text()
    figs = _md_figures(md)
    assert figs == ["state_x1.png", "state_x2.png", "state_x3.png", "state_error_x1.png", "state_error_x2.png",
                    "state_error_x3.png", "fault.png", "fault_error.png", "sigma1.png"]
    for name in figs:
        _check_png(run_folder / name)
    _check_html(html_path, figs)
    assert md.index("## Study") < md.index("## Findings")
    assert "rms_error" in md and "Example 6.1" in md and "semi_implicit" in md
    assert "What is missing" not in md
    total = sum(p.stat().st_size for p in run_folder.iterdir() if p.name != "trace.parquet")
    assert total < 400_000, f"run report folder is {total} bytes without its trace"


@pytest.mark.slow
def test_run_report_without_trace(run_folder, tmp_path):
    import shutil

    out = tmp_path / "notrace"
    shutil.copytree(run_folder, out)
    (out / "trace.parquet").unlink()
    for p in out.glob("*.png"):
        p.unlink()
    make_report(out)
    md = (out / "report.md").read_text()
    assert "What is missing" in md and "trace.parquet" in md and "rms_error" in md
    assert _md_figures(md) == []
    assert read_folder(out).kind == "run"
