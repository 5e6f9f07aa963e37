"""Where the integrator steps: a uniform grid of dt, or a grid graded inside each sensor sample.

A sensor's held sample makes the measurement jump once per period Ts (`noise.sample_period`), and
every jump kicks the boundary-layer mode σ̇ ≈ −(ρm/δ)σ, whose time constant δ/(ρm) (67 µs in
Example 6.1) is far shorter than Ts. A uniform dt must resolve that transient everywhere; the graded
grid (`solver.grid = "graded"`) resolves it only where it is: `solver.graded_steps` = N steps per
sample period, the first of length `solver.dt` right after the jump, each next one longer by the
same ratio r, so that dt·(rᴺ − 1)/(r − 1) = Ts. Refining it (the convergence check's "dt/2") halves
the first step and doubles N (`convergence.refined`).

`at(k, dt, sample_period)` gives step k's start time, its length and the index of the sensor sample
it lies in (the noise and sample-and-hold index), traceable; `n_steps(cfg, dt)` the compiled count.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from smojax.registry import ConfigError, Registry

GRIDS = Registry("solver.grid")


@dataclass(frozen=True)
class StepGrid:
    name: str
    summary: str

    def build(self, cfg) -> "StepGrid":
        """This grid for the validated config (`smojax.config.Config`; a graded grid computes its
        steps); errors are ConfigErrors."""
        return self

    def n_steps(self, t_final: float, dt: float) -> int:
        return int(math.ceil(t_final / dt - 1e-9))

    def largest_step(self, dt: float) -> float:
        return dt

    def step_lengths(self, dt) -> list:
        """The distinct step lengths (what a per-step-length constant is computed for), traceable."""
        return [dt]

    def slot(self, k):
        """Which of `step_lengths` step k takes."""
        return 0

    def at(self, k, dt, sample_period):
        raise NotImplementedError


@dataclass(frozen=True)
class Uniform(StepGrid):
    name: str = "uniform"
    summary: str = "every step dt"

    def at(self, k, dt, sample_period):
        held = sample_period > dt  # the safe divisor keeps 0/0 out of both branches
        idx = jnp.where(held, jnp.floor(k * dt / jnp.where(held, sample_period, dt) + 1e-9), k)
        return k * dt, dt, idx.astype(jnp.int32)


@dataclass(frozen=True)
class Graded(StepGrid):
    name: str = "graded"
    summary: str = "N geometrically growing steps per sensor sample, the first dt"
    period: float = 0.0
    widths: tuple = ()

    def build(self, cfg) -> "Graded":
        Ts, dt, n = cfg.noise.sample_period, cfg.solver.dt, cfg.solver.graded_steps
        if Ts <= 0:
            raise ConfigError("solver.grid = 'graded' grades the steps inside each sensor sample: set "
                              "noise.sample_period > 0 (the sensor's period)")
        if cfg.observer.implementation != "continuous":
            raise ConfigError("solver.grid = 'graded' is for the continuous observer; a sampled observer "
                              "steps the plant on the uniform grid of solver.dt")
        return dataclasses.replace(self, period=Ts, widths=tuple(graded_widths(Ts, dt, n)))

    def n_steps(self, t_final, dt):
        return int(math.ceil(t_final / self.period - 1e-9)) * len(self.widths)

    def largest_step(self, dt):
        return max(self.widths)

    def step_lengths(self, dt):
        return [jnp.asarray(w, jnp.result_type(dt)) for w in self.widths]

    def slot(self, k):
        return k % len(self.widths)

    def at(self, k, dt, sample_period):
        n = len(self.widths)
        w = jnp.asarray(self.widths, dt.dtype)
        off = jnp.asarray(np.concatenate([[0.0], np.cumsum(self.widths)[:-1]]), dt.dtype)
        j, i = k // n, k % n
        return j * jnp.asarray(self.period, dt.dtype) + off[i], w[i], j.astype(jnp.int32)


def graded_widths(period: float, first: float, n: int) -> np.ndarray:
    """n steps growing geometrically from `first`, summing to `period`."""
    if n < 1 or first * n > period * (1 + 1e-12) or (n == 1 and not math.isclose(first, period)):
        raise ConfigError(f"solver.grid = 'graded': {n} steps starting at dt = {first:g} cannot fill the "
                          f"sensor period {period:g} with growing steps (need dt·N < Ts); use a smaller "
                          "solver.dt or fewer solver.graded_steps, or the uniform grid")
    if math.isclose(first * n, period) or n == 1:
        return np.full(n, period / n)
    from scipy.optimize import brentq  # here: 0.3–1 s to import, for the graded grid alone

    f = lambda r: first * (r**n - 1) / (r - 1) - period  # noqa: E731
    r = brentq(f, 1 + 1e-12, (period / first) ** (1 / (n - 1)) + 1)
    w = first * r ** np.arange(n)
    return w * (period / w.sum())  # exact sum to round-off


GRIDS.register(Uniform())
GRIDS.register(Graded())
