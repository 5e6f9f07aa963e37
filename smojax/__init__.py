"""smojax: Monte-Carlo robustness studies of sliding-mode fault-reconstruction observers in JAX.

Public API (the CLI `smojax run | sweep | design | report` is built on it):
  Plant, InputLaw, linear_system, example_61, example_62    the plant (2.1)–(2.2)
  decouple, Decoupled                                       Section 3
  Design                                                    observer (4.2)–(4.8)
  SCHEMES, ButcherTableau, Scheme                           integration schemes (registry)
  INJECTIONS, InjectionLaw                                  injection laws (registry)
  FAULTS, NOISES                                            fault and noise kinds (registries)
  METRICS, MetricSpec                                       the metric table and window
  make_simulator, step, stability_warning                   the scanned step
  load_config, Config, Experiment                           experiment files: TOML → a typed Config

Importing smojax changes no JAX setting. The CLI runs in float64 (`jax_enable_x64`); a library user
who wants float64 turns it on, or scopes it with `jax.enable_x64(True)`.
"""
# The names below are imported on first use (PEP 562), so that `import smojax.config` or the CLI's
# argument and config checks do not import JAX: a mistyped key is refused at once.
_LAZY = {
    "Config": "config.spec", "ConfigError": "registry", "load_config": ("config", "load"), "Decoupled": "model.decoupling", "decouple": "model.decoupling",
    "example_61": "model.examples", "example_62": "model.examples", "Experiment": "config.experiment", "INJECTIONS": "dynamics.injection",
    "InjectionLaw": "dynamics.injection", "METRICS": "dynamics.metrics", "MetricSpec": "dynamics.metrics", "Design": "dynamics.observer",
    "SCHEMES": "dynamics.schemes", "ButcherTableau": "dynamics.schemes", "Scheme": "dynamics.schemes", "stability_warning": "dynamics.schemes",
    "FAULTS": "dynamics.signals", "NOISES": "dynamics.signals", "make_simulator": "dynamics.simulate", "step": "dynamics.simulate",
    "AssumptionError": "model.system", "InputLaw": "model.system", "System": "model.system", "linear_system": "model.system",
    "Check": "study.checks", "DesignReport": "study.checks", "admissibility": "study.checks", "check_design": "study.checks",
    "constrained_lyap": "model.synthesis", "invariant_zeros": "model.synthesis", "lyap": "model.synthesis", "obsv": "model.synthesis",
    "place": "model.synthesis", "synthesize": "model.synthesis", "propose": "model.synthesis",
    "PLANTS": "model.plants", "register_plant": "model.plants", "Plant": "model.system", "PlantError": "model.system",
}


def _version() -> str:
    """The installed version (importlib.metadata: 50–500 ms to import, so only when asked)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("smojax")
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "0+unknown"


def __getattr__(name):
    if name == "__version__":
        globals()[name] = _version()
        return globals()[name]
    where = _LAZY.get(name)
    if where is None:
        raise AttributeError(f"module 'smojax' has no attribute {name!r}")
    module, attr = where if isinstance(where, tuple) else (where, name)
    import importlib

    value = getattr(importlib.import_module(f"smojax.{module}"), attr)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY) | {"__version__"})


__all__ = ["AssumptionError", "ButcherTableau", "Check", "Config", "ConfigError", "Decoupled", "Design", "DesignReport",
           "Experiment", "FAULTS", "INJECTIONS", "InjectionLaw", "InputLaw", "METRICS", "MetricSpec", "NOISES",
           "PLANTS", "Plant", "PlantError", "SCHEMES", "Scheme", "admissibility", "check_design", "constrained_lyap", "decouple",
           "example_61", "example_62", "invariant_zeros", "linear_system", "load_config", "lyap",
           "make_simulator", "obsv", "place", "propose", "register_plant", "stability_warning", "step", "synthesize"]
