"""Vectorised chunk runner: `jit(vmap(simulate))` over a fixed batch of sample indices, sharded over devices.

The compiled program takes the chunk's global sample indices (integers, sharded over the devices) and
the shared params of one sample (replicated); each sample's varied leaves and noise key are drawn
in the program itself from its index (`Study.sample`). So a chunk's rows are a function of its
sample indices only, whatever the chunk size, the device count or the process that runs it.
The batch is padded to a fixed size (a multiple of the device count), so one compiled program runs
every chunk of a study, the short last one included. How one sample's function is batched is the
study's `solver.batching` (`soa.BATCHINGS`): `jax.vmap` of the physics as written, or the faster
structure-of-arrays rewriting, applied here, from outside the physics.
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from smojax.engine import distributed
from smojax.engine.programs import compile_program
from smojax.numerics.soa import BATCHINGS, Batching
from smojax.registry import ConfigError


def _has_avx512() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            return " avx512f" in f.read()
    except OSError:
        return False


# XLA:CPU options of a chunk's program. YNNPACK fusion hands elementwise parts of the step to a
# library as whole-array operations, one pass over memory each, where XLA's own loop fusion does
# them in one pass; turning it off gave the scanned step of Example 6.1 1.4–2× the throughput. The
# step is elementwise over the samples: on a CPU with AVX-512, 512-bit vectors gave it 1.17–1.19×
# (XLA prefers 256 bits by default), with the same numbers (the lanes are independent samples).
CPU_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "",
                        **({"xla_cpu_prefer_vector_width": 512} if _has_avx512() else {})}


def _compile(lowered, devices):
    """lowered.compile() with CPU_COMPILER_OPTIONS on CPU devices; without them where this XLA
    does not know them (a later jaxlib may rename an experimental option)."""
    if not all(d.platform == "cpu" for d in devices):
        return lowered.compile()
    try:
        return lowered.compile(compiler_options=CPU_COMPILER_OPTIONS)
    except Exception as exc:  # noqa: BLE001  (XLA reports an unknown option as a runtime error)
        if "compile option" not in str(exc):
            raise
        return lowered.compile()


CACHE_ENV = "SMOJAX_XLA_CACHE"  # the folder of compiled programs, or "off"
CACHE_MAX_BYTES = 1 << 30


def use_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Keep compiled chunk programs across runs: JAX's persistent compilation cache in `path`, else
    $SMOJAX_XLA_CACHE, else the folder JAX is already set to (JAX_COMPILATION_CACHE_DIR), else
    ~/.cache/smojax/xla (under $XDG_CACHE_HOME if set); "off" keeps none (`cache_dir`).
    A study whose program (config structure, shapes, dtype, devices) was compiled before on this
    machine loads it instead of compiling it again: 2.9 s become 0.9 s for Example 6.1 (tracing
    and loading). The folder holds at most CACHE_MAX_BYTES, the least recently used evicted; it
    holds nothing but compiled programs, so deleting it is always safe. Returns the folder."""
    path = cache_dir(path)
    if path is None:
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    return path


def cache_dir(path: str | os.PathLike | None = None, env=os.environ) -> Path | None:
    """The compilation cache's folder, or None for none. A given value (`path`, else $SMOJAX_XLA_CACHE)
    is "off" in any case and spacing, or a folder, absolute or under `~`; anything else is a
    ConfigError. Without one: JAX's own setting, else $XDG_CACHE_HOME/smojax/xla, else
    $HOME/.cache/smojax/xla when HOME is set and is a folder; else none (never another user's home,
    never a home that does not exist)."""
    raw = path if path is not None else env.get(CACHE_ENV)
    if raw is not None:
        v = str(raw).strip()
        if v.lower() == "off":
            return None
        home = env.get("HOME", "").strip()
        p = Path(home) / v[2:] if (v == "~" or v.startswith("~/")) and home else Path(v)
        if not v or not p.is_absolute():
            raise ConfigError(f"{CACHE_ENV} = {str(raw)!r}: give an absolute folder (or ~/…, with HOME set) for "
                              "the compiled programs, or off for none")
        return p
    if jax.config.jax_compilation_cache_dir:
        return Path(jax.config.jax_compilation_cache_dir)
    xdg, home = env.get("XDG_CACHE_HOME", "").strip(), env.get("HOME", "").strip()
    if xdg and Path(xdg).is_absolute():
        return Path(xdg) / "smojax" / "xla"
    if home and Path(home).is_absolute() and Path(home).is_dir():
        return Path(home) / ".cache" / "smojax" / "xla"
    return None


