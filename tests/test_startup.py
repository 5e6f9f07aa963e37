"""A command imports only what it uses: `--help`, `--version` and a config refused for a key, a type or
a bound import none of JAX, SciPy, matplotlib, cvxpy, pandas (each costs 0.5–4 s to import); a run
imports neither matplotlib with --no-report, nor cvxpy and scipy.signal when its gains are given."""
import json
import os
import subprocess
import sys

import pytest

HEAVY = ("jax", "jaxlib", "scipy", "matplotlib", "cvxpy", "pandas", "pyarrow", "optax")
EX61 = "experiments/paper/ex61_fault1.toml"

# the CLI in a fresh interpreter; prints its exit code and the heavy packages it imported
PROBE = """
import json, sys
from smojax.cli import main
try:
    rc = main(sys.argv[1:])
except SystemExit as exc:
    rc = exc.code
print(json.dumps([rc, sorted({m.split('.')[0] for m in sys.modules} & set(%r))]))
""" % (HEAVY,)


def _imported(*argv):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    out = subprocess.run([sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


@pytest.mark.parametrize("argv", [["--version"], ["--help"], ["run", "--help"]])
def test_help_and_version_import_nothing_heavy(argv):
    (rc, heavy), _ = _imported(*argv)
    assert rc == 0 and heavy == []


@pytest.mark.parametrize("override, says", [("observer.rho11=1", "did you mean 'observer.rho1'"),
                                            ('observer.rho1="a"', "must be a float"),
                                            ("solver.dt=-1", "must be > 0")])
def test_a_config_error_imports_nothing_heavy(override, says):
    (rc, heavy), err = _imported("run", EX61, "--set", override)
    assert rc == 2 and says in err and "Traceback" not in err
    assert heavy == [], f"a config error imported {heavy}"


@pytest.mark.slow
def test_a_run_without_report_imports_no_plotting_and_no_synthesis(tmp_path):
    """The modules of `smojax run --no-report` up to its simulation: the run workflow, the design
    checks and the Experiment with given gains (the simulation itself is left out: it imports nothing)."""
    probe = f"""
import json, sys
from smojax.config import load
from smojax.config.experiment import Experiment
from smojax.study import run, checks
exp = Experiment(load({EX61!r}, []))
exp.design
print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in ('matplotlib', 'cvxpy')
                        or m.startswith(('scipy.signal', 'scipy.optimize', 'smojax.report')))))
"""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, check=True)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []
