"""Output-error injection laws, as registered objects: the paper's (4.4) and (5.6) and the laws an
engineer would compare them with.

For a scalar sliding variable σ = F(v̂ − v) a law gives the injection w(σ) (its explicit value) and,
where one exists, its implicit end-of-step solution: with r the end-of-step σ without injection and
m = ∂σ⁺/∂w > 0 (≈ dt·F C̄ Ē), it solves σ⁺ = r + m·w(σ⁺) for w, so that the boundary layer's
eigenvalue no longer limits dt. `slope` is |∂w/∂σ| inside the boundary layer: the boundary-layer
mode is σ̇ ≈ −(F C̄ Ē)·slope·σ, whose |λ|·dt an explicit scheme must keep below its stability limit
(`schemes.stability_ratio`). A law may carry an internal state in the scan (`init`, `state_rhs`,
and its end-of-step update in `implicit`). `reading` says how the fault is read from the law (5.1).

Each method takes `g`, the parameters of one injection (`observer.Design.injection_params`): ρ₁ δ₃
for w₁, ρ₂ δ₄ for w₂, and every parameter the registered laws declare (`InjectionLaw.params`): one
value for both injections, or element i of a per-injection one (k1[0] for w₁, k1[1] for w₂).

Adding a law is one class and one registration; a parameter of its own is one `Param`, which
becomes the config key `observer.<name>` (its default and bounds checked there), a per-sample value a
study may vary and `smojax tune` may tune:

    @INJECTIONS.register
    class Cubic(InjectionLaw):
        name = "cubic"
        params = {"gain": Param(1.0, lo=0.0, strict=True, doc="the cubic's weight")}
        def explicit(self, sigma, g, state):
            return -g["gain"] * g["rho"] * jnp.clip(sigma / g["delta"], -1, 1) ** 3

In a file named by the config's `plugins = ["my_laws.py"]`, it is registered before the config's
names are checked, in every process of a study.
"""
from __future__ import annotations

from smojax.registry import Param, Registry

__all__ = ["INJECTIONS", "InjectionLaw", "Param", "declared_params"]


class _LazyJnp:
    """jax.numpy, imported when a law is first evaluated: the config's schema reads the laws'
    declared parameters, and a mistyped key is refused, before JAX is imported."""

    def __getattr__(self, name):
        import jax.numpy

        return getattr(jax.numpy, name)


jnp = _LazyJnp()

RESERVED = ("rho", "delta")  # the keys of g every law gets (ρ, δ of its injection)


def _check_law(name, law) -> None:
    """A law's parameters share the [observer] keys with the other laws': a name two laws declare
    must be the same parameter (as k1, k2 would be for two super-twisting variants)."""
    for k, p in law.params.items():
        if not isinstance(p, Param):
            raise ValueError(f"injection law {name!r}: params[{k!r}] must be a smojax.Param, got {type(p).__name__}")
        if k in RESERVED or not k.isidentifier():
            raise ValueError(f"injection law {name!r}: parameter name {k!r} is {'reserved' if k in RESERVED else 'not an identifier'}; "
                             "choose another name")
        if not p.per_sample:
            raise ValueError(f"injection law {name!r}: parameter {k!r}: a law's parameters are per-sample "
                             "values of the design (per_sample=True)")
        for other in INJECTIONS.values():
            q = other.params.get(k)
            if q is not None and q != p and other.name != name:
                raise ValueError(f"injection law {name!r} declares observer.{k} = {p}, but law {other.name!r} "
                                 f"declares it as {q}; give the parameter another name")


INJECTIONS = Registry("observer.injection", check=_check_law)


def declared_params() -> dict[str, Param]:
    """{name: Param} of every registered law, in registration order: the law keys of [observer]."""
    out: dict[str, Param] = {}
    for law in INJECTIONS.values():
        out.update(law.params)
    return out


def safe_sign(s):
    """sign(s), 0 at s = 0, with a zero (not NaN) gradient everywhere."""
    return jnp.where(s > 0, 1.0, jnp.where(s < 0, -1.0, 0.0))


