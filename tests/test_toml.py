"""The results folder's config.toml is read back as the config it was written from (`config.to_toml`):
a property over arbitrary keys and values, and the cases users hit (a multi-line description, a
sweep dimension on a matrix element), and every shipped experiment's whole config as a results folder
writes it."""
import pytest
import copy
import json
import math
import tempfile
import tomllib
from pathlib import Path

from hypothesis import given, settings, strategies as st

from smojax.config import load, plain_name, to_toml
from smojax.engine.store import jsonable, write_config

keys = st.text(min_size=1, max_size=12)
scalars = st.one_of(st.booleans(), st.integers(-2**63, 2**63 - 1), st.text(max_size=20),
                    st.floats(allow_nan=False))
values = st.one_of(scalars, st.lists(scalars, max_size=4), st.lists(st.lists(st.floats(allow_nan=False), max_size=3),
                                                                    max_size=3))
section = st.dictionaries(keys, values, max_size=5)
free = st.dictionaries(keys, st.one_of(values, st.dictionaries(keys, st.one_of(values, section), max_size=3)),
                       max_size=4)
configs = st.fixed_dictionaries({"name": st.text(max_size=10)}, optional={
    "description": st.text(max_size=40), "observer": section, "solver": section, "sweep": free, "tune": free})


@pytest.mark.slow
@settings(max_examples=300, deadline=None)
@given(configs)
def test_to_toml_round_trips(cfg):
    assert tomllib.loads(to_toml(cfg)) == cfg


def test_the_cases_users_hit():
    cfg = {"name": "x", "description": 'line one\nline "two" \\ end', "seed": 3,
           "solver": {"dt": 1e-3, "bound": math.inf},
           "sweep": {"random": {"disturbance.phase[0,1]": {"uniform": [0.0, 6.283185307179586]}},
                     "grid": {"observer.delta3": [0.01, 0.1]}}}
    text = to_toml(cfg)
    assert '[sweep.random."disturbance.phase[0,1]"]' in text and '"observer.delta3" = [0.01, 0.1]' in text
    assert tomllib.loads(text) == cfg


SHIPPED = sorted((Path(__file__).resolve().parents[1] / "experiments").rglob("*.toml"))
_RESOLVED = {}


def _resolved(path):
    if path not in _RESOLVED:
        _RESOLVED[path] = load(path)
    return copy.deepcopy(_RESOLVED[path])


@pytest.mark.slow
@settings(max_examples=30, deadline=None)
@given(st.sampled_from(SHIPPED), st.text(max_size=60), st.text(max_size=12))
def test_every_config_smojax_writes_reads_back_as_itself(path, description, name_tail):
    """The whole resolved config of each shipped experiment, with an arbitrary description (multi-line,
    unicode, quotes, backslashes) and name, written as a results folder writes it (`store.write_config`:
    plant and plugin files relative to the folder) and loaded again from there, is the same config."""
    cfg = _resolved(path)
    cfg = cfg.replace(description=description, name=plain_name("n" + name_tail))
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "results" / "x"
        out.mkdir(parents=True)
        write_config(out, cfg)
        again = load(out / "config.toml")
    assert json.dumps(jsonable(again), sort_keys=True) == json.dumps(jsonable(cfg), sort_keys=True)
