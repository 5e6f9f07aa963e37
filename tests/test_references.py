"""The scanned simulation against independent references: the matrix exponential of a linear plant
and observer, the empirical order of every scheme, a NumPy RK4 of Example 6.1, per-sample steps and
float32; the references on both batchings a study can choose (`solver.batching`: "vmap", the physics
as written, and "soa", the structure-of-arrays rewriting with polynomial sines)."""
import dataclasses

import jax
import numpy as np
import pytest
import scipy.linalg as sla
from numpy.testing import assert_allclose

from smojax import SCHEMES, Experiment, load_config, make_simulator
from smojax.engine.runner import ChunkRunner
from smojax.config.study import parse_study
from smojax.numerics.soa import BATCHINGS
from tables import RTOL

EX61 = "experiments/paper/ex61_fault1.toml"


def batched(sim, batching: str):
    """jit of `sim` over params with a leading sample axis, batched as a study with
    `solver.batching = batching` batches it."""
    fn = jax.jit(lambda p, one: BATCHINGS[batching].vmap(sim, 0, one)(p))
    return lambda p: fn(p, np.float64(1.0))


def one_sample(params):
    return jax.tree.map(lambda a: np.asarray(a)[None], params)


# ---------------------------------------------------------------- a linear plant with ρ = 0 against expm


@pytest.fixture(scope="module")
def linear():
    """Example 6.1 with f = 0, no input, fault or disturbance, and ρ₁ = ρ₂ = 0: plant and observer
    are one linear system d/dt [x; ẑ] = M [x; ẑ] with
    M = [[A, 0], [L S C, TAT⁻¹ − L C̄]],  L = diag(L₁, L₂),  C̄ = diag(C̄₁₁, C̄₂₂)."""
    e = Experiment(load_config(None, {
        "system.physical": {"a": 0.0, "b": 0.0, "c": 0.0}, "input.amplitude": 0.0, "input.K": [[0.0, 0.0]],
        "fault.kind": "none", "disturbance.amplitude": [[0.0, 0.0]], "solver.t_final": 1.0}))
    dec, des = e.decoupled, dataclasses.replace(e.design, rho1=0.0, rho2=0.0)
    A, C = (e.system.matrices()[k] for k in "AC")
    L, Cbar = sla.block_diag(des.L1, des.L2), sla.block_diag(dec.C11, dec.C22)
    M = np.block([[A, np.zeros_like(A)], [L @ dec.S @ C, dec.T @ A @ dec.Tinv - L @ Cbar]])
    params = dict(e.base_params(), design=des.astype(np.float64, np))
    y0 = np.r_[params["x0"], dec.T @ params["xhat0"]]
    return e, params, M, y0


def _linear_error(linear, scheme, dt, batching="vmap"):
    e, params, M, y0 = linear
    sim = make_simulator(e.system, e.decoupled, fault_kind="none", noise_kind="none", scheme=scheme,
                         n_steps=int(round(1.0 / dt)), t_final=1.0, record_every=1)
    _, tr = batched(sim, batching)(one_sample(dict(params, dt=np.float64(dt))))
    tr = jax.tree.map(lambda a: np.asarray(a)[0], tr)
    got = np.c_[tr["x"], tr["zhat"]]
    want = np.array([sla.expm(M * t) @ y0 for t in np.asarray(tr["t"])])
    return np.max(np.abs(got - want))


@pytest.mark.slow
def test_linear_plant_and_observer_match_expm(linear):
    for scheme in ("rk4", "semi_implicit"):
        assert _linear_error(linear, scheme, 1e-3) < 1e-10, scheme  # RK4: ≈ 2e-11 at dt = 1e-3


# "soa" on one scheme of each kind of step (explicit stages, held injections, imex stages): heun and
# euler run rk4's code, and each program costs seconds to compile
@pytest.mark.parametrize("scheme, batching", [(s, "vmap") for s in sorted(SCHEMES)]
                         + [(s, "soa") for s in ("imex3", "rk4", "semi_implicit")])
@pytest.mark.slow
def test_empirical_order_of_each_scheme_on_the_linear_system(linear, scheme, batching):
    """The error against expm falls as dtᵖ with p the tableau's order (ρ = 0: nothing is held)."""
    errs = [_linear_error(linear, scheme, dt, batching) for dt in (0.01, 0.005)]
    order = np.log2(errs[0] / errs[1])
    assert abs(order - SCHEMES[scheme].order) < 0.15, (scheme, errs)


