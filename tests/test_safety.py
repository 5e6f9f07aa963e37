"""Never lose a user's files or results, and refuse bad input with one line `error: …` (exit 2).

Each test reproduces one way results or user files were lost or a traceback was printed; tiny
studies (0.2 s, four samples) keep them fast."""
from __future__ import annotations

import errno
import io
import itertools
import json
import os
import shlex
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from smojax.engine import store as results
from smojax.study import resume as sweep_resume
from smojax.cli import main
from smojax.config import ConfigError, load
from smojax.study.sweep import run_sweep
from smojax.study.plan import plan
from smojax.report.dispatch import make_report
from tables import assert_same_table

ROOT = Path(__file__).resolve().parents[1]
EX61 = str(ROOT / "experiments/paper/ex61_fault1.toml")
FAST = ["--set", "solver.t_final=0.2", "--set", "metrics.t_eval=0.1", "--set", "metrics.t_end=0.2"]
STUDY = textwrap.dedent('''
    name = "tiny"
    seed = 3
    [system]
    kind = "example_6_1"
    [fault]
    kind = "sin_u"
    t0 = 0.05
    [solver]
    dt = 1e-3
    t_final = 0.2
    [metrics]
    t_eval = 0.1
    [sweep]
    n_per_point = 2
    [sweep.grid]
    "observer.rho1" = [5.0, 10.0]
    [sweep.random]
    "disturbance.amplitude" = { uniform = [0.5, 1.5], relative = true }
''')
N = 4


def quiet(**kw):
    return dict(progress=False, stream=io.StringIO(), **kw)


