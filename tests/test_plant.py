"""Your own plant: smojax.Plant through TOML (system.kind = "python") and through the Python API,
the linear Plant against the custom kind, synthesized gains, the recorded model, and bad input."""
import json
import shutil
import textwrap
from pathlib import Path

import numpy as np
import pytest

from smojax import ConfigError, Experiment, Plant, PlantError, load_config, register_plant
from smojax.study.checks import FAILS, HOLDS, check_design
from smojax.cli import main
from smojax.model.plants import PLANTS
from smojax.study.run import run, simulate_run

HERE = Path(__file__).parent
SHORT = """
[plant]
x0 = [-1.0, 0.0, 3.0]
[observer]
xhat0 = [0.0, 0.0, 0.0]
{gains}
[input]
amplitude = 0.5
K = [[15.0, 0.0]]
[fault]
kind = "step"
t0 = 0.3
amplitude = 0.5
[disturbance]
amplitude = [[4.0, 1.0]]
frequency = [[5.0, 50.0]]
[solver]
dt = 1e-3
t_final = 1.0
[metrics]
t_eval = 0.5
"""
GAINS = "L1 = [[6.0], [8.0]]\nL2 = [[1.0]]\nF1 = [[1.0]]\nF2 = [[-7.0]]"


def _config(tmp_path, system: str, gains: str = GAINS, name="p") -> Path:
    f = tmp_path / f"{name}.toml"
    f.write_text(f'name = "{name}"\n[system]\n{system}\n' + SHORT.format(gains=gains))
    return f


def _metrics(cfg) -> dict:
    return simulate_run(Experiment(cfg))[0]


@pytest.fixture
def plant_dir(tmp_path):
    shutil.copy(HERE / "plant_pendulum.py", tmp_path / "plant_pendulum.py")
    return tmp_path


@pytest.mark.slow
def test_toml_and_python_api_give_identical_metrics(plant_dir):
    cfg_file = _config(plant_dir, 'kind = "python"\nmodel = "plant_pendulum.py:pendulum"')
    by_file = _metrics(load_config(cfg_file))
    assert not by_file["diverged"] and by_file["rms_error"] < 0.05
    from plant_pendulum import pendulum  # the same definition, imported as a module
    register_plant(pendulum, name="pendulum_api", replace=True)
    try:
        by_api = _metrics(load_config(_config(plant_dir, 'kind = "pendulum_api"', name="q")))
    finally:
        PLANTS.unregister("pendulum_api")
    assert by_file == by_api


@pytest.mark.slow
def test_linear_plant_equals_custom_kind_bit_for_bit(plant_dir):
    from plant_pendulum import A61

    custom = ('kind = "custom"\nA = ' + json.dumps(A61) + '\nB = [[1.0], [1.0], [1.0]]\n'
              'C = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\nD = [[0.0], [1.0], [1.0]]\nE = [5.0, 1.0, -14.0]')
    a = _metrics(load_config(_config(plant_dir, custom, name="c")))
    b = _metrics(load_config(_config(plant_dir, 'kind = "python"\nmodel = "plant_pendulum.py:linear"', name="l")))
    assert a == b


@pytest.mark.slow
def test_synthesized_gains_pass_structural_checks_and_reconstruct_a_step(plant_dir, capsys):
    cfg_file = _config(plant_dir, 'kind = "python"\nmodel = "plant_pendulum.py:pendulum"', gains="")
    report = check_design(load_config(cfg_file))
    assert report.admissible, [c.name for c in report.failures]
    blocking = [c for c in report.checks if c.blocking]
    assert all(c.status == HOLDS for c in blocking), [(c.name, c.status) for c in blocking]
    assert report.proposal and "joint LMI" in report.proposal["how"]
    assert main(["design", str(cfg_file), "--out", str(plant_dir / "d.json")]) == 0
    out = capsys.readouterr().out
    assert "[observer]\n    L1 = [[" in out and "synthesized = " in out
    res = run(load_config(cfg_file), plant_dir / "res")
    assert not res.metrics["diverged"] and res.metrics["rms_error"] < 0.05
    saved = load_config(plant_dir / "res" / "config.toml")  # the results folder records the gains
    assert saved.design.synthesized and np.shape(saved.observer.L1) == (2, 1)
    assert _metrics(saved) == res.metrics  # and its config.toml reruns the same design
    assert check_design(saved).admissible  # the recorded gains pass the checks as given gains


