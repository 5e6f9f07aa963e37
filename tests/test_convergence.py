"""`smojax run --check-convergence`: the run's metrics at dt/2 and dt/4, and the verdict."""
import json

import pytest

from smojax import ConfigError, load_config
from smojax.cli import main
from smojax.study.convergence import check

EX61 = "experiments/paper/ex61_fault1.toml"
SHORT = {"solver.t_final": 6.0, "metrics.t_eval": 4.0, "metrics.t_end": 6.0}
NOISE = {"noise.kind": "uniform", "noise.amplitude": 1e-3, "noise.sample_period": 1e-3}  # a 1 kHz sensor


@pytest.mark.parametrize("over,converged", [
    ({"solver.scheme": "rk4"}, False),  # past its stability limit: the integrator's chattering
    ({}, True),                         # semi-implicit, noise-free
    (NOISE, False),                     # each held-noise jump kicks the boundary layer faster than dt resolves
])
@pytest.mark.slow
def test_verdicts_on_example_61(over, converged):
    c = check(load_config(EX61, {**SHORT, **over}))
    assert c["converged"] is converged
    assert c["steps"] == [1e-3, 5e-4, 2.5e-4] and set(c["values"]) == {"rms_error", "max_error", "chatter_tv",
                                                                        "state_rms_error"}
    for k, (v1, v2, v4) in c["values"].items():  # the changes, worked from the three values
        assert c[k] == pytest.approx(abs(v1 - v2) / abs(v2), rel=1e-12), k
        assert c["change_half_to_quarter"][k] == pytest.approx(abs(v2 - v4) / abs(v4), rel=1e-12), k
    assert c["converged"] is all(c[k] < 0.1 for k in c["values"])


@pytest.mark.slow
def test_run_writes_the_verdict_into_metrics_json(tmp_path, capsys):
    out = tmp_path / "r"
    sets = [x for k, v in SHORT.items() for x in ("--set", f"{k}={v}")]
    assert main(["run", EX61, *sets, "--out", str(out), "--check-convergence"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["convergence"]["converged"] is True and m["convergence"]["tolerance"] == 0.1
    assert "— converged" in capsys.readouterr().out


def test_noise_drawn_every_step_is_refused():
    with pytest.raises(ConfigError, match="noise held over a sensor period"):
        check(load_config(EX61, {**SHORT, **NOISE, "noise.sample_period": 0.0}))
