"""The sampled observer's nested scan (an outer step per sensor sample, the observer updated once,
an inner scan over the plant steps) against a flat scan over the plant steps that computes the
update at every step and keeps it where a sample begins, written here; on both batchings."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from numpy.testing import assert_allclose

from smojax import Experiment, load_config
from smojax.config.study import parse_study
from smojax.dynamics import metrics as metric_acc
from smojax.dynamics import simulate as S
from smojax.engine.runner import ChunkRunner

# Ts = 4 dt; noise held over each sensor sample of Ts (drawn once per observer sample by the nested
# scan); per-sample ρ₁, δ₃ and disturbance phase, as in the shipped δ₃ × ρ₁ study
OVER = {"observer.implementation": "sampled", "observer.discretisation": "implicit", "observer.sample_period": 1e-3,
        "solver.dt": 2.5e-4, "solver.scheme": "rk4", "solver.t_final": 0.05, "metrics.t_eval": 0.01,
        "metrics.t_end": 0.05, "fault.t0": 0.0, "noise.kind": "uniform", "noise.amplitude": 1e-3,
        "noise.sample_period": 1e-3}
RANDOM = {"observer.rho1": {"uniform": [2.0, 40.0]}, "observer.delta3": {"log_uniform": [1e-3, 0.3]},
          "disturbance.phase[0,0]": {"uniform": [0.0, 6.0]}}
SAMPLES = np.arange(4)


def flat_reference(exp: Experiment, M: int):
    """One sample's metrics by a flat scan over the plant steps: the observer's update computed at
    every step, taken where k is a multiple of M = Ts/dt, the previous values held elsewhere."""
    c = exp.cfg

    def simulate(params):
        params = dict(params, design=params["design"].astype(jnp.float64), dt=jnp.asarray(params["dt"]))
        model = S.make_model(exp.system, exp.decoupled, exp.system.matrices()["params"], params,
                             scheme=c.solver.scheme, fault_kind=c.fault.kind, noise_kind=c.noise.kind,
                             metrics=exp.metric_spec, t_final=c.solver.t_final, dtype=jnp.float64,
                             discretisation=c.observer.discretisation)

        def body(state, k):
            fresh = S.sample_update(model, params, state, k, masked=False)
            now = k % M == 0
            old = S.Update(zhat=state.zhat, injection=state.injection, held=state.held, now=jnp.zeros((), bool))
            update = jax.tree.map(lambda a, b: jnp.where(now, a, b), fresh, old)
            return S.step(state, k, params, model, update)[0], None

        state, _ = lax.scan(body, S.initial_state(model, params, jnp.float64), jnp.arange(exp.n_steps))
        return metric_acc.finalise(state.acc, params["dt"]), None

    return simulate


@pytest.fixture(scope="module")
def case():
    cfg = load_config("experiments/paper/ex61_fault1.toml", OVER).replace(sweep={"random": RANDOM})
    exp = Experiment(cfg)
    assert exp.sample_steps() == 4 and exp.held_noise() and exp.n_steps % 4 == 0
    study = parse_study(cfg, exp.base_params())
    ref = ChunkRunner(flat_reference(exp, 4), study.sample, exp.base_params(), batch=len(SAMPLES))
    return exp, study, ChunkRunner.result(ref.submit(SAMPLES))[0]


@pytest.mark.slow
@pytest.mark.parametrize("batching", ["vmap", "soa"])
def test_the_nested_scan_is_the_flat_masked_scan(case, batching):
    exp, study, want = case
    r = ChunkRunner(exp.simulator(), study.sample, exp.base_params(), batch=len(SAMPLES), batching=batching)
    got = ChunkRunner.result(r.submit(SAMPLES))[0]
    assert not np.any(got["diverged"]) and np.all(np.isfinite(got["rms_error"]))
    for k in want:
        assert_allclose(got[k], want[k], rtol=1e-10, atol=1e-14, err_msg=k)


@pytest.mark.slow
def test_a_study_that_varies_ts_or_dt_runs_the_flat_scan(case):
    """Ts/dt differs between the samples: no nested scan (`Experiment.sample_steps` 0), and the
    noise is drawn at every plant step where its period may differ between the samples."""
    exp = case[0]
    assert exp.sample_steps([("sample_period",)]) == 0 and exp.sample_steps([("dt",)]) == 0
    assert not exp.held_noise([("noise", "sample_period")]) and exp.held_noise([("observer", "rho1")])
