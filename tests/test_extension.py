"""The open extension points: a law, a scheme and a fault kind registered from outside the package
are accepted by the config and run; unknown names are refused with the valid ones; import has no
side effect on JAX."""
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.testing import assert_allclose

import paper_odes
from smojax import FAULTS, INJECTIONS, SCHEMES, ButcherTableau, Experiment, InjectionLaw, Scheme, load_config
from smojax.cli import main
from smojax.dynamics.schemes import stability_warning
from smojax.dynamics.signals import FaultKind
from smojax.dynamics.simulate import initial_state, make_model, step

EX61 = "experiments/paper/ex61_fault1.toml"
SHORT = {"solver.t_final": 1.0, "metrics.t_eval": 0.5, "metrics.t_end": 1.0, "fault.t0": 0.2}


class Saturation(InjectionLaw):
    """w = −ρ sat(σ/δ), with its closed-form end-of-step solution: inside the layer σ⁺ = rδ/(δ + ρm)."""

    name = "test_saturation"

    def explicit(self, sigma, g, state):
        return -g["rho"] * jnp.clip(sigma / g["delta"], -1.0, 1.0)

    def implicit(self, r, m, g, state, dt):
        return -g["rho"] * jnp.clip(r / (g["delta"] + g["rho"] * m), -1.0, 1.0), state


class Clock(InjectionLaw):
    """The paper's law with an internal state q, q̇ = 1: proves a law's state is carried in the scan."""

    name = "test_clock"

    def init(self, dtype):
        return jnp.zeros((), dtype)

    def state_rhs(self, sigma, g, state):
        return jnp.ones_like(state)

    def explicit(self, sigma, g, state):
        return -g["rho"] * sigma / (jnp.abs(sigma) + g["delta"])


@pytest.fixture
def registered():
    laws = [INJECTIONS.register(Saturation), INJECTIONS.register(Clock)]
    SCHEMES.register(Scheme("test_midpoint", ButcherTableau(c=(0.0, 0.5), a=((), (0.5,)), b=(0.0, 1.0)), order=2))
    yield
    for law in laws:
        INJECTIONS.unregister(law.name)
    SCHEMES.unregister("test_midpoint")


def _metrics(over):
    exp = Experiment(load_config(EX61, {**SHORT, **over}))
    m, _ = jax.jit(exp.simulator())(exp.base_params())
    return {k: float(v) for k, v in m.items()}


@pytest.mark.slow
def test_a_law_registered_in_a_test_file_runs_in_both_schemes(registered):
    g = dict(rho=10.0, delta=0.01)
    for r, m in [(0.0, 0.015), (0.004, 0.015), (-3.0, 0.015), (0.2, 1e-4)]:
        w, _ = Saturation().implicit(r, m, g, (), 1e-3)
        assert_allclose(float(w), float(Saturation().explicit(r + m * w, g, ())), atol=1e-12)
    semi = _metrics({"observer.injection": "test_saturation"})
    rk4 = _metrics({"observer.injection": "test_saturation", "solver.scheme": "rk4", "solver.dt": 1e-4})
    # the package's own saturation law is the same function written apart: the same run to rounding
    builtin = _metrics({"observer.injection": "saturation"})
    assert not semi["diverged"]
    for k in ("rms_error", "max_error", "chatter_tv", "state_rms_error"):
        assert_allclose(semi[k], builtin[k], rtol=1e-12, err_msg=k)
    assert_allclose(semi["rms_error"], rk4["rms_error"], rtol=0.2)  # held vs pointwise readings
    exp = Experiment(load_config(EX61, {"observer.injection": "test_saturation", "solver.scheme": "rk4"}))
    assert "dt·ρ₁m₁/δ₃ = 15" in exp.warning()  # its slope ρ/δ sets the boundary-layer eigenvalue


def test_a_registered_scheme_is_accepted_and_its_limit_computed(registered):
    assert SCHEMES["test_midpoint"].explicit_limit == pytest.approx(2.0)  # R(z) = 1 + z + z²/2
    m = _metrics({"solver.scheme": "test_midpoint", "solver.dt": 5e-5})
    # the continuous observer's exact solution (the hand-worked ODE by solve_ivp), sampled at the
    # same 5e-5 s over [0.5, 1] s: 5.99616e-3, the midpoint rule 7e-6 off it (measured)
    want = paper_odes.example_61(t0=0.2, t_final=1.0).rms_error(0.5, 1.0, 10001)
    assert_allclose(m["rms_error"], want, rtol=1e-4)


