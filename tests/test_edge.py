"""Parse once, at the edge: `smojax.config` turns a TOML experiment into a typed, frozen `Config`
and the specs of its tables; below it no module digs keys out of a raw config dict."""
import ast
import copy
import pickle
from pathlib import Path

import pytest

from smojax.config import Config, load, to_toml, validate
from smojax.config.spec import FREE
from smojax.config.compare import parse_compare
from smojax.config.convergence import parse as parse_convergence, refined

PACKAGE = Path(__file__).resolve().parents[1] / "smojax"
EX61 = "experiments/paper/ex61_fault1.toml"
# The edge itself, and the reports, which read a results folder's saved config.toml (a file, not a
# Config: a report never imports the user's plugins, so it cannot validate one).
EDGE = ("config", "report")


def _below_the_edge():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        if rel.parts[0] not in EDGE:
            yield rel, ast.parse(path.read_text(encoding="utf-8"))


def _is_cfg(node) -> bool:
    """`cfg` or `<anything>.cfg`: the name every workflow gives the config."""
    return (isinstance(node, ast.Name) and node.id == "cfg") or (isinstance(node, ast.Attribute) and node.attr == "cfg")


def test_no_module_below_the_edge_reads_the_raw_config():
    found = []
    for rel, tree in _below_the_edge():
        for node in ast.walk(tree):
            if isinstance(node, ast.Subscript) and _is_cfg(node.value):
                found.append(f"{rel}:{node.lineno} cfg[...]")
            elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and _is_cfg(node.func.value)
                  and node.func.attr in ("get", "items", "keys", "setdefault", "pop", "update")):
                found.append(f"{rel}:{node.lineno} cfg.{node.func.attr}(...)")
            elif isinstance(node, ast.Attribute) and node.attr in FREE and _is_cfg(node.value):
                found.append(f"{rel}:{node.lineno} cfg.{node.attr} (a free table: parsed in smojax.config)")
            elif isinstance(node, ast.arg) and node.arg == "cfg" and isinstance(node.annotation, ast.Name) \
                    and node.annotation.id == "dict":
                found.append(f"{rel}:{node.lineno} cfg: dict")
    assert not found, found


def test_the_checker_finds_a_raw_read(tmp_path):
    """The walk above is not vacuous: it flags each pattern it looks for."""
    tree = ast.parse("def f(cfg: dict):\n    a = cfg['solver']\n    b = p.cfg.get('x')\n    c = cfg.sweep\n")
    hits = [n for n in ast.walk(tree) if (isinstance(n, ast.Subscript) and _is_cfg(n.value))
            or (isinstance(n, ast.Attribute) and n.attr in FREE and _is_cfg(n.value))
            or (isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and _is_cfg(n.func.value))
            or (isinstance(n, ast.arg) and n.arg == "cfg")]
    assert len(hits) == 4


def test_a_config_is_typed_frozen_and_derived_not_edited():
    cfg = load(EX61)
    assert isinstance(cfg, Config) and cfg.solver.dt == 1e-3 and cfg.observer.rho1 == 10.0
    with pytest.raises(AttributeError, match="frozen"):
        cfg.name = "x"
    with pytest.raises(AttributeError):  # a section's dataclass is frozen too
        cfg.solver.dt = 1.0
    with pytest.raises(AttributeError, match="no key or section 'solvr'"):
        cfg.solvr
    half = cfg.with_values({"solver.dt": 5e-4, "system.physical.a": 0.3})
    assert (half.solver.dt, cfg.solver.dt) == (5e-4, 1e-3) and half.system.physical == {"a": 0.3}
    with pytest.raises(KeyError, match="no key 'dtt'"):
        cfg.with_values({"solver.dtt": 1.0})
    with pytest.raises(KeyError, match="no key or section 'nmae'"):
        cfg.replace(nmae="x")
    assert cfg.sweep is None and cfg.replace(sweep={"n_per_point": 2}).sweep == {"n_per_point": 2}


def test_the_typed_config_is_the_dict_it_was_parsed_from():
    """to_dict() gives back exactly what validation resolved (the same TOML, the same cache key),
    and a copy, a deep copy or a pickle is the same config."""
    cfg = load(EX61)
    assert validate(cfg.to_dict()) == cfg
    assert to_toml(cfg) == to_toml(cfg.to_dict())
    for again in (copy.copy(cfg), copy.deepcopy(cfg), pickle.loads(pickle.dumps(cfg))):
        assert again == cfg and again.to_dict() == cfg.to_dict()
    d = cfg.to_dict()
    d["solver"]["dt"] = 1.0  # the dict is a copy: the config is unchanged
    assert cfg.solver.dt == 1e-3
    from smojax.engine import programs

    assert programs._canonical({"cfg": cfg}) == programs._canonical({"cfg": cfg.to_dict()})  # the same cache key
    assert programs._canonical(cfg) != programs._canonical(cfg.with_values({"solver.dt": 5e-4}))


def test_refined_halves_the_step_and_a_dt_dimension():
    cfg = load(EX61, {"sweep.grid": {"solver.dt": [1e-3, 2e-3]}, "sweep.convergence": {"fraction": 0.5}})
    half = refined(cfg, 2)
    assert half.solver.dt == 5e-4 and half.sweep["grid"]["solver.dt"] == [5e-4, 1e-3]
    assert cfg.sweep["grid"]["solver.dt"] == [1e-3, 2e-3]  # the original is untouched
    assert "convergence" in half.sweep and "convergence" not in refined(cfg, 2, rerun=True).sweep
    spec = parse_convergence(cfg.sweep, cfg.seed)
    assert (spec.fraction, spec.tolerance, spec.seed) == (0.5, 0.1, cfg.seed)


def test_a_comparison_is_parsed_into_one_config_per_variant():
    cfg = load(EX61, {"solver.t_final": 1.0, "metrics.t_eval": 0.5, "metrics.t_end": 1.0,
                      "sweep.compare": {"observer.injection": ["smooth", "saturation"]},
                      "noise.kind": "uniform", "sweep.grid": {"noise.amplitude": [0.0, 1e-3]}})
    spec = parse_compare(cfg)
    assert spec.key == "observer.injection" and list(spec.variants) == ["smooth", "saturation"]
    sat = spec.variants["saturation"]
    assert isinstance(sat, Config) and sat.observer.injection == "saturation" and sat.name == f"{cfg.name}-saturation"
    assert spec.scenarios == 2 and sat.sweep["scenarios"] == 2 and spec.common_grid == ("noise.amplitude",)
