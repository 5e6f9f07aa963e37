"""A comparison's `[sweep.compare]` table → `CompareSpec`: the compared key, one validated config per
variant, the shared scenarios and the reference (the table and the folder it makes are described in
smojax/study/compare.py, which runs it)."""
from __future__ import annotations

from dataclasses import dataclass

from smojax.config import Config, ConfigError, set_key, validate
from smojax.config.experiment import Experiment
from smojax.config.study import parse_study
from smojax.dynamics.injection import INJECTIONS
from smojax.dynamics.sampled import DISCRETISATIONS
from smojax.registry import check_keys

LAW_KEYS = ("grid", "set")
VARIANT_TABLES = ("variant", "law")  # [sweep.variant.<name>], and its older name [sweep.law.<name>]


@dataclass(frozen=True)
class Comparable:
    """A static config key whose values a comparison sets side by side: the registry that holds its
    names and the noun the report uses for one of them."""

    key: str
    registry: object
    noun: str          # "law", "discretisation": the report's headings and column labels
    plural: str


COMPARABLE = {c.key: c for c in (
    Comparable("observer.injection", INJECTIONS, "law", "laws"),
    Comparable("observer.discretisation", DISCRETISATIONS, "discretisation", "discretisations"),
)}
COMPARE_KEY = "observer.injection"  # the default (a folder from before `compared` was recorded)
REFERENCE_KEYS = ("rms_error", "within", "source")


def reference(sw: dict) -> dict | None:
    """`sweep.reference = { rms_error = …, within = 2.0, source = "…" }`: a number measured elsewhere
    (e.g. the continuous observer) that the report holds every variant's median rms_error against:
    per variant, the last level of the panels' dimension whose median stays within `within` × it."""
    ref = sw.get("reference")
    if ref is None:
        return None
    if not isinstance(ref, dict):
        raise ConfigError(f"'sweep.reference' = {ref!r} must be a table, e.g. reference = {{ rms_error = 0.05, "
                          "within = 2.0, source = \"results/…\" }}")
    check_keys(ref, REFERENCE_KEYS, "sweep.reference")
    for k, need in (("rms_error", True), ("within", False)):
        v = ref.get(k)
        if (v is None and need) or (v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                                        or not v > 0)):
            raise ConfigError(f"'sweep.reference.{k}' = {v!r} must be a number > 0")
    if not isinstance(ref.get("source", ""), str):
        raise ConfigError("'sweep.reference.source' must be a string (where the reference number comes from)")
    return dict(rms_error=float(ref["rms_error"]), within=float(ref.get("within", 2.0)), source=ref.get("source", ""))


@dataclass(frozen=True)
class CompareSpec:
    """key: the compared config key; variants: {name: the validated config of its study}; scenarios:
    the samples every variant shares; reference: `sweep.reference` (None: none); common_grid: the
    common [sweep.grid] keys."""

    key: str
    variants: dict
    scenarios: int
    reference: dict | None
    common_grid: tuple


def is_comparison(cfg: Config) -> bool:
    return "compare" in (cfg.sweep or {})


def compared(sw: dict) -> Comparable:
    """The comparable key of a comparison's [sweep.compare] (checked: exactly one known key)."""
    cmp = sw["compare"]
    keys = " or ".join(f"'{c.key}' = [{c.noun}, ...]" for c in COMPARABLE.values())
    if not isinstance(cmp, dict) or len(cmp) != 1 or next(iter(cmp)) not in COMPARABLE:
        raise ConfigError(f"[sweep.compare] takes one key, {keys}; got {cmp!r}")
    return COMPARABLE[next(iter(cmp))]


def compared_key(meta: dict) -> str:
    """The compared key of a comparison folder's meta.json (older folders compared injection laws)."""
    return (meta or {}).get("compared") or COMPARE_KEY


def variant_tables(sw: dict) -> tuple[str, dict]:
    """(the spelling used, {variant: its table}) of [sweep.variant.<name>] or [sweep.law.<name>]."""
    used = [t for t in VARIANT_TABLES if t in sw]
    if len(used) > 1:
        raise ConfigError("[sweep.variant.<name>] and [sweep.law.<name>] are two spellings of the same tables; "
                          "use one of them")
    name = used[0] if used else VARIANT_TABLES[0]
    per = sw.get(name, {}) or {}
    if not isinstance(per, dict):
        raise ConfigError(f"sweep.{name} must be a table: [sweep.{name}.<name>.grid] / [sweep.{name}.<name>.set]")
    return name, per


def parse_compare(cfg: Config) -> CompareSpec:
    """The comparison of `cfg`'s [sweep.compare]: {variant: the config of its study}, each the common
    [sweep] with the variant's own grid first, its `set` keys applied, `sweep.scenarios` = common
    grid points × n_per_point. Every check of the tables happens here, before anything runs."""
    sw = cfg.sweep
    what = compared(sw)
    key = what.key
    laws = sw["compare"][key]
    if not isinstance(laws, list) or not laws or len(set(map(str, laws))) != len(laws):
        raise ConfigError(f"sweep.compare.'{key}' must be a list of distinct {what.noun} names, got {laws!r}")
    for law in laws:
        what.registry[law]  # an unregistered name: ConfigError with the registered ones
    tab, per_law = variant_tables(sw)
    for law, table in per_law.items():
        if law not in laws:
            raise ConfigError(f"[sweep.{tab}.{law}]: '{law}' is not compared (sweep.compare lists {laws})")
        bad = [k for k in table if k not in LAW_KEYS]
        if bad:
            raise ConfigError(f"[sweep.{tab}.{law}]: unknown key(s) {bad}; use [sweep.{tab}.{law}.grid] for its own "
                              f"grid dimensions and [sweep.{tab}.{law}.set] for config keys fixed for it")
        for k in (table.get("grid") or {}):
            if k in (sw.get("grid") or {}) or k in (sw.get("random") or {}):
                raise ConfigError(f"[sweep.{tab}.{law}.grid]: '{k}' is also a common dimension of [sweep]")
    ref = reference(sw)
    common = {k: v for k, v in sw.items() if k not in ("compare", "reference", *VARIANT_TABLES)}
    with_common = cfg.with_values({"sweep": common})
    scenarios = parse_study(with_common, Experiment(with_common).base_params()).n_samples
    out = {}
    for law in laws:
        table = per_law.get(law, {})
        raw = cfg.with_values({"sweep": None}).to_dict()
        for k, value in ({key: law} | (table.get("set") or {})).items():
            if k.startswith("sweep"):
                raise ConfigError(f"[sweep.{tab}.{law}.set]: '{k}' is a sweep key; put it in [sweep]")
            set_key(raw, k, value)
        out[law] = validate(raw).with_values({
            "name": f"{cfg.name}-{law}",
            "sweep": dict(common, scenarios=scenarios, grid={**(table.get("grid") or {}), **(common.get("grid") or {})})})
    return CompareSpec(key=key, variants=out, scenarios=scenarios, reference=ref, common_grid=tuple(common.get("grid") or {}))
