"""A run figure's axes are placed (`plots.fit`) where matplotlib's constrained layout puts them."""
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest

from smojax.report import plots


@pytest.fixture(scope="module")
def trace():
    t = np.linspace(0.0, 3.0, 300)
    cols = {"t": t, "fault": np.where(t >= 1, np.sin(t), 0.0), "sigma1": 1e-3 * np.sin(40 * t)}
    cols["fault_hat"] = cols["fault"] + 0.01 * np.sin(30 * t)
    for i in (1, 2):
        cols[f"x{i}"] = 1e3 * np.cos(i * t)  # wide tick labels: a left margin of its own
        cols[f"x{i}_hat"] = cols[f"x{i}"] + 20 * np.exp(-t)
    return pd.DataFrame(cols)


@pytest.mark.parametrize("name", ["state_x1.png", "fault_error.png", "sigma1.png"])
def test_fit_places_the_axes_as_constrained_layout(trace, tmp_path, monkeypatch, name):
    kw = dict(window=(1.5, 3.0), names=("position", "speed"), units=("m", "m/s"))
    fig = plots._run_canvas()
    plots.run_figure(fig, name, trace, tmp_path, 1e-3, "title", **kw)
    fitted = fig.axes[0].get_position().bounds
    monkeypatch.setattr(plots, "fit", lambda fig: None)  # (a placed axes is out of constrained layout)
    ref = plt.figure(figsize=plots.FIGSIZE, dpi=plots.DPI, layout="constrained")
    plots.run_figure(ref, name, trace, tmp_path, 1e-3, "title", **kw)
    expected = ref.axes[0].get_position().bounds
    plt.close(fig), plt.close(ref)
    width, height = plots.FIGSIZE[0] * plots.DPI, plots.FIGSIZE[1] * plots.DPI
    px = [abs(a - b) * s for a, b, s in zip(fitted, expected, (width, height, width, height))]
    assert max(px) < 0.5, (name, px)


def test_a_figure_is_the_same_bytes_whatever_was_drawn_before(trace, tmp_path):
    """The place `fit` finds depends on the figure alone, not on the figure this process drew last:
    a report's PNGs are the same whether this process or a figure worker (`pool`) draws them."""
    kw = dict(window=(1.5, 3.0), names=("position", "speed"), units=("m", "m/s"))
    drawn = []
    for before in (None, "state_x1.png", "fault_error.png"):
        out = tmp_path / str(before)
        out.mkdir()
        fig = plots._run_canvas()
        if before is not None:
            plots.run_figure(fig, before, trace, out, 1e-3, "title", **kw)
        plots.run_figure(fig, "sigma1.png", trace, out, 1e-3, "title", **kw)
        plt.close(fig)
        drawn.append((out / "sigma1.png").read_bytes())
    assert drawn[0] == drawn[1] == drawn[2]
