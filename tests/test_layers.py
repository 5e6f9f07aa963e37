"""The package's layering: import-linter's contracts (pyproject.toml) hold and the import graph is
acyclic. A new import that climbs a layer, or ties two modules into a cycle, fails here."""
from pathlib import Path

import grimp
from importlinter.cli import lint_imports

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_are_kept():
    assert lint_imports(config_filename=str(ROOT / "pyproject.toml"), no_cache=True) == 0


def _cycle(graph, modules):
    """One import cycle among `modules` (a list of names), or None."""
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for n in sorted(graph.find_modules_directly_imported_by(m)):
            if state.get(n) == "open":
                return stack[stack.index(n):] + [n]
            if n not in state:
                found = visit(n)
                if found:
                    return found
        state[m] = "done"
        stack.pop()
        return None

    for m in sorted(modules):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def test_import_graph_is_acyclic():
    graph = grimp.build_graph("smojax")
    modules = graph.modules
    assert len(modules) > 40  # the whole package was read, not an empty graph
    assert _cycle(graph, modules) is None, " → ".join(_cycle(graph, modules))


def test_cycle_finder_finds_a_cycle():
    class G:  # a → b → c → a, and d alone
        edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}

        def find_modules_directly_imported_by(self, m):
            return self.edges[m]

    assert _cycle(G(), ["d", "a", "b", "c"]) == ["a", "b", "c", "a"]
    G.edges["c"] = set()
    assert _cycle(G(), ["a", "b", "c", "d"]) is None
