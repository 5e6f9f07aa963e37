"""Command line: smojax run | sweep | design | tune | report.

Arguments, the config file and its keys are checked before JAX is imported (`smojax.config` looks
the registries' names up last), so a mistyped key is refused at once; every command then turns on
float64 (`_jax_setup`). An error in the input or the output folder is one line `error: …` saying what to
do, exit code 2, with nothing written.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import shlex
import signal
import sys
from pathlib import Path
from typing import Sequence


def _out(args, cfg) -> Path:
    args.results = Path(args.out) if args.out else Path("results") / cfg.name  # beside it: a bug report
    return args.results


def _load(args):
    from smojax.config import load

    return load(args.config, args.set)


def _jax_setup() -> None:
    """The CLI computes in float64 (studies may ask for float32) and keeps its compiled programs
    (`engine.use_compilation_cache`), the small ones too: JAX keeps by default only those that took
    a second to compile, and a warm `run` of Example 6.1 compiled its 14 small ones (its PRNG key, the
    design checks' arrays) again each time, 0.2 s of CPU. After the config is checked."""
    import jax

    from smojax.engine.runner import use_compilation_cache

    jax.config.update("jax_enable_x64", True)
    if use_compilation_cache() is not None:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def program() -> str:
    """The executable as the user ran it, for commands printed to be run again: `python -m smojax.cli`
    (the interpreter's path) when run as a module, else the script's path as typed (`smojax` when on PATH)."""
    argv = getattr(sys, "orig_argv", None) or [sys.executable, *sys.argv]
    if "-m" in argv[1:3]:
        i = argv.index("-m")
        return " ".join(shlex.quote(a) for a in (sys.executable, "-m", argv[i + 1]))
    script = sys.argv[0] if sys.argv and sys.argv[0] else "smojax"
    if os.path.basename(script) == script:  # found on PATH
        return shlex.quote(script)
    return shlex.quote(script)


def cmd_run(args) -> int:
    from smojax.engine import store as results

    cfg = _load(args)
    out = _out(args, cfg)
    results.check_target(out, overwrite=args.overwrite)  # a refused folder before any computing
    finish = _report(args, workers="run")  # figure workers, where asked for, start now: while this computes
    _jax_setup()
    from smojax.study.run import run

    cfg, warnings = _admissible(cfg, args.force)  # a bad plant or design: refused before the lock leaves a trace
    args.hold(results.writer(out))
    results.check_target(out, overwrite=args.overwrite)  # again, now as the folder's one writer
    res = run(cfg, out, overwrite=args.overwrite, finish=finish, check_convergence=args.check_convergence,
              warnings=warnings)
    print(f"{cfg.name}: {_metrics_line(res.metrics)}  (compile {res.meta['compile_seconds']:.2f} s, "
          f"run {res.meta['run_seconds']:.2f} s)")
    conv = res.metrics.get("convergence")
    if conv:
        print("convergence at dt/2: " + ", ".join(f"{k} {100 * conv[k]:.2g} %" for k in conv["values"])
              + (" — converged" if conv["converged"] else
                 f" — NOT converged (a change ≥ {100 * conv['tolerance']:g} %): the numbers are the integrator's"))
    print(_where(args, out))
    return 0


def _metrics_line(m: dict) -> str:
    """`name = value [unit]` for each metric of the table (smojax/dynamics/metrics.py) that `m` holds."""
    from smojax.dynamics.metrics import METRICS

    def value(metric):
        v = m[metric.name]
        return str(v) if isinstance(v, bool) else f"{v:.4g}" + (f" {metric.unit}" if metric.unit else "")

    return ", ".join(f"{metric.name} = {value(metric)}" for metric in METRICS if metric.name in m)


def cmd_sweep(args) -> int:
    from smojax.engine import store as results

    cfg = _load(args)  # before JAX: a config error costs nothing
    out = _out(args, cfg)
    if args.processes is None and not args.distributed:
        args.hold(results.writer(out))  # before JAX: a second writer is refused at once
    _jax_setup()
    from smojax.engine import distributed
    from smojax.config.compare import is_comparison
    from smojax.study.compare import run_compare
    from smojax.study.sweep import run_sweep, use_cpu_devices
    from smojax.study.resume import resume_command
    from smojax.report.dispatch import make_report

    if args.processes is not None and not args.distributed:  # the local launcher: N workers below
        argv = worker_argv(args.sweep_parser, args, drop=LAUNCHER_DESTS)
        return distributed.launch_cli("sweep", argv, args.processes, out, share_cores=args.cpu_devices is None)
    use_cpu_devices(args.cpu_devices)  # before JAX starts its backend: one CPU device per core
    if args.distributed:  # one process of a jax.distributed run; only process 0 writes
        try:
            distributed.initialize(args.coordinator, args.num_processes, args.process_id,
                                   init_timeout=args.init_timeout, heartbeat_timeout=args.heartbeat_timeout)
        except distributed.DistributedError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return distributed.EXIT_LOST
    lead = distributed.cluster().is_coordinator
    if lead and args.distributed:  # the one writer of a multi-process run
        args.hold(results.writer(out))
    hint = ""
    again = resume_command(out, args.config, args.set, program=program(), chunk_size=args.chunk_size,
                           dtype=args.dtype, force=args.force,
                           extra=_launcher_flags(args) if args.distributed else ())
    try:
        hint = f"Chunks finished so far are kept in {out}/chunks; resume with: {again}"
        cfg, warnings = _admissible(cfg, args.force)
        if is_comparison(cfg):
            run_compare(cfg, out, resume=args.resume, overwrite=args.overwrite, chunk_size=args.chunk_size,
                        dtype=args.dtype, resume_command=again, warnings=warnings)
            if lead and _report(args):
                make_report(out)
        else:
            run_sweep(cfg, out, resume=args.resume, overwrite=args.overwrite, chunk_size=args.chunk_size,
                      dtype=args.dtype, resume_command=again, warnings=warnings,
                      finish=_report(args, workers="sweep") if lead else None)
        if lead:
            print(_where(args, out))
    except BaseException as exc:
        if not args.distributed:
            raise
        # Exit at once: JAX's shutdown barrier would wait for a dead peer, then abort.
        distributed.abort(exc, hint=hint, user_errors=user_errors())
    distributed.shutdown()
    return 0


def _launcher_flags(args) -> list[str]:
    """The flags of a multi-process run that its resume command repeats."""
    out = ["--distributed"]
    for flag, v in (("--coordinator", args.coordinator), ("--num-processes", args.num_processes),
                    ("--process-id", args.process_id)):
        if v is not None:
            out += [flag, str(v)]
    return out


# the flags of `--processes N` itself, not handed on to its workers (smojax/engine/distributed/launcher.py)
LAUNCHER_DESTS = ("processes", "distributed", "coordinator", "num_processes", "process_id", "func")


def worker_argv(sub_parser, args, drop: Sequence[str] = ()) -> list[str]:
    """Rebuild the command line of an argparse sub-command from its parsed `args`.

    Used by `--processes N` to hand each worker the same study flags the user gave; `drop` lists
    destinations not to pass on (the launcher's own flags). Options equal to their default are left out.
    """
    argv: list[str] = []
    positional: list[str] = []
    for act in sub_parser._actions:
        if isinstance(act, argparse._HelpAction) or act.dest in drop or act.dest == argparse.SUPPRESS:
            continue
        val = getattr(args, act.dest, act.default)
        if not act.option_strings:
            positional += [str(v) for v in (val if isinstance(val, list) else [val])]
            continue
        flag = act.option_strings[-1] if act.option_strings[-1].startswith("--") else act.option_strings[0]
        if val == act.default or val is None:
            continue
        if isinstance(act, argparse._StoreTrueAction):
            argv.append(flag)
        elif isinstance(act, argparse._StoreFalseAction):
            argv.append(flag)
        elif isinstance(act, argparse._AppendAction):
            for v in val:
                argv += [flag, str(v)]
        elif isinstance(act, argparse._StoreAction):
            if act.nargs in ("*", "+") or isinstance(act.nargs, int):
                argv += [flag, *map(str, val)]
            else:
                argv += [flag, str(val)]
        else:
            raise ValueError(f"cannot pass option {flag} on to the workers (action {type(act).__name__})")
    return positional + argv


def cmd_design(args) -> int:
    cfg = _load(args)
    _jax_setup()
    from smojax.report.design import design_command

    return design_command(cfg, config=args.config, out=args.out)


def cmd_tune(args) -> int:
    from smojax.engine import store as results

    cfg = _load(args)
    out = _out(args, cfg)
    args.hold(results.writer(out))
    _jax_setup()
    from smojax.report.tune import toml_block
    from smojax.study.resume import resume_command
    from smojax.study.tune import tune

    cfg, warnings = _admissible(cfg, args.force)
    again = resume_command(out, args.config, args.set, program=program(), force=args.force, command="tune")
    res = tune(cfg, out, overwrite=args.overwrite, finish=_report(args), warnings=warnings, resume=args.resume,
               resume_command=again)
    v = res["runs"][res["best_run"]]["validation"]
    print(f"{cfg.name}: validation {res['objective']} objective {v['objective']:.4g} ± {v['objective_sem']:.2g}, "
          f"rms_error {v['rms_error']:.4g}, chatter_tv {v['chatter_tv']:.4g} 1/s  ({res['tune_seconds']:.1f} s)")
    print(toml_block(res["tuned"], cfg.to_dict()))
    print(_where(args, out))
    return 0


def cmd_worst(args) -> int:
    from smojax.engine import store as results

    cfg = _load(args)
    out = _out(args, cfg)
    _jax_setup()
    from smojax.study.worst import prepare, worst

    prepare(cfg)  # a bad [worst] table is refused before the design checks
    results.check_target(out, overwrite=args.overwrite)
    cfg, _ = _admissible(cfg, args.force)
    res = worst(cfg, out, overwrite=args.overwrite, finish=_report(args))
    w, r = res["worst"], res["random_search"]["worst"]
    print(f"{cfg.name}: worst {res['method']} objective {w['objective']:.4g} ({res['simulations']:.0f} simulations), "
          f"random search {r['objective']:.4g} ({res['random_search']['simulations']:.0f}), nominal "
          f"{res['nominal']['objective']:.4g}; at dt/2 the worst case's metrics change by "
          + ", ".join(f"{k} {100 * res['convergence'][k]:.2g} %" for k in res["convergence"]["values"]))
    print(_where(args, out))
    return 0


def cmd_report(args) -> int:
    from smojax.report.folder import read_folder

    from smojax.registry import ConfigError

    from smojax.engine import store as results

    kind = read_folder(args.dir).kind  # not a results folder: refused before anything is imported or drawn
    args.hold(results.writer(Path(args.dir)))
    if args.chatter_limit is not None and not args.chatter_limit > 0:
        raise ConfigError(f"--chatter-limit {args.chatter_limit}: must be a number > 0 (chatter_tv per second)")
    if kind in ("run", "sweep"):  # the kinds whose figures the workers draw (`report.pool`)
        from smojax.report import plots, pool

        pool.start(pool.RUN if kind == "run" else pool.SWEEP, plots.warm_up)
    _jax_setup()
    from smojax.report.dispatch import make_report

    path = make_report(Path(args.dir), chatter_limit=args.chatter_limit)
    print(f"report: {path}")
    return 0


def _where(args, out: Path) -> str:
    return f"results in {out}" + ("" if args.no_report else f", report {out / 'report.html'}")


def _report(args, workers: str | None = None):
    """What a command draws into its results folder before it is final: the report, unless --no-report
    (then matplotlib is not imported). workers: "run" starts the figure workers (`report.pool`) now,
    "sweep" when the report begins (the study itself needs every core)."""
    if args.no_report:
        return None
    from smojax.report import plots, pool
    from smojax.report.dispatch import make_report

    if workers == "run":
        pool.start(pool.RUN, plots.warm_up)
    if workers == "sweep":
        return lambda folder: (pool.start(pool.SWEEP, plots.warm_up), make_report(folder))[1]
    return make_report


def _admissible(cfg, force: bool):
    """Run the design checks first; refuse an inadmissible design unless --force. Returns the config
    to run (with the gains the design proposes where it leaves them out) and the pre-run warnings it
    printed (meta.json records them)."""
    from smojax.study.checks import admissibility

    report = admissibility(cfg, force=force, stream=sys.stderr)
    return report.config, report.prerun_warnings


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"{n} must be ≥ 1")
    return n


