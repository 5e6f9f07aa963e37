"""`soa.vmap` is `jax.vmap` with the structure-of-arrays layout: the same numbers (to round-off and
fastmath's sine) for every kind of op, scan carries that become batched, fallbacks, and whole
studies; the products with known zero coefficients are left out."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.testing import assert_allclose

from smojax import Experiment, load_config
from smojax.numerics import soa
from smojax.engine.runner import ChunkRunner
from smojax.config.study import parse_study

A = np.array([[0.0, 1.0, -0.9], [4.9, -2.0, 1.0], [-0.1, 0.0, -1.0]])


def _per_sample(x, c, key):
    """One sample: a small state through products, shape ops, reductions, a nested scan with a
    per-step output, a carry that starts shared and becomes batched, and ops without a rule."""
    def inner(s, k):
        return s + 0.1 * jnp.cos(s * k), jnp.tanh(s)

    def body(carry, k):
        x, shared = carry
        y = A @ x + c * jnp.sin(x[::-1]) + jnp.stack([x[0] * x[1], jnp.sum(x), jnp.max(x)])
        y = jnp.where(x > 0, y, -y) / (jnp.abs(x) + 1.0)
        m = jnp.outer(x, x)[:2, 1:].T.reshape(-1)  # transpose, slice, reshape
        s, taus = jax.lax.scan(inner, m[0], jnp.arange(3.0))
        x = x + 0.01 * (y + jnp.concatenate([m[1:2], taus[:1], jnp.full((1,), s)]))
        shared = shared * 0.5 + x[0]  # batched from the first step on
        return (x, shared), jnp.linalg.norm(x)

    (x, shared), ys = jax.lax.scan(body, (x, jnp.float64(1.0)), jnp.arange(6))
    noise = jax.random.normal(key, (40,))  # a large value: kept whole, PRNG ops through jax.vmap
    return dict(x=x, shared=shared, ys=ys, cum=jnp.cumsum(ys), big=jnp.sort(noise * x[0]), c=c)


@pytest.mark.slow
def test_soa_vmap_is_jax_vmap():
    x = np.random.default_rng(0).normal(size=(7, 3))
    keys = jax.random.split(jax.random.key(0), 7)
    keys = jax.random.key_data(keys)
    f = lambda x, k, c: _per_sample(x, c, jax.random.wrap_key_data(k))  # noqa: E731
    want = jax.jit(jax.vmap(f, in_axes=(0, 0, None)))(x, keys, 0.3)
    got = jax.jit(soa.vmap(f, in_axes=(0, 0, None)))(x, keys, 0.3)
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        assert g.shape == w.shape and g.dtype == w.dtype
        assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-12, atol=1e-14)


def test_products_with_known_zero_or_unit_coefficients_are_left_out():
    M = np.array([[0.0, 1.0, 2.0], [0.0, 0.0, 3.0]])
    jaxpr = jax.make_jaxpr(soa.vmap(lambda x: M @ x))(np.ones((5, 3)))
    muls = sum(e.primitive.name == "mul" for e in jaxpr.jaxpr.eqns)
    adds = sum(e.primitive.name == "add" for e in jaxpr.jaxpr.eqns)
    assert (muls, adds) == (2, 1)  # 2·x₂ and 3·x₂ multiplied, 1·x₁ taken as it is, one sum
    assert_allclose(np.asarray(jax.jit(soa.vmap(lambda x: M @ x))(np.arange(15.0).reshape(5, 3))),
                    np.arange(15.0).reshape(5, 3) @ M.T)


def test_in_axes_other_than_0_or_none_are_refused():
    with pytest.raises(ValueError, match="in_axes must be 0 or None"):
        soa.vmap(lambda x: x, in_axes=1)(np.ones((2, 3)))


@pytest.mark.slow
def test_a_study_chunk_is_the_same_with_either_batching():
    """Example 6.1 with noise and per-sample phases, 8 samples over 0.2 s, the semi-implicit scheme
    (RK4 for the plant, forward-mode derivatives of f̄ in the observer's step): `solver.batching`
    "soa" (`soa.vmap` of the rewritten step, `smallmat.once`) against "vmap"."""
    over = {"solver.scheme": "semi_implicit", "solver.dt": 1e-3, "solver.t_final": 0.2, "metrics.t_eval": 0.05,
            "metrics.t_end": 0.2, "fault.t0": 0.0, "noise.kind": "uniform", "noise.amplitude": 1e-3}
    cfg = load_config("experiments/paper/ex61_fault1.toml", over).replace(sweep={"random": {"disturbance.phase[0,0]": {"uniform": [0.0, 6.0]}}})
    exp = Experiment(cfg)
    study = parse_study(cfg, exp.base_params())
    out = {}
    for batching in ("vmap", "soa"):
        r = ChunkRunner(exp.simulator(), study.sample, exp.base_params(), batch=8, batching=batching)
        out[batching] = ChunkRunner.result(r.submit(np.arange(8)))
    (m_jax, d_jax), (m_soa, d_soa) = out["vmap"], out["soa"]
    assert set(m_jax) == set(m_soa)
    for k in m_jax:
        assert_allclose(m_soa[k], m_jax[k], rtol=1e-9, atol=1e-15, err_msg=k)
    for k in d_jax:
        np.testing.assert_array_equal(d_soa[k], d_jax[k])


def test_a_study_runs_the_batching_its_config_names():
    """`solver.batching` reaches the study's compiled runner (default "vmap"); an unknown name is a
    ConfigError that lists the registered ones."""
    from smojax.config import ConfigError
    from smojax.study.chunks import Engine
    from smojax.study.plan import plan

    def engine(over):
        cfg = load_config("experiments/paper/ex61_fault1.toml", over).replace(sweep={"random": {"disturbance.phase[0,0]": {"uniform": [0.0, 6.0]}}, "n_per_point": 4})
        return Engine(plan(cfg))

    assert engine({}).runner.batching is soa.BATCHINGS["vmap"]
    assert engine({"solver.batching": "soa"}).runner.batching is soa.BATCHINGS["soa"]
    with pytest.raises(ConfigError, match="solver.batching = 'fast' is not one of 'vmap', 'soa'"):
        load_config("experiments/paper/ex61_fault1.toml", {"solver.batching": "fast"})


def test_an_op_on_a_known_element_inside_an_outer_jit():
    """A small batched value with an element known while tracing (a plant's parameter vector with one
    parameter drawn per sample and the others fixed), under an elementwise op, when `soa.vmap` is
    itself traced by `jax.jit` as the study's runner does: the known element is computed at once (it
    was a TracerArrayConversionError)."""
    f = lambda x, k: -jnp.stack([x, jnp.asarray(2.0), k]) * x  # noqa: E731
    xs, k = jnp.arange(3.0), jnp.asarray(1.5)
    assert_allclose(jax.jit(soa.vmap(f, (0, None)))(xs, k), jax.vmap(f, (0, None))(xs, k), rtol=1e-15)
