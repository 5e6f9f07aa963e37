"""The pieces that make the scanned step fast keep it the same step: the disturbance's shared
form, the written-out products, materialised values, the semi-implicit step's J, a 32-bit float32
program; the rewriting (`once`) only where a study asks for it (`solver.batching = "soa"`)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.testing import assert_allclose

from smojax import Experiment, load_config
from smojax.dynamics import signals
from smojax.dynamics import simulate as sim
from smojax.engine.runner import ChunkRunner
from smojax.numerics.smallmat import MAX_EXPANDED, materialize, matvec, once, reused
from smojax.numerics.soa import BATCHINGS
from smojax.config.study import parse_study

EX61 = "experiments/paper/ex61_fault1.toml"


def test_disturbance_terms_give_the_same_d_with_per_sample_phase_and_frequency():
    rng = np.random.default_rng(0)
    p = dict(amplitude=rng.uniform(0.5, 4.0, (8, 1, 2)), frequency=rng.uniform(1.0, 60.0, (8, 1, 2)),
             phase=rng.uniform(0.0, 2 * np.pi, (8, 1, 2)))
    ts = np.linspace(0.0, 20.0, 7)
    want = np.sum(p["amplitude"][:, None] * np.sin(p["frequency"][:, None] * ts[None, :, None, None]
                                                   + p["phase"][:, None]), axis=-1)
    terms = jax.vmap(signals.disturbance_terms)(p)
    got = jax.vmap(lambda q: jax.vmap(lambda t: signals.disturbance(q, t))(jnp.asarray(ts)))(terms)
    assert_allclose(np.asarray(got), want, atol=1e-12)
    raw = jax.vmap(lambda q: signals.disturbance(q, jnp.asarray(ts[3])))(p)  # the raw leaves still work
    assert_allclose(np.asarray(raw), want[:, 3], atol=1e-12)


@pytest.mark.slow
def test_once_is_the_same_function_with_each_transcendental_materialised():
    """Value and gradient unchanged, batched too; one division by the traced 1 after each
    transcendental op, also inside a nested jit (here tanh), and none elsewhere."""
    def f(x, p):
        s = jnp.sin(x[0])
        return jnp.stack([p["a"] * s, jax.jit(jnp.tanh)(x[1]) + s * x[2]])

    p, one = {"a": jnp.float64(0.5)}, jnp.float64(1.0)
    x = jnp.asarray([0.3, -1.2, 2.0])
    g = once(f, one)
    assert_allclose(np.asarray(g(x, p)), np.asarray(f(x, p)), rtol=0, atol=0)
    assert_allclose(np.asarray(jax.jacfwd(g)(x, p)), np.asarray(jax.jacfwd(f)(x, p)), rtol=1e-15)
    assert_allclose(np.asarray(jax.grad(lambda x: g(x, p).sum())(x)), np.asarray(jax.grad(lambda x: f(x, p).sum())(x)))
    xs = jnp.stack([x, 2 * x])
    assert_allclose(np.asarray(jax.vmap(g, in_axes=(0, None))(xs, p)), np.asarray(jax.vmap(f, in_axes=(0, None))(xs, p)))
    eqns = jax.make_jaxpr(g)(x, p).jaxpr.eqns
    assert [e.primitive.name for e in eqns].count("div") == 2 and not any(e.primitive.name == "jit" for e in eqns)


def _names(jaxpr):
    """The primitive names of a jaxpr and of every program nested in it."""
    out = []
    for e in jaxpr.eqns:
        out.append(e.primitive.name)
        for v in e.params.values():
            inner = getattr(v, "jaxpr", v)
            if hasattr(inner, "eqns"):
                out += _names(inner)
    return out


def test_once_rewrites_scan_bodies_and_computes_reused_values_once():
    """Inside a scan: the sine by polynomial (no sin op left), the sine and the `reused` value each
    divided once by the traced 1, the label gone; the values those of the plain function."""
    def f(x):
        def body(c, k):
            s = reused(c * k + 1.0)
            return c + 0.1 * jnp.sin(s) * s, s
        return jax.lax.scan(body, x, jnp.arange(1.0, 6.0))

    one, x = jnp.float64(1.0), jnp.float64(0.3)
    names = _names(jax.make_jaxpr(once(f, one))(x).jaxpr)
    assert "sin" not in names and "name" not in names and names.count("div") == 2, names
    assert "name" in _names(jax.make_jaxpr(f)(x).jaxpr)  # the label is in the plain program, and nothing else
    got, want = once(f, one)(x), f(x)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-15)


@pytest.mark.slow
def test_only_the_soa_batching_rewrites_the_physics():
    """A study's program: the plant's and the observer's sines as XLA's `sin` by default ("vmap"),
    none left with "soa" (all by polynomial) — from the same simulator."""
    exp = Experiment(load_config(EX61, {"solver.t_final": 0.01, "metrics.t_eval": 0.0, "metrics.t_end": 0.01}))
    cfg = exp.cfg.replace(sweep={"random": {"disturbance.phase[0,0]": {"uniform": [0.0, 6.0]}}})
    study = parse_study(cfg, exp.base_params())
    names = {}
    for b in BATCHINGS:
        r = ChunkRunner(exp.simulator(), study.sample, exp.base_params(), batch=4, batching=b)
        names[b] = _names(jax.make_jaxpr(r._fn)(np.arange(4), r._shared, r._one).jaxpr)
    assert names["vmap"].count("sin") >= 4 and "name" in names["vmap"]  # sin x₃, sin u, sin ωt; the labels
    assert "sin" not in names["soa"] and "cos" not in names["soa"] and "name" not in names["soa"]
    assert names["soa"].count("div") > names["vmap"].count("div") + 8  # each reused value and sine once


@pytest.mark.parametrize("shape", [(3, 3), (2, 3), (1, 1), (4, 2), (2, MAX_EXPANDED + 1), (3, 0)])
def test_matvec_is_the_matrix_product(shape):
    rng = np.random.default_rng(1)
    A, x = rng.normal(size=shape), rng.normal(size=shape[1])
    assert_allclose(np.asarray(matvec(A, x)), A @ x, rtol=1e-14, atol=1e-14)
    batched = jax.vmap(matvec, in_axes=(None, 0))(A, np.stack([x, 2 * x]))
    assert_allclose(np.asarray(batched), np.stack([A @ x, 2 * A @ x]), rtol=1e-14, atol=1e-14)


def test_materialize_is_the_identity_with_its_gradient():
    x = jnp.array([1.5, -0.0, jnp.inf, -jnp.inf, jnp.nan, 1e-300])  # (XLA:CPU flushes subnormals anyway)
    one = jnp.asarray(2.0) / jnp.asarray(2.0)
    got = materialize(dict(x=x, i=jnp.arange(3), b=jnp.array([True, False])), one)
    assert np.array_equal(np.asarray(got["x"]), np.asarray(x), equal_nan=True)
    assert np.signbit(np.asarray(got["x"])[1])
    assert got["i"].dtype == jnp.arange(3).dtype and got["b"].dtype == jnp.bool_
    assert float(jax.grad(lambda v: materialize(v * v, one))(3.0)) == 6.0


def _semi_step_model(dt):
    e = Experiment(load_config(EX61, {}))
    base = e.base_params()
    params = dict(base, design=base["design"].astype(jnp.float64), dt=jnp.asarray(dt))
    model = sim.make_model(e.system, e.decoupled, e.system.matrices()["params"], params, scheme="semi_implicit",
                           fault_kind="sin_u", noise_kind="none", metrics=e.metric_spec, t_final=20.0,
                           dtype=jnp.float64)
    return e, params, model


@pytest.mark.slow
def test_semi_implicit_gain_against_forward_mode_through_the_observer_step():
    """J of the held injections (constant linear part + the leading Jacobian term of f̄) against the
    derivative of the observer step itself: about 1e-6 relative at dt = 1e-3, third order in dt."""
    errs = []
    for dt in (1e-3, 5e-4):
        e, params, model = _semi_step_model(dt)
        des, t = params["design"], 3.0
        x, zh = jnp.array([0.3, -0.5, 1.2]), jnp.array([0.2, -0.4, 1.0])
        q = (des.law.init(jnp.float64), des.law.init(jnp.float64))
        ny = jnp.zeros(2)
        no_delay = jnp.zeros((0, 2))  # no sensor delay buffer
        _, stages = sim.rk_step(model.scheme.tableau,
                                lambda ts, xx, i: sim.plant_rhs(model, params, ts, xx, ny, no_delay), t, x, params["dt"])
        step = lambda w: sim._observer_step(model, des, t, zh, q, stages, params["dt"], (w[0], w[1]))[0]  # noqa: E731
        exact = jax.jacfwd(step)(jnp.zeros(2)).T
        fbar = lambda z: sim._fbar(model, t, z, stages[0].u)  # noqa: E731
        GE = jax.vmap(lambda v: jax.jvp(fbar, (zh,), (v,))[1])(model.held["E"])
        J_lin = model.held["J"][0]  # the uniform grid's one step length
        J = J_lin + 0.5 * dt * dt * GE
        errs.append(float(jnp.max(jnp.abs(J - exact)) / jnp.max(jnp.abs(exact))))
        lin = float(jnp.max(jnp.abs(J_lin - exact)) / jnp.max(jnp.abs(exact)))
        assert errs[-1] < 0.05 * lin  # the Jacobian term is most of what the linear part misses
    assert errs[0] < 3e-6
    assert 2.5 < errs[0] / errs[1] < 6, errs  # relative error O(dt²): J itself is O(dt)


@pytest.mark.slow
@pytest.mark.parametrize("batching", BATCHINGS.names())
def test_float32_chunk_program_is_32_bit_throughout(batching):
    cfg = load_config(EX61, {"solver.t_final": 0.01, "metrics.t_eval": 0.0, "metrics.t_end": 0.01,
                                  "noise.kind": "uniform", "noise.amplitude": 1e-3}).replace(sweep={"random": {"disturbance.phase[0,0]": {"uniform": [0.0, 6.0]}}})
    exp = Experiment(cfg)
    study = parse_study(cfg, exp.base_params())
    for scheme in ("rk4", "semi_implicit") if batching == "vmap" else ("semi_implicit",):  # (its plant: rk4)
        exp = Experiment(cfg.with_values({"solver.scheme": scheme}))
        runner = ChunkRunner(exp.simulator(dtype=np.float32), study.sample, exp.base_params(), batch=4,
                             devices=jax.devices()[:1], dtype=np.float32, batching=batching)
        runner.compile()
        text = runner._compiled.as_text()
        assert "f64" not in text, f"{scheme}: a float64 value in the float32 program"


@pytest.mark.slow
def test_a_second_run_loads_its_compiled_programs_from_the_cache(tmp_path):
    """Two CLI calls with SMOJAX_XLA_CACHE set (`smojax design`, whose programs are small: every
    compiled program kept): the first writes its programs to the folder, the second loads them (no
    new entry) and writes the same report."""
    import os
    import subprocess
    import sys

    cache = tmp_path / "xla"
    env = dict(os.environ, SMOJAX_XLA_CACHE=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    reports = []
    for run in ("first", "second"):
        out = tmp_path / run
        r = subprocess.run([sys.executable, "-m", "smojax.cli", "design", EX61, "--out", str(out)], env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=300)
        assert r.returncode == 0, r.stdout[-3000:]
        reports.append((out / "design.json").read_text())
        entries = sorted(p.name for p in cache.glob("*-cache"))
        if run == "first":
            first = entries
            assert first, "nothing was written to the cache"
    assert entries == first  # the second call compiled nothing new
    assert reports[0] == reports[1]
