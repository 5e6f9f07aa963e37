"""What `smojax tune` and `smojax worst` both read of a [tune] table: the options of one
[tune.params] entry, the entries as dotted keys, and whether the simulation has a gradient."""
from __future__ import annotations

from smojax.config.spec import Config

PARAM_KEYS = ("bounds", "scale", "start")  # the options of one [tune.params."<key>"] entry


def flat_params(table: dict, prefix: str = "") -> dict:
    """[tune.params] written as quoted keys or as nested TOML tables → {"dotted.key": its entry}."""
    out = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v and not set(v) & set(PARAM_KEYS):
            out.update(flat_params(v, key + "."))
        else:
            out[key] = v
    return out


def no_gradient(cfg: Config) -> str | None:
    """Why the configured simulation has no usable gradient (None: it has one): a law or scheme
    registered as not differentiable."""
    from smojax.dynamics.injection import INJECTIONS
    from smojax.dynamics.schemes import SCHEMES

    for what, obj in (("observer.injection", INJECTIONS[cfg.observer.injection]),
                      ("solver.scheme", SCHEMES[cfg.solver.scheme])):
        if not getattr(obj, "differentiable", True):
            return f"{what} = '{obj.name}' has no differentiable step"
    return None