@pytest.mark.slow
def test_a_law_state_is_carried_in_the_scan(registered):
    cfg = load_config(EX61, {**SHORT, "observer.injection": "test_clock", "solver.scheme": "rk4", "solver.dt": 1e-4})
    exp = Experiment(cfg)
    params = exp.base_params()
    model = make_model(exp.system, exp.decoupled, exp.system.matrices()["params"], params, scheme="rk4",
                       fault_kind=cfg.fault.kind, noise_kind="none", metrics=exp.metric_spec, t_final=1.0,
                       dtype=jnp.float64)
    state = initial_state(model, params, jnp.float64)
    final, out = jax.jit(lambda s: jax.lax.scan(lambda c, k: step(c, k, params, model), s, jnp.arange(1000)))(state)
    assert_allclose([float(q) for q in final.injection], [0.1, 0.1], rtol=1e-12)  # ∫₀^0.1 1 dt
    smooth = Experiment(load_config(EX61, {**SHORT, "solver.scheme": "rk4", "solver.dt": 1e-4}))
    _, tr = jax.jit(smooth.simulator(n_steps=1000, record_every=1))(smooth.base_params())
    assert_allclose(np.asarray(out["zhat"]), np.asarray(tr["zhat"]), rtol=1e-13, atol=1e-15)


@pytest.mark.slow
def test_a_registered_fault_kind_states_its_bound():
    class Chirp(FaultKind):
        def shape(self, p, t, u):
            return p["amplitude"] * jnp.sin(p["frequency"] * t * t)

    FAULTS.register(Chirp("test_chirp", "a·sin(ω t²)"))
    try:
        m = _metrics({"fault.kind": "test_chirp", "fault.amplitude": 0.5})
        assert not m["diverged"] and m["rms_error"] < 0.05
        g2, how = FAULTS["test_chirp"].bound({"amplitude": -0.5}, 20.0)
        assert g2 == 0.5 and how == "|a|"
    finally:
        FAULTS.unregister("test_chirp")


@pytest.mark.parametrize("command", ["run", "sweep"])
@pytest.mark.parametrize("key,bad,valid", [
    ("solver.scheme", "rk5x", ["'semi_implicit'", "'rk4'", "'heun'", "'euler'"]),
    ("observer.injection", "foo", ["'smooth'", "'discontinuous'", "'super_twisting'"]),
    ("fault.kind", "spike", ["'sin_u'", "'step'"]),
])
def test_unknown_names_are_refused_with_the_valid_ones(tmp_path, capsys, command, key, bad, valid):
    cfg = "experiments/sweeps/ex61_delta3_rho1.toml" if command == "sweep" else EX61
    out = tmp_path / "out"
    assert main([command, cfg, "--set", f"{key}={bad}", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and f"{key} = '{bad}'" in err and "Traceback" not in err
    assert all(v in err for v in valid), err
    assert not out.exists()


def test_a_stability_warning_names_the_scheme_limit():
    exp = Experiment(load_config(EX61, {"solver.scheme": "euler"}))
    w = stability_warning("euler", exp.design, exp.decoupled, 1e-3).text()
    assert "|λ|dt < 2:" in w and "semi_implicit" in w
    assert stability_warning("semi_implicit", exp.design, exp.decoupled, 1e-3) is None


def test_import_does_not_switch_on_x64():
    out = subprocess.run([sys.executable, "-c", "import smojax, jax; print(jax.config.jax_enable_x64)"],
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_public_names_are_the_objects_whatever_was_imported_first():
    """A lazily exported name must not be shadowed by a submodule of the same name once that
    submodule is imported (the package attribute would then be the module)."""
    import pkgutil

    import smojax

    import smojax.config.experiment  # noqa: F401  (imports most submodules)
    clash = {m.name for m in pkgutil.iter_modules(smojax.__path__)} & set(smojax._LAZY)
    assert not clash
    assert callable(smojax.decouple) and smojax.decouple.__name__ == "decouple"
