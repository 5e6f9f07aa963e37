"""Sobol indices of a study's random dimensions (smojax/study/sensitivity.py): the Ishigami function
against its analytic indices and against SALib on the same samples."""
import textwrap

import numpy as np
import pandas as pd
import pytest

from smojax.config import ConfigError, load
from smojax.numerics import float64
from smojax.study import sensitivity
from smojax.study.plan import plan

PI = np.pi
STUDY = textwrap.dedent(f'''
    name = "ishigami"
    seed = 3
    [system]
    kind = "example_6_1"
    [fault]
    kind = "sin_u"
    [solver]
    dt = 1e-3
    t_final = 0.05
    [sweep.random]
    "disturbance.phase[0,0]" = {{ uniform = [{-PI!r}, {PI!r}] }}
    "disturbance.phase[0,1]" = {{ uniform = [{-PI!r}, {PI!r}] }}
    "disturbance.amplitude[0,0]" = {{ uniform = [{-PI!r}, {PI!r}] }}
    [sweep.sensitivity]
    n = 16384
    bootstrap = 20
''')
A, B = 7.0, 0.1  # the Ishigami function's usual coefficients
V1, V2, V3 = B * PI ** 4 / 5 + B ** 2 * PI ** 8 / 50 + 0.5, A ** 2 / 8, 0.0
V13 = 8 * B ** 2 * PI ** 8 / 225
V = V1 + V2 + V13
S1 = np.array([V1, V2, V3]) / V
ST = np.array([V1 + V13, V2, V13]) / V


def ishigami(x):
    return np.sin(x[:, 0]) + A * np.sin(x[:, 1]) ** 2 + B * x[:, 2] ** 4 * np.sin(x[:, 0])


@pytest.fixture(scope="module")
def ishigami_study(tmp_path_factory):
    f = tmp_path_factory.mktemp("ishigami") / "ishigami.toml"
    f.write_text(STUDY)
    with float64():
        p = plan(load(f))
        cols, _ = p.study.table(np.arange(p.n_samples), p.exp.base_params())  # the draws every chunk makes
    return p, cols


def test_ishigami_indices_through_the_study_match_the_analytic_ones_and_salib(ishigami_study):
    from SALib.analyze import sobol as analyze
    from SALib.sample import sobol as sample

    p, cols = ishigami_study
    factors = [d.key for d in p.study.random]
    assert p.n_samples == 16384 * 5 and p.study.n_per_point == p.n_samples
    x = np.stack([cols[k] for k in factors], axis=1)
    spec = p.statistics.sensitivity
    rows = pd.DataFrame({"sample": np.arange(p.n_samples), "grid_point": 0, "ishigami": ishigami(x)})
    got = sensitivity.indices(rows, factors, spec, 0.95, metrics=("ishigami",)).set_index("factor").loc[factors]
    np.testing.assert_allclose(got["S1"], S1, atol=0.02)
    np.testing.assert_allclose(got["ST"], ST, atol=0.02)
    assert ((got["S1_lo"] <= got["S1"]) & (got["S1"] <= got["S1_hi"])).all()
    # SALib on its own samples of the same problem: the same matrix, the same indices and intervals
    prob = dict(num_vars=3, names=factors, bounds=[[-PI, PI]] * 3)
    xs = sample.sample(prob, 16384, calc_second_order=False, scramble=True, seed=spec.seed)
    np.testing.assert_allclose(x, xs, rtol=0, atol=1e-12)
    ref = analyze.analyze(prob, ishigami(xs), calc_second_order=False, num_resamples=spec.bootstrap,
                          conf_level=0.95, seed=spec.seed)
    for k in ("S1", "ST"):
        np.testing.assert_allclose(got[k], ref[k], rtol=0, atol=1e-12)
        np.testing.assert_allclose(got[k + "_hi"] - got[k], ref[k + "_conf"], rtol=0, atol=1e-12)


def test_rows_of_a_block_share_the_noise_key(ishigami_study):
    p, _ = ishigami_study
    with float64():
        _, params = p.study.table(np.arange(12), p.exp.base_params())
    keys = np.asarray(params["key"]).reshape(12, -1)
    assert (keys[:5] == keys[0]).all() and (keys[5:10] == keys[5]).all() and not (keys[5] == keys[0]).all()


def test_a_choice_dimension_or_a_wrong_n_per_point_is_refused(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(STUDY.replace('"disturbance.amplitude[0,0]" = { uniform', '"disturbance.amplitude[0,0]" = { choice'))
    with pytest.raises(ConfigError, match="choice"):
        plan(load(f))
    f.write_text(STUDY.replace("[sweep.random]", "[sweep]\nn_per_point = 10\n[sweep.random]"))
    with pytest.raises(ConfigError, match="n_per_point = 10 with sweep.sensitivity"):
        plan(load(f))
