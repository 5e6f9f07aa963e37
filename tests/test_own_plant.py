"""The Python API for your own plant: run_plant and study_plant (smojax.study.own_plant)."""
import io

import numpy as np
import pytest

from smojax import Plant
from smojax.model.system import AssumptionError
from smojax.study.own_plant import plant_config, run_plant

# Example 6.1's linear part, with names: x0, xhat0 and the disturbance are left to their defaults
PLANT = Plant(name="api_plant", A=[[0, 1, -0.9], [4.9, -2, 1], [-0.1, 0, -1]], B=[[1], [1], [1]],
              C=[[0, 1, 0], [0, 0, 1]], D=[[0], [1], [1]], E=[5, 1, -14], states=("a", "b", "c"),
              outputs=("b", "c"))

GAINS = {"observer.L1": [[6], [8]], "observer.L2": [[1]], "observer.F1": [[1]], "observer.F2": [[-7]],
         "design.gamma3": 0.0, "design.gamma4": 0.0}  # Example 6.1's: nothing to synthesize


@pytest.mark.slow
def test_run_plant_returns_metrics_and_a_trace_with_defaults_filled():
    printed = io.StringIO()
    r = run_plant(PLANT, {"fault.kind": "step", "fault.t0": 0.01, "solver.t_final": 0.1, "metrics.t_eval": 0.05,
                          "output.record_dt": 0.0, "input.K": [[15, 0]], "observer.rho1": 0.5, **GAINS},
                  stream=printed)
    # the pre-run warnings are printed once each and kept in meta.json (ρ1 = 0.5 < γ2 = 1: (4.12) fails)
    lines = [ln[len("warning: "):] for ln in printed.getvalue().splitlines() if ln.startswith("warning: ")]
    assert lines and lines == r.meta["warnings"] and any("(4.12)" in w for w in lines)
    assert set(r.metrics) >= {"rms_error", "max_error", "diverged"} and not r.metrics["diverged"]
    assert len(r.trace) == 100 and {"t", "fault", "fault_hat"} <= set(r.trace.columns)
    assert np.all(np.isfinite(r.trace["fault_hat"]))
    cfg = plant_config(PLANT)
    assert cfg.plant.x0 == [0.0] * 3 and cfg.name == "api_plant"


def test_run_plant_refuses_an_inadmissible_plant():
    bad = PLANT.replace(name="api_bad", E=[1, 0, 0])   # the fault misses the measured states: C̄11Ē1 = 0
    with pytest.raises(AssumptionError, match="inadmissible"):
        run_plant(bad, {"solver.t_final": 0.1, "metrics.t_eval": 0.05})


def test_state_names_and_units_label_the_run_figures():
    import matplotlib

    matplotlib.use("Agg")
    import pandas as pd

    from smojax.report import plots

    t = np.linspace(0, 1, 5)
    df = pd.DataFrame({"t": t, **{f"x{i}{s}": t for i in (1, 2) for s in ("", "_hat")}})
    names, units = ("i", "omega_m"), ("A", "rad/s")
    fig = plots.plot_state(df, 2, names=names, units=units)
    assert fig.axes[0].get_ylabel() == "$x_{2}$ (omega_m) [rad/s]"
    fig = plots.plot_state_error(df, 1, names=names, units=units)
    assert "(i) [A]" in fig.axes[0].get_ylabel()
    p = PLANT.replace(units=("m", "m/s", ""))
    assert p.describe()["units"] == ["m", "m/s", ""]
    with pytest.raises(Exception, match="one unit per state"):
        PLANT.replace(units=("m",)).check()
