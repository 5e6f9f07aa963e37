"""Figures of a single run, like the paper's Figures 1–14.

Each `plot_*` function takes a trace DataFrame (the columns of `trace.parquet`: t, fault, fault_hat,
sigma1, x1..xn, x1_hat..xn_hat, …), draws on `ax=` (a new figure when None) and returns the figure.
`run_figures` writes the whole set as small PNGs (see `save_png`). Headless: the Agg backend.
"""
from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

FIGSIZE = (6.4, 2.5)
DPI = 90
# zlib level of the PNGs: 6 encodes a run's nine figures in 0.12 s of CPU against 0.28 s for
# `optimize=True` (level 9), for 6 % more bytes (124 against 117 KiB), measured on Example 6.1's run figures
PNG_LEVEL = 6
PAD = 3 / 72  # inches around the axes' decorations: constrained layout's w_pad and h_pad
TRUE = dict(color="0.15", lw=1.1, ls="-")      # the paper: solid for the true signal …
ESTIMATE = dict(color="tab:red", lw=1.3, ls=":")  # … dotted for its estimate
ERROR = dict(color="tab:blue", lw=0.9)

plt.rcParams.update({"font.size": 8, "axes.titlesize": 9, "axes.labelsize": 8, "legend.fontsize": 7,
                     "axes.grid": True, "grid.alpha": 0.3, "grid.linewidth": 0.5})


def _ax(ax, figsize=FIGSIZE):
    if ax is None:
        fig, ax = plt.subplots(figsize=figsize, constrained_layout=True)
    return ax.figure, ax


