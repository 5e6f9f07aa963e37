"""The suite computes in float64, as the CLI does (importing smojax changes no JAX setting).

Compiled programs are kept in the suite's own folder, .pytest_cache/d/xla (`engine.use_compilation_cache`,
with the traced programs of `engine.programs` beside them), shared by the workers, by the CLI processes
the tests start and by later runs: a study that another test already ran (the same config, batch and
devices) is loaded instead of traced and compiled again, 0.6 s of CPU instead of 6 s for the tiny studies
here. Every program is kept, however fast it compiled. SMOJAX_XLA_CACHE=off (or a folder) overrides it.
"""
import os

import jax
import pytest

jax.config.update("jax_enable_x64", True)


def pytest_configure(config):
    cache = getattr(config, "cache", None)  # absent under -p no:cacheprovider: then no folder is kept
    os.environ.setdefault("SMOJAX_XLA_CACHE", str(cache.mkdir("xla")) if cache is not None else "off")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")  # the CLI processes' setting too
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    from smojax.engine.runner import use_compilation_cache

    use_compilation_cache()


@pytest.hookimpl(tryfirst=True)  # before xdist reads the xdist_group marks (pytest-xdist's --dist loadgroup)
def pytest_collection_modifyitems(config, items):
    """How the two workers share the suite (`--dist loadgroup` in pyproject.toml).

    * The tests of a module that use its module-scoped fixtures (a study run once, a results folder)
      form one xdist group, so they run on one worker and each fixture is computed once. Spread over both
      workers, each worker computed it (test_worst's linear study: 27 s of CPU, twice).
    * The other tests go one at a time to whichever worker is free, the tests marked slow first: a
      worker that takes a 40-s test last leaves the other core idle meanwhile.
    """
    if not hasattr(config, "workerinput"):  # not an xdist worker's collection: a serial run keeps the file order
        return
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        if info and any(d and d[-1].scope == "module" for d in info.name2fixturedefs.values()):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)  # stable: file order within each