class _Version(argparse.Action):
    """--version: the version looked up when asked for (importlib.metadata costs every other command)."""

    def __call__(self, parser, namespace, values, option_string=None):
        from smojax import __version__

        print(f"smojax {__version__}")
        parser.exit()


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="smojax", description="Monte-Carlo robustness studies of sliding-mode "
                                "fault-reconstruction observers: smojax run | sweep | design | report.")
    p.add_argument("--version", action=_Version, nargs=0, help="show smojax's version and exit")
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp, out=True):
        sp.add_argument("config", help="TOML experiment file")
        sp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config key by its dotted path, e.g. observer.delta3=0.1")
        if out:
            sp.add_argument("--out", help="results folder (default results/<name>)")
            sp.add_argument("--overwrite", action="store_true", help="replace an existing results folder")
            sp.add_argument("--force", action="store_true", help="run even if the design checks fail")
            sp.add_argument("--no-report", action="store_true",
                            help="write the results without drawing their report (smojax report DIR draws it later)")
            sp.add_argument("--max-memory", metavar="SIZE", default=None,
                            help="refuse a computation estimated to need more memory than this (e.g. 16G; "
                                 "default: half of this machine's)")

    r = sub.add_parser("run", help="one scenario, with traces and figures")
    common(r)
    r.add_argument("--check-convergence", action="store_true",
                   help="rerun the metrics at dt/2 and dt/4 and say whether they are converged (metrics.json)")
    r.set_defaults(func=cmd_run)

    s = sub.add_parser("sweep", help="a Monte-Carlo study")
    common(s)
    s.add_argument("--resume", action="store_true", help="finish an interrupted study in --out")
    s.add_argument("--chunk-size", type=_positive_int, default=None, help="samples per chunk (memory bound)")
    s.add_argument("--dtype", choices=("float64", "float32"), default=None,
                   help="float64 (default) or float32 (sweep.dtype)")
    s.add_argument("--cpu-devices", type=_positive_int, default=None, metavar="N",
                   help="split the CPU into N JAX devices that share the chunks (default: one per core; "
                        "no effect on a GPU)")
    g = s.add_argument_group("several processes (jax.distributed)")
    g.add_argument("--processes", type=_positive_int, default=None, metavar="N",
                   help="run the study as N local worker processes (127.0.0.1, a free port)")
    g.add_argument("--distributed", action="store_true",
                   help="be one process of a multi-process run (jax.distributed.initialize); the "
                        "other flags, or JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID, "
                        "or Slurm / Open MPI, say which")
    g.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0")
    g.add_argument("--num-processes", type=int, default=None, metavar="N")
    g.add_argument("--process-id", type=int, default=None, metavar="I")
    g.add_argument("--init-timeout", type=float, default=120.0, metavar="S",
                   help="seconds to wait for all processes to join (default 120)")
    g.add_argument("--heartbeat-timeout", type=float, default=30.0, metavar="S",
                   help="seconds after which a silent process counts as dead (default 30)")
    s.set_defaults(func=cmd_sweep, sweep_parser=s)

    d = sub.add_parser("design", help="transformation, gains and the paper's conditions, as a report")
    common(d, out=False)
    d.add_argument("--out", help="where to write the JSON report (default: <config>.design.json beside the config)")
    d.set_defaults(func=cmd_design)

    t = sub.add_parser("tune", help="tune observer parameters by gradient descent through the simulation")
    common(t)
    t.add_argument("--resume", action="store_true",
                   help="continue an interrupted tuning in --out from its last completed step")
    t.set_defaults(func=cmd_tune)

    w = sub.add_parser("worst", help="the worst case inside the [sweep.random] uncertainty, by gradient ascent "
                                     "through the simulation, beside a random search of the same budget")
    common(w)
    w.set_defaults(func=cmd_worst)

    rp = sub.add_parser("report", help="(re)draw the report of a results folder",
                        description="(Re)draw report.md and report.html of a results folder from its files, "
                                    "without simulating anything.")
    rp.add_argument("dir", metavar="DIR", help="a results folder written by `smojax run` or `smojax sweep` "
                                              "(e.g. results/ex61_delta3_rho1), complete or interrupted")
    rp.add_argument("--chatter-limit", type=float, default=None, metavar="X",
                    help="the best-setting table's limit on median chatter_tv [1/s] (default: the study's "
                         "sweep.chatter_limit, else the median over the grid)")
    rp.set_defaults(func=cmd_report)
    return p


