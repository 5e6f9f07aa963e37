"""A report's figures drawn by worker processes, several at a time (opt-in: `SMOJAX_FIGURE_WORKERS`).

The PNGs of a report do not depend on each other, and drawing them is all matplotlib (text layout,
Agg, the PNG encoder), one core each. `start(modules)` launches the workers from a thread, while
the command still imports JAX and computes: their server is a fresh interpreter (`multiprocessing`'s
forkserver, never a fork of a process that runs JAX) that imports `modules`, and each worker, a
fork of it, first draws a throw-away figure (`plots.warm_up`), so that fonts, the mathtext parser
and the text caches are loaded before the first real figure. `submit(fn, *args)` then draws there;
`fn` and its arguments are pickled (a module-level function; a DataFrame).

Without `start` (the Python API, the tests), or with `SMOJAX_FIGURE_WORKERS` unset or below 2 (see
`workers` for why that is the default), `submit` draws in this process, in order: the same PNGs,
byte for byte. A pool that breaks (a worker killed) has the figure drawn here instead.
"""
from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import Future

ENV = "SMOJAX_FIGURE_WORKERS"  # how many worker processes (0: draw in this process)
RUN = ("smojax.report.plots",)  # what the workers of a run's report import, and of a sweep's
SWEEP = ("smojax.report.plots", "smojax.report.sweep_plots")
MAX_WORKERS = 4  # a report has 6–10 figures: more workers than that would mostly start and wait

_executor = None
_starting = None  # the thread that starts the workers (`start`)


def workers() -> int:
    """The number of figure workers: `SMOJAX_FIGURE_WORKERS` (default 0: draw in this process; fewer
    than 2 is the same). Opt-in, because on the machine this was measured on (2 cores shared with
    other work, load 3–5) a warm `run` of Example 6.1 took 7.7–8.4 s with two workers against
    6.1–6.7 s in-process, even at nice −10: the workers' start and warm-up (about a second of CPU
    each) slowed the command's own computing by 1.9 s, and the nine figures took 2.15 s in the
    workers against 1.74 s here. It is for a machine whose cores are idle."""
    env = os.environ.get(ENV, "").strip()
    try:
        return max(0, int(env)) if env else 0
    except ValueError:
        return 0


def start(modules: tuple[str, ...] = RUN, warm_up: Callable | None = None) -> bool:
    """Launch the workers (idempotent), from a thread, so that this process goes on computing while
    their server imports `modules` (those holding the figure functions a command will submit) and
    each worker runs `warm_up()` (a module-level function, e.g. `plots.warm_up`): a new worker's
    start waits for its server to be ready. Returns whether workers are being started."""
    global _starting
    if _starting is not None:
        return True
    n = workers()
    if n < 2:
        return False

    def launch():
        global _executor
        try:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            ctx = mp.get_context("forkserver")
            ctx.set_forkserver_preload(list(modules))
            executor = ProcessPoolExecutor(n, mp_context=ctx)
            for _ in range(n if warm_up is not None else 0):
                executor.submit(warm_up)
            _executor = executor
        except (OSError, ValueError, ImportError):  # no forkserver here (a platform, a sandbox): draw here
            _executor = None

    _starting = threading.Thread(target=launch, name="smojax-figure-workers", daemon=True)
    _starting.start()
    return True


def _ready():
    """The workers' executor once started (None: draw here)."""
    if _starting is not None:
        _starting.join()
    return _executor


def stop() -> None:
    """Shut the workers down (they also end with this process)."""
    global _executor, _starting
    if _ready() is not None:
        _executor.shutdown(wait=True)
    _executor = _starting = None


def running() -> bool:
    """Whether the workers run (`start`): `submit` then draws there."""
    return _ready() is not None


def submit(fn: Callable, *args, **kwargs) -> Job:
    """Draw `fn(*args, **kwargs)` in a worker where the pool runs, else now; `.result()` is its value."""
    job = Job(fn, args, kwargs)
    executor = _ready()
    if executor is not None:
        try:
            job.future = executor.submit(fn, *args, **kwargs)
            return job
        except RuntimeError:  # the pool was shut down or broke: draw here
            pass
    job.value = fn(*args, **kwargs)
    return job


class Job:
    """A submitted figure: `result()` waits for it (and draws it here if its worker died)."""

    def __init__(self, fn, args, kwargs):
        self.fn, self.args, self.kwargs = fn, args, kwargs
        self.future: Future | None = None
        self.value = None

    def result(self):
        if self.future is not None:
            from concurrent.futures.process import BrokenProcessPool

            try:
                self.value = self.future.result()
            except BrokenProcessPool:
                self.value = self.fn(*self.args, **self.kwargs)
            self.future = None
        return self.value
