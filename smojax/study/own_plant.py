"""Your own `Plant` from Python: one call runs it, one call studies it, no TOML file needed.

    from smojax.study.own_plant import run_plant, study_plant
    result = run_plant(plant, {"fault.kind": "step", "fault.amplitude": 1.0, "solver.t_final": 4.0})
    result.metrics["rms_error"], result.trace["fault_hat"]          # a dict, a pandas DataFrame

`overrides` are config keys as `--set` takes them ("section.key": value); what a plant needs and a
config does not default is filled from the plant: x0 = 0 and xhat0 = 0 (n entries), a zero
disturbance (q channels), and `name` = the plant's name. The design is checked first as by `smojax
run` (`study.checks.admissibility`: an inadmissible design raises AssumptionError unless force=True;
failed sufficient conditions are printed as warnings), and the gains the config leaves out are
synthesized. How often the trace is recorded: `output.record_dt` seconds (default 0.01; 0 records
every step).
"""
from __future__ import annotations

import sys
from pathlib import Path

from smojax.config import load
from smojax.model.plants import register_plant
from smojax.model.system import Plant


def plant_config(plant: Plant, overrides: dict | None = None) -> dict:
    """A validated config for `plant` (registered as `system.kind` = its name), with `overrides`
    applied over the defaults the plant implies (module docstring)."""
    register_plant(plant, replace=True)
    m = plant.matrices()
    n, q = m["A"].shape[0], m["D"].shape[1]
    base = {"name": plant.name, "system.kind": plant.name, "plant.x0": [0.0] * n, "observer.xhat0": [0.0] * n,
            "disturbance.amplitude": [[0.0]] * q, "disturbance.frequency": [[1.0]] * q,
            "disturbance.phase": [[0.0]] * q}
    return load(None, {**base, **dict(overrides or {})})


def run_plant(plant: Plant, overrides: dict | None = None, force: bool = False, out: str | Path | None = None,
              stream=None):
    """One simulation of `plant` (`study.run.run`): a RunResult with `metrics` (a dict) and `trace`
    (a DataFrame: t, fault, fault_hat, σ's, x, x̂, z, ẑ at output.record_dt); `out` optionally writes
    the results folder as `smojax run --out` does."""
    from smojax.study.checks import admissibility
    from smojax.study.run import run

    cfg = plant_config(plant, overrides)
    report = admissibility(cfg, force=force, stream=sys.stderr if stream is None else stream)
    return run(report.config, out=None if out is None else Path(out), stream=stream, warnings=report.prerun_warnings)


def study_plant(plant: Plant, overrides: dict, out: str | Path, force: bool = False, progress: bool = False,
                stream=None):
    """A study of `plant` into the results folder `out` (`study.sweep.run_sweep`): `overrides` hold
    the `sweep.*` keys, e.g. {"sweep.n_per_point": 8, "sweep.grid": {"observer.rho1": [1.0, 5.0]}}.
    Returns the SweepResult (its tables are those of `smojax sweep`)."""
    from smojax.study.checks import admissibility
    from smojax.study.sweep import run_sweep

    cfg = plant_config(plant, overrides)
    report = admissibility(cfg, force=force, stream=sys.stderr if stream is None else stream)
    return run_sweep(report.config, Path(out), progress=progress, stream=stream, warnings=report.prerun_warnings)
