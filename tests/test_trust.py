"""A results folder from elsewhere is untrusted: --overwrite deletes only the files smojax recorded,
inside the folder; anything else its marker or ledger says is refused with nothing deleted.

The folders are built with the store's own writes (no simulation), so the tests cost milliseconds."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from smojax.engine import store


def tree(path: Path) -> dict:
    """Every file and link under `path` with its bytes (a link: its target), to compare before/after."""
    out = {}
    for d, dirs, names in os.walk(path):
        for n in dirs + names:
            p = Path(d) / n
            out[str(p.relative_to(path))] = (os.readlink(p) if p.is_symlink() else
                                             p.read_bytes() if p.is_file() else None)
    return out


@pytest.fixture()
def world(tmp_path):
    """A user's folder beside a results folder that smojax wrote (two files recorded, a chunk, and
    a file of the user's own), nested two empty folders deep."""
    victim = tmp_path / "victim"
    (victim / "deep").mkdir(parents=True)
    (victim / "thesis.txt").write_text("three years of work")
    (victim / "deep" / "data.csv").write_text("1,2,3\n")
    out = tmp_path / "a" / "b" / "results"
    out.mkdir(parents=True)
    store.claim(out, "sweep", ["config.toml", "meta.json"])
    store.write_text(out / "config.toml", 'name = "x"\n')
    store.write_json(out / "meta.json", {"smojax": "test", "kind": "sweep"})
    store.write_text(store.chunk_path(out, 0), "chunk")
    (out / "notes.txt").write_text("mine")
    return tmp_path, victim, out


def test_overwrite_deletes_the_recorded_files_and_never_a_parent(world):
    tmp, victim, out = world
    assert store.remove_results(out) == ["notes.txt"]
    assert sorted(os.listdir(out)) == ["notes.txt"]
    (out / "notes.txt").unlink()
    store.claim(out, "run", [])
    assert store.remove_results(out) == [] and not out.exists()
    assert (tmp / "a" / "b").is_dir()  # emptied by the removal, yet kept: not a results folder


def ledger_line(out: Path, path: str, target: Path | None = None, **kw) -> None:
    """Append a record to the ledger of `out`, by default with the true size and hash of `target`."""
    rec = {"path": path, **kw}
    if target is not None:
        rec |= {"size": target.stat().st_size, "sha256": store._sha256(target)}
    with open(out / store.LEDGER, "a") as fh:
        fh.write(json.dumps(rec) + "\n")


def hostile(kind: str, tmp: Path, victim: Path, out: Path) -> None:
    """Make the marker or ledger of `out` point at the victim's files, the way a crafted commit or a
    shared folder could."""
    thesis = victim / "thesis.txt"
    if kind == "absolute path":
        ledger_line(out, str(thesis), thesis)
    elif kind == "dot-dot":
        ledger_line(out, "../../../victim/thesis.txt", thesis)
    elif kind == "dot-dot in files":
        m = json.loads((out / store.MARKER).read_text())
        (out / store.MARKER).write_text(json.dumps(m | {"files": m["files"] + ["../../../victim"]}))
    elif kind == "absolute in files":
        m = json.loads((out / store.MARKER).read_text())
        (out / store.MARKER).write_text(json.dumps(m | {"files": m["files"] + [str(victim)]}))
    elif kind == "symlinked folder inside":
        (out / "link").symlink_to(victim)
        ledger_line(out, "link/thesis.txt", thesis)
    elif kind == "symlinked chunks folder":
        (out / "chunks" / "chunk_00000.parquet").unlink()
        (out / "chunks").rmdir()
        (out / "chunks").symlink_to(victim / "deep")
        ledger_line(out, "chunks/data.csv", victim / "deep" / "data.csv")
    elif kind == "symlinked file":
        (out / "report.md").symlink_to(thesis)
        ledger_line(out, "report.md", thesis)
    elif kind == "temporary file that is not one":
        (out / "mine.txt").write_text("mine")
        ledger_line(out, "mine.txt", tmp=True)
    elif kind == "not a record":
        with open(out / store.LEDGER, "a") as fh:
            fh.write('{"path": "notes.txt", "size": "all"}\n{"path": "meta.json", "tmp": true}\n')
    elif kind == "patterns of the old format":
        m = json.loads((out / store.MARKER).read_text())
        (out / store.MARKER).write_text(json.dumps(m | {"format": 1, "patterns": ["../../../victim/*"]}))
    else:
        raise AssertionError(kind)


