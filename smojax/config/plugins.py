"""The config's `plugins = ["my_laws.py", "pkg.module"]`: user files that register extensions.

Each entry is a Python file (a path relative to the config file) or an importable module. It is
imported before the config's names and keys are checked, so that the injection laws, schemes, fault
and noise kinds it registers, and the parameters its laws declare, are known there. A plugin is
recorded as a plant file is (`system.model`): by its absolute path and its SHA-256
(`plugins_sha256`, one per plugin, "" for a module without a source file), so that a results
folder's config.toml (the paths rewritten relative to the folder: `relative`) reruns the same code
and refuses a file changed since. The workers of `smojax sweep --processes N` re-read the config,
and with it this key, so every process registers the same plugins.
"""
from __future__ import annotations

from pathlib import Path

from smojax.registry import ConfigError, import_source, relative_source, resolve_source

EXAMPLE = 'plugins = ["my_laws.py"] (a path relative to the config file, or a module name)'


def _strings(key: str, value) -> list[str]:
    if not (isinstance(value, list) and all(isinstance(v, str) for v in value)):
        raise ConfigError(f"'{key}' must be a list of strings, e.g. {EXAMPLE}; got {value!r}")
    return value


def resolve(refs, recorded, base: Path | None) -> tuple[list[str], list[str]] | None:
    """Import the plugins `refs` (relative to `base`, the config file's folder); returns (their
    resolved references, their SHA-256s), or None for no plugins. A recorded hash (`recorded`, from
    `plugins_sha256`) must match the file as it is now."""
    if refs is None or refs == []:
        if recorded:
            raise ConfigError("'plugins_sha256' is given without 'plugins'; delete it, or name the plugins: " + EXAMPLE)
        return None
    refs = _strings("plugins", refs)
    if recorded is not None and len(_strings("plugins_sha256", recorded)) != len(refs):
        raise ConfigError(f"'plugins_sha256' must have one hash per plugin ({len(refs)}), got {len(recorded)}; "
                          "delete it to record the files as they are now")
    targets, digests = [], []
    for i, ref in enumerate(refs):
        what = f"plugins[{i}] = {ref!r}"
        if not ref.strip():
            raise ConfigError(f"{what}: empty; give a file path or a module name, e.g. {EXAMPLE}")
        target, digest = resolve_source(ref, base, what, "plugin")
        want = recorded[i] if recorded else ""
        if want and digest and want != digest:
            raise ConfigError(f"{what}: the plugin file has changed since this config was written "
                              f"(plugins_sha256[{i}] = {want[:12]}…, the file now {digest[:12]}…), so it would "
                              "not run the same code; restore the file, or delete plugins_sha256 to run the "
                              "files as they are now")
        import_source(target, what, "plugin")
        targets.append(target)
        digests.append(digest or "")
    return targets, digests


def relative(refs: list[str], folder) -> list[str]:
    """The plugins' file paths relative to `folder`, where a config.toml naming them is written."""
    return [relative_source(r, Path(folder)) for r in refs]
