"""Every experiment file shipped under experiments/ runs end to end through the CLI, at a tiny size.

Each file is loaded as a user would load it and shrunk by `tiny`: a short horizon, one or two values per
grid dimension, one or two samples per grid point, one tuning step. It is written back to TOML
(plant and plugin files named relative to where it is written, as a results folder's config.toml
names them), then `smojax run | sweep | tune --no-report` runs it (the reports have tests of their
own; drawing one per shipped file would cost a minute of the suite); a study runs again on the other
batching (`solver.batching`: vmap or soa) and must give the same rows to round-off. A shipped file that no longer loads or
runs fails here, and so does a study that breaks only when its own combination of keys (plant,
batching, scheme, observer implementation) meets the engine.
"""
from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from smojax import registry
from smojax.cli import main
from smojax.config import for_folder, load, to_toml
from smojax.dynamics.injection import INJECTIONS
from tables import assert_same_table

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
SHIPPED = sorted(p for p in EXPERIMENTS.rglob("*.toml"))
T_FINAL = 0.1  # [s]: 100 sensor samples at 1 kHz, 2000 steps at the smallest shipped uniform dt


def _fewer(spec):
    """A grid dimension with at most two values (a list, or a logspace/linspace table)."""
    if isinstance(spec, list):
        return spec[:2]
    if isinstance(spec, dict):
        out = dict(spec)
        for k in ("logspace", "linspace"):
            if k in out:
                out[k] = [out[k][0], out[k][1], min(2, out[k][2])]
        if "values" in out:
            out["values"] = out["values"][:2]
        return out
    return spec


def tiny(cfg) -> dict:
    """`cfg` shrunk to a run of seconds, with every section it states kept (a resolved dict)."""
    c = cfg.to_dict()
    c["solver"]["t_final"] = T_FINAL
    c["metrics"]["t_eval"] = T_FINAL / 2
    c["metrics"]["t_end"] = None
    c["fault"]["t0"] = min(c["fault"]["t0"], T_FINAL / 4)
    sw = c.get("sweep")
    if sw:
        sw["n_per_point"] = 1 if "compare" in sw else 2
        if "sensitivity" in sw:  # the Saltelli design sets n_per_point: the smallest base sample count
            sw.pop("n_per_point")
            sw["sensitivity"].update(n=8, bootstrap=10)
        sw.pop("chunk_size", None)
        sw.pop("convergence", None)  # the reruns at dt/2 and dt/4 have tests of their own
        for table in [sw, *(v for k in ("variant", "law") for v in (sw.get(k) or {}).values())]:
            if "grid" in table:
                table["grid"] = {k: _fewer(v) for k, v in table["grid"].items()}
        if "compare" in sw:
            sw["compare"] = {k: v[:2] for k, v in sw["compare"].items()}
            kept = set(next(iter(sw["compare"].values())))
            for k in ("variant", "law"):
                if sw.get(k):
                    sw[k] = {name: t for name, t in sw[k].items() if name in kept}
    wo = c.get("worst")
    if wo:  # two starts, one round, the smallest budget it takes
        wo.update(starts=2, restarts=0, budget=16)
    tu = c.get("tune")
    if tu:
        tu.update(train=2, validate=2, steps=1)
        tu.pop("map", None)
        for p in tu["params"].values():
            if isinstance(p.get("start"), list):
                p["start"] = p["start"][:1]
    return c


@pytest.fixture(autouse=True)
def forget_plugins():
    """A shipped study's plugin registers its law in this process: forget the law and its module after
    the test, so that the next test this worker runs sees the package as shipped."""
    laws, modules = set(INJECTIONS.names()), set(registry._MODULES)
    yield
    for name in set(INJECTIONS.names()) - laws:
        INJECTIONS.unregister(name)
    for digest in set(registry._MODULES) - modules:
        registry._MODULES.pop(digest)


def _command(cfg: dict) -> str:
    return "tune" if cfg.get("tune") else "sweep" if cfg.get("sweep") else "run"


@pytest.mark.slow
@pytest.mark.parametrize("path", SHIPPED, ids=[str(p.relative_to(EXPERIMENTS)) for p in SHIPPED])
def test_shipped_experiment_runs_at_a_tiny_size(path, tmp_path):
    cfg = tiny(load(path))
    small = tmp_path / path.name
    small.write_text(to_toml(for_folder(cfg, tmp_path)))  # plant and plugin files named relative to it
    out = tmp_path / "out"
    assert main([_command(cfg), str(small), "--out", str(out), "--no-report"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["kind"] in {"run", "sweep", "compare", "tune"} and not (out / "report.html").exists()
    if meta["kind"] == "run":
        m = json.loads((out / "metrics.json").read_text())
        assert not m["diverged"] and m["rms_error"] >= 0
    assert load(out / "config.toml").solver.t_final == T_FINAL  # the folder's config reruns
    if meta["kind"] in ("sweep", "compare"):  # the other batching: the same rows to round-off
        other = {"vmap": "soa", "soa": "vmap"}[cfg["solver"]["batching"]]
        again = tmp_path / other
        assert main(["sweep", str(small), "--out", str(again), "--no-report", "--set", f"solver.batching={other}"]) == 0
        assert_same_table(pd.read_parquet(again / "samples.parquet"), pd.read_parquet(out / "samples.parquet"))


def test_every_kind_of_shipped_file_is_covered():
    assert {_command(load(p).to_dict()) for p in SHIPPED} == {"run", "sweep", "tune"}
    assert any("compare" in (load(p).sweep or {}) for p in SHIPPED)


RESULTS = Path(__file__).resolve().parents[1] / "results"


@pytest.mark.parametrize("folder", sorted(p.parent for p in RESULTS.glob("*/config.toml")), ids=lambda p: p.name)
def test_every_shipped_result_names_a_config_that_reruns(folder):
    """A shipped results folder is rerun from its own config.toml: it must load, its plant and plugin
    files (named relative to the folder) found, with the tables its kind of study reads."""
    cfg = load(folder / "config.toml")
    kind = json.loads((folder / "meta.json").read_text())["kind"]
    assert {"run": True, "sweep": cfg.sweep, "compare": (cfg.sweep or {}).get("compare"), "tune": cfg.tune,
            "worst": cfg.worst}[kind], kind
