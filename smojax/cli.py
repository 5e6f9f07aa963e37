"""Command line: smojax run | sweep | design | report."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .config import ConfigError
from .results import ResultsExistError
from .system import AssumptionError


def _out(args, cfg) -> Path:
    return Path(args.out) if args.out else Path("results") / cfg["name"]


def _load(args) -> dict:
    from .config import load

    return load(args.config, args.set)


def cmd_run(args) -> int:
    from .run import run

    cfg = _load(args)
    _admissible(cfg, args.force)
    out = _out(args, cfg)
    res = run(cfg, out, overwrite=args.overwrite)
    m = res.metrics
    print(f"{cfg['name']}: rms_error = {m['rms_error']:.4g}, max_error = {m['max_error']:.4g}, "
          f"chatter_tv = {m['chatter_tv']:.4g}/s, reach_time = {m['reach_time']:.4g} s, "
          f"diverged = {m['diverged']}  (compile {res.meta['compile_seconds']:.2f} s, "
          f"run {res.meta['run_seconds']:.2f} s)")
    _report(out)
    print(f"results in {out}")
    return 0


def cmd_sweep(args) -> int:
    from .sweep import run_sweep

    cfg = _load(args)
    _admissible(cfg, args.force)
    out = _out(args, cfg)
    run_sweep(cfg, out, resume=args.resume, overwrite=args.overwrite, chunk_size=args.chunk_size,
              dtype=args.dtype, args=args)
    _report(out)
    print(f"results in {out}")
    return 0


def cmd_design(args) -> int:
    from .checks import design_command

    cfg = _load(args)
    return design_command(cfg, args)


def cmd_report(args) -> int:
    path = _report(Path(args.dir), required=True)
    print(f"report: {path}")
    return 0


def _admissible(cfg, force: bool) -> None:
    """Run the design checks first; refuse an inadmissible design unless --force (issue 3)."""
    try:
        from .checks import admissibility
    except ImportError:
        return
    admissibility(cfg, force=force, stream=sys.stderr)


def _report(out: Path, required: bool = False):
    try:
        from .report import make_report
    except ImportError:
        if required:
            raise
        return None
    return make_report(out)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="smojax", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp, out=True):
        sp.add_argument("config", help="TOML experiment file")
        sp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config key by its dotted path, e.g. observer.delta3=0.1")
        if out:
            sp.add_argument("--out", help="results folder (default results/<name>)")
            sp.add_argument("--overwrite", action="store_true", help="replace an existing results folder")
            sp.add_argument("--force", action="store_true", help="run even if the design checks fail")

    r = sub.add_parser("run", help="one scenario, with traces and figures")
    common(r)
    r.set_defaults(func=cmd_run)

    s = sub.add_parser("sweep", help="a Monte-Carlo study")
    common(s)
    s.add_argument("--resume", action="store_true", help="finish an interrupted study in --out")
    s.add_argument("--chunk-size", type=int, default=None, help="samples per chunk (memory bound)")
    s.add_argument("--dtype", choices=("float64", "float32"), default=None)
    s.set_defaults(func=cmd_sweep)

    d = sub.add_parser("design", help="transformation, gains and the paper's conditions, as a report")
    common(d, out=False)
    d.add_argument("--out", help="where to write design.json (default: beside the config)")
    d.set_defaults(func=cmd_design)

    rp = sub.add_parser("report", help="(re)draw the report of a results folder")
    rp.add_argument("dir")
    rp.set_defaults(func=cmd_report)
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, AssumptionError, ResultsExistError, ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
