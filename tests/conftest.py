"""The suite computes in float64, as the CLI does (importing smojax changes no JAX setting).

Compiled programs are kept in the suite's own folder, .pytest_cache/d/xla (`engine.use_compilation_cache`,
with the traced programs of `engine.programs` beside them), shared by the workers, by the CLI processes
the tests start and by later runs: a study that another test already ran (the same config, batch and
devices) is loaded instead of traced and compiled again, 0.6 s of CPU instead of 6 s for the tiny studies
here. Every program is kept, however fast it compiled. SMOJAX_XLA_CACHE=off (or a folder) overrides it.
"""
import os

import jax

jax.config.update("jax_enable_x64", True)


def pytest_configure(config):
    cache = getattr(config, "cache", None)  # absent under -p no:cacheprovider: then no folder is kept
    os.environ.setdefault("SMOJAX_XLA_CACHE", str(cache.mkdir("xla")) if cache is not None else "off")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")  # the CLI processes' setting too
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    from smojax.engine.runner import use_compilation_cache

    use_compilation_cache()