@pytest.mark.slow
def test_semi_implicit_is_first_order_when_the_injection_acts():
    """With the injection held over the step the semi-implicit scheme is first order in dt (measured
    1.00 for the smooth law at dt = 1e-3 → 5e-4 against a dt = 2e-6 RK4 reference); here from three
    steps alone: |z(h) − z(h/2)| / |z(h/2) − z(h/4)| ≈ 2."""
    def zhat_at(dt, t=0.8):
        e = Experiment(load_config(EX61, {"solver.t_final": 1.0, "metrics.t_eval": 0.5, "metrics.t_end": 1.0,
                                          "fault.t0": 0.2, "solver.dt": dt}))
        _, tr = jax.jit(e.simulator(n_steps=e.n_steps, record_every=1))(e.base_params())
        k = int(round(t / dt))
        assert abs(float(tr["t"][k]) - t) < 1e-12
        return np.asarray(tr["zhat"])[k]

    z = [zhat_at(dt) for dt in (1e-3, 5e-4, 2.5e-4)]
    order = np.log2(np.max(np.abs(z[0] - z[1])) / np.max(np.abs(z[1] - z[2])))
    assert 0.8 < order < 1.4, order


# ---------------------------------------------------------------- a NumPy RK4 of Example 6.1, 64 samples


def numpy_example_61(phases, dt, t_final, t_eval, t0):
    """Example 6.1 (6.1)–(6.3) with observer (6.7), written from the paper alone in NumPy: RK4 on the
    joint system, the sample axis first; T, S of (6.5); w = −ρσ/(|σ| + δ); f̂_a = w₁ (5.6).
    Returns rms_error, max_error, chatter_tv, state_rms_error over W = [t_eval, t_final)."""
    A = np.array([[0.0, 1.0, -0.9], [4.9, -2.0, 1.0], [-0.1, 0.0, -1.0]])
    B = np.ones(3)
    C = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    D = np.array([0.0, 1.0, 1.0])
    E = np.array([5.0, 1.0, -14.0])
    T = np.array([[1.0, 0, 0], [0, 1, -1], [0, 0, 1]])
    S = np.array([[1.0, -1], [0, 1]])
    Ti = np.linalg.inv(T)
    TAT, TE, TB = T @ A @ Ti, T @ E, T @ B
    L1, L2, F1, F2, rho, d3, d4 = np.array([6.0, 8.0]), 1.0, 1.0, -7.0, 10.0, 0.01, 0.1

    def f(x):  # (6.2), on (N, 3)
        s = 0.5 * np.sin(x[:, 2])
        return np.stack([-0.2 * x[:, 1], 0.2 * np.abs(x[:, 0] + x[:, 1]) + s, s], axis=1)

    def rhs(t, x, z):
        y = x @ C.T
        u = 0.5 * np.sin(t) - 15.0 * y[:, 0]
        fa = np.where(t >= t0, np.sin(u), 0.0)
        d = 4.0 * np.sin(5.0 * t + phases[:, 0]) + np.sin(50.0 * t + phases[:, 1])
        dx = x @ A.T + f(x) + np.outer(fa, E) + np.outer(d, D) + np.outer(u, B)
        v = y @ S.T
        e1 = v[:, 0] - z[:, 1]  # C̄₁₁ = [0 1], C̄₂₂ = 1
        e2 = v[:, 1] - z[:, 2]
        s1, s2 = -F1 * e1, -F2 * e2
        w1, w2 = -rho * s1 / (np.abs(s1) + d3), -rho * s2 / (np.abs(s2) + d4)
        dz = z @ TAT.T + f(z @ Ti.T) @ T.T + np.outer(u, TB)
        dz[:, :2] += np.outer(w1, TE[:2]) + np.outer(e1, L1)
        dz[:, 2] += TE[2] * w2 + L2 * e2
        return dx, dz, w1 - fa, s1

    n = phases.shape[0]
    x = np.tile([-1.0, 0.0, 3.0], (n, 1))
    z = np.zeros((n, 3))
    sse = sse_z = tv = 0.0
    maxe = np.zeros(n)
    prev = None
    count = 0
    for k in range(int(round(t_final / dt))):
        t = k * dt
        k1x, k1z, err, _ = rhs(t, x, z)
        if t >= t_eval - 1e-12:
            ez = z - x @ T.T
            sse, sse_z, count = sse + err ** 2, sse_z + np.sum(ez ** 2, axis=1), count + 1
            maxe = np.maximum(maxe, np.abs(err))
            tv = tv + (np.abs(err - prev) if prev is not None else 0.0)
            prev = err
        k2x, k2z, _, _ = rhs(t + dt / 2, x + dt / 2 * k1x, z + dt / 2 * k1z)
        k3x, k3z, _, _ = rhs(t + dt / 2, x + dt / 2 * k2x, z + dt / 2 * k2z)
        k4x, k4z, _, _ = rhs(t + dt, x + dt * k3x, z + dt * k3z)
        x = x + dt / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
        z = z + dt / 6 * (k1z + 2 * k2z + 2 * k3z + k4z)
    return dict(rms_error=np.sqrt(sse / count), max_error=maxe, chatter_tv=tv / ((count - 1) * dt),
                state_rms_error=np.sqrt(sse_z / count))


