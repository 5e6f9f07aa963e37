"""Programs kept across runs (`engine.programs`): what their key holds, and a kept program that is
loaded instead of traced gives the same numbers. The suite's compilation cache is off; these tests
keep their programs in a tmp folder."""
import importlib
import sys
from collections import namedtuple
from types import SimpleNamespace

import jax
import numpy as np
import pytest

from smojax import Experiment, load_config
from smojax.config.study import parse_study
from smojax.engine import programs
from smojax.engine.runner import ChunkRunner

EX61 = "experiments/paper/ex61_fault1.toml"
State = namedtuple("State", "count mu")  # an optimiser's state
SHORT = {"solver.t_final": 0.05, "metrics.t_eval": 0.0, "metrics.t_end": 0.05, "output.record_dt": 0.01}


@pytest.fixture
def kept(tmp_path, monkeypatch):
    """The programs' folder: a tmp one (the compilation cache itself stays off)."""
    monkeypatch.setattr(programs, "folder", lambda: tmp_path / "exported")
    return tmp_path / "exported"


def _key(key=None, leaves=(np.zeros(3),), devices=None):
    leaves = list(leaves)
    return programs.program_key({"cfg": {"a": 1}} if key is None else key, jax.tree.structure(leaves), leaves,
                                [None] * len(leaves), jax.devices() if devices is None else devices)


def test_the_key_changes_with_the_config_its_values_and_the_arguments():
    base = _key()
    assert _key() == base  # the same program, the same key
    assert _key({"cfg": {"a": 1, "b": 2}}) != base  # another structure
    assert _key({"cfg": {"a": 2}}) != base  # another value (dt sets the number of steps)
    assert _key({"cfg": {"a": 1.0}}) != base  # 1.0 is not 1
    assert _key(leaves=(np.zeros(4),)) != base and _key(leaves=(np.zeros(3, np.float32),)) != base


def test_the_key_changes_with_the_jax_version_and_the_device_set(monkeypatch):
    base = _key()
    cpu = SimpleNamespace(platform="cpu", device_kind="cpu")
    assert _key(devices=[cpu]) == _key(devices=[cpu])
    assert _key(devices=[cpu, cpu]) != _key(devices=[cpu])  # two devices: another program
    assert _key(devices=[SimpleNamespace(platform="gpu", device_kind="NVIDIA H100")]) != _key(devices=[cpu])
    real = programs._versions()
    monkeypatch.setattr(programs, "_versions", lambda: {**real, "jax": "0.0.1"})
    assert _key() != base


