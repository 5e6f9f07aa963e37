"""The text of a `DesignReport` (`smojax.study.checks`) and the `smojax design` entry point.

The maths is in `smojax.study.checks`; this module only formats: `mat` and `num` put a matrix or a number
on one line (the checks use them for their details), `render` lays out a whole report, and
`design_command` prints it and writes its JSON.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from smojax.config import to_toml
from smojax.study.checks import HOLDS, NOT_CHECKED, mat, num


def toml_block(gains: dict, how: str) -> str:
    """The synthesized gains as an [observer] block to paste into a config (`config.to_toml`, full
    precision, so that the pasted config runs exactly the design smojax run/sweep use and record)."""
    observer = {k: np.atleast_2d(np.asarray(gains[k], float)).tolist() for k in ("L1", "L2", "F1", "F2")}
    return to_toml({"observer": observer, "design": {"synthesized": how}}).strip()


def proposal_lines(prop: dict) -> list[str]:
    out = ["Proposed gains: [observer] leaves them out, so smojax synthesized them",
           f"  how: {prop['how']}",
           f"  eig(A01) = {mat(prop['poles1'])}   eig(A02) = {mat(prop['poles2'])}",
           "  smojax run/sweep use these gains and record them in the results folder's config.toml;",
           "  to fix them in your config, paste:", ""]
    out += ["    " + ln if ln else "" for ln in toml_block(prop["gains"], prop["how"]).splitlines()]
    return out + [""]


def search_lines(fs: dict) -> list[str]:
    """The search of the family of decouplings: each construction tried, how it fared, the choice."""
    out = [f"Decoupling search (Section 3): every decoupling is z2 = z2⁰ + K·v1 with K of {fs['free_parameters']} "
           "free number(s); subsystem 1 is the same for all of them up to output injection"]
    for m in fs["members"]:
        if m["error"]:
            out.append(f"  {m['label']:<12} not built: {m['error']}")
            continue
        bad = [c for c in m["conditions"] if not c["holds"]]
        state = "passes" if not bad else "fails " + "; ".join(f"{c['name']}: {c['detail']}" for c in bad)
        out.append(f"  {m['label']:<12} cond(T) = {num(m['cond_T'], 3)}: {state}")
        if m["label"] == "searched" and m["T"] is not None:
            out.append(f"               T = {mat(m['T'])}   S = {mat(m['S'])}")
    out.append(f"  chosen: {fs['chosen']}: {fs['why']}" if fs["chosen"] else f"  verdict: {fs['verdict']}")
    return out + [""]


def sensor_lines(sets: list) -> list[str]:
    """The output sets tried where no decoupling works, those that make the plant admissible first."""
    good = [x for x in sets if x["ok"]]
    out = [f"Sensor advice: {len(sets)} output set(s) tried (a measured state replacing an output or added, and "
           "[design] candidate_outputs), keeping n > p > q"]
    if good:
        out += [f"  admissible with: {x['label']} → y = [{', '.join(x['outputs'])}] ({x['why']})" for x in good]
    else:
        out.append("  none of them makes the plant admissible: no set of measured states does"
                   + ("" if any("candidate " in x["label"] for x in sets) else
                      "; [design] candidate_outputs = [[…]] tries combinations a sensor could measure"))
    out += [f"  rejected: {x['label']}: {x['why']}" for x in sets if not x["ok"]]
    return out + [""]


def render(r) -> str:
    """The text `smojax design` prints for the DesignReport `r`."""
    out = [f"smojax design: {r.name} ({r.system})", ""]
    if getattr(r, "search", None):
        out += search_lines(r.search)
    if getattr(r, "sensors", None):
        out += sensor_lines(r.sensors)
    d = r.decoupling
    if d:
        out.append(f"Decoupling (Section 3), method {d['method']!r}")
        out.append(f"  T = {mat(d['T'])}   S = {mat(d['S'])}")
        out.append(f"  Ā11 = {mat(d['A11'])}   Ā12 = {mat(d['A12'].ravel())}ᵀ   Ē1 = {mat(d['E1'])}ᵀ   C̄11 = {mat(d['C11'])}")
        out.append(f"  Ā21 = {mat(d['A21'])}   Ā22 = {mat(d['A22'])}   Ē2 = {mat(d['E2'])}   D̄2 = {mat(d['D2'])}   C̄22 = {mat(d['C22'])}")
        out.append("")
    g = r.gains
    if g:
        out.append("Gains (4.6)")
        for i in (1, 2):
            out.append(f"  L{i} = {mat(g[f'L{i}'])}   eig(A0{i}) = {mat(g[f'eig_A0{i}'])}   F{i} = {mat(g[f'F{i}'])}")
            if f"poles{i}" in g:
                if f"L{i}_from_poles" in g:
                    diff = g[f"L{i}_from_poles_diff"]
                    same = "matches observer.L{}".format(i) if diff < 1e-6 else \
                        f"observer.L{i} differs by up to {num(diff, 3)}"
                    out.append(f"    place(Ā{i}{i}, C̄{i}{i}, {mat(g[f'poles{i}'])}) = {mat(g[f'L{i}_from_poles'])} ({same})")
                else:
                    out.append(f"    place(…, {mat(g[f'poles{i}'])}) failed: {g[f'L{i}_from_poles_error']}")
        out.append("")
    if getattr(r, "proposal", None):
        out += proposal_lines(r.proposal)
    if getattr(r, "super_twisting", None):
        st = r.super_twisting
        out += ["Proposed super-twisting gains: [observer] leaves k1, k2 out (Levant's condition with a margin: k1 = 4√(C/m), k2 = 2C)",
                f"  C1 = {num(st['C1'])}, C2 = {num(st['C2'])} ({st['how']}); m = {mat(st['m'])}",
                "  the checks below use them; to run them, paste:", ""]
        out += ["    " + ln for ln in to_toml({"observer": {"k1": st["k1"], "k2": st["k2"]}}).strip().splitlines()]
        out.append("")
    if r.certificates:
        out.append("Lyapunov pairs (4.7)–(4.8)")
        for i, c in r.certificates.items():
            if c["found"]:
                out.append(f"  P{i} = {mat(c['P'])}   Q{i} = {mat(c['Q'])}   F{i} = {mat(c['F'])}   ({c['method']})")
                out.append(f"     eig P{i} = {mat(c['eig_P'])}   eig Q{i} = {mat(c['eig_Q'])}   "
                           f"‖P{i}Ē{i} − C̄{i}{i}ᵀF{i}ᵀ‖ = {c['residual']:.2g}")
            else:
                out.append(f"  P{i}: none found")
        out.append("")
    b = r.bounds
    if b:
        out.append("Bounds")
        out.append(f"  γ1 = {num(b['gamma1'])}  (|d̄| through the matching of Assumption 4.6)")
        out.append(f"  γ2 = {num(b['gamma2'])}  ({b['gamma2_how']})")
        out.append(f"  γ3 = {num(b['gamma3'])}, γ4 = {num(b['gamma4'])}  ({b['gamma34_how']})")
        out.append("")
    if r.mu:
        mu = r.mu
        parts = [f"μ{k} = {num(mu[f'mu{k}'])}" for k in range(1, 6) if f"mu{k}" in mu]
        out.append("Lemma 4.7 / 4.9 (4.11), (4.21):  " + ", ".join(parts) +
                   f";  Ē1ᵀP1Ē1 = F1C̄11Ē1 = {num(mu['m1'])}")
        out.append("")
    out.append("Checks")
    for c in r.checks:
        tag = {HOLDS: "holds", NOT_CHECKED: "not checked"}.get(c.status, "FAILS" if c.blocking else "fails (warning)")
        out.append(f"  {tag:<16} {c.name}: {c.detail}")
    out.append("")
    if r.admissible:
        w = ", ".join(c.name for c in r.warnings)
        out.append("Verdict: admissible" + (f"; sufficient conditions not met (warnings): {w}" if w else ""))
    else:
        fix = [x["label"] for x in (getattr(r, "sensors", None) or []) if x["ok"]]
        out.append("Verdict: INADMISSIBLE: " + "; ".join(c.name for c in r.failures) +
                   (f" (for every decoupling; outputs that fix it: {'; '.join(fix)})" if fix else "") +
                   ". smojax run/sweep refuse it unless --force.")
    return "\n".join(out)


def _check_design_target(path: Path) -> None:
    """Refuse to write the design report over a results folder's own file or over a file that is not
    a design report (JSON with "admissible" and "checks"); check the folder can be written."""
    from smojax.engine import store as results

    if path.exists() and not path.is_file():
        raise results.ResultsExistError(f"design --out {path}: exists and is not a file; give a .json path")
    if path.parent.is_dir() and results.folder_kind(path.parent) is not None:
        raise results.ResultsExistError(f"design --out {path}: that is inside the results folder "
                                        f"{path.parent}; give another .json path")
    if path.is_file():
        try:
            old = json.loads(path.read_text())
            ok = isinstance(old, dict) and "admissible" in old and "checks" in old
        except (ValueError, OSError):
            ok = False
        if not ok:
            raise results.ResultsExistError(f"design --out {path}: the file exists and is not a design report; "
                                            "not overwriting it. Give another .json path")
    results.check_writable(path.parent)


def design_command(cfg, config: str | Path | None, out: str | Path | None = None, stream=None) -> int:
    """`smojax design CONFIG [--out PATH]`: print the report of `cfg` (loaded from the file `config`)
    to `stream` (default sys.stdout), and write its JSON to `out` (a .json path, or a folder that gets design.json), by
    default to <config stem>.design.json beside the config (one per experiment file, so that files in
    one folder do not overwrite each other's). Returns the exit code: 0 if the design is admissible,
    1 if not (2 is left for errors in the input)."""
    from smojax.engine import store as results
    from smojax.study.checks import check_design

    stream = sys.stdout if stream is None else stream
    if out:
        path = Path(out)
        if path.is_dir() or path.suffix.lower() != ".json":
            path = path / "design.json"
    elif config is not None:
        path = Path(config).resolve().with_suffix(".design.json")
    else:
        raise ValueError("design_command: give `out` where the config came from no file")
    _check_design_target(path)
    report = check_design(cfg)
    print(render(report), file=stream)
    path.parent.mkdir(parents=True, exist_ok=True)
    results.write_text(path, json.dumps(report.to_dict(), indent=2, ensure_ascii=False) + "\n")
    print(f"\nwritten {path}", file=stream)
    return 0 if report.admissible else 1
