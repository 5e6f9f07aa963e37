"""User extensions from TOML: `plugins = [...]` and the parameters a law declares for itself.

The plugin is the shipped example experiments/plugins/my_law.py (a power-rate law with its own
exponent α, `observer.alpha`), copied into a temporary folder. The reference that does not go
through the plugin machinery: at α = 1 the power-rate law is the boundary-layer saturation law, so
on the same samples its metrics are those of `injection = "saturation"`; its implicit root is
checked against bisection. The studies are tiny (4 samples, 1 s) and use the explicit Euler
scheme (the fastest to compile), but for the comparison, which goes through the implicit form.
"""
from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from smojax.cli import main
from smojax.config import ConfigError, for_folder, load, to_toml
from smojax.dynamics.injection import INJECTIONS
from smojax.dynamics.signals import FAULTS
from smojax import registry
from smojax.engine import distributed
from smojax.study.sweep import run_sweep

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = ROOT / "experiments" / "plugins" / "my_law.py"

BASE = """
name = "plugin_study"
seed = 5
plugins = ["laws/my_law.py"]

[system]
kind = "example_6_1"

[observer]
injection = "power_rate"
delta3 = 0.05

[fault]
kind = "sin_u"
t0 = 0.2

[solver]
scheme = "{scheme}"
dt = {dt}
t_final = 1.0

[metrics]
t_eval = 0.5
"""
RANDOM = """
[sweep.random]
"disturbance.amplitude[0,0]" = { uniform = [0.5, 1.5], relative = true }
"disturbance.phase[0,1]" = { uniform = [0.0, 6.283185307179586] }
"""
STUDY = BASE.format(scheme="euler", dt=2e-4) + """
[sweep]
n_per_point = 2
chunk_size = 2

[sweep.grid]
"observer.alpha" = [1.0, 3.0]
""" + RANDOM
COMPARE = BASE.format(scheme="semi_implicit", dt=1e-3) + """
[sweep]
n_per_point = 2

[sweep.compare]
"observer.injection" = ["saturation", "power_rate"]

[sweep.variant.power_rate.grid]
"observer.alpha" = [1.0, 3.0]
""" + RANDOM
TUNE = BASE.format(scheme="euler", dt=2e-4) + RANDOM + """
[tune]
train = 2
validate = 2
steps = 1
learning_rate = 0.05

[tune.params."observer.alpha"]
bounds = [1.0, 4.0]
scale = "linear"
start = 3.0
"""
METRIC_COLUMNS = ["rms_error", "max_error", "chatter_tv", "state_rms_error"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """A study folder with the plugin in laws/ (named relative to the config files)."""
    d = tmp_path_factory.mktemp("plugins")
    (d / "laws").mkdir()
    shutil.copy(PLUGIN, d / "laws" / "my_law.py")
    for name, text in (("study.toml", STUDY), ("compare.toml", COMPARE), ("tune.toml", TUNE)):
        (d / name).write_text(text)
    yield d


@pytest.fixture(autouse=True)
def forget_the_plugin():
    """After each test, forget the law and the module that registered it (imported once per file
    content): a later config naming the file imports it again and registers the law anew, and a test
    of another module that the same worker runs next sees the package as shipped."""
    yield
    INJECTIONS.unregister("power_rate")
    registry._MODULES.pop(registry.file_hash(PLUGIN), None)


@pytest.fixture(scope="module")
def reference(folder):
    """The study through the CLI in one process: 2 grid points of α × 2 draws."""
    out = folder / "results" / "study"
    assert main(["sweep", str(folder / "study.toml"), "--out", str(out)]) == 0
    return pd.read_parquet(out / "samples.parquet")


def test_the_law_declares_its_parameter(folder, capsys):
    cfg = load(folder / "study.toml")
    assert cfg.observer.alpha == 2.0  # the declared default, from the plugin file
    assert cfg.plugins == [str(folder / "laws" / "my_law.py")]
    import hashlib

    assert cfg.plugins_sha256 == [hashlib.sha256(PLUGIN.read_bytes()).hexdigest()]
    with pytest.raises(ConfigError, match=r"'observer.alpha' = 0.5 must be in \[1, 4\]"):
        load(folder / "study.toml", ["observer.alpha=0.5"])
    with pytest.raises(ConfigError, match=r"'observer.k1' = \[0.0, 1.0\] must have every entry > 0"):
        load(folder / "study.toml", ["observer.k1=[0.0, 1.0]"])  # super_twisting's declaration, per injection
    assert main(["run", str(folder / "study.toml"), "--set", "observer.alpah=2"]) == 2
    assert "did you mean 'observer.alpha'" in capsys.readouterr().err


@pytest.mark.slow
def test_sweep_over_the_plugin_parameter_and_resume(folder, reference):
    assert reference["observer.alpha"].tolist() == [1.0, 1.0, 3.0, 3.0]
    assert not reference["diverged"].any()
    # α changes the reconstruction: the flatter law (α = 3) tracks the fault less closely
    assert (reference["rms_error"][2:].to_numpy() > 1.5 * reference["rms_error"][:2].to_numpy()).all()
    saved = (folder / "results" / "study" / "config.toml").read_text()
    assert 'plugins = ["../../laws/my_law.py"]' in saved  # relative to the results folder

    out = folder / "results" / "interrupted"

    def interrupt(chunk):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(load(folder / "study.toml"), out, progress=False, on_chunk=interrupt, stream=io.StringIO())
    assert len(list((out / "chunks").glob("chunk_*.parquet"))) == 1
    assert main(["sweep", str(folder / "study.toml"), "--out", str(out), "--resume"]) == 0
    pd.testing.assert_frame_equal(pd.read_parquet(out / "samples.parquet"), reference, check_exact=True)
    # the folder's config.toml names the plugin relative to the folder: read from there, the same file
    assert load(out / "config.toml").plugins == [str(folder / "laws" / "my_law.py")]


@pytest.mark.slow
def test_a_registered_law_stays_out_of_other_configs(folder, tmp_path):
    """Loading the plugin registers power_rate in this process; a study of another law resolves
    without its observer.alpha (nor super_twisting's k1, k2), sets it when it names it, and a folder
    written while every law's defaults were filled in (study.json holding them) still resumes."""
    load(folder / "study.toml")  # registers the plugin's law
    other = tmp_path / "smooth.toml"
    other.write_text(STUDY.replace('injection = "power_rate"', 'injection = "smooth"')
                     .replace('plugins = ["laws/my_law.py"]', "").replace('"observer.alpha" = [1.0, 3.0]',
                                                                          '"observer.delta3" = [0.05, 0.1]'))
    cfg = load(other)
    assert "power_rate" in INJECTIONS and not {"alpha", "k1", "k2"} & set(cfg.to_dict()["observer"])
    assert load(other, ["observer.injection=power_rate"]).observer.alpha == 2.0  # its own law: filled
    assert load(other, ["observer.k1=[1.0, 2.0]"]).observer.k1 == [1.0, 2.0]     # given: kept
    out = tmp_path / "old"
    assert main(["sweep", str(other), "--out", str(out), "--no-report"]) == 0
    state = json.loads((out / "study.json").read_text())
    state["config"]["observer"].update(alpha=2.0, tau=0.01)  # as an earlier version wrote it
    (out / "study.json").write_text(json.dumps(state))
    assert main(["sweep", str(other), "--out", str(out), "--resume", "--no-report"]) == 0
    state["config"]["observer"]["alpha"] = 3.0  # not a default: a different study
    (out / "study.json").write_text(json.dumps(state))
    assert main(["sweep", str(other), "--out", str(out), "--resume", "--no-report"]) == 2


def _multiprocess_possible() -> bool:
    try:
        distributed.free_port()
    except OSError:
        return False
    return hasattr(os, "fork") or sys.platform != "win32"


@pytest.mark.skipif(not _multiprocess_possible(), reason="no local TCP port for the coordinator")
@pytest.mark.slow
def test_two_worker_processes_load_the_plugin(folder, reference):
    out = folder / "results" / "two"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("XLA_FLAGS", None)
    r = subprocess.run([sys.executable, "-m", "smojax.cli", "sweep", str(folder / "study.toml"), "--out", str(out),
                        "--processes", "2", "--heartbeat-timeout", "10", "--init-timeout", "60"],
                       env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-4000:]
    assert json.loads((out / "meta.json").read_text())["processes"] == 2
    two = pd.read_parquet(out / "samples.parquet")
    # 2 processes × 1 device against 1 × 1: another per-device batch, the same numbers to round-off
    pd.testing.assert_frame_equal(two, reference, check_exact=False, rtol=1e-12)


@pytest.mark.slow
def test_alpha_one_is_the_saturation_law_in_a_comparison(folder):
    out = folder / "results" / "compare"
    assert main(["sweep", str(folder / "compare.toml"), "--out", str(out)]) == 0
    rows = pd.read_parquet(out / "samples.parquet")
    sat = rows[rows["observer.injection"] == "saturation"].set_index("scenario")
    power = rows[rows["observer.injection"] == "power_rate"]
    one = power[power["observer.alpha"] == 1.0].set_index("scenario")
    three = power[power["observer.alpha"] == 3.0].set_index("scenario")
    assert len(sat) == len(one) == len(three) == 2
    np.testing.assert_allclose(one[METRIC_COLUMNS].to_numpy(), sat[METRIC_COLUMNS].to_numpy(), rtol=1e-10)
    assert (three["rms_error"] > 1.5 * sat["rms_error"]).all()


@pytest.mark.slow
def test_tune_over_the_plugin_parameter(folder, reference):
    out = folder / "results" / "tune"
    assert main(["tune", str(folder / "tune.toml"), "--out", str(out)]) == 0
    res = json.loads((out / "tune.json").read_text())
    assert res["params"] == {"observer.alpha": {"bounds": [1.0, 4.0], "scale": "linear"}}
    assert 1.0 < res["tuned"]["observer.alpha"] < 4.0
    path = pd.read_parquet(out / "tune.parquet")
    # its validation samples 2, 3 at the start α = 3 are the sweep's samples 2, 3 (α = 3, the same draws)
    start = path[path["step"] == 0].iloc[0]
    assert start["observer.alpha"] == pytest.approx(3.0, rel=1e-12)
    assert start["validation_rms_error"] == pytest.approx(reference["rms_error"][2:].mean(), rel=1e-10)


@pytest.mark.slow
def test_power_rate_law_against_saturation_and_bisection(folder):
    load(folder / "study.toml")  # registers the plugin
    law, sat = INJECTIONS["power_rate"], INJECTIONS["saturation"]
    rng = np.random.default_rng(0)
    r = rng.normal(scale=0.3, size=200)
    m = 10.0 ** rng.uniform(-4, -1, size=200)
    g = dict(rho=10.0, delta=0.05)
    with jax.enable_x64(True):
        sigma = jnp.asarray(r)
        assert np.array_equal(law.explicit(sigma, {**g, "alpha": 1.0}, ()), sat.explicit(sigma, g, ()))
        w1, _ = jax.jit(lambda r, m: law.implicit(r, m, {**g, "alpha": 1.0}, (), 1e-3))(r, m)
        np.testing.assert_allclose(w1, sat.implicit(jnp.asarray(r), jnp.asarray(m), g, (), 1e-3)[0],
                                   rtol=1e-13, atol=1e-15)
        for alpha in (1.5, 2.0, 4.0):
            w, _ = jax.jit(lambda r, m: law.implicit(r, m, {**g, "alpha": alpha}, (), 1e-3))(r, m)
            # σ⁺ = r + m·w solved by bisection on s = |σ⁺| ∈ [0, |r|]: s + ρm·min(1, s/δ)^α = |r|
            lo, hi = np.zeros_like(r), np.abs(r)
            for _ in range(200):
                mid = 0.5 * (lo + hi)
                low = mid + g["rho"] * m * np.minimum(1.0, mid / g["delta"]) ** alpha < np.abs(r)
                lo, hi = np.where(low, mid, lo), np.where(low, hi, mid)
            s = 0.5 * (lo + hi)
            np.testing.assert_allclose(w, -g["rho"] * np.sign(r) * np.minimum(1.0, s / g["delta"]) ** alpha,
                                       rtol=1e-9, atol=1e-12)


def test_a_changed_plugin_file_is_refused(folder, tmp_path, capsys):
    (tmp_path / "laws").mkdir()
    shutil.copy(PLUGIN, tmp_path / "laws" / "my_law.py")
    (tmp_path / "study.toml").write_text(STUDY)
    cfg = load(tmp_path / "study.toml")
    (tmp_path / "saved").mkdir()
    (tmp_path / "saved" / "config.toml").write_text(to_toml(for_folder(cfg, tmp_path / "saved")))
    with open(tmp_path / "laws" / "my_law.py", "a") as f:
        f.write("\n# edited\n")
    assert main(["run", str(tmp_path / "saved" / "config.toml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "plugins[0] = '../laws/my_law.py': the plugin file has changed since this config was written" in err
    assert "delete plugins_sha256" in err and not (tmp_path / "o").exists()


def test_a_missing_or_broken_plugin_is_a_config_error(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text('plugins = ["nope.py"]\n')
    assert main(["run", str(cfg)]) == 2
    assert f"plugin file '{tmp_path / 'nope.py'}' does not exist" in capsys.readouterr().err
    (tmp_path / "bad.py").write_text("import math\ndef broken(:\n    pass\n")
    cfg.write_text('plugins = ["bad.py"]\n')
    assert main(["run", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "importing the plugin file" in err and f"(at {tmp_path / 'bad.py'}, line 2)" in err
    (tmp_path / "raises.py").write_text("x = 1\nraise RuntimeError('no license')\n")
    cfg.write_text('plugins = ["raises.py"]\n')
    assert main(["run", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "RuntimeError: no license" in err and f"(at {tmp_path / 'raises.py'}, line 2)" in err
    cfg.write_text('plugins = "laws.py"\n')
    assert main(["run", str(cfg)]) == 2
    assert "'plugins' must be a list of strings" in capsys.readouterr().err


def test_a_module_plugin_registers_a_fault_kind(tmp_path, monkeypatch):
    (tmp_path / "smojax_test_square_fault.py").write_text(
        "import jax.numpy as jnp\n"
        "from smojax.dynamics.signals import FAULTS, FaultKind\n\n\n"
        "@FAULTS.register\n"
        "class Square(FaultKind):\n"
        "    def __init__(self):\n"
        "        super().__init__('test_square', 'a·sign(sin(ω t))')\n\n"
        "    def shape(self, p, t, u):\n"
        "        return p['amplitude'] * jnp.sign(jnp.sin(p['frequency'] * t))\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        cfg = load(None, {"plugins": ["smojax_test_square_fault"], "fault.kind": "test_square"})
        import hashlib

        assert cfg.plugins == ["smojax_test_square_fault"]  # a module name stays as written
        assert cfg.plugins_sha256 == [hashlib.sha256((tmp_path / "smojax_test_square_fault.py").read_bytes()).hexdigest()]
        assert cfg.fault.kind == "test_square"
    finally:
        FAULTS.unregister("test_square")
        sys.modules.pop("smojax_test_square_fault", None)