def test_the_key_changes_with_a_user_plant_file(tmp_path, monkeypatch):
    """A plant (or plugin) file the program calls is hashed with the program: edited, a new key."""
    src = tmp_path / "my_plant_for_key.py"
    src.write_text("def f(t, x, u, p):\n    return x\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.import_module("my_plant_for_key")
    try:
        base = _key()
        assert str(src.resolve()) in programs.user_sources()
        src.write_text("def f(t, x, u, p):\n    return 2 * x\n")
        assert _key() != base
    finally:
        sys.modules.pop("my_plant_for_key", None)


def test_a_kept_program_is_loaded_not_traced_and_gives_the_same_numbers(kept):
    traced = []

    def fn(p):
        traced.append(1)
        return {"y": jax.numpy.sin(p["x"]) * p["k"], "z": (p["x"].sum(),)}

    args = ({"x": np.linspace(0.0, 1.0, 5), "k": np.float64(3.0)},)
    first = programs.compile_program(fn, args, key="sin")
    assert len(traced) == 1 and len(list(kept.glob("*.jaxexport"))) == 1
    second = programs.compile_program(fn, args, key="sin")
    assert len(traced) == 1  # loaded: not traced again
    a, b, direct = first(*args), second(*args), jax.jit(fn)(*args)
    assert jax.tree.structure(b) == jax.tree.structure(direct)
    for x, y in zip(jax.tree.leaves(b), jax.tree.leaves(direct)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_array_equal(np.asarray(a["y"]), np.asarray(b["y"]))
    (kept / next(kept.iterdir()).name).write_bytes(b"not a program")  # a damaged file: made again
    n = len(traced)
    programs.compile_program(fn, args, key="sin")
    assert len(traced) == n + 1


@pytest.mark.slow
def test_a_run_and_a_chunk_from_exported_programs_are_bit_for_bit_those_traced(kept, monkeypatch):
    """The run's program and a study chunk's (sharded, two outputs) called through their export,
    against the same programs traced and compiled directly (explicit Euler: the cheapest to compile)."""
    from smojax.study.run import simulate_run

    cfg = load_config(EX61, {**SHORT, "solver.scheme": "euler"})
    exp = Experiment(cfg)
    study = parse_study(exp.cfg.replace(sweep={"random": {"disturbance.phase[0,0]": {"uniform": [0.0, 6.0]}}}),
                        exp.base_params())
    got = {}
    for how, where in (("exported", lambda: kept), ("traced", lambda: None)):
        monkeypatch.setattr(programs, "folder", where)
        runner = ChunkRunner(exp.simulator(), study.sample, exp.base_params(), batch=4, key={"cfg": exp.cfg})
        got[how] = simulate_run(exp)[:2], ChunkRunner.result(runner.submit(np.arange(3)))
    assert len(list(kept.glob("*.jaxexport"))) == 2
    (m, trace), rows = got["exported"]
    (m_ref, trace_ref), rows_ref = got["traced"]
    np.testing.assert_equal(m, m_ref)  # reach_time: nan in both (a 0.05 s run does not reach the band)
    np.testing.assert_array_equal(trace.to_numpy(), trace_ref.to_numpy())
    assert jax.tree.structure(rows) == jax.tree.structure(rows_ref)
    for x, y in zip(jax.tree.leaves(rows), jax.tree.leaves(rows_ref)):
        np.testing.assert_array_equal(x, y)


def test_jit_keeps_one_program_per_argument_structure(kept):
    """`programs.jit`, as tune uses it: an optimiser's state (a named tuple, a weakly typed scalar)."""
    traced = []

    def update(u, state, rate):
        traced.append(1)
        return u - rate * state.mu, State(state.count + 1, 0.5 * state.mu)

    f = programs.jit(update, key="descent")
    u, s = f(np.ones(2), State(np.int32(0), np.full(2, 2.0)), 0.1)
    u, s = f(u, s, 0.1)  # the same structure: the same program
    assert len(traced) == 1 and isinstance(s, State) and int(s.count) == 2
    np.testing.assert_allclose(np.asarray(u), [1 - 0.2 - 0.1] * 2)
    again = programs.jit(update, key="descent")  # a new process, as it were: loaded, not traced
    again(np.ones(2), State(np.int32(0), np.full(2, 2.0)), 0.1)
    assert len(traced) == 1


def test_the_lipschitz_jacobian_is_kept_only_for_a_named_function():
    """A module-level f is named by module and name (its source is in the key); a lambda or a
    closure, whose captured values a name does not fix, is traced on every run."""
    from smojax.model.examples import EXAMPLE_6_1
    from smojax.study.checks import _kept_name

    assert _kept_name(EXAMPLE_6_1) == "smojax.model.examples:_f_61"
    c = 0.5
    assert _kept_name(EXAMPLE_6_1.replace(f=lambda t, x, u, p: 0 * x)) is None
    assert _kept_name(EXAMPLE_6_1.replace(f=lambda t, x, u, p, c=c: c * x)) is None

    def closure(t, x, u, p):
        return c * x

    assert _kept_name(EXAMPLE_6_1.replace(f=closure)) is None
    assert _kept_name(EXAMPLE_6_1.replace(f=None)) is None


def test_the_lipschitz_estimate_is_kept_and_computed_again_for_another_box(kept, monkeypatch):
    """The estimate read back is the one computed; a changed input (the box) computes it again."""
    from smojax.model.decoupling import decouple
    from smojax.model.examples import EXAMPLE_6_1
    from smojax.study import checks

    dec = decouple(EXAMPLE_6_1)
    first = checks.lipschitz_estimate(EXAMPLE_6_1, dec, 10.0, samples=64)
    (path,) = kept.glob("*.json")
    good = path.read_text()
    path.write_text('{"value": [1.0, 2.0, 3.0]}')  # not two numbers: computed again
    assert checks.lipschitz_estimate(EXAMPLE_6_1, dec, 10.0, samples=64) == first
    assert path.read_text() == good
    monkeypatch.setattr(checks, "_fbar_jacobians", lambda *a: pytest.fail("computed, not read back"))
    assert checks.lipschitz_estimate(EXAMPLE_6_1, dec, 10.0, samples=64) == first
    with pytest.raises(pytest.fail.Exception):
        checks.lipschitz_estimate(EXAMPLE_6_1, dec, 5.0, samples=64)
