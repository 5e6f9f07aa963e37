"""The report's figure workers (`smojax.report.pool`) draw the same PNGs, byte for byte, as this process."""
import numpy as np
import pandas as pd
import pytest

from smojax.report import plots, pool


def _trace(n=300):
    t = np.linspace(0.0, 3.0, n)
    cols = {"t": t, "fault": np.where(t >= 1, np.sin(t), 0.0), "sigma1": 1e-3 * np.sin(40 * t)}
    cols["fault_hat"] = cols["fault"] + 0.01 * np.sin(30 * t)
    for i in (1, 2):
        cols[f"x{i}"] = np.cos(i * t)
        cols[f"x{i}_hat"] = np.cos(i * t) + 0.02 * np.exp(-t)
    return pd.DataFrame(cols)


@pytest.mark.slow
def test_workers_draw_the_same_pngs(tmp_path, monkeypatch):
    df = _trace()
    kw = dict(band=1e-3, title="pool", t0=1.0, window=(1.5, 3.0), names=("a", "b"), units=("m", ""))
    here = plots.run_figures(df, tmp_path / "here", **kw)
    monkeypatch.setenv(pool.ENV, "2")
    assert pool.start(pool.RUN, plots.warm_up)
    try:
        there = plots.run_figures(df, tmp_path / "there", **kw)
    finally:
        pool.stop()
    assert here == there == plots.run_figure_names(df)
    for name in here:
        assert (tmp_path / "here" / name).read_bytes() == (tmp_path / "there" / name).read_bytes(), name


def test_no_workers_unless_asked(monkeypatch):
    monkeypatch.delenv(pool.ENV, raising=False)
    assert pool.workers() == 0 and not pool.start()
    for value in ("0", "1", "two"):
        monkeypatch.setenv(pool.ENV, value)
        assert pool.workers() < 2 and not pool.start()
    assert pool.submit(sum, [1, 2]).result() == 3  # drawn here