class InjectionLaw:
    """One injection law. Subclasses set `name` and `explicit`; `implicit` is None where the law has
    no end-of-step solution (the semi-implicit scheme then injects it explicitly at every stage,
    and the explicit stability limit applies)."""

    name: str = ""
    params: dict[str, Param] = {}  # its own parameters, config keys observer.<name>
    requires: tuple = ()  # the ones it needs given (declared without a default), set from `params`
    differentiable: bool = True  # its w has gradients almost everywhere (`smojax tune` needs them)
    implicit = None  # (r, m, g, state, dt) -> (w, state at the end of the step)

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        cls.requires = tuple(k for k, p in cls.params.items() if p.default is None)

    def init(self, dtype):
        """The law's internal state at t = 0, a pytree carried in the scan (() for none)."""
        return ()

    def state_rhs(self, sigma, g, state):
        """d(state)/dt; integrated by an explicit scheme with the observer."""
        return ()

    def explicit(self, sigma, g, state):
        raise NotImplementedError

    def slope(self, rho, delta):
        """|∂w/∂σ| inside the boundary layer (ρ/δ for the paper's law)."""
        return rho / delta

    def reading(self, w, sigma, g, state, held: bool):
        """f̂_a of (5.1) at this step from the law's injection w (held: the semi-implicit scheme's
        end-of-step w, else the explicit value at t_k): by default w itself."""
        return w

    def __repr__(self):
        return f"<injection law {self.name!r}>"


def smooth(sigma, rho, delta):
    """(5.6): −ρσ/(|σ| + δ)."""
    return -rho * sigma / (jnp.abs(sigma) + delta)


def smooth_implicit(r, m, rho, delta):
    """w with σ = r + m·w and w = −ρσ/(|σ| + δ).

    sign(σ) = sign(r); s = |σ| is the positive root of s² + (δ + ρm − |r|)s − |r|δ = 0, written in
    the cancellation-free form for each sign of the linear coefficient b. The discriminant is
    b² + 4|r|δ > 0 for δ > 0, so both branches (and their gradients) stay finite.
    """
    ar = jnp.abs(r)
    b = delta + rho * m - ar
    root = jnp.sqrt(b * b + 4.0 * ar * delta)
    s_pos = 2.0 * ar * delta / jnp.where(b > 0, b + root, 1.0)
    s_neg = 0.5 * (root - b)
    s = jnp.where(b > 0, s_pos, s_neg)
    return -rho * safe_sign(r) * s / (s + delta)


def discontinuous(sigma, rho):
    """(4.4): −ρ sign(σ), 0 at σ = 0."""
    return -rho * safe_sign(sigma)


def discontinuous_implicit(r, m, rho):
    """w ∈ −ρ Sign(σ) with σ = r + m·w: σ = 0 and w = −r/m while |r| ≤ ρm, else w = −ρ sign(r).

    The selection inside the band is the equivalent injection w_eq of (5.3)–(5.4).
    """
    return -jnp.clip(r / m, -rho, rho)


@INJECTIONS.register
class Smooth(InjectionLaw):
    """w_σ of (5.6), injected into the observer as Example 6.1's (6.7) does."""

    name = "smooth"

    def explicit(self, sigma, g, state):
        return smooth(sigma, g["rho"], g["delta"])

    def implicit(self, r, m, g, state, dt):
        return smooth_implicit(r, m, g["rho"], g["delta"]), state


@INJECTIONS.register
class Discontinuous(InjectionLaw):
    """w of (4.4)/(4.5), injected as the general observer (4.2)–(4.3) does. An explicit scheme reads
    the fault through the smoothed w_σ₁ of (5.6); the semi-implicit one through the implicit
    selection, the equivalent injection (5.4). Its slope is that of the reading (5.6), ρ/δ, which
    turns the explicit chatter of σ (amplitude ≈ dt·ρm) into error."""

    name = "discontinuous"

    def explicit(self, sigma, g, state):
        return discontinuous(sigma, g["rho"])

    def implicit(self, r, m, g, state, dt):
        return discontinuous_implicit(r, m, g["rho"]), state

    def reading(self, w, sigma, g, state, held):
        return w if held else smooth(sigma, g["rho"], g["delta"])


@INJECTIONS.register
class Saturation(InjectionLaw):
    """The boundary-layer saturation w = −ρ·sat(σ/δ) (Slotine and Li, *Applied Nonlinear Control*,
    1991, §7.3). Implicit: inside the layer σ⁺ = rδ/(δ + ρm), so w = −ρ·sat(r/(δ + ρm))."""

    name = "saturation"

    def explicit(self, sigma, g, state):
        return -g["rho"] * jnp.clip(sigma / g["delta"], -1.0, 1.0)

    def implicit(self, r, m, g, state, dt):
        return -g["rho"] * jnp.clip(r / (g["delta"] + g["rho"] * m), -1.0, 1.0), state


TANH_NEWTON_STEPS = 10


