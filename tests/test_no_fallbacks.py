"""No silent fallback in the package source: a registry's name is looked up, never assumed.

The source of smojax/**/*.py is parsed (`ast`) and searched for three patterns:

* a default that is a registered name: `x.get("injection", "smooth")`, `name if name in REG else "rk4"`,
  `config_value(cfg, "solver.scheme") or "semi_implicit"` (an unknown or missing name silently becomes
  another one, instead of a ConfigError that lists the registered names);
* in the reports and workflows, a number standing in for a config default, `config_value(cfg,
  "observer.delta3") or 0.01` (the schema's, stated again: `report.folder.config_or_default` reads it),
  or a registered name as a parameter's default, `def draw_conditions(…, law="smooth")`;
* text cut out of a warning: `stability_warning(...).split(...)`, `w = ...warning(...); w.split(": ")[1]`
  (`schemes.StabilityWarning` is data: its caller formats the fields it needs);
* advice that names a fixed registered choice, `"… or solver.scheme = \"semi_implicit\""`, whatever the
  current one is (`schemes.implicit_alternative` and `sampled.implicit_discretisation` ask the registry).
"""
import ast
import re
from pathlib import Path

from smojax.dynamics.injection import INJECTIONS
from smojax.dynamics.sampled import DISCRETISATIONS, IMPLEMENTATIONS
from smojax.dynamics.schemes import SCHEMES
from smojax.dynamics.signals import FAULTS, NOISES
from smojax.dynamics.timegrid import GRIDS
from smojax.model.plants import PLANTS

PACKAGE = Path(__file__).resolve().parents[1] / "smojax"
# the names a config chooses from a registry; "none" is left out: it is also an English word in messages
NAMES = {n for r in (INJECTIONS, SCHEMES, DISCRETISATIONS, IMPLEMENTATIONS, FAULTS, NOISES, GRIDS, PLANTS)
         for n in r} - {"none"}
ADVICE = re.compile(r'\b(?:use|or) (?:solver\.scheme|observer\.discretisation|observer\.injection) = "(\w+)"')
TEXT_OPS = {"split", "rsplit", "partition", "rpartition", "replace", "find", "index", "strip", "splitlines"}


def _registered(node) -> bool:
    return isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in NAMES


def _is_lookup(node) -> bool:
    """A read of a config value: x.get(...), config_value(...), x[...]."""
    if isinstance(node, ast.Call):
        f = node.func
        return (isinstance(f, ast.Attribute) and f.attr == "get") or (isinstance(f, ast.Name) and f.id == "config_value")
    return isinstance(node, ast.Subscript)


def _warning_call(node) -> bool:
    f = node.func if isinstance(node, ast.Call) else None
    name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
    return "warning" in name


def _root(node):
    """The innermost receiver of a chain a.b(...)[...].c(...)."""
    while isinstance(node, (ast.Attribute, ast.Subscript, ast.Call)):
        node = node.func if isinstance(node, ast.Call) else node.value
    return node


def fallbacks(source: str, filename: str = "<source>") -> list[str]:
    """'file:line: what' for each fallback pattern in `source`."""
    tree = ast.parse(source)
    found = []
    report = any(part in filename.replace("\\", "/") for part in ("/report/", "/study/"))
    warned = {t.id for n in ast.walk(tree) if isinstance(n, ast.Assign) and _warning_call(n.value)
              for t in n.targets if isinstance(t, ast.Name)}
    for node in ast.walk(tree):
        line = getattr(node, "lineno", 0)
        if report and isinstance(node, (ast.FunctionDef, ast.Lambda)):  # what a study chose, read from its config
            found += [f"{filename}:{line}: a registered name as a parameter default: {d.value!r}"
                      for d in node.args.defaults + [x for x in node.args.kw_defaults if x is not None] if _registered(d)]
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            found += [f"{filename}:{line}: fixed advice: {m.group(0)}" for m in ADVICE.finditer(node.value)
                      if m.group(1) in NAMES]
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get"
                and len(node.args) == 2 and _registered(node.args[1])):
            found.append(f"{filename}:{line}: a registered name as a default: {ast.unparse(node)}")
        elif (isinstance(node, ast.IfExp) and isinstance(node.test, ast.Compare)
              and any(isinstance(o, (ast.In, ast.NotIn)) for o in node.test.ops)
              and (_registered(node.body) or _registered(node.orelse))):
            found.append(f"{filename}:{line}: a registered name where a lookup fails: {ast.unparse(node)}")
        elif isinstance(node, ast.BoolOp) and isinstance(node.op, ast.Or) and any(map(_is_lookup, node.values[:-1])):
            last = node.values[-1]
            if _registered(last) or (report and isinstance(last, ast.Constant)
                                     and isinstance(last.value, (int, float)) and not isinstance(last.value, bool)
                                     and any(isinstance(v, ast.Call) and isinstance(v.func, ast.Name)
                                             and v.func.id == "config_value" for v in node.values[:-1])):
                found.append(f"{filename}:{line}: a default stated again: {ast.unparse(node)}")
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in TEXT_OPS:
            root = _root(node.func.value)
            chain_call = node.func.value
            while isinstance(chain_call, (ast.Attribute, ast.Subscript)):
                chain_call = chain_call.value
            if (isinstance(root, ast.Name) and root.id in warned) or _warning_call(chain_call):
                found.append(f"{filename}:{line}: a warning's text cut up: {ast.unparse(node)}")
    return found


def test_the_detector_finds_each_pattern():
    """The patterns the package had, each found (so that the search below can fail)."""
    bad = '''
scheme = sol.get("scheme", "semi_implicit")
law = law if law in INJECTIONS else "smooth"
kind = config_value(cfg, "observer.injection") or "smooth"
w = stability_warning("euler", design, dec, Ts)
head = w.split(": ", 1)[1].split(". ")[0].replace("dt·", "Ts·")
tail = self.warning().split(". ")[0]
msg = f"dt = {dt}; use a smaller dt or solver.scheme = \\"semi_implicit\\"."
'''
    assert {"smooth", "semi_implicit", "implicit", "sampled", "uniform"} <= NAMES  # read from the registries
    hits = fallbacks(bad)
    assert {int(h.split(":")[1]) for h in hits} == {2, 3, 4, 6, 7, 8}, hits
    band = "band = (config_value(cfg, 'metrics.band_rel') or 1.0) * (config_value(cfg, 'observer.delta3') or 0.01)"
    assert len(fallbacks(band, "smojax/report/run.py")) == 2
    assert len(fallbacks("def draw(ax, *, limit=None, law='smooth'):\n    pass", "smojax/report/x.py")) == 1
    fine = '''
law = INJECTIONS[config_value(cfg, "observer.injection")]
names = ", ".join(sorted(params)) or "none"
w = stability_warning("euler", design, dec, Ts)
text = w.text() if w else ""
parts = line.split(": ")
t_end = config_value(cfg, "metrics.t_end") or config_value(cfg, "solver.t_final")
msg = f"use a smaller dt or solver.scheme = \\"{alt}\\"."
'''
    assert fallbacks(fine, "smojax/report/x.py") == []


def test_the_package_has_no_fallback():
    files = sorted(PACKAGE.rglob("*.py"))
    assert len(files) > 40
    found = [h for f in files for h in fallbacks(f.read_text(), str(f.relative_to(PACKAGE.parent)))]
    assert not found, "silent fallbacks:\n" + "\n".join(found)

