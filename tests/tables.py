"""The meaning of "the same samples.parquet row for row", shared by the sweep and distributed tests.

Same samples in the same order, every drawn parameter and the diverged flag bit for bit, every
metric to RTOL relative: XLA:CPU vectorises a vmap of 1, 2 or many samples per device differently,
which moves the last bits of a metric, never a drawn number. Measured on 256 samples of
experiments/sweeps/ex61_delta3_rho1.toml (12 s, 12 000 steps) with chunks of 256, 37 and 8 on one and
two CPU devices: up to 3.2e-12 relative (max_error; rms_error 9e-14, chatter_tv 2e-13, reach_time
exact), and up to 7e-12 over the full 4 096 samples. Round-off accumulates over the horizon, so the
bound is 1e-10: well above what was measured, far below any difference a study reports.
"""
import pandas as pd

from smojax.dynamics.metrics import FLOAT_METRICS as METRICS

RTOL = 1e-10


def assert_same_table(got: pd.DataFrame, want: pd.DataFrame, rtol: float = RTOL) -> None:
    assert list(got.columns) == list(want.columns)
    exact = [c for c in want.columns if c not in METRICS]
    pd.testing.assert_frame_equal(got[exact].reset_index(drop=True), want[exact].reset_index(drop=True),
                                  check_exact=True)
    pd.testing.assert_frame_equal(got[list(METRICS)].reset_index(drop=True),
                                  want[list(METRICS)].reset_index(drop=True), check_exact=False, rtol=rtol, atol=0)