@pytest.mark.slow
def test_results_folder_records_model_and_reruns_it(plant_dir):
    cfg_file = _config(plant_dir, 'kind = "python"\nmodel = "plant_pendulum.py:pendulum"')
    out = plant_dir / "results" / "p"
    res = run(load_config(cfg_file), out)
    text = (out / "config.toml").read_text()
    assert 'model = "../../plant_pendulum.py:pendulum"' in text and "model_sha256" in text
    meta = json.loads((out / "meta.json").read_text())
    assert meta["plant"]["name"] == "pendulum" and meta["plant"]["states"] == ["theta", "omega", "p"]
    assert meta["plant"]["model_sha256"] and "test plant" in meta["plant"]["doc"]
    again = run(load_config(out / "config.toml"), None)
    assert again.metrics == res.metrics
    (plant_dir / "plant_pendulum.py").write_text((plant_dir / "plant_pendulum.py").read_text() + "\n# edit\n")
    with pytest.raises(ConfigError, match="has changed since this config was written"):
        load_config(out / "config.toml")


def test_physical_sampling_for_any_plant(plant_dir):
    from smojax.config.study import parse_study

    cfg = load_config(_config(plant_dir, 'kind = "python"\nmodel = "plant_pendulum.py:pendulum"'))
    exp = Experiment(cfg)
    cfg = cfg.replace(sweep={"random": {"system.physical.c": {"uniform": [0.5, 1.5], "relative": True}}})
    study = parse_study(cfg, exp.base_params())
    table, params = study.table(np.arange(4), exp.base_params())
    factor = table["system.physical.c"]  # relative: the sample's c is the plant's c = 0.1 times it
    assert np.all((factor >= 0.5) & (factor < 1.5)) and len(np.unique(factor)) == 4
    np.testing.assert_allclose(params["physical"]["c"], 0.1 * factor, rtol=1e-15)
    np.testing.assert_array_equal(params["physical"]["g"], [9.81] * 4)  # the others keep the plant's values
    np.testing.assert_array_equal(params["physical"]["l"], [4.0] * 4)
    cfg = cfg.replace(sweep={"random": {"system.physical.mass": {"uniform": [0.5, 1.5]}}})
    with pytest.raises(ConfigError, match="unknown physical parameter 'system.physical.mass'.*known: c, g, l"):
        parse_study(cfg, exp.base_params())


@pytest.mark.slow
def test_f_returning_nan_marks_the_sample_diverged(plant_dir):
    (plant_dir / "nan_plant.py").write_text(textwrap.dedent("""
        import jax.numpy as jnp
        from plant_pendulum import pendulum
        def f(t, x, u, p):
            return jnp.where(t > 0.5, jnp.nan, 0.0) * x
        plant = pendulum.replace(f=f)
    """))
    import sys
    sys.path.insert(0, str(plant_dir))
    try:
        m = _metrics(load_config(_config(plant_dir, 'kind = "python"\nmodel = "nan_plant.py:plant"')))
    finally:
        sys.path.remove(str(plant_dir))
    assert m["diverged"] is True and np.isnan(m["rms_error"])


# ---------------------------------------------------------------- bad input: exit 2, nothing written

HEAD = "import jax.numpy as jnp\nimport numpy as np\nfrom smojax import Plant\n"
BASE = ("A=[[0.0, 1.0, -0.9], [4.9, -2.0, 1.0], [-0.1, 0.0, -1.0]], B=[[1.0], [1.0], [1.0]], "
        "C=[[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], D=[[0.0], [1.0], [1.0]], E=[5.0, 1.0, -14.0]")
