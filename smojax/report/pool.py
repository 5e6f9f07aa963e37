"""A report's figures drawn by worker processes, as many at a time as there are cores.

The PNGs of a report do not depend on each other, and drawing them is all matplotlib (text layout,
Agg, the PNG encoder), one core each. `start(modules)` launches the workers early, while the command
still imports JAX and computes: their server is a fresh interpreter (`multiprocessing`'s forkserver,
never a fork of a process that runs JAX) that imports `modules`, and each worker, a fork of it,
first draws a throw-away figure (`plots.warm_up`), so that fonts, the mathtext parser and the text caches
are loaded before the first real figure. `submit(fn, *args)` then draws there; `fn` and its
arguments are pickled (a module-level function; a DataFrame).

Without `start` (the Python API, the tests), with fewer than two idle cores (`workers`), or with
`SMOJAX_FIGURE_WORKERS=0`, `submit` draws in this process, in order: the same PNGs, byte for byte. A pool that breaks (a worker
killed) has the figure drawn here instead.
"""
from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import Future

ENV = "SMOJAX_FIGURE_WORKERS"  # how many worker processes (0: draw in this process)
RUN = ("smojax.report.plots",)  # what the workers of a run's report import, and of a sweep's
SWEEP = ("smojax.report.plots", "smojax.report.sweep_plots")
MAX_WORKERS = 4  # a report has 6–10 figures: more workers than that would mostly start and wait

_executor = None


def workers() -> int:
    """The number of figure workers to use: `SMOJAX_FIGURE_WORKERS`, else the usable cores that the
    machine's load leaves idle (the 1-minute load average; at most MAX_WORKERS). Fewer than 2 means
    drawing in this process: on cores that other work keeps busy, a worker costs more than it saves
    (its start and warm-up are about a second of CPU each; measured on the shared 2 cores at load 5,
    a run's report took 2–4 s longer with two workers than in-process)."""
    env = os.environ.get(ENV, "").strip()
    if env:
        try:
            return max(0, int(env))
        except ValueError:
            return 0
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    idle = cores - (os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0)
    return max(0, min(MAX_WORKERS, cores, int(idle + 0.5)))


def start(modules: tuple[str, ...] = RUN, warm_up: Callable | None = None) -> bool:
    """Launch the workers (idempotent): their server imports `modules` (those holding the figure
    functions a command will submit), and each worker runs `warm_up()` first (a module-level
    function, e.g. `plots.warm_up`). Returns whether a pool runs."""
    global _executor
    n = workers()
    if _executor is not None or n < 2:
        return _executor is not None
    try:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(list(modules))
        _executor = ProcessPoolExecutor(n, mp_context=ctx)
        for _ in range(n if warm_up is not None else 0):
            _executor.submit(warm_up)
    except (OSError, ValueError, ImportError):  # no forkserver here (a platform, a sandbox): draw here
        _executor = None
    return _executor is not None


def stop() -> None:
    """Shut the workers down (they also end with this process)."""
    global _executor
    if _executor is not None:
        _executor.shutdown(wait=True)
        _executor = None


def running() -> bool:
    """Whether the workers run (`start`): `submit` then draws there."""
    return _executor is not None


def submit(fn: Callable, *args, **kwargs) -> Job:
    """Draw `fn(*args, **kwargs)` in a worker where the pool runs, else now; `.result()` is its value."""
    job = Job(fn, args, kwargs)
    if _executor is not None:
        try:
            job.future = _executor.submit(fn, *args, **kwargs)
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
