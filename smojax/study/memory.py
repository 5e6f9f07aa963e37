"""The memory a run, study or tune needs, estimated before it starts, and the limit it must stay
under: half the machine's physical memory unless `--max-memory` (`set_limit`) says otherwise.

The estimates are the arrays that grow with the horizon or the batch, 8 bytes a float64: a run's
trace (every recorded step × its columns: t, fault, f̂, σ₁, σ₂, u, d and x, x̂, z, ẑ), a tune's
reverse-mode tape (the checkpointed scan keeps the carry of every step of every training sample:
plant and observer states and the metric accumulators), a study's sample table (`plan.check_size`).
A computation above the limit is refused with the figure, not started and then killed."""
from __future__ import annotations

import os

from smojax.registry import ConfigError

_limit: int | None = None  # bytes; None: half the physical memory


def physical() -> int | None:
    """Physical memory in bytes (None where the platform does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def set_limit(nbytes: int | None) -> None:
    global _limit
    _limit = nbytes


def limit() -> int | None:
    have = physical()
    return _limit if _limit is not None else (have // 2 if have else None)


def size(n: float) -> str:
    """Bytes as a figure with its unit: 1.5 GiB."""
    for unit, scale in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale:
            return f"{n / scale:,.3g} {unit}"
    return f"{n:,.0f} B"


def parse_size(text: str) -> int:
    """'16G', '500M', '2.5T', '1000000' (bytes) → bytes; ConfigError otherwise."""
    t = str(text).strip().upper().removesuffix("B").removesuffix("I")
    scale = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}.get(t[-1:], 1)
    try:
        n = float(t[:-1] if scale > 1 else t) * scale
    except ValueError:
        n = -1.0
    if not n > 0 or n != n or n == float("inf"):
        raise ConfigError(f"--max-memory {text!r}: give a size such as 16G, 500M or 2T")
    return int(n)


def check(need: float, what: str, advice: str) -> None:
    """Refuse a computation that needs `need` bytes (`what`: how that figure comes about) above the limit."""
    lim = limit()
    if lim is not None and need > lim:
        whose = "the --max-memory limit" if _limit is not None else "half of this machine's memory"
        raise ConfigError(f"this needs about {size(need)} of memory ({what}), above {whose} ({size(lim)}); "
                          f"{advice}, or pass --max-memory {size(need).replace(' ', '').replace('iB', '')} "
                          "to try anyway")


def trace_floats(exp) -> int:
    """The columns of a run's trace (`study.run.trace_frame`)."""
    return 7 + 4 * exp.decoupled.T.shape[0]


def carry_floats(exp) -> int:
    """A generous count of one sample's scan carry: plant and observer states, their filters, the
    metric accumulators."""
    return 8 * exp.decoupled.T.shape[0] + 32
