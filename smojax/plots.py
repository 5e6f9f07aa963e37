"""Figures of a single run, like the paper's Figures 1–14. Each function takes `ax=` and returns the figure."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _ax(ax, figsize=(7, 3)):
    if ax is None:
        fig, ax = plt.subplots(figsize=figsize, constrained_layout=True)
    return ax.figure, ax


def plot_state(df, i, ax=None):
    """State x_i (solid) and its estimate x̂_i (dotted), as Figures 1–3."""
    fig, ax = _ax(ax)
    ax.plot(df["t"], df[f"x{i}"], "-", lw=1.2, label=f"$x_{i}$")
    ax.plot(df["t"], df[f"x{i}_hat"], ":", lw=1.6, label=f"$\\hat x_{i}$")
    ax.set(xlabel="t [s]", ylabel=f"$x_{i}$", title=f"state $x_{i}$ and its estimate")
    ax.legend(loc="best")
    return fig


def plot_state_error(df, i, ax=None):
    """Estimation error x̂_i − x_i, as Figures 4–6."""
    fig, ax = _ax(ax)
    ax.plot(df["t"], df[f"x{i}_hat"] - df[f"x{i}"], lw=1.0)
    ax.set(xlabel="t [s]", ylabel=f"$\\hat x_{i} - x_{i}$", title=f"estimation error of $x_{i}$")
    return fig


def plot_fault(df, ax=None):
    """Fault f_a (solid) and its reconstruction f̂_a (dotted), as Figures 7, 9, 11, 13."""
    fig, ax = _ax(ax)
    ax.plot(df["t"], df["fault"], "-", lw=1.2, label="$f_a$")
    ax.plot(df["t"], df["fault_hat"], ":", lw=1.6, label="$\\hat f_a$")
    ax.set(xlabel="t [s]", ylabel="fault", title="fault and its reconstruction (5.1)")
    ax.legend(loc="best")
    return fig


def plot_fault_error(df, ax=None):
    """Reconstruction error f̂_a − f_a, as Figures 8, 10, 12, 14."""
    fig, ax = _ax(ax)
    ax.plot(df["t"], df["fault_hat"] - df["fault"], lw=1.0)
    ax.set(xlabel="t [s]", ylabel="$\\hat f_a - f_a$", title="fault reconstruction error")
    return fig


def plot_sigma(df, band, ax=None):
    """Sliding variable σ₁ = F₁(v̂₁ − v₁) (4.20) with the reach band ±band (symlog axis)."""
    fig, ax = _ax(ax)
    ax.plot(df["t"], df["sigma1"], lw=1.0, label="$\\sigma_1$")
    ax.axhspan(-band, band, color="tab:green", alpha=0.2, label=f"band ±{band:g}")
    ax.set_yscale("symlog", linthresh=max(band / 10, 1e-12))
    ax.set(xlabel="t [s]", ylabel="$\\sigma_1$", title="sliding variable $\\sigma_1$")
    ax.legend(loc="best")
    return fig


def run_figures(df, outdir: Path, band: float, title: str = "") -> list[str]:
    """Write every run figure as PNG into `outdir`; returns the file names."""
    outdir = Path(outdir)
    n = sum(1 for c in df.columns if c.startswith("x") and c[1:].isdigit())
    figs = {}
    for i in range(1, n + 1):
        figs[f"state_x{i}.png"] = plot_state(df, i)
        figs[f"state_error_x{i}.png"] = plot_state_error(df, i)
    figs["fault.png"] = plot_fault(df)
    figs["fault_error.png"] = plot_fault_error(df)
    figs["sigma1.png"] = plot_sigma(df, band)
    for name, fig in figs.items():
        if title:
            fig.suptitle(title, fontsize=9)
        fig.savefig(outdir / name, dpi=90)
        plt.close(fig)
    return sorted(figs)