def cast_params(params: dict, dtype) -> dict:
    """Float leaves to the study's dtype; integer leaves (the PRNG key) as they are."""
    return jax.tree.map(lambda a: np.asarray(a, dtype) if np.issubdtype(np.asarray(a).dtype, np.floating)
                        else np.asarray(a), params)


class ChunkRunner:
    """Compiled `vmap` of `i ↦ (simulate(sample(i)), drawn numbers)` for `batch` indices at a time
    (rounded up to a multiple of the number of devices), the sample axis sharded over `devices`.

    simulate: `params -> (metrics, trace)` of one sample (`Experiment.simulator()`).
    sample:   `(i, shared) -> (columns, params)`, traceable (`Study.sample`).
    shared:   one sample's full params dict (`Experiment.base_params()`), cast to `dtype`.
    batching: how one sample's function is batched: a name of `soa.BATCHINGS` (`solver.batching`;
              "vmap", the reference, or "soa", the faster rewriting) or a `soa.Batching`.
    key:      what determines `simulate` and `sample` (the study's resolved config and their static
              arguments), under which the program is kept across runs (`programs.compile_program`);
              None: traced and lowered on every compile.
    """

    def __init__(self, simulate: Callable, sample: Callable, shared: dict, batch: int, devices=None,
                 dtype=np.float64, batching: str | Batching = "vmap", key=None):
        self.devices = list(devices if devices is not None else jax.devices())
        # A float32 study is traced with x64 off, so that every default dtype inside the simulation
        # (zeros, PRNG draws, Python scalars) is 32-bit too; its sample index is then int32.
        self.x64 = np.dtype(dtype) == np.float64
        self.index_dtype = np.int64 if self.x64 else np.int32
        nd = len(self.devices)
        self.batch = -(-batch // nd) * nd
        self.sharded = distributed.sample_sharding(self.devices)  # smojax/engine/distributed/collectives.py
        self.replicated = distributed.sample_sharding(self.devices, replicated=True)
        self.mesh = self.sharded.mesh
        self._shared = jax.device_put(cast_params(shared, dtype), self.replicated)
        self.batching = batching if isinstance(batching, Batching) else BATCHINGS[batching]
        # a 1 the compiler cannot fold: an input of the program (`Batching`)
        self._one = jax.device_put(np.ones((), dtype), self.replicated)

        def per_sample(i, s):
            cols, params = sample(i, s)
            return simulate(params)[0], cols

        self._fn = lambda i, s, one: self.batching.vmap(per_sample, (0, None), one)(i, s)
        self.key = None if key is None else dict(program="chunk", of=key, batching=self.batching.name)
        self._compiled = None
        self.compile_seconds = None

    def compile(self) -> float:
        """Lower and compile once (seconds); every later chunk reuses the executable."""
        t0 = time.perf_counter()
        idx = jax.ShapeDtypeStruct((self.batch,), self.index_dtype, sharding=self.sharded)
        shardings = dict(in_shardings=(self.sharded, self.replicated, self.replicated), out_shardings=self.sharded)
        with jax.enable_x64(self.x64):
            args = (idx, self._shared, self._one)
            if self.key is None:  # the caller did not say what determines the program: traced every time
                self._compiled = _compile(jax.jit(self._fn, **shardings).lower(*args), self.devices)
            else:
                self._compiled = compile_program(self._fn, args, key=self.key, devices=self.devices,
                                                 compile=lambda lowered: _compile(lowered, self.devices), **shardings)
        self.compile_seconds = time.perf_counter() - t0
        return self.compile_seconds

    def submit(self, samples: np.ndarray):
        """Dispatch one chunk of global sample indices (≤ batch; padded with copies of the last one).
        Returns a handle for `result`; the computation runs asynchronously meanwhile."""
        if self._compiled is None:
            self.compile()
        samples = np.asarray(samples, np.int64)
        n = len(samples)
        if not 0 < n <= self.batch:
            raise ValueError(f"chunk of {n} samples does not fit the compiled batch of {self.batch}")
        idx = np.concatenate([samples, np.repeat(samples[-1:], self.batch - n)]).astype(self.index_dtype)
        # Each process puts only the indices of its own devices (no cross-process check, unlike
        # device_put), so in a multi-process run it computes only its own samples.
        return n, self._compiled(distributed.shard_samples(lambda rows: rows, idx, self.sharded), self._shared,
                                 self._one)

    @staticmethod
    def result(handle) -> tuple[dict, dict]:
        """Wait for a submitted chunk: (metrics, drawn numbers) as NumPy arrays of its real samples."""
        n, out = handle
        return jax.tree.map(lambda a: a[:n], distributed.gather(out))  # all processes' rows