@INJECTIONS.register
class Tanh(InjectionLaw):
    """w = −ρ·tanh(σ/δ). Implicit: s = |σ⁺| is the root of h(s) = s + ρm·tanh(s/δ) − |r| on
    [0, |r|]; h is increasing and concave there, so Newton's method started below the root
    (the larger of the linearised root |r|/(1 + ρm/δ) and the saturated one |r| − ρm, both lower
    bounds) rises monotonically to it. The slowest case is the knee |r| ≈ ρm with a large ρm/δ
    (the stability ratio dt·ρm₁/δ); `TANH_NEWTON_STEPS` = 10 reach round-off for ρm/δ up to 10⁴
    (checked over |r| ∈ [1e-10, 100], ρm ∈ [1e-6, 100], δ ∈ [1e-4, 1])."""

    name = "tanh"

    def explicit(self, sigma, g, state):
        return -g["rho"] * jnp.tanh(sigma / g["delta"])

    def implicit(self, r, m, g, state, dt):
        rho, delta = g["rho"], g["delta"]
        ar, k = jnp.abs(r), rho * m
        s = jnp.maximum(ar / (1.0 + k / delta), ar - k)

        for _ in range(TANH_NEWTON_STEPS):
            th = jnp.tanh(s / delta)
            s = s - (s + k * th - ar) / (1.0 + k / delta * (1.0 - th * th))
        return -rho * safe_sign(r) * jnp.tanh(s / delta), state


@INJECTIONS.register
class DiscontinuousLPF(InjectionLaw):
    """The discontinuous injection (4.4), with f̂_a read through a first-order low-pass filter of it,
    τ·q̇ = w₁ − q (the classic readout of the equivalent injection: Edwards, Spurgeon and Patton,
    "Sliding mode observers for fault detection and isolation", Automatica 36(4), 2000). The state q
    is the filter output, one per injection (the second is carried and unused). Implicit: the
    injection as `discontinuous`, the filter advanced exactly over the step with w held."""

    name = "discontinuous_lpf"
    params = {"tau": Param(0.01, lo=0.0, strict=True, doc="[s] time constant τ of the reading filter τ·q̇ = w₁ − q")}

    def init(self, dtype):
        return jnp.zeros((), dtype)

    def state_rhs(self, sigma, g, state):
        return (discontinuous(sigma, g["rho"]) - state) / g["tau"]

    def explicit(self, sigma, g, state):
        return discontinuous(sigma, g["rho"])

    def implicit(self, r, m, g, state, dt):
        w = discontinuous_implicit(r, m, g["rho"])
        return w, state + (1.0 - jnp.exp(-dt / g["tau"])) * (w - state)

    def reading(self, w, sigma, g, state, held):
        return state


@INJECTIONS.register
class SuperTwisting(InjectionLaw):
    """The super-twisting law w = −k₁|σ|^½ sign σ + v, v̇ = −k₂ sign σ (Levant, "Robust exact
    differentiation via sliding mode technique", Automatica 34(3), 1998; as an observer: Davila,
    Fridman and Levant, "Second-order sliding-mode observer for mechanical systems", IEEE TAC 50(11),
    2005). Its state is v; f̂_a = w (= v on the sliding surface). No boundary layer: `slope` is 0.

    Implicit (Brogliato, Polyakov and Efimov, "The implicit discretization of the super-twisting
    sliding-mode control algorithm", IEEE TAC 65(8), 2020): σ⁺ = r + m·w with w = −k₁|σ⁺|^½s + v⁺,
    v⁺ = v − dt·k₂·s, s ∈ Sign(σ⁺). With q = r + m·v: if |q| ≤ m·dt·k₂ then σ⁺ = 0 and w = v⁺ = −r/m
    (the equivalent injection); else s = sign q and x = |σ⁺|^½ solves x² + m·k₁·x − (|q| − m·dt·k₂) = 0.
    """

    name = "super_twisting"
    params = {"k1": Param(None, lo=0.0, strict=True, per_injection=True, doc="gain k₁ of |σ|^½ sign σ, [for w₁, for w₂]"),
              "k2": Param(None, lo=0.0, strict=True, per_injection=True, doc="gain k₂ of v̇ = −k₂ sign σ, [for w₁, for w₂]")}

    def init(self, dtype):
        return jnp.zeros((), dtype)

    def state_rhs(self, sigma, g, state):
        return -g["k2"] * safe_sign(sigma)

    def explicit(self, sigma, g, state):
        return -g["k1"] * jnp.sqrt(jnp.abs(sigma)) * safe_sign(sigma) + state

    def slope(self, rho, delta):
        return 0.0 * rho

    def implicit(self, r, m, g, state, dt):
        k1, k2 = g["k1"], g["k2"]
        q = r + m * state
        band = m * dt * k2
        inside = jnp.abs(q) <= band
        s = safe_sign(q)
        c = jnp.maximum(jnp.abs(q) - band, 0.0)
        x = 2.0 * c / (m * k1 + jnp.sqrt((m * k1) ** 2 + 4.0 * c))  # cancellation-free root, ≥ 0
        v_out = state - dt * k2 * s
        v = jnp.where(inside, -r / m, v_out)
        w = jnp.where(inside, -r / m, v_out - k1 * x * s)
        return w, v
