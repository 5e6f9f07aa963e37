"""smojax: Monte-Carlo robustness studies of sliding-mode fault-reconstruction observers in JAX.

Public API (the CLI `smojax run | sweep | design | report` is built on it):
  System, InputLaw, linear_system, example_61, example_62   the plant (2.1)–(2.2)
  decouple, Decoupled                                       Section 3
  Design                                                    observer (4.2)–(4.8)
  make_simulator, MetricSpec, stability_warning             the scanned step and its metrics
  load_config, Experiment, run                              experiment files and single runs
"""
import jax

jax.config.update("jax_enable_x64", True)  # float64 by default; studies may ask for float32

__version__ = "0.1.0"

from .config import ConfigError  # noqa: E402
from .config import load as load_config  # noqa: E402
from .decouple import Decoupled, decouple  # noqa: E402
from .examples import example_61, example_62  # noqa: E402
from .experiment import Experiment  # noqa: E402
from .observer import Design  # noqa: E402
from .metrics import MetricSpec  # noqa: E402
from .simulate import make_simulator, stability_warning  # noqa: E402
from .system import AssumptionError, InputLaw, System, linear_system  # noqa: E402

__all__ = ["AssumptionError", "ConfigError", "Decoupled", "Design", "Experiment", "InputLaw",
           "MetricSpec", "System", "decouple", "example_61", "example_62", "linear_system",
           "load_config", "make_simulator", "stability_warning"]

# issue 3: synthesis (4.6)–(4.8) and the design checks of Sections 2–4
from .checks import Check, DesignReport, admissibility, check_design  # noqa: E402
from .synthesis import constrained_lyap, invariant_zeros, lyap, obsv, place, synthesize  # noqa: E402

__all__ += ["Check", "DesignReport", "admissibility", "check_design", "constrained_lyap", "invariant_zeros",
            "lyap", "obsv", "place", "synthesize"]