@pytest.fixture(scope="module")
def example_61_numpy_and_smojax():
    """Example 6.1 on 64 samples of random phases, 1 s at dt = 1e-4: the NumPy RK4 and smojax's rk4
    scheme on each batching."""
    dt, t_final, t_eval, t0 = 1e-4, 1.0, 0.5, 0.2
    exp = Experiment(load_config(EX61, {"solver.scheme": "rk4", "solver.dt": dt, "solver.t_final": t_final,
                                        "metrics.t_eval": t_eval, "metrics.t_end": t_final, "fault.t0": t0}))
    phases = np.random.default_rng(0).uniform(0, 2 * np.pi, (64, 2))
    p = exp.base_params()
    batch = jax.tree.map(lambda a: np.broadcast_to(a, (64,) + np.shape(a)), p)
    batch["disturbance"] = dict(batch["disturbance"], phase=phases[:, None, :])
    got = {b: jax.tree.map(np.asarray, batched(exp.simulator(), b)(batch)[0]) for b in BATCHINGS}
    return numpy_example_61(phases, dt, t_final, t_eval, t0), got


@pytest.mark.slow
@pytest.mark.parametrize("batching", BATCHINGS.names())
def test_example_61_against_a_numpy_rk4_of_64_samples(example_61_numpy_and_smojax, batching):
    want, got = example_61_numpy_and_smojax
    for k, v in want.items():
        assert_allclose(got[batching][k], v, rtol=1e-9, err_msg=k)
    assert np.ptp(want["rms_error"]) > 0.1 * np.mean(want["rms_error"])  # the phases matter


@pytest.mark.slow
def test_the_batchings_agree_on_example_61(example_61_numpy_and_smojax):
    """"soa" is "vmap" to round-off: the mean squares to 1e-10 (measured: 2e-12), the maximum and the
    total variation of the error, which amplify round-off (a sum of |Δe| over 5 000 steps), to 1e-9
    (measured: 1e-10 and 5e-10, as far as each is from NumPy's RK4)."""
    _, got = example_61_numpy_and_smojax
    for k, rtol in (("rms_error", 1e-10), ("state_rms_error", 1e-10), ("max_error", 1e-9), ("chatter_tv", 1e-9)):
        assert_allclose(got["soa"][k], got["vmap"][k], rtol=rtol, err_msg=k)
    assert not all(np.array_equal(got["soa"][k], got["vmap"][k]) for k in got["soa"])  # two programs


# ---------------------------------------------------------------- per-sample dt, float32


@pytest.mark.slow
def test_per_sample_dt_equals_single_runs_at_each_dt():
    over = {"solver.t_final": 1.0, "metrics.t_eval": 0.5, "metrics.t_end": 1.0, "fault.t0": 0.2}
    cfg = load_config(EX61, over).replace(sweep={"grid": {"solver.dt": [1e-3, 5e-4, 2.5e-4]}})
    exp = Experiment(cfg)
    study = parse_study(cfg, exp.base_params())
    n_steps = int(round(1.0 / study.min_dt(cfg.solver.dt)))
    sim, base = exp.simulator(n_steps=n_steps), exp.base_params()
    got = jax.jit(jax.vmap(lambda i: sim(study.sample(i, base)[1])[0]))(np.arange(3))
    for i, dt in enumerate((1e-3, 5e-4, 2.5e-4)):
        single = Experiment(load_config(EX61, dict(over, **{"solver.dt": dt})))
        want, _ = jax.jit(single.simulator())(single.base_params())
        for k in want:  # to round-off: a vmap of 3 and a single run vectorise differently (tables.RTOL)
            assert_allclose(np.asarray(got[k])[i], np.asarray(want[k]), rtol=RTOL, err_msg=f"{k} at dt = {dt}")
    assert len({float(r) for r in np.asarray(got["rms_error"])}) == 3


@pytest.mark.slow
def test_float32_is_really_used():
    """A float32 chunk (traced with x64 off) gives metrics about 1e-6 relative from float64's, not 0."""
    cfg = load_config(EX61, {"solver.t_final": 1.0, "metrics.t_eval": 0.5, "metrics.t_end": 1.0, "fault.t0": 0.2}).replace(sweep={"grid": {"observer.delta3": [0.01, 0.02]}})
    exp = Experiment(cfg)
    study = parse_study(cfg, exp.base_params())
    out = {}
    for dtype in (np.float64, np.float32):
        runner = ChunkRunner(exp.simulator(dtype=dtype), study.sample, exp.base_params(), batch=2,
                             devices=jax.devices()[:1], dtype=dtype)
        out[dtype], _ = ChunkRunner.result(runner.submit(np.arange(2)))
    a, b = (np.asarray(out[d]["rms_error"], np.float64) for d in (np.float64, np.float32))
    assert out[np.float32]["rms_error"].dtype == np.float32
    rel = np.abs(a - b) / a
    assert np.all(rel > 1e-9) and np.all(rel < 1e-3), rel