def save_png(fig, path, dpi: int = DPI, colors: int = 256, close: bool = True) -> Path:
    """Save `fig` as a compact PNG (`path` a path or a binary file object): rendered at `dpi`, reduced
    to a `colors`-entry palette, optimised.

    Line plots and heatmaps lose nothing visible in the palette and come out 2–4× smaller, which keeps
    report folders small enough for git. Closes the figure unless `close` is False (to draw it again).
    """
    from PIL import Image

    if not hasattr(path, "write"):  # a path, not a file object
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="rgba", dpi=dpi, facecolor="white")  # the pixels, not a PNG to decode again
    size = fig.canvas.renderer.width, fig.canvas.renderer.height  # those of the renderer just used
    if close:
        plt.close(fig)
    im = Image.frombuffer("RGBA", size, buf.getbuffer(), "raw", "RGBA", 0, 1)
    im = im.convert("RGB").quantize(colors=colors, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    im.save(path, format="PNG", compress_level=PNG_LEVEL)
    return path


def _state_label(i, names=None, units=None, sym=None):
    """'$x_i$ (name) [unit]': the plant's name and unit of state i where it gives them."""
    sym = sym or f"$x_{{{i}}}$"
    name = f" ({names[i - 1]})" if names and len(names) >= i else ""
    unit = f" [{units[i - 1]}]" if units and len(units) >= i and units[i - 1] else ""
    return sym + name + unit


def _shade_window(ax, window):
    if window is not None:
        ax.axvspan(*window, color="tab:orange", alpha=0.08, lw=0, label="metric window W")


def plot_state(df, i, ax=None, names=None, units=None):
    """State x_i (solid) and its estimate x̂_i = (T⁻¹ẑ)_i (dotted), as Figures 1–3."""
    fig, ax = _ax(ax)
    ax.plot(df["t"], df[f"x{i}"], **TRUE, label=f"$x_{{{i}}}$")
    ax.plot(df["t"], df[f"x{i}_hat"], **ESTIMATE, label=f"$\\hat x_{{{i}}}$")
    ax.set(xlabel="time t [s]", ylabel=_state_label(i, names, units),
           title=f"state $x_{{{i}}}$ (solid) and its estimate $\\hat x_{{{i}}}$ (dotted)")
    ax.legend(loc="best")
    return fig


def plot_state_error(df, i, ax=None, names=None, units=None):
    """Estimation error x̂_i − x_i, as Figures 4–6."""
    fig, ax = _ax(ax)
    e = df[f"x{i}_hat"] - df[f"x{i}"]
    ax.plot(df["t"], e, **ERROR)
    ax.axhline(0.0, color="0.5", lw=0.6)
    ax.set(xlabel="time t [s]", ylabel=_state_label(i, names, units, sym=f"$\\hat x_{{{i}}} - x_{{{i}}}$"),
           title=f"estimation error of {_state_label(i, names)}")
    return fig


def plot_fault(df, ax=None, t0=None):
    """Fault f_a (solid) and its reconstruction f̂_a from w_σ₁ (5.1) (dotted), as Figures 7, 9, 11, 13.

    When the initial transient of f̂_a exceeds 3× the fault's amplitude, the y axis shows the fault's
    range (the title says so)."""
    fig, ax = _ax(ax)
    ax.plot(df["t"], df["fault"], **TRUE, label="fault $f_a$")
    ax.plot(df["t"], df["fault_hat"], **ESTIMATE, label="reconstruction $\\hat f_a$")
    if t0 is not None and t0 > 0:
        ax.axvline(t0, color="0.5", lw=0.6, ls="--", label=f"fault onset t = {t0:g} s")
    title = "fault $f_a$ (solid) and its reconstruction $\\hat f_a$ (5.1) (dotted)"
    fa, fh = df["fault"].to_numpy(float), df["fault_hat"].to_numpy(float)
    amp = np.nanmax(np.abs(fa)) if np.isfinite(fa).any() else 0.0
    if amp > 0 and np.isfinite(fh).any() and np.nanmax(np.abs(fh)) > 3 * amp:
        lo, hi = np.nanmin(fa), np.nanmax(fa)
        pad = 0.6 * (hi - lo) + 0.1 * amp
        ax.set_ylim(lo - pad, hi + pad)
        title += ", transient clipped"
    ax.set(xlabel="time t [s]", ylabel="$f_a$, $\\hat f_a$", title=title)
    ax.legend(loc="best")
    return fig


def plot_fault_error(df, ax=None, window=None):
    """Reconstruction error f̂_a − f_a, as Figures 8, 10, 12, 14.

    `window` = (t_eval, t_end) shades the metric window; when the initial transient is over 10× the
    error inside the window, the y axis is zoomed on the window (the title says so).
    """
    fig, ax = _ax(ax)
    t = df["t"].to_numpy()
    e = (df["fault_hat"] - df["fault"]).to_numpy()
    ax.plot(t, e, **ERROR)
    ax.axhline(0.0, color="0.5", lw=0.6)
    _shade_window(ax, window)
    title = "fault reconstruction error $\\hat f_a - f_a$"
    if window is not None:
        inside = e[(t >= window[0]) & (t <= window[1]) & np.isfinite(e)]
        full = np.nanmax(np.abs(e)) if np.isfinite(e).any() else 0.0
        if inside.size and 0 < np.max(np.abs(inside)) and full > 10 * np.max(np.abs(inside)):
            lim = 1.6 * np.max(np.abs(inside))
            ax.set_ylim(-lim, lim)
            title += " (zoomed on W; the initial transient is clipped)"
        ax.legend(loc="upper right")
    ax.set(xlabel="time t [s]", ylabel="$\\hat f_a - f_a$", title=title)
    return fig


def plot_sigma(df, band, ax=None):
    """Sliding variable σ₁ = F₁(v̂₁ − v₁) (4.20) with the reach band ±band (symlog axis)."""
    fig, ax = _ax(ax)
    ax.plot(df["t"], df["sigma1"], color="tab:purple", lw=0.9, label="$\\sigma_1$")
    ax.axhspan(-band, band, color="tab:green", alpha=0.2, lw=0, label=f"band $|\\sigma_1| \\leq$ {band:g}")
    ax.set_yscale("symlog", linthresh=max(band / 10, 1e-12))
    ax.set(xlabel="time t [s]", ylabel="$\\sigma_1$ (symlog)",
           title="sliding variable $\\sigma_1 = F_1(\\hat v_1 - v_1)$ (4.20) and its band")
    ax.legend(loc="best")
    return fig


def n_states(df) -> int:
    """Number n of plant states in a trace (columns x1..xn)."""
    return sum(1 for c in df.columns if c.startswith("x") and c[1:].isdigit())


RUN_FIGURES = {
    "state_x{i}.png": "State $x_i$ and its estimate (as the paper's Figures 1–3).",
    "state_error_x{i}.png": "Estimation error of $x_i$ (Figures 4–6).",
    "fault.png": "Fault and its reconstruction (Figures 7, 9, 11, 13).",
    "fault_error.png": "Reconstruction error (Figures 8, 10, 12, 14).",
    "sigma1.png": "Sliding variable σ₁ and its reach band.",
}


def run_figure_names(df) -> list[str]:
    """The PNG files of a run's figures (`run_figure`), in reading order."""
    n = n_states(df)
    return ([f"state_x{i}.png" for i in range(1, n + 1)] + [f"state_error_x{i}.png" for i in range(1, n + 1)]
            + ["fault.png", "fault_error.png"] + (["sigma1.png"] if "sigma1" in df else []))


def run_figure(fig, name: str, df, outdir: Path, band: float, title: str = "", *, t0=None, window=None,
               names=None, units=None, dpi: int = DPI) -> str:
    """Draw the run figure `name` (of `run_figure_names`) on `fig`, cleared first (None: this
    process's own figure, kept from one call to the next), and write it as PNG into `outdir`."""
    if fig is None:
        fig = _kept_figure(dpi)
    fig.clear()
    ax = fig.add_subplot()
    if fig.get_layout_engine() is None:  # `fit` places it, from here, whatever this process drew before
        ax.set_position(START)
    if name.startswith("state_x"):
        plot_state(df, int(name[len("state_x"):-4]), ax=ax, names=names, units=units)
    elif name.startswith("state_error_x"):
        plot_state_error(df, int(name[len("state_error_x"):-4]), ax=ax, names=names, units=units)
    elif name == "fault.png":
        plot_fault(df, ax=ax, t0=t0)
    elif name == "fault_error.png":
        plot_fault_error(df, ax=ax, window=window)
    elif name == "sigma1.png":
        plot_sigma(df, band, ax=ax)
    else:
        raise ValueError(f"no run figure {name!r} (known: {', '.join(run_figure_names(df))})")
    if title:
        fig.suptitle(title, fontsize=8, x=0.01, ha="left", color="0.4")
    fig.set_dpi(dpi)
    fit(fig)
    save_png(fig, Path(outdir) / name, dpi=dpi, close=False)
    return name


_KEPT = []  # a worker's one figure (`run_figure`), cleared for each PNG
# Where `fit` starts a run figure's axes: about where it ends for most (Example 6.1's nine end at
# left 0.07-0.12, bottom 0.17, width 0.88-0.92, height 0.65-0.66). A fixed start, not the last
# figure's place: the place found then depends on the figure alone, so a report's PNGs are the same
# bytes whichever process draws them and whatever it drew before (the figure workers, `pool`).
START = (0.085, 0.17, 0.905, 0.655)


def _run_canvas(dpi: int = DPI):
    """The figure a run's PNGs are drawn on: at the PNGs' dpi (text extents are cached per dpi) and
    with no layout engine: `fit` places its axes."""
    return plt.figure(figsize=FIGSIZE, dpi=dpi)


def _kept_figure(dpi: int = DPI):
    if not _KEPT:
        _KEPT.append(_run_canvas(dpi))
    return _KEPT[0]


def fit(fig) -> None:
    """Place the one axes of `fig` as constrained layout would: its decorations (tick labels, axis
    labels, title, legend) `PAD` inside the figure's edges, and the suptitle above them.

    The same positions as matplotlib's constrained layout to 0.1 px for a run's figures, in one
    measurement instead of its two passes and the extra draw `savefig` makes for a layout engine:
    the nine figures of Example 6.1 take 1.45 s of CPU against 1.7 s. The axes start near their place
    (`START`), so one measurement mostly suffices; it is repeated where the ticks (which depend on
    the axes' size) change with the move."""
    (ax,) = fig.axes
    renderer = fig.canvas.get_renderer()
    to_fig = fig.transFigure.inverted().transform_bbox
    w, h = fig.get_size_inches()
    wp, hp = PAD / w, PAD / h
    top = 0.0
    if fig._suptitle is not None:
        fig._suptitle.set_y(1 - hp)
        top = to_fig(fig._suptitle.get_tightbbox(renderer)).height + 2 * hp
    ticks = lambda: (tuple(ax.xaxis.get_majorticklocs()), tuple(ax.yaxis.get_majorticklocs()))  # noqa: E731
    for _ in range(3):  # the ticks depend on the axes' size: measure again until they stay the same
        measured = ticks()
        pos, deco = ax.get_position(), to_fig(ax.get_tightbbox(renderer, for_layout_only=True))
        left, right = pos.x0 - deco.x0 + wp, deco.x1 - pos.x1 + wp
        bottom, above = pos.y0 - deco.y0 + hp, deco.y1 - pos.y1 + hp
        ax.set_position([left, bottom, 1 - right - left, 1 - top - above - bottom])
        if ticks() == measured:  # the same decorations where the axes now are: this is their place
            break


def warm_up() -> None:
    """Draw one throw-away run figure (mathtext, legend, ticks, the palette PNG), so that a fresh
    process has its fonts, mathtext parser and text caches loaded before its first real figure: in
    a report's worker (`pool`), while the command is still computing."""
    t = np.linspace(0.0, 1.0, 50)
    fig = _kept_figure()
    try:
        ax = fig.add_subplot()
        ax.plot(t, np.sin(t), **TRUE, label="$x_{1}$")
        ax.plot(t, np.cos(t), **ESTIMATE, label="$\\hat x_{1}$")
        ax.axvspan(0.2, 0.4, color="tab:orange", alpha=0.08, lw=0, label="metric window W")
        ax.set(xlabel="time t [s]", ylabel="$\\hat f_a - f_a$", title="$\\sigma_1 = F_1(\\hat v_1 - v_1)$")
        ax.legend(loc="best")
        fig.suptitle("warm-up", fontsize=8, x=0.01, ha="left", color="0.4")
        fit(fig)
        save_png(fig, io.BytesIO(), close=False)
    finally:
        fig.clear()


def run_figures(df, outdir: Path, band: float, title: str = "", *, t0: float | None = None,
                window: tuple[float, float] | None = None, names=None, units=None, dpi: int = DPI) -> list[str]:
    """Write every run figure as PNG into `outdir`; returns the file names, in reading order.

    df: the trace; band: the σ₁ reach band (metrics.band_rel·δ₃); title: a suptitle (the run's name);
    t0: the fault onset; window: the metric window (t_eval, t_end); names: state names.

    The figures are drawn by the report's worker processes where they run (`pool`), else here. Each
    process clears and draws again one figure for each PNG: its renderer, and with it matplotlib's
    cache of text extents (tick labels, titles), is kept from one to the next; measuring text is most
    of the layout's time.
    """
    from smojax.report import pool

    files = run_figure_names(df)
    kw = dict(t0=t0, window=window, names=names, units=units, dpi=dpi)
    fig = None if pool.running() else _run_canvas(dpi)
    try:
        jobs = [pool.submit(run_figure, fig, name, df, Path(outdir), band, title, **kw) for name in files]
        for job in jobs:
            job.result()
    finally:
        if fig is not None:
            plt.close(fig)
    return files
