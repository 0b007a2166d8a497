"""Deposition, interpolation, drag laws and the momentum exchange."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cfddem_jax as cd
from cfddem_jax import drag, exchange, fluid, simulation
from cfddem_jax.config import (Config, ContactConfig, CouplingConfig, DomainConfig, FluidConfig, ParticlesConfig,
                               TimeConfig)

SHAPE, SPACING = (5, 4, 6), (0.1, 0.1, 0.1)


def _random_particles(n, lo, hi, seed=0):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.uniform(lo, hi, size=(n, 3)))


@pytest.mark.parametrize("kernel", ["trilinear", "centroid"])
@pytest.mark.parametrize("periodic", [(True, True, True), (False, False, False), (True, False, False)])
def test_deposited_volume_equals_particle_volume(kernel, periodic):
    # sum_c (1 - eps_c) dV = sum_i 4/3 pi r_i^3, to round-off (the kernel weights sum to one,
    # and next to a bounded face the kernel is clamped inside the box, so nothing leaks).
    x = _random_particles(200, 0.0, np.array(SHAPE) * 0.1)
    r = jnp.full(200, 0.01)
    vol = 4.0 / 3.0 * math.pi * r**3
    st = exchange.stencil(x, SHAPE, SPACING, periodic, kernel)
    eps, clamped = exchange.voidage(st, vol, SHAPE, 1e-3, 0.01)
    assert int(clamped) == 0
    assert float(jnp.sum(1.0 - eps) * 1e-3) == pytest.approx(float(jnp.sum(vol)), rel=1e-13)


def test_trilinear_interpolation_is_exact_for_linear_fields():
    # f = 1 + 2x - 3y + 0.5z sampled at cell centres; trilinear interpolation reproduces it
    # exactly between the outermost centres.
    centres = [(np.arange(n) + 0.5) * h for n, h in zip(SHAPE, SPACING)]
    X, Y, Z = np.meshgrid(*centres, indexing="ij")
    f = jnp.asarray(1 + 2 * X - 3 * Y + 0.5 * Z)
    x = _random_particles(50, 0.05, np.array(SHAPE) * 0.1 - 0.05, seed=2)
    st = exchange.stencil(x, SHAPE, SPACING, (False, False, False))
    xn = np.asarray(x)
    expected = 1 + 2 * xn[:, 0] - 3 * xn[:, 1] + 0.5 * xn[:, 2]
    np.testing.assert_allclose(np.asarray(exchange.interpolate(st, f)), expected, rtol=1e-13)


@pytest.mark.parametrize("kernel", ["trilinear", "centroid"])
def test_deposit_is_the_transpose_of_interpolate(kernel):
    # <deposit(q), f>_cells = <q, interpolate(f)>_particles: what makes the exchange conservative.
    x = _random_particles(30, 0.0, np.array(SHAPE) * 0.1, seed=3)
    st = exchange.stencil(x, SHAPE, SPACING, (True, False, True), kernel)
    q = jnp.asarray(np.random.default_rng(4).normal(size=30))
    f = jnp.asarray(np.random.default_rng(5).normal(size=SHAPE))
    lhs = float(jnp.sum(exchange.deposit(st, q, SHAPE) * f))
    rhs = float(jnp.sum(q * exchange.interpolate(st, f)))
    assert lhs == pytest.approx(rhs, rel=1e-13)


# ---------------------------------------------------------------------------
# drag laws against the published formulas, written out here

RHO, MU = 1000.0, 1e-3
DI_FELICE = tuple(jnp.asarray(v) for v in (3.7, 0.65, 1.5, 0.63, 4.8))  # Di Felice's (1994) constants


def _law(name, slip_kind="superficial"):
    if name == "di_felice":
        return drag.DiFelice(*DI_FELICE, slip=slip_kind)
    return drag.LAWS[name]()


def _di_felice_reference(slip, eps, r, superficial):
    # Di Felice (1994), Int. J. Multiphase Flow 20, 153: chi = 3.7 - 0.65 exp(-(1.5 - log10 Re)^2/2),
    # C_D = (0.63 + 4.8 / sqrt(Re))^2, F = 1/2 rho C_D pi r^2 |U| U eps^-chi.
    U = eps * slip if superficial else slip
    s = np.linalg.norm(U)
    re = 2 * RHO * r * s / MU
    cd_ = (0.63 + 4.8 / math.sqrt(re)) ** 2
    chi = 3.7 - 0.65 * math.exp(-((1.5 - math.log10(re)) ** 2) / 2)
    return 0.5 * RHO * cd_ * math.pi * r**2 * s * U * eps ** (-chi)


def _schiller_naumann_reference(slip, r):
    s = np.linalg.norm(slip)
    re = 2 * RHO * r * s / MU
    cd_ = 24 / re * (1 + 0.15 * re**0.687) if re < 1000 else 0.44
    return 0.5 * RHO * cd_ * math.pi * r**2 * s * slip


def _gidaspow_reference(slip, eps, r):
    # Gidaspow (1994): Ergun below eps = 0.8, Wen & Yu above; F = V_p beta U / (1 - eps).
    d = 2 * r
    s = np.linalg.norm(slip)
    if eps < 0.8:
        beta = 150 * (1 - eps) ** 2 * MU / (eps * d**2) + 1.75 * (1 - eps) * RHO * s / d
    else:
        re = RHO * d * s * eps / MU
        cd_ = 24 / re * (1 + 0.15 * re**0.687) if re < 1000 else 0.44
        beta = 0.75 * cd_ * eps * (1 - eps) * RHO * s / d * eps ** (-2.65)
    return 4 / 3 * math.pi * r**3 * beta * slip / (1 - eps)


CASES = [(np.array([0.001, -0.002, 0.0005]), 0.95), (np.array([0.05, 0.01, -0.2]), 0.6),
         (np.array([1.5, 0.0, 0.3]), 0.85)]


@pytest.mark.parametrize("slip,eps", CASES)
def test_drag_laws_match_published_formulas(slip, eps):
    r = 0.002
    args = (jnp.asarray(slip[None]), jnp.asarray([eps]), jnp.asarray([r]), RHO, MU)
    got = {
        "di_felice_superficial": _law("di_felice", "superficial")(*args),
        "di_felice_interstitial": _law("di_felice", "interstitial")(*args),
        "stokes": _law("stokes")(*args),
        "schiller_naumann": _law("schiller_naumann")(*args),
        "gidaspow": _law("gidaspow")(*args),
    }
    want = {
        "di_felice_superficial": _di_felice_reference(slip, eps, r, True),
        "di_felice_interstitial": _di_felice_reference(slip, eps, r, False),
        "stokes": 6 * math.pi * MU * r * slip,
        "schiller_naumann": _schiller_naumann_reference(slip, r),
        "gidaspow": _gidaspow_reference(slip, eps, r),
    }
    for name in want:
        np.testing.assert_allclose(np.asarray(got[name])[0], want[name], rtol=1e-12, err_msg=name)


@pytest.mark.parametrize("law,slip_kind", [("di_felice", "superficial"), ("di_felice", "interstitial"),
                                           ("stokes", "superficial"), ("schiller_naumann", "superficial"),
                                           ("gidaspow", "superficial")])
@pytest.mark.parametrize("eps", [0.6, 0.95])
def test_drag_gradients_are_finite_at_zero_slip(law, slip_kind, eps):
    def total(slip, f, rho, mu):
        return jnp.sum(f(slip, jnp.asarray([eps]), jnp.asarray([0.002]), rho, mu))

    zero = jnp.zeros((1, 3))
    args = (zero, _law(law, slip_kind), jnp.asarray(RHO), jnp.asarray(MU))
    grads = jax.grad(total, argnums=(0, 1, 2, 3))(*args)
    for leaf in jax.tree_util.tree_leaves((grads, jax.jacfwd(total, argnums=(0, 2, 3))(*args))):
        assert np.all(np.isfinite(np.asarray(leaf)))


# ---------------------------------------------------------------------------
# momentum exchange in a periodic box


PERIODIC = {f: "periodic" for f in ("x_lo", "x_hi", "y_lo", "y_hi", "z_lo", "z_hi")}


def _periodic_suspension(kernel, law="di_felice", drag="explicit", formulation="A"):
    rng = np.random.default_rng(7)
    n = 24
    pos = []  # random centres at least a diameter apart (periodic images too): the contacts come in flight
    while len(pos) < n:
        x = rng.uniform(0.0, 0.2, size=3)
        d = np.asarray(pos).reshape(-1, 3) - x
        d -= 0.2 * np.round(d / 0.2)
        if not len(pos) or np.min(np.linalg.norm(d, axis=1)) >= 0.02:
            pos.append(x)
    pos = np.asarray(pos)
    vel = rng.uniform(-0.2, 0.2, size=(n, 3))
    cfg = Config(
        name="test",
        domain=DomainConfig(size=(0.2, 0.2, 0.2), cells=(5, 5, 5), **PERIODIC),
        fluid=FluidConfig(rho=1000.0, mu=0.01, cg_tol=1e-13, cg_maxiter=2000),
        particles=ParticlesConfig(positions=tuple(map(tuple, pos)), velocities=tuple(map(tuple, vel)),
                                  radius=0.01, rho=2500.0),
        contact=ContactConfig(stiffness=1e3),
        coupling=CouplingConfig(two_way=True, substeps=20, kernel=kernel, drag=drag, formulation=formulation),
        drag=dataclasses.replace(Config().drag, law=law),
        time=TimeConfig(dt=2e-3, t_end=1.0), gravity=(0.0, 0.0, 0.0), precision="float64")
    return cd.validate(cfg)


def _total_momentum(cfg, state):
    lay = simulation.layout(cfg)
    p_f = fluid.fluid_momentum(lay, state.fluid, cfg.fluid.rho)
    p_p = jnp.sum(state.particles.mass[:, None] * state.particles.velocity, axis=0)
    scale = float(jnp.sum(state.particles.mass * jnp.linalg.norm(state.particles.velocity, axis=1)))
    return np.asarray(p_f + p_p), scale


@pytest.mark.parametrize("kernel,law,drag,formulation", [
    ("trilinear", "di_felice", "explicit", "A"), ("centroid", "gidaspow", "explicit", "A"),
    ("trilinear", "di_felice", "semi_implicit", "A"), ("trilinear", "gidaspow", "explicit", "B")])
def test_fluid_plus_particle_momentum_is_conserved(kernel, law, drag, formulation):
    # No gravity, no walls: drag, pressure and contacts are internal forces, so the total
    # momentum must not change beyond round-off (1e-10 relative to the particles' momentum scale);
    # semi-implicit drag too, since the fluid receives the impulse the particles' update applied,
    # and model B, whose fluid alone feels the pressure and gets the plain face average of the drag.
    cfg = _periodic_suspension(kernel, law, drag, formulation)
    state, params = cd.init(cfg)
    p0, scale = _total_momentum(cfg, state)
    final, _ = cd.rollout(cd.make_step(cfg), state, params, n_steps=15, save_every=5)
    p1, _ = _total_momentum(cfg, final)
    # The exchange really happened: the fluid picked up momentum of the particles' order.
    p_fluid = np.asarray(fluid.fluid_momentum(simulation.layout(cfg), final.fluid, cfg.fluid.rho))
    assert np.abs(p_fluid).max() > 1e-3 * scale
    assert np.abs(p1 - p0).max() < 1e-10 * scale
    assert float(final.fluid.eps.min()) < 0.97  # a genuinely non-uniform voidage
