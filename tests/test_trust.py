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
    assert tree(tmp) == before
