"""A comparison of a sampled observer's discretisations (`[sweep.compare] "observer.discretisation"`):
identical samples for every discretisation, the compared key recorded and used by the report."""
import io
import json

import pandas as pd
import pytest

from smojax import ConfigError, load_config
from smojax.study.compare import run_compare
from smojax.report.dispatch import make_report

EX61 = "experiments/paper/ex61_fault1.toml"
KEY = "observer.discretisation"
RHO1 = 10.0


def _cfg(**sweep):
    cfg = load_config(EX61, {"solver.t_final": 1.0, "metrics.t_eval": 0.5, "metrics.t_end": 1.0, "fault.t0": 0.1, "solver.scheme": "rk4",
                             "solver.dt": 2e-4, "observer.implementation": "sampled",
                             "observer.sample_period": 2e-4, "name": "disc"})
    return cfg.replace(sweep={"n_per_point": 2, "compare": {KEY: ["euler", "implicit"]},
                            "variant": {"implicit": {"grid": {"observer.delta3": [0.01, 0.1]}}},
                            "grid": {"observer.sample_period": [2e-4, 1e-3]},
                            "random": {"disturbance.phase[0,1]": {"uniform": [0.0, 6.283185307179586]}},
                            "reference": {"rms_error": 0.01, "within": 2.0, "source": "a stated number"},
                            **sweep})


@pytest.mark.slow
def test_discretisations_are_compared_on_identical_samples_and_reported_as_such(tmp_path):
    res = run_compare(_cfg(), tmp_path / "c", progress=False, stream=io.StringIO())
    s = res.samples
    assert list(s[KEY].unique()) == ["euler", "implicit"] and "observer.injection" not in s
    assert len(s) == 4 + 2 * 4 and set(s["scenario"]) == set(range(4))
    drawn = ["observer.sample_period", "disturbance.phase[0,1]"]
    ref = s[s[KEY] == "euler"].set_index("scenario")[drawn]
    for _, part in s[s[KEY] == "implicit"].groupby("observer.delta3"):
        pd.testing.assert_frame_equal(part.set_index("scenario")[drawn], ref, check_exact=True)
    # at Ts = 1 ms, δ₃ = 0.01 the explicit update chatters at the sample rate (w₁ flips between ±ρ₁
    # every sample: TV ≈ 2ρ₁/Ts), the implicit one does not
    summ = res.summary.set_index([KEY, "observer.sample_period"])
    euler = summ.loc[("euler", 1e-3)]
    impl = summ[summ["observer.delta3"] == 0.01].loc[("implicit", 1e-3)]
    assert euler["chatter_tv_p50"] > 0.5 * 2 * RHO1 / 1e-3 > 10 * impl["chatter_tv_p50"]
    assert res.meta["compared"] == KEY and res.meta["reference"]["within"] == 2.0
    assert json.loads((tmp_path / "c" / "compare.json").read_text())["compared"] == KEY

    make_report(tmp_path / "c")
    md = (tmp_path / "c" / "report.md").read_text()
    assert md.startswith("# Discretisation comparison disc")
    assert "Best discretisation within the chatter limit" in md and "sampled-data study" in md
    assert "within 2× the reference rms_error 0.01" in md and "| observer.discretisation |" in md
    assert "law" not in md.split("## Study")[0].lower()
    within = pd.read_csv(tmp_path / "c" / "within_reference.csv")
    assert list(within[KEY]) == ["euler", "implicit"]


@pytest.mark.parametrize("sweep,message", [
    ({"compare": {KEY: ["euler", "rk2"]}}, "observer.discretisation = 'rk2' is not one of"),
    ({"law": {"euler": {}}}, "two spellings of the same tables"),
    ({"variant": {"exact_linear": {"grid": {"observer.delta3": [0.1]}}}}, "'exact_linear' is not compared"),
    ({"reference": {"rms_error": -1.0}}, "'sweep.reference.rms_error' = -1.0 must be a number > 0"),
])
def test_bad_discretisation_comparisons_are_refused_before_anything_runs(tmp_path, sweep, message):
    with pytest.raises(ConfigError) as exc:
        run_compare(_cfg(**sweep), tmp_path / "c", progress=False, stream=io.StringIO())
    assert message in str(exc.value)
    assert not (tmp_path / "c").exists()