@pytest.fixture(scope="module")
def study_file(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("study") / "tiny.toml"
    p.write_text(STUDY)
    return p


@pytest.fixture(scope="module")
def finished(study_file, tmp_path_factory):
    """A complete study in chunks of 1 (four chunk files) with its report."""
    out = tmp_path_factory.mktemp("fin") / "out"
    res = run_sweep(load(study_file), out, chunk_size=1, finish=make_report, **quiet())
    return res


def user_folder(path: Path, config=False) -> Path:
    path.mkdir(parents=True)
    (path / "thesis.txt").write_text("three years of work")
    (path / "src").mkdir()
    (path / "src" / "main.c").write_text("int main(void) { return 0; }\n")
    if config:
        (path / "config.toml").write_text("# my own config\n")
    return path


def same_files(path: Path) -> dict:
    return {str(p.relative_to(path)): p.read_bytes() for p in path.rglob("*") if p.is_file()}


# ---------------------------------------------------------------- 1–4: deleting what is not ours


def test_run_overwrite_refuses_a_user_folder(tmp_path, capsys):
    v = user_folder(tmp_path / "v")
    before = same_files(v)
    assert main(["run", EX61, "--out", str(v), "--overwrite", *FAST]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "not a smojax results folder" in err and "not deleting" in err
    assert same_files(v) == before


@pytest.mark.slow
def test_run_overwrite_keeps_the_users_files_in_a_results_folder(tmp_path):
    from smojax.study.run import run

    out = tmp_path / "r"
    cfg = load(EX61, [a for a in FAST if a != "--set"])
    run(cfg, out)
    marker = json.loads((out / results.MARKER).read_text())
    assert marker["format"] == results.FORMAT and marker["kind"] == "run"
    assert {"config.toml", "meta.json", "metrics.json", "trace.parquet"} <= set(marker["files"])
    (out / "notes.txt").write_text("mine")
    first = json.loads((out / "metrics.json").read_text())
    (out / "trace.parquet").unlink()  # one of ours gone: nothing to delete
    (out / "metrics.json").write_text("edited")  # one of ours changed since: it may be the user's now
    with pytest.raises(results.ResultsExistError, match="metrics.json changed since smojax wrote it"):
        run(cfg, out, overwrite=True)
    assert (out / "metrics.json").read_text() == "edited" and (out / "config.toml").is_file()
    (out / "metrics.json").unlink()
    run(cfg, out, overwrite=True)
    assert (out / "notes.txt").read_text() == "mine" and json.loads((out / "metrics.json").read_text()) == first
    assert "notes.txt" not in json.loads((out / results.MARKER).read_text())["files"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left


@pytest.mark.parametrize("name", ["../../etc", "/tmp/x", "", ".hidden", "a/b", "a b"])
def test_a_name_is_a_plain_folder_name(name):
    with pytest.raises(ConfigError, match="must be a plain folder name"):
        load(EX61, {"name": name})


def test_a_file_stem_becomes_a_valid_name(tmp_path):
    f = tmp_path / "my study (v2).toml"
    f.write_text('[system]\nkind = "example_6_1"\n')
    assert load(f).name == "my_study__v2_"


def test_empty_name_cannot_delete_results(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    shipped = tmp_path / "results" / "ex62"
    shipped.mkdir(parents=True)
    (shipped / "report.md").write_text("shipped")
    assert main(["run", EX61, "--set", 'name=""', "--overwrite", *FAST]) == 2
    assert "plain folder name" in capsys.readouterr().err
    assert (shipped / "report.md").read_text() == "shipped"


def test_sweep_overwrite_refuses_a_user_folder_with_a_config(study_file, tmp_path):
    v = user_folder(tmp_path / "v", config=True)
    before = same_files(v)
    with pytest.raises(results.ResultsExistError, match="not a smojax results folder"):
        run_sweep(load(study_file), v, overwrite=True, **quiet())
    assert same_files(v) == before


def test_legacy_results_folder_is_never_deleted_from(tmp_path):
    """A folder written before the ledger (a smojax meta.json, or a format-1 marker) records no sizes
    or hashes: --overwrite deletes nothing in it and says what to do."""
    old = tmp_path / "old"
    old.mkdir()
    (old / "meta.json").write_text(json.dumps({"smojax": "0.1", "kind": "run"}))
    for f in ("config.toml", "report.md", "fault.png", "state_x1.png"):
        (old / f).write_text("x")
    before = same_files(old)
    with pytest.raises(results.ResultsExistError, match="did not record its files' sizes and hashes"):
        results.remove_results(old)
    (old / results.MARKER).write_text(json.dumps({"format": 1, "kind": "run", "files": ["config.toml"]}))
    with pytest.raises(results.ResultsExistError, match="did not record"):
        results.check_target(old, overwrite=True)
    assert same_files(old) == before | {results.MARKER: (old / results.MARKER).read_bytes()}


@pytest.mark.slow
def test_sweep_overwrite_computes_apart_and_ctrl_c_keeps_the_old_study(study_file, finished, tmp_path):
    import shutil

    out = tmp_path / "study"
    shutil.copytree(finished.out, out)
    before = same_files(out)

    def interrupt(c):
        raise KeyboardInterrupt

    err = io.StringIO()
    with pytest.raises(KeyboardInterrupt):
        run_sweep(load(study_file, {"seed": 4}), out, overwrite=True, chunk_size=2, on_chunk=interrupt,
                  progress=False, stream=err)
    assert "untouched" in err.getvalue()
    assert same_files(out) == before
    assert [p.name for p in tmp_path.iterdir()] == ["study"]  # the staging folder is gone
    (out / "mine.txt").write_text("mine")
    res = run_sweep(load(study_file, {"seed": 4}), out, overwrite=True, chunk_size=2, **quiet())
    assert res.meta["seed"] == 4 and res.meta["n_chunks"] == 2
    assert sorted(p.name for p in (out / "chunks").iterdir()) == ["chunk_00000.parquet", "chunk_00001.parquet"]
    assert (out / "mine.txt").read_text() == "mine"
    assert not (out / "report.md").exists()  # the old report went with the old study


# ---------------------------------------------------------------- 5: the resume command


@pytest.mark.slow
def test_printed_resume_command_runs_as_printed(study_file, tmp_path, capsys, monkeypatch):
    """Started as `python -m smojax.cli sweep …` and stopped after one chunk, the command it prints is
    run as printed, in a new process: it exits 0 and finishes the study with the rows of a study run
    straight through."""
    from smojax.study import chunks

    out = tmp_path / "o"
    finish = chunks.Engine.finish
    calls = []

    def finish_then_stop(self, handle):
        if calls:
            raise KeyboardInterrupt
        calls.append(1)
        return finish(self, handle)

    monkeypatch.setattr(chunks.Engine, "finish", finish_then_stop)
    argv = ["sweep", str(study_file), "--out", str(out), "--chunk-size", "1", "--dtype", "float32",
            "--set", "observer.rho2=11.0"]
    monkeypatch.setattr(sys, "orig_argv", [sys.executable, "-m", "smojax.cli", *argv])  # as the user ran it
    assert main(argv) == 130
    err = capsys.readouterr().err
    cmd = err.split("resume with:\n")[1].strip().splitlines()[0]
    assert cmd.startswith(f"{shlex.quote(sys.executable)} -m smojax.cli sweep "), cmd
    assert "--chunk-size 1" in cmd and "--dtype float32" in cmd and "--set observer.rho2=11.0" in cmd
    assert json.loads((out / "meta.json").read_text())["chunks_done"] == 1
    done = subprocess.run(shlex.split(cmd), capture_output=True, text=True, cwd=tmp_path, timeout=240, check=False)
    assert done.returncode == 0, done.stdout + done.stderr
    meta = json.loads((out / "meta.json").read_text())
    assert meta["complete"] and meta["chunks_done"] == N and meta["chunk_size"] == 1 and meta["dtype"] == "float32"
    assert [sess["chunks"] for sess in meta["sessions"]] == [1, N - 1]  # the first chunk was not redone
    monkeypatch.setattr(chunks.Engine, "finish", finish)
    straight = run_sweep(load(study_file, ["observer.rho2=11.0"]), tmp_path / "straight", chunk_size=1,
                         dtype="float32", **quiet())
    # float32 in two processes: the CLI's process compiles with its own device split and XLA flags, which
    # round differently (measured 9e-6 relative on rms_error after 200 steps); the draws stay bit for bit
    assert_same_table(pd.read_parquet(out / "samples.parquet"), straight.samples, rtol=1e-4)


def test_resume_command_names_the_executable():
    cmd = sweep_resume.resume_command(Path("o"), "s.toml", [], program="/venv/bin/python -m smojax.cli",
                                      chunk_size=8, dtype="float64", force=True)
    assert cmd == "/venv/bin/python -m smojax.cli sweep s.toml --chunk-size 8 --dtype float64 --force --out o --resume"


# ---------------------------------------------------------------- 6: finding the chunks still to do


def test_done_chunks_of_a_5000_chunk_plan_reads_each_file_once(tmp_path, monkeypatch):
    cfg = load(None, {"system.kind": "example_6_1", "solver.t_final": 0.2, "metrics.t_eval": 0.1,
                      "sweep.n_per_point": 5000,
                      "sweep.random": {"disturbance.amplitude": {"uniform": [0.5, 1.5], "relative": True}}})
    p = plan(cfg, chunk_size=1)
    assert p.n_chunks == 5000
    out = tmp_path / "o"
    results.chunk_dir(out).mkdir(parents=True)
    done = list(range(0, 5000, 50))
    for c in done:
        pq.write_table(pa.table({"sample": p.chunk_samples(c)}), results.chunk_path(out, c))
    results.chunk_path(out, 7).write_bytes(b"PAR1 truncated")  # a crash mid-write: redone
    pq.write_table(pa.table({"sample": np.array([1, 2])}), results.chunk_path(out, 9))  # wrong rows
    (results.chunk_dir(out) / "notes.txt").write_text("not a chunk")
    reads = []
    real = sweep_resume.chunk_is_complete
    monkeypatch.setattr(sweep_resume, "chunk_is_complete", lambda f, s: reads.append(f) or real(f, s))
    have = sweep_resume.done_chunks(out, p)
    assert have == set(done)
    assert len(reads) == len(done) + 2  # one footer per chunk file, none for the 4 898 absent chunks


# ---------------------------------------------------------------- 7 and the kill -9: damaged tables


@pytest.mark.slow
def test_report_rebuilds_a_damaged_summary_and_keeps_figures(finished, tmp_path):
    import shutil

    from smojax.report.dispatch import make_report

    out = tmp_path / "s"
    shutil.copytree(finished.out, out)
    (out / "summary.csv").write_text("garbage,\n1,2\n")
    make_report(out)
    md = (out / "report.md").read_text()
    assert "No grid point has results yet" not in md and "heatmap_rms_error.png" in md
    assert (out / "heatmap_rms_error.png").is_file()
    pd.testing.assert_frame_equal(pd.read_csv(out / "summary.csv"), pd.read_csv(finished.out / "summary.csv"))


@pytest.mark.slow
def test_report_rebuilds_damaged_samples_from_the_chunks(finished, tmp_path):
    import shutil

    from smojax.report.dispatch import make_report

    out = tmp_path / "s"
    shutil.copytree(finished.out, out)
    data = (out / "samples.parquet").read_bytes()
    (out / "samples.parquet").write_bytes(data[: len(data) // 2])
    make_report(out)
    assert "rebuilt from the 4 rows of chunks/" in (out / "report.md").read_text()
    assert_same_table(pd.read_parquet(out / "samples.parquet"), finished.samples)


@pytest.mark.slow
def test_kill_during_the_final_samples_write_then_resume_loses_nothing(study_file, finished, tmp_path):
    """A kill -9 while samples.parquet is written leaves the temporary file of the atomic write (and,
    on a file system that does not rename atomically, a truncated samples.parquet): --resume
    rebuilds it from the chunks and computes nothing."""
    import shutil

    out = tmp_path / "s"
    shutil.copytree(finished.out, out)
    data = (out / "samples.parquet").read_bytes()
    tmp = out / f".samples.parquet.x1y2z3w4{results.TMP_SUFFIX}"
    results._record(tmp, out, tmp=True)  # as the atomic write does before it starts
    tmp.write_bytes(data[:100])
    (out / "samples.parquet").write_bytes(data[:100])
    err = io.StringIO()
    res = run_sweep(load(study_file), out, resume=True, stream=err)
    assert "nothing to compute" in err.getvalue()
    assert_same_table(res.samples, finished.samples)
    assert_same_table(pd.read_parquet(out / "samples.parquet"), finished.samples)
    assert len(res.meta["sessions"]) == 1  # nothing was computed: no new session, no new timings
    assert res.meta["run_seconds"] == finished.meta["run_seconds"]
    assert results.remove_results(out) == []  # the leftover temporary file is smojax's too


# ---------------------------------------------------------------- errors, not tracebacks


def test_read_only_output_is_found_before_simulating(tmp_path, capsys, study_file, monkeypatch):
    from smojax.study import run as run_mod

    ro = "/sys/smojax-test-read-only"  # not writable, even by root
    monkeypatch.setattr(run_mod, "simulate_run", lambda exp: pytest.fail("simulated before the folder check"))
    for argv in (["run", EX61, "--out", ro, *FAST], ["sweep", str(study_file), "--out", ro],
                 ["design", EX61, "--out", ro + "/d.json"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("error: cannot write") and "choose another --out" in err, err


def test_disk_full_mid_sweep_says_how_to_resume(study_file, tmp_path, capsys, monkeypatch):
    out = tmp_path / "full"
    real = results.write_parquet
    n = []

    def fill_up(path, df):
        if Path(path).parent.name == "chunks" and n:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        n.append(1)
        real(path, df)

    monkeypatch.setattr(results, "write_parquet", fill_up)
    assert main(["sweep", str(study_file), "--out", str(out), "--chunk-size", "1"]) == 2
    err = capsys.readouterr().err
    assert "\nerror: writing" in "\n" + err and "No space left on device" in err
    assert "resume with:" in err and "--chunk-size 1" in err and "--resume" in err
    meta = json.loads((out / "meta.json").read_text())
    assert meta["chunks_done"] == 1 and meta["complete"] is False


@pytest.mark.parametrize("sets, message", [
    (["sweep.n_per_point=1000000000000"], "would need about"),
    (["sweep.n_per_point=1e12"], "must be a positive integer"),
    (["seed=18446744073709551616"], "in [0, 2⁶³)"),
    (["seed=9223372036854775808"], "in [0, 2⁶³)"),
])
def test_size_and_seed_limits(study_file, tmp_path, capsys, sets, message):
    out = tmp_path / "o"
    assert main(["sweep", str(study_file), "--out", str(out), *(x for s in sets for x in ("--set", s))]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err, err
    assert not out.exists()


@pytest.mark.slow
def test_design_out_never_overwrites_other_files(finished, tmp_path, capsys):
    own = tmp_path / "notes.json"
    own.write_text("not json at all")
    for target, message in ((own, "not a design report"), (finished.out / "meta.json", "inside the results folder")):
        before = target.read_bytes()
        assert main(["design", EX61, "--out", str(target)]) == 2
        err = capsys.readouterr().err
        assert message in err, err
        assert target.read_bytes() == before
    good = tmp_path / "d.json"
    assert main(["design", EX61, "--out", str(good)]) == 0
    assert main(["design", EX61, "--out", str(good)]) == 0  # a design report may be replaced


@pytest.mark.slow
def test_study_json_without_config_is_refused(study_file, finished, tmp_path):
    import shutil

    out = tmp_path / "s"
    shutil.copytree(finished.out, out)
    (out / "study.json").write_text(json.dumps({"n_samples": 4}))
    with pytest.raises(results.ResultsExistError, match='study.json is damaged \\(no "config" table\\)'):
        run_sweep(load(study_file), out, resume=True, **quiet())


@pytest.mark.slow
def test_config_folder_and_cpu_devices(tmp_path, capsys, finished):
    assert main(["run", str(finished.out), "--out", str(tmp_path / "o")]) == 2
    assert "is a folder, not a TOML experiment file (it holds config.toml: give that)" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["sweep", EX61, "--cpu-devices", "0"])
    assert exc.value.code == 2 and "--cpu-devices: 0 must be ≥ 1" in capsys.readouterr().err


@pytest.mark.slow
def test_files_follow_the_umask(finished):
    assert results.umask() == 0o022, "the test assumes the usual umask"
    for p in [finished.out, *finished.out.rglob("*")]:
        mode = stat.S_IMODE(p.stat().st_mode)
        assert mode == (0o755 if p.is_dir() else 0o644), (p, oct(mode))


def test_meta_is_written_after_each_chunk(study_file, tmp_path):
    out = tmp_path / "m"
    seen = []
    run_sweep(load(study_file), out, chunk_size=1,
              on_chunk=lambda c: seen.append(json.loads((out / "meta.json").read_text())), **quiet())
    assert [m["chunks_done"] for m in seen] == [1, 2, 3, 4]
    assert all(m["complete"] is False for m in seen)
    runs = [m["run_seconds"] for m in seen]  # cumulative: every chunk adds its time
    assert 0 < runs[0] and all(a < b for a, b in itertools.pairwise(runs))
    assert [m["samples_computed"] for m in seen] == [1, 2, 3, 4]


@pytest.mark.slow
def test_existing_study_error_mentions_resume(study_file, finished, capsys):
    assert main(["sweep", str(study_file), "--out", str(finished.out)]) == 2
    err = capsys.readouterr().err
    assert "--resume to finish it" in err and "--overwrite" in err


def test_version_and_report_help(capsys):
    with pytest.raises(SystemExit):
        main(["--version"])
    assert capsys.readouterr().out.startswith("smojax ")
    with pytest.raises(SystemExit):
        main(["report", "--help"])
    out = capsys.readouterr().out
    assert "a results folder written by" in out and "--chatter-limit" in out


def test_config_errors_come_before_jax_is_imported(tmp_path):
    code = ("import sys; from smojax.cli import main; rc = main(['run', %r, '--set', 'observer.delta_3=1']); "
            "print(rc, 'jax' in sys.modules)" % EX61)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.stdout.split() == ["2", "False"], r.stdout + r.stderr  # refused, and JAX never imported
    assert "did you mean 'observer.delta3'" in r.stderr