BAD = {
    "missing_file": (None, "nope.py:plant", ["nope.py", "does not exist", "fix the path"]),
    "missing_attr": ("plant = Plant(name='x', " + BASE + ")\n", "bad.py:plnt",
                     ["bad.py", "has no attribute 'plnt'", "it defines: plant", "name a Plant"]),
    "factory_raises": ("def make():\n    raise RuntimeError('no licence')\n", "bad.py:make",
                       ["bad.py", "factory make", "RuntimeError: no licence", "line 5", "fix it"]),
    "shapes": ("plant = Plant(name='x', A=np.eye(3), B=np.ones((2, 1)), C=np.eye(3)[:2], D=np.ones((3, 1)), "
               "E=np.ones(3))\n", "bad.py:plant", ["bad.py", "B must have n=3 rows", "fix"]),
    "f_shape": ("def f(t, x, u, p):\n    return x[:2]\nplant = Plant(name='x', f=f, " + BASE + ")\n",
                "bad.py:plant", ["bad.py", "f(t, x, u, params)", "returns shape (2,)", "(3,)", "one entry per state"]),
    "f_not_array": ("def f(t, x, u, p):\n    return [x[0], x[1], x[2]]\nplant = Plant(name='x', f=f, " + BASE + ")\n",
                    "bad.py:plant", ["bad.py", "f (", "returned list, not an array", "jnp.stack"]),
    "f_python_if": ("def f(t, x, u, p):\n    return x if x[0] > 0 else -x\nplant = Plant(name='x', f=f, " + BASE + ")\n",
                    "bad.py:plant", ["bad.py", "line 4", "Python `if`", "jnp.where"]),
    "f_numpy": ("def f(t, x, u, p):\n    return np.sin(x)\nplant = Plant(name='x', f=f, " + BASE + ")\n",
                "bad.py:plant", ["bad.py", "f (", "NumPy", "jax.numpy"]),
    "not_a_plant": ("def make():\n    return 3\n", "bad.py:make", ["bad.py", "returned int, not a smojax.Plant"]),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_plant_input_exits_2_and_writes_nothing(case, tmp_path, monkeypatch, capsys):
    code, ref, words = BAD[case]
    if code is not None:
        (tmp_path / "bad.py").write_text(HEAD + code)
    cfg = _config(tmp_path, f'kind = "python"\nmodel = "{ref}"')
    monkeypatch.chdir(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    for cmd in (["run", str(cfg)], ["design", str(cfg)]):
        assert main(cmd) == 2
        err = capsys.readouterr().err
        for w in words:
            assert w in err, (case, w, err)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "__pycache__") == before


def test_structural_failures_are_named_in_the_plants_terms(tmp_path):
    # E2 = 0: the fault only drives states the disturbance does not (Example 6.1 with E = [1, 1, 0]
    # decouples with Ē2 = 0)
    e2 = _config(tmp_path, 'kind = "custom"\nA = [[-1.0, 1.0, 0.0], [0.0, -2.0, 1.0], [0.0, 0.0, -3.0]]\n'
                 'B = [[1.0], [1.0], [0.0]]\nC = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]\nD = [[0.0], [0.0], [1.0]]\n'
                 'E = [1.0, 1.0, 0.0]', gains="", name="e2")
    r = check_design(load_config(e2, {"system.decoupling": "paper"}))
    c = r.check("Ē2 ≠ 0: the fault reaches the disturbance subsystem")
    assert c.status == FAILS and c.blocking and "does not reach the disturbance subsystem" in c.detail
    assert "Another decoupling passes" in c.detail   # z2 = x3 + K·x1: the search (the default "auto") passes it
    assert check_design(load_config(e2)).check("Ē2 ≠ 0: the fault reaches the disturbance subsystem").status != FAILS
    assert "flip the sign" not in " ".join(x.detail for x in r.checks)
    # relative degree two: the fault drives an unmeasured state only
    rd = _config(tmp_path, 'kind = "custom"\nA = [[-1.0, 1.0, 0.0], [0.0, -2.0, 1.0], [0.0, 1.0, -3.0]]\n'
                 'B = [[0.0], [1.0], [0.0]]\nC = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]\nD = [[0.0], [0.0], [1.0]]\n'
                 'E = [0.0, 1.0, 1.0]', gains="", name="rd")
    c = check_design(load_config(rd)).check("C̄11Ē1 ≠ 0: relative degree one")
    assert c.status == FAILS and "does not act directly on the measured outputs" in c.detail


def test_plant_api_refuses_bad_definitions():
    with pytest.raises(PlantError, match="B missing"):
        Plant(name="x", A=np.eye(2), C=np.eye(2)[:1], D=np.ones((2, 1)), E=np.ones(2))
    with pytest.raises(PlantError, match="parameter 'k'"):
        Plant(name="x", A=np.eye(2), B=np.ones((2, 1)), C=np.eye(2)[:1], D=np.ones((2, 1)), E=np.ones(2),
              params={"k": "stiff"})
    p = Plant(name="x", A=np.eye(3), B=np.ones((3, 1)), C=np.eye(3)[:2], D=np.ones((3, 1)), E=np.ones(3),
              states=("a", "b"))
    with pytest.raises(PlantError, match="one name per state"):
        p.check()
    with pytest.raises(ConfigError, match="unknown parameter"):
        p.with_params(k=1.0)


def test_system_is_a_deprecated_name_of_plant():
    with pytest.warns(DeprecationWarning, match="use smojax.Plant"):
        from smojax.model import system
        assert system.System is Plant
