"""A chunk of a study: the compiled runner of its plan (`Engine`) and the rows it gives (`chunk_frame`),
shared by the study itself (`sweep`) and its reruns at dt/2, dt/4 (`sweep_convergence`)."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pandas as pd

from smojax.config.study import Study
from smojax.dynamics.metrics import FLOAT_METRICS
from smojax.engine.runner import ChunkRunner
from smojax.study.plan import Plan


class Engine:
    """The compiled runner of a plan: `submit(c)` / `finish(handle)` give chunk c's rows."""

    def __init__(self, p: Plan, devices=None):
        self.plan = p
        jdt = jnp.float64 if p.dtype == "float64" else jnp.float32
        varied = {d.path for d in p.study.dims}
        sim = p.exp.simulator(n_steps=p.n_steps, dtype=jdt, max_delay=p.max_delay, varied=varied,
                              quantised=p.quantised)
        self.runner = ChunkRunner(sim, p.study.sample, p.exp.base_params(), batch=p.chunk_size,
                                  devices=devices, dtype=np.dtype(p.dtype), batching=p.cfg.solver.batching,
                                  key=dict(cfg=p.cfg, n_steps=p.n_steps, dtype=p.dtype, max_delay=p.max_delay,
                                           quantised=p.quantised, varied=sorted(map(str, varied))))

    def submit(self, c: int):
        samples = self.plan.chunk_samples(c)
        return c, samples, self.runner.submit(samples)

    def finish(self, handle) -> tuple[int, pd.DataFrame]:
        c, samples, h = handle
        metrics, cols = ChunkRunner.result(h)
        return c, chunk_frame(self.plan.study, samples, cols, metrics)

    def compute_chunk(self, c: int) -> pd.DataFrame:
        """Rows of chunk c: a function of its global sample indices only."""
        return self.finish(self.submit(c))[1]


def chunk_frame(study: Study, samples: np.ndarray, cols: dict, metrics: dict) -> pd.DataFrame:
    """sample, grid_point, one column per varied key (the drawn number), the metrics, diverged."""
    frame = {"sample": samples.astype(np.int64), "grid_point": study.grid_point(samples)}
    frame.update({d.key: np.asarray(cols[d.key], np.float64) for d in study.dims})
    diverged = np.asarray(metrics["diverged"], bool)
    for m in FLOAT_METRICS:
        frame[m] = np.where(diverged, np.nan, np.asarray(metrics[m], np.float64))
    frame["diverged"] = diverged
    return pd.DataFrame(frame)
