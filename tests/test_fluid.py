"""The VANS fluid against analytic flows, and the projection's constraint."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cfddem_jax as cd
from cfddem_jax import fluid, simulation
from cfddem_jax.config import Config, CouplingConfig, DomainConfig, FluidConfig, ParticlesConfig, TimeConfig


def fluid_only(size, cells, faces, mu=1.0, rho=1.0, gravity=(0.0, 0.0, 0.0), dt=1e-3, **kw):
    dom = DomainConfig(size=size, cells=cells, **dict(zip(("x_lo", "x_hi", "y_lo", "y_hi", "z_lo", "z_hi"), faces)),
                       **kw)
    return cd.validate(Config(name="test", domain=dom, fluid=FluidConfig(rho=rho, mu=mu, cg_tol=1e-12, **{}),
                              particles=ParticlesConfig(count=0, radius=0.001), gravity=gravity,
                              coupling=CouplingConfig(eps_floor=0.9), time=TimeConfig(dt=dt, t_end=1.0),
                              precision="float64"))


def test_plane_poiseuille_parabola():
    # Body-force-driven flow between walls at y = 0 and y = H (periodic in x and z):
    # u(y) = g / (2 nu) y (H - y). After t = 1.2 H^2/nu the slowest transient has decayed by
    # exp(-pi^2 * 1.2) ~ 7e-6. Tolerance 1% (L2): the O(dy^2) wall treatment on 16 cells.
    H, nu, g = 1.0, 1.0, 1.0
    cfg = fluid_only((1.0, H, 1.0), (2, 16, 2), ("periodic", "periodic", "wall", "wall", "periodic", "periodic"),
                     mu=nu, gravity=(g, 0.0, 0.0), dt=1e-3)
    state, params = cd.init(cfg)
    final, _ = cd.rollout(cd.make_step(cfg), state, params, n_steps=1200, save_every=400)
    y = (np.arange(16) + 0.5) / 16 * H
    exact = g / (2 * nu) * y * (H - y)
    u = np.asarray(final.fluid.u[0]).mean(axis=(0, 2))
    err = np.linalg.norm(u - exact) / np.linalg.norm(exact)
    assert err < 0.01


def test_taylor_green_decay_rate():
    # 2D Taylor–Green vortex, periodic: kinetic energy decays as exp(-4 nu k^2 t) exactly.
    # 32 cells per wavelength: the discrete Laplacian's k_eff^2 = k^2 (1 - dx^2/12) is 0.3% low,
    # well inside the 2% tolerance.
    L, n, nu, U = 2 * math.pi, 32, 0.1, 1.0
    cfg = fluid_only((L, L, L / 16), (n, n, 2), ("periodic",) * 6, mu=nu, dt=0.02)
    cfg = dataclasses.replace(cfg, fluid=dataclasses.replace(cfg.fluid, advection="central"))
    state, params = cd.init(cfg)
    h = L / n
    xf = np.arange(n) * h  # lower faces
    xc = (np.arange(n) + 0.5) * h
    ux = U * np.sin(xf)[:, None, None] * np.cos(xc)[None, :, None] * np.ones((1, 1, 2))
    uy = -U * np.cos(xc)[:, None, None] * np.sin(xf)[None, :, None] * np.ones((1, 1, 2))
    u = (jnp.asarray(ux), jnp.asarray(uy), jnp.zeros((n, n, 2)))
    state = dataclasses.replace(state, fluid=dataclasses.replace(state.fluid, u=u))

    def energy(s):
        return sum(float(jnp.sum(c**2)) for c in s.fluid.u)

    n_steps = 100
    final, _ = cd.rollout(cd.make_step(cfg), state, params, n_steps=n_steps, save_every=n_steps)
    t = n_steps * cfg.time.dt
    rate = -math.log(energy(final) / energy(state)) / (4 * t)
    assert rate == pytest.approx(nu * 1.0**2, rel=0.02)


def _random_faces(lay, key, scale=1.0):
    return tuple(scale * jax.random.normal(jax.random.fold_in(key, d), lay.face_shape(d)) for d in range(3))


def test_projection_satisfies_eps_weighted_continuity():
    # After one step with eps^k != eps^{k+1} (both non-uniform), the discrete
    # div(eps u) + d(eps)/dt must vanish to the CG tolerance: below 1e-8 relative to U/dx.
    # Walls, an inlet and an outlet are all present so every boundary face kind is exercised.
    faces = ("wall", "wall", "periodic", "periodic", "inlet", "outlet")
    cfg = fluid_only((1.0, 1.0, 2.0), (6, 5, 8), faces, mu=0.01, inlet_velocity=0.3)
    lay = simulation.layout(cfg)
    key = jax.random.PRNGKey(1)
    xs = simulation.cell_centres(cfg, jnp.float64)
    eps_old = 0.7 + 0.2 * jnp.sin(3 * xs[0]) * jnp.cos(2 * xs[2])
    eps_new = eps_old + 0.05 * jnp.cos(4 * xs[1] + xs[2])
    u = _random_faces(lay, key)
    state = fluid.FluidState(u=u, p=jnp.zeros(lay.shape), eps=eps_old)
    force = _random_faces(lay, jax.random.PRNGKey(2), 10.0)
    dt = 1e-3
    new, _ = fluid.advance(lay, state, eps_new, force, dt, fluid.FluidParams(1000.0, 0.01),
                           fluid.DomainParams(0.3, 0.0, 0.0), jnp.asarray((0.0, 0.0, -9.81)), cg_tol=1e-14,
                           cg_maxiter=2000)
    res = fluid.continuity_residual(lay, new.u, eps_old, eps_new, dt)
    u_scale = max(float(jnp.abs(c).max()) for c in new.u)
    assert float(jnp.abs(res).max()) * min(lay.spacing) / u_scale < 1e-8
    # The boundary faces keep their conditions: walls closed, inlet at its superficial speed.
    assert float(jnp.abs(new.u[0][0]).max()) == 0.0 and float(jnp.abs(new.u[0][-1]).max()) == 0.0
    eps_inlet = np.asarray(fluid.face_voidage(lay, eps_new)[2][:, :, 0])
    np.testing.assert_allclose(eps_inlet * np.asarray(new.u[2][:, :, 0]), 0.3, rtol=1e-12)


def test_inlet_outlet_flux_is_conserved():
    # Plug inflow at z = 0, pressure outlet at z = L, walls around: at steady state the volume
    # flux through every z-face equals the inlet's, U * A (exact by construction, to CG tolerance).
    U = 0.05
    cfg = fluid_only((0.1, 0.1, 0.3), (4, 4, 12), ("wall", "wall", "wall", "wall", "inlet", "outlet"),
                     mu=1e-3, rho=1000.0, gravity=(0.0, 0.0, -9.81), dt=5e-3, inlet_velocity=U)
    state, params = cd.init(cfg)
    final, _ = cd.rollout(cd.make_step(cfg), state, params, n_steps=40, save_every=40)
    flux = np.asarray(final.fluid.u[2]).sum(axis=(0, 1)) * (0.1 / 4) ** 2
    np.testing.assert_allclose(flux, U * 0.1 * 0.1, rtol=1e-8)
    # Hydrostatic pressure is kept: p rises downward by rho g per metre (to the viscous part).
    p = np.asarray(final.fluid.p).mean(axis=(0, 1))
    assert np.diff(p).mean() / (0.3 / 12) == pytest.approx(-1000.0 * 9.81, rel=1e-3)


def test_constant_eps_projection_matches_jax_cfd():
    # With eps = 1 in a periodic box our CG projection must agree with jax-cfd's own
    # (spectral, fast-diagonalization) projection of the same field: the one place where the
    # two codes solve the same discrete problem. Our face i is jax-cfd's face i - 1.
    from jax_cfd.base import boundaries, grids, pressure

    n = (8, 6, 4)
    cfg = fluid_only((1.0, 0.75, 0.5), n, ("periodic",) * 6)
    lay = simulation.layout(cfg)
    u = _random_faces(lay, jax.random.PRNGKey(4))
    ones = jnp.ones(n)
    q = u
    rhs = fluid.divergence(lay, q)
    phi = fluid.solve_pressure(lay, fluid.face_voidage(lay, ones), rhs, 1e-13, 1000)
    g = fluid.gradient(lay, phi, 0.0)
    ours = tuple(q[d] - g[d] for d in range(3))

    grid = simulation.jax_cfd_grid(cfg)
    bc = boundaries.periodic_boundary_conditions(3)
    v = tuple(grids.GridVariable(grids.GridArray(jnp.roll(u[d], -1, d), grid.cell_faces[d], grid), bc)
              for d in range(3))
    theirs = pressure.projection(v, solve=pressure.solve_fast_diag)
    for d in range(3):
        np.testing.assert_allclose(np.asarray(jnp.roll(ours[d], -1, d)), np.asarray(theirs[d].array.data),
                                   atol=1e-9)


def test_cell_centres_are_jax_cfds_and_the_initial_pressure_is_hydrostatic():
    # The host-built centres (the initial fields' coordinates) against jax-cfd's Grid, and the
    # initial pressure against rho_f g (H - z) + p_out, a closed form (water, 2 m column).
    cfg = fluid_only((1.0, 0.75, 2.0), (5, 3, 8), ("periodic",) * 4 + ("inlet", "outlet"), rho=1000.0,
                     gravity=(0.0, 0.0, -9.81), inlet_velocity=0.3)
    for ours, theirs in zip(simulation.host_cell_centres(cfg), simulation.jax_cfd_grid(cfg).mesh()):
        np.testing.assert_allclose(ours, np.asarray(theirs), rtol=1e-6)
    cfg = cd.with_updates(cfg, {"domain.outlet_pressure": 250.0})
    z = (np.arange(8) + 0.5) * 0.25
    p = np.asarray(simulation.hydrostatic_pressure(cfg, jnp.float64))
    np.testing.assert_allclose(p, np.broadcast_to(1000.0 * 9.81 * (2.0 - z) + 250.0, p.shape), rtol=1e-12)
    u = simulation.initial_velocity(cfg, jnp.float32)
    assert [float(np.abs(c).max()) for c in u] == [0.0, 0.0, pytest.approx(0.3)]


def test_drag_on_the_faces_of_a_voidage_step_gives_each_half_cell_its_gradient():
    # A bed (eps_b) between clear cells, drag on the fluid f = -eps_b G in the bed. In steady state
    # eps grad p = f in every half cell, so a face between a clear and a bed cell spans G / 2 of
    # pressure gradient and a face inside the bed G, and the bed's drop is G times its length.
    # The plain face average, mean(f) / mean(eps), gives the end faces G eps_b / (1 + eps_b).
    faces = ("periodic",) * 4 + ("inlet", "outlet")
    lay = simulation.layout(fluid_only((0.02, 0.02, 0.1), (2, 2, 10), faces, mu=1e-3, rho=1000.0, inlet_velocity=0.01))
    eps_b, grad = 0.4, 2.0e3
    bed = (np.arange(10) >= 3) & (np.arange(10) <= 6)
    eps = jnp.asarray(np.where(bed, eps_b, 1.0) * np.ones((2, 2, 1)))
    f = jnp.zeros((2, 2, 10, 3)).at[..., 2].set(jnp.asarray(np.where(bed, -eps_b * grad, 0.0)))
    g = fluid.drag_to_faces(lay, f, eps)[2] / fluid.face_voidage(lay, eps)[2]
    expected = -grad * np.array([0, 0, 0, 0.5, 1, 1, 1, 0.5, 0, 0, 0])
    np.testing.assert_allclose(np.asarray(g), np.broadcast_to(expected, (2, 2, 11)), rtol=1e-12, atol=1e-9)
    plain = fluid.cell_to_face(f[..., 2], 2, False) / fluid.face_voidage(lay, eps)[2]
    assert float(plain[0, 0, 3]) == pytest.approx(-grad * eps_b / (1 + eps_b), rel=1e-12)
    # Where eps is uniform the faces carry the plain average of the force.
    for d in range(3):
        np.testing.assert_allclose(np.asarray(fluid.drag_to_faces(lay, f, jnp.full(lay.shape, 0.6))[d]),
                                   np.asarray(fluid.cell_to_face(f[..., d], d, lay.periodic[d])), rtol=1e-12)


def test_face_forces_gain_exactly_what_the_particles_pressure_correction_takes():
    # Momentum balance of the pair: over a periodic box the face forces exceed the cells' forces
    # by sum (1 - eps) c dV, c the pressure-gradient correction the particles (volume (1 - eps) dV
    # per cell) receive as -V c; so fluid and particles together gain nothing, for any fields.
    lay = simulation.layout(fluid_only((0.4, 0.5, 0.6), (4, 5, 6), ("periodic",) * 6, mu=1e-3))
    key = jax.random.PRNGKey(3)
    eps = jax.random.uniform(key, lay.shape, minval=0.35, maxval=1.0)
    f = 1e3 * jax.random.normal(jax.random.fold_in(key, 1), lay.shape + (3,))
    faces = fluid.drag_to_faces(lay, f, eps)
    corr = fluid.pressure_gradient_correction(lay, f, eps)
    for d in range(3):
        gained = float(jnp.sum(faces[d]) - jnp.sum(f[..., d]))
        taken = float(jnp.sum((1.0 - eps) * corr[..., d]))
        assert abs(gained) > 1e-3 * float(jnp.sum(jnp.abs(f[..., d])))  # the correction is not trivial
        assert gained == pytest.approx(taken, rel=1e-12)


@pytest.mark.parametrize("scale", [1e-15, 1e-19, 1e-25])
def test_float32_pressure_solve_of_a_tiny_right_hand_side(scale):
    # Reverse mode runs the pressure solve on cotangents, which for a rollout's gradient can be
    # 1e-20 and smaller. The solve is linear, so phi(s b) = s phi(b); jax's CG alone, in float32 on
    # the Goldschmidt grid, gave 0.33 phi at s = 1e-15, NaN at 1e-19 and 0 at 1e-25 (its squared
    # residuals underflow); all three scales fail here without the rescaling.
    faces = ("wall", "wall", "periodic", "periodic", "inlet", "outlet")
    lay = simulation.layout(fluid_only((0.015, 0.15, 0.45), (2, 6, 18), faces, mu=1e-5, inlet_velocity=1.0))
    eps_f = fluid.face_voidage(lay, jnp.full(lay.shape, 0.6, jnp.float32))
    rhs = jax.random.normal(jax.random.PRNGKey(0), lay.shape, jnp.float32)
    unit = fluid.solve_pressure(lay, eps_f, rhs, 1e-6, 400)
    tiny = fluid.solve_pressure(lay, eps_f, rhs * jnp.float32(scale), 1e-6, 400)
    assert tiny.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(tiny) / scale, np.asarray(unit), rtol=1e-3,
                               atol=1e-3 * float(jnp.abs(unit).max()))