def user_errors() -> tuple[type[Exception], ...]:
    """The errors that are the user's to fix: one line `error: …`, exit code 2. Imported after the
    arguments are parsed, so that --help and --version import nothing of smojax but this module."""
    from smojax.registry import ConfigError
    from smojax.engine.store import ResultsExistError, ResultsWriteError

    return ConfigError, ResultsExistError, ResultsWriteError, ValueError, FileNotFoundError


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    terminated = []

    def on_sigterm(signum, frame):  # stop as Ctrl-C does: the study keeps its chunks and says how to resume
        terminated.append(signum)
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, on_sigterm)
    except ValueError:  # not the main thread: signals stay as they are
        previous = None
    try:
        with contextlib.ExitStack() as held:  # what a command holds while it runs: its folder's lock
            args.hold = held.enter_context
            if getattr(args, "max_memory", None) is not None:
                from smojax.study import memory

                memory.set_limit(memory.parse_size(args.max_memory))
                held.callback(memory.set_limit, None)
            return args.func(args)
    except user_errors() as exc:
        # ValueError covers the paper's assumptions (system.AssumptionError)
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file that cannot be read or written
        what = f"{exc.strerror or exc}" + (f": {exc.filename}" if exc.filename else "")
        print(f"error: {what}; check the path and its permissions and free space, then run again", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("terminated" if terminated else "interrupted", file=sys.stderr)
        return 128 + signal.SIGTERM if terminated else 130
    except Exception as exc:  # noqa: BLE001  (a bug: one line here, the traceback in a file)
        if isinstance(exc, MemoryError) or "RESOURCE_EXHAUSTED" in str(exc):  # XLA's out of memory
            what = (str(exc).strip().splitlines() or [""])[0][:200]
            print(f"error: out of memory{' (' + what + ')' if what else ''}; make the computation smaller "
                  "(solver.t_final, solver.dt, sweep.chunk_size, tune.train) and run again", file=sys.stderr)
            return 2
        print(f"error: {_bug_report(args, exc)}", file=sys.stderr)
        return EXIT_BUG
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


EXIT_BUG = 70  # EX_SOFTWARE: an internal error, not the user's input


def _bug_report(args, exc: Exception) -> str:
    """Write the traceback of an unexpected exception beside the results folder (else in the temporary
    folder) and say where, in one line."""
    import platform
    import tempfile
    import time
    import traceback

    from smojax import __version__

    where = getattr(args, "results", None) or (Path(args.dir) if getattr(args, "dir", None) else None)
    name = f"smojax-bug-{where.name if where else args.command}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.txt"
    text = (f"smojax {__version__}, Python {platform.python_version()}, {platform.platform()}\n"
            f"command: {shlex.join(getattr(sys, 'orig_argv', sys.argv))}\n\n{traceback.format_exc()}")
    path = None
    for folder in ([where.parent] if where is not None else []) + [Path(tempfile.gettempdir())]:
        try:
            folder.mkdir(parents=True, exist_ok=True)
            (folder / name).write_text(text)
            path = folder / name
            break
        except OSError:
            continue
    what = (str(exc).strip().splitlines() or [""])[0][:200]
    return (f"unexpected {type(exc).__name__}{': ' + what if what else ''}. This is a bug in smojax, not in your "
            f"input; " + (f"the traceback is in {path}: please send it" if path else "please report it")
            + " with the command and config")


if __name__ == "__main__":
    sys.exit(main())