HOSTILE = ["absolute path", "dot-dot", "dot-dot in files", "absolute in files", "symlinked folder inside",
           "symlinked chunks folder", "symlinked file", "temporary file that is not one", "not a record",
           "patterns of the old format"]


@pytest.mark.parametrize("kind", HOSTILE)
def test_a_hostile_marker_is_refused_with_nothing_deleted(world, kind):
    tmp, victim, out = world
    hostile(kind, tmp, victim, out)
    before = tree(tmp)
    with pytest.raises(store.ResultsExistError, match="[Nn]othing was deleted|deletes nothing"):
        store.check_target(out, overwrite=True)
    with pytest.raises(store.ResultsExistError):
        store.remove_results(out)
    assert tree(tmp) == before  # neither the victim's files nor the results folder's own


def test_a_symlinked_results_folder_is_refused(world):
    tmp, victim, out = world
    link = tmp / "link"
    link.symlink_to(out)
    before = tree(tmp)
    with pytest.raises(store.ResultsExistError, match="symbolic link"):
        store.remove_results(link)
    assert tree(tmp) == before


def test_a_hostile_marker_through_the_cli_is_one_line_exit_2(world, capsys):
    from smojax.cli import main

    tmp, victim, out = world
    hostile("dot-dot", tmp, victim, out)
    before = tree(tmp)
    exp = Path(__file__).resolve().parents[1] / "experiments/paper/ex61_fault1.toml"
    assert main(["run", str(exp), "--out", str(out), "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Nothing was deleted" in err
    assert {k: v for k, v in tree(tmp).items() if not k.endswith(".lock")} == before  # the lock file stays


# ---------------------------------------------------------------- one writer per results folder

TINY = """
[system]
kind = "example_6_1"
[solver]
t_final = 0.05
[metrics]
t_eval = 0.02
"""  # a tenth of a second of Example 6.1

STUDY = 'name = "race"' + TINY + """
[sweep]
n_per_point = 2
[sweep.random]
"disturbance.amplitude" = { uniform = [0.5, 1.5], relative = true }
"""


WRITER = """
import json, sys, time
from pathlib import Path
from smojax.engine import store
out, seed, gate = Path(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3])
(gate / f"ready{seed}").touch()
while not (gate / "go").exists():  # both processes reach the lock at the same moment
    time.sleep(0.001)
try:
    with store.writer(out):
        store.claim(out, "sweep", ["meta.json"])
        store.write_json(out / "meta.json", {"seed": seed})
        time.sleep(0.5)
except store.ResultsBusyError as exc:
    print(exc, file=sys.stderr)
    sys.exit(2)
"""


def test_two_writers_started_at_once_one_is_refused_naming_the_owner(tmp_path):
    """Two processes that write one new results folder, started at the same moment: one writes, the
    other is refused naming the first's process and host."""
    import socket
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    procs = [subprocess.Popen([sys.executable, "-c", WRITER, str(out), str(seed), str(tmp_path)], env=env,
                              stderr=subprocess.PIPE, text=True) for seed in (1, 2)]
    t_end = time.monotonic() + 60
    while not all((tmp_path / f"ready{s}").exists() for s in (1, 2)) and time.monotonic() < t_end:
        time.sleep(0.01)
    (tmp_path / "go").touch()
    done = [(p.wait(timeout=60), p.communicate()[1]) for p in procs]
    assert sorted(rc for rc, _ in done) == [0, 2], done
    w = [rc for rc, _ in done].index(0)
    assert f"process {procs[w].pid} on {socket.gethostname()}" in done[1 - w][1]
    assert json.loads((out / "meta.json").read_text()) == {"seed": w + 1}
    assert not store.lock_paths(out)[1].exists()  # released


@pytest.mark.slow
def test_a_second_sweep_is_refused_before_anything_is_written(tmp_path):
    """`smojax sweep` into a folder another process writes: one line naming the owner, exit 2,
    before JAX is imported and with nothing written."""
    import subprocess
    import sys

    cfg = tmp_path / "race.toml"
    cfg.write_text(STUDY)
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    with store.writer(out):
        r = subprocess.run([sys.executable, "-m", "smojax.cli", "sweep", str(cfg), "--out", str(out)], env=env,
                           capture_output=True, text=True, timeout=120)
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(err) == 1, r.stderr
    assert err[0].startswith(f"error: {out} is being written by another smojax: process {os.getpid()} on ")
    assert not out.exists()


def test_a_dead_writers_lock_is_taken_over_with_a_message(tmp_path):
    """The owner file of a process that died (its flock went with it), and the staging folder it
    left, are taken over and removed, each with a message."""
    import io
    import subprocess
    import sys

    out = tmp_path / "study"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    lock, owner = store.lock_paths(out)
    owner.write_text(json.dumps({"pid": dead.pid, "host": "h", "started": "then", "command": ["smojax"]}))
    left = tmp_path / ".study.staging-abc123"
    left.mkdir()
    (left / "meta.json").write_text("{}")
    err = io.StringIO()
    with store.writer(out, stream=err):
        assert json.loads(owner.read_text())["pid"] == os.getpid()
        with pytest.raises(store.ResultsBusyError, match=f"process {os.getpid()} on"):
            with store.writer(out, stream=io.StringIO()):
                pass
    assert f"left by process {dead.pid} on h" in err.getvalue() and "taking it over" in err.getvalue()
    assert f"removed {left}" in err.getvalue() and not left.exists()
    assert not owner.exists()


# ---------------------------------------------------------------- checked before anything is written

COMPARE = 'name = "cmp"' + TINY + """
[sweep]
n_per_point = 1
[sweep.compare]
"observer.injection" = ["smooth", "super_twisting"]
[sweep.variant.super_twisting.set]
"observer.k1" = [5.1, 2.2]
"observer.k2" = [64.0, 74.0]
[sweep.grid]
"disturbance.amplitude" = [0.5, 1.0]
"""


GAINS = '[sweep.variant.super_twisting.set]\n"observer.k1" = [5.1, 2.2]\n"observer.k2" = [64.0, 74.0]\n'
SWEEP = "[sweep]\nn_per_point = 1\n"
GRID = '"disturbance.amplitude" = [0.5, 1.0]'
BAD = {  # case: (text of COMPARE, what replaces it, the refusal)
    "a variant without its gains": (GAINS, "", "needs observer.k1 and observer.k2"),
    "fraction 0": (SWEEP, SWEEP + "convergence = { fraction = 0 }\n", "fraction' = 0 must be"),
    "negative tolerance": (SWEEP, SWEEP + "convergence = { fraction = 0.5, tolerance = -0.1 }\n", "tolerance"),
    "logspace through 0": (GRID, '"disturbance.amplitude" = { logspace = [0.0, 1.0, 2] }', "logspace"),
}


@pytest.mark.parametrize("case", BAD)
def test_a_comparison_is_refused_before_anything_is_written(tmp_path, case):
    """A bad variant (the super-twisting law without its gains, though it comes second), a
    convergence table out of range, or a logspace through 0, is refused before the folder exists."""
    from smojax.config import ConfigError, load
    from smojax.study.compare import run_compare

    old, new, message = BAD[case]
    f = tmp_path / "cmp.toml"
    f.write_text(COMPARE.replace(old, new))
    with pytest.raises(ConfigError, match=message):
        run_compare(load(f), tmp_path / "out", progress=False)
    assert sorted(os.listdir(tmp_path)) == ["cmp.toml"]


# ---------------------------------------------------------------- the compilation cache's folder

@pytest.mark.parametrize("value, env, want", [
    ("OFF", {}, None), (" off ", {}, None), ("Off\n", {}, None),
    ("~/xc", {"HOME": "/home/u"}, Path("/home/u/xc")), ("/var/cache/x", {}, Path("/var/cache/x")),
    (None, {"HOME": "/nonexistent"}, None), (None, {}, None),
    (None, {"XDG_CACHE_HOME": "/xdg"}, Path("/xdg/smojax/xla")),
])
def test_the_cache_folder_is_parsed_strictly(value, env, want):
    import jax

    from smojax.engine.runner import CACHE_ENV, cache_dir

    old = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        assert cache_dir(env=env | ({CACHE_ENV: value} if value is not None else {})) == want
    finally:
        jax.config.update("jax_compilation_cache_dir", old)


@pytest.mark.parametrize("value, env", [("xc", {}), ("~/xc", {}), ("", {}), ("  ", {"HOME": "/h"})])
def test_a_cache_folder_that_is_not_one_is_refused(value, env):
    from smojax.config import ConfigError
    from smojax.engine.runner import CACHE_ENV, cache_dir

    with pytest.raises(ConfigError, match="give an absolute folder .* or off"):
        cache_dir(env=env | {CACHE_ENV: value})


# ---------------------------------------------------------------- no tracebacks

EX61 = str(Path(__file__).resolve().parents[1] / "experiments/paper/ex61_fault1.toml")


def test_an_unexpected_exception_is_one_line_naming_a_bug_report(tmp_path, capsys, monkeypatch):
    from smojax import cli

    def broken(args):
        cli._out(args, {"name": "x"})
        raise RuntimeError("something smojax did not foresee\nsecond line")

    monkeypatch.setattr(cli, "cmd_run", broken)
    out = tmp_path / "res" / "study"
    assert cli.main(["run", EX61, "--out", str(out)]) == cli.EXIT_BUG
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: unexpected RuntimeError: something smojax did not foresee.")
    report = Path(err.split("the traceback is in ")[1].split(":")[0])
    assert report.parent == out.parent and "Traceback" in report.read_text() and "broken" in report.read_text()


def test_sigterm_stops_like_ctrl_c(capsys, monkeypatch):
    import signal
    import time

    from smojax import cli

    def study(args):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(10)

    monkeypatch.setattr(cli, "cmd_sweep", study)
    before = signal.getsignal(signal.SIGTERM)
    assert cli.main(["sweep", EX61]) == 143
    assert capsys.readouterr().err == "terminated\n" and signal.getsignal(signal.SIGTERM) == before


@pytest.mark.parametrize("text", ["x = " + "[" * 5000 + "]" * 5000, "[" + ".".join(["a"] * 2000) + "]\nk = 1"])
def test_deeply_nested_toml_is_refused_in_one_line(tmp_path, capsys, text):
    from smojax.cli import main

    f = tmp_path / "deep.toml"
    f.write_text(text)
    assert main(["run", str(f)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nested more than 24 deep" in err


@pytest.mark.parametrize("argv, message", [
    (["run", EX61, "--set", "solver.t_final=1e9"], "recorded steps × 19 trace columns"),
    (["tune", str(Path(EX61).parents[1] / "tune/ex61_noise.toml"), "--set", "tune.train=1000000000000"],
     "tune.train = 1,000,000,000,000 samples"),
])
def test_a_computation_too_big_for_memory_is_refused_with_the_figure(tmp_path, capsys, argv, message):
    from smojax.cli import main

    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "TiB of memory" in err and "--max-memory" in err
    assert not (tmp_path / "out").exists()


def test_max_memory_lowers_and_raises_the_limit(tmp_path, capsys):
    from smojax.cli import main

    assert main(["run", EX61, "--max-memory", "1K", "--out", str(tmp_path / "out")]) == 2
    assert "above the --max-memory limit (1 KiB)" in capsys.readouterr().err
    assert main(["run", EX61, "--max-memory", "lots"]) == 2
    assert "give a size such as 16G" in capsys.readouterr().err


# ---------------------------------------------------------------- messages that say what is wrong

@pytest.mark.parametrize("model, message", [
    ("/etc/passwd:plant", "'/etc/passwd' is not a Python file (its name does not end in .py)"),
    ("~/no_such_plant_smojax.py:plant", f"plant file '{Path.home()}/no_such_plant_smojax.py' does not exist; fix"),
    ("{tmp}/exit7.py:plant", "exit7.py raised SystemExit: 7 (at "),
])
def test_a_plant_reference_that_cannot_be_imported_says_why(tmp_path, capsys, model, message):
    from smojax.cli import main

    (tmp_path / "exit7.py").write_text("import sys\nsys.exit(7)\n")
    argv = ["run", EX61, "--set", "system.kind=python", "--set", f"system.model={model.format(tmp=tmp_path)}"]
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err


@pytest.mark.parametrize("f, message", [
    ("x * jnp.nan", "f is not finite at 4096 of 4096 points sampled for the Lipschitz estimate"),  # NaN everywhere
    ("jnp.full_like(x, jnp.nan)", "f is not finite at 4096 of 4096 points"),  # its Jacobian is 0
    ("jnp.cbrt(x - x[0])", "its Jacobian is not finite at 4096 of 4096 points"),  # finite, but ∂/∂x at x₁ − x₁ = 0
])
def test_a_plant_whose_f_is_not_finite_is_refused_naming_f_and_the_point(tmp_path, capsys, f, message):
    from smojax.cli import main

    (tmp_path / "bad.py").write_text(f"import jax.numpy as jnp\nfrom smojax import Plant\n\n\ndef f(t, x, u, p):\n"
                                     f"    return {f}\n\n\nplant = Plant(name='bad', A=[[0.0, 1.0, -0.9], [4.9, -2.0, "
                                     "1.0], [-0.1, 0.0, -1.0]], B=[[1.0], [1.0], [1.0]], C=[[0.0, 1.0, 0.0], [0.0, 0.0, "
                                     "1.0]], D=[[0.0], [1.0], [1.0]], E=[5.0, 1.0, -14.0], f=f)\n")
    out = tmp_path / "d.json"
    argv = ["design", EX61, "--set", "system.kind=python", "--set", f"system.model={tmp_path}/bad.py:plant"]
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: plant 'bad' (") and message in err, err
    assert "f (" in err and "bad.py, line 5)" in err and ", e.g. at t = " in err and "[design] box" in err
    assert not out.exists()


def test_a_section_set_as_a_value_names_the_section():
    from smojax.config import ConfigError, load

    with pytest.raises(ConfigError, match=r"'tune' is a section \(\[tune\]\), not a key; set one of its keys"):
        load(EX61, ["tune=5"])


def test_infinite_tune_bounds_are_refused(tmp_path, capsys):
    from smojax.cli import main

    tune = tmp_path / "tune.toml"
    text = (Path(EX61).parents[1] / "tune/ex61_noise.toml").read_text()
    tune.write_text(text.replace("bounds = [1e-3, 1.0]", "bounds = [1e-3, inf]", 1))
    assert main(["tune", str(tune), "--out", str(tmp_path / "out")]) == 2
    assert "bounds must be [low, high], two finite numbers with low < high, got [0.001, inf]" in capsys.readouterr().err


def test_a_damaged_marker_says_what_to_do_without_naming_a_missing_option(tmp_path):
    (tmp_path / store.MARKER).write_text("{oops")
    with pytest.raises(store.ResultsExistError) as e:
        store.read_marker(tmp_path)
    assert "--out" not in str(e.value) and "move it away or delete it yourself" in str(e.value)


def test_a_tune_map_over_600_decades_is_drawn(tmp_path):
    """Bounds [1e-300, 1e300] on a log scale: the map is drawn with log₁₀ of the parameter on a linear
    axis (a log axis over 600 decades made matplotlib raise OverflowError and lose the tune)."""
    import numpy as np
    import pandas as pd

    from smojax.report.plots import save_png
    from smojax.report.tune import _path_on_map

    axes = [np.geomspace(1e-300, 1e300, 3), np.geomspace(2.0, 40.0, 3)]
    keys = ["observer.delta3", "observer.rho1"]
    grid = {"axes": [a.tolist() for a in axes], "objective": [[1.0, np.nan, np.inf]] * 3, keys[0]: 1.0, keys[1]: 10.0}
    path = pd.DataFrame({"run": [0, 0], "step": [0, 1], keys[0]: [1e-3, 1e250], keys[1]: [5.0, 6.0]})
    fig = _path_on_map(grid, path, keys, [True, True])
    assert fig.axes[0].get_xscale() == "linear" and fig.axes[0].get_yscale() == "log"
    assert fig.axes[0].get_xlabel().startswith("log₁₀ ")
    save_png(fig, tmp_path / "map.png", dpi=40)
    assert (tmp_path / "map.png").stat().st_size > 0
