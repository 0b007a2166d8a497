"""The cylindrical column (``domain.shape = cylinder``): its DEM wall against rigid-body mechanics
and the contact laws' closed forms on both contact paths (the compiled kernels and the JAX laws);
its fluid against Poiseuille flow, the spheres' volume kept in its cells, gradients through it
against finite differences; placement and packing inside it; bad settings."""

import dataclasses
import math

import jax
import numpy as np
import pytest

import cfddem_jax as cd
from cfddem_jax import fluid, native, step
from cfddem_jax.config import (Config, ConfigError, ContactConfig, CouplingConfig, DomainConfig, FluidConfig,
                               ParticlesConfig, TimeConfig)
from cfddem_jax.simulation import layout
from util import particles_only, run, value_and_gradient

R, RADIUS, RHO = 0.1, 0.01, 2500.0  # cylinder and sphere radius (m), sphere density (kg/m^3)
MASS = RHO * 4.0 / 3.0 * math.pi * RADIUS**3
LAWS = {"linear": {"contact.stiffness": 1e4},
        "hertz": {"contact.youngs_modulus": 5e6, "contact.poisson": 0.45}}


@pytest.fixture(params=["kernels", "jax"])
def path(request, monkeypatch):
    if request.param == "jax":
        monkeypatch.setattr(native, "usable", lambda dtype, dt: False)
        monkeypatch.setattr(step, "_CHUNKS", {})  # a chunk compiled with the kernels is not reused
    elif not native.enabled():
        pytest.skip("the contact kernels are not built here")
    return request.param


def _column(position, velocity, gravity, model, **updates):
    """One sphere (r = 1 cm) in a cylinder of radius 10 cm filling a 0.2 m box, particles only."""
    return particles_only([position], velocities=[velocity], radius=RADIUS, size=(0.2, 0.2, 0.2), gravity=gravity,
                          **{"domain.shape": "cylinder", "domain.diameter": 2 * R, "contact.model": model,
                             **LAWS[model], **updates})


@pytest.mark.parametrize("model", ["linear", "hertz"])
def test_sphere_pressed_on_the_wall_rests_at_the_laws_overlap(model, path):
    # A body force along +x holds the sphere on the wall where it meets the box's x face: it rests
    # at the overlap of F = m g (linear: delta = F / k_n; Hertz: F = 4/3 E* sqrt(r) delta^(3/2),
    # the wall flat), felt from the cylinder alone (the box's x and y faces are no walls around it).
    g = 9.81
    cfg = _column((0.1 + R - RADIUS - 1e-4, 0.1, 0.1), (0.0, 0.0, 0.0), (g, 0.0, 0.0), model,
                  **{"contact.restitution": 0.3})
    final, _ = run(cfg, 500)
    x = np.asarray(final.particles.position)[0]
    if model == "linear":
        delta = MASS * g / 1e4
    else:
        e_star = 5e6 / (2 * (1 - 0.45**2))
        delta = (3 * MASS * g / (4 * e_star * math.sqrt(RADIUS))) ** (2 / 3)
    assert x[0] - (0.1 + R - RADIUS) == pytest.approx(delta, rel=1e-6)  # measured 3e-10 (float64, settled)
    np.testing.assert_allclose(x[1:], [0.1, 0.1], atol=1e-12)


@pytest.mark.parametrize("model", ["linear", "hertz"])
def test_sphere_launched_along_the_wall_ends_rolling_with_five_sevenths_of_its_speed(model, path):
    # Without gravity, a sphere sent along the inside of the wall at v0 with no spin slides until
    # friction makes it roll: then v = 5/7 v0 (a solid sphere's I = 2/5 m r^2: m v + I w / r is
    # kept about the contact line) and w (r - delta/2) = v. Rolling round the wall, its energy is
    # kept (the wall does no work), and the wall carries the centripetal force: linear overlap
    # delta = m v^2 / (rho k_n), rho = R - r + delta the orbit's radius.
    v0 = 0.2
    cfg = _column((0.1 + R - RADIUS, 0.1, 0.1), (0.0, v0, 0.0), (0.0, 0.0, 0.0), model,
                  **{"contact.restitution": 0.5, "contact.friction": 0.5, "contact.wall_friction": 0.5})
    state, params = cd.init(cfg)
    final, frames = run(cfg, 3000, save_every=100)
    x = np.asarray(frames.position)[:, 0]
    v = np.linalg.norm(np.asarray(frames.velocity)[:, 0], axis=1)
    spin = float(np.asarray(final.particles.omega)[0, 2])
    rho = np.hypot(x[:, 0] - 0.1, x[:, 1] - 0.1)
    delta = rho[-1] - (R - RADIUS)
    # The rigid-body values hold to the contact's size, delta / r (1.6e-4 for Hertz, measured
    # 1.1e-5 linear and 1.3e-4 Hertz off 5/7).
    assert v[-1] == pytest.approx(5 / 7 * v0, rel=3e-4)
    assert -spin * (RADIUS - 0.5 * delta) == pytest.approx(v[-1], rel=1e-6)
    energy = 0.5 * MASS * v**2 + 0.5 * 0.4 * MASS * RADIUS**2 * (v / (RADIUS - 0.5 * delta)) ** 2
    rolling = energy[10:]  # from 1 s on; the slip ends within 0.5 s
    assert np.ptp(rolling) < 1e-9 * rolling[0]
    assert np.ptp(rho[10:]) < 1e-12
    if model == "linear":
        assert delta == pytest.approx(MASS * v[-1] ** 2 / (rho[-1] * 1e4), rel=1e-6)
    assert np.ptp(x[:, 2]) == 0.0  # nothing acts along the axis
    assert not bool(final.diagnostics.escaped)


def test_spheres_are_placed_inside_the_cylinder():
    cfg = cd.with_updates(particles_only([(0.1, 0.1, 0.1)]), {
        "particles.positions": None, "particles.count": 300, "particles.radius": 0.006, "domain.size": (0.2, 0.2, 0.3),
        "domain.shape": "cylinder", "domain.diameter": 0.15, "coupling.substeps": 40})
    state, _ = cd.init(cfg)
    x = np.asarray(state.particles.position)
    assert x.shape == (300, 3)
    assert np.hypot(x[:, 0] - 0.1, x[:, 1] - 0.1).max() <= 0.075 - 0.006
    assert state.particles.wall_history.shape == (300, 2, 3)  # the z walls' slot, then the cylinder's
    with pytest.raises(ConfigError, match="particles.count .* fit in the cylinder"):
        cd.init(cd.with_updates(cfg, {"particles.count": 5000}))


@pytest.mark.parametrize("updates,key", [
    ({"domain.diameter": 0.25}, "domain.diameter"),
    ({"domain.diameter": None}, "domain.diameter"),
    ({"domain.diameter": 0.1}, "domain.diameter"),  # holds none of the 2 x 2 cells' centres: no fluid
    ({"domain.x_lo": "periodic", "domain.x_hi": "periodic"}, "domain.x_lo"),
    ({"coupling.kernel": "centroid"}, "coupling.kernel"),
    ({"particles.positions": ((0.19, 0.19, 0.1),)}, "particles.positions"),
    ({"particles.radius": 0.12}, "particles.radius"),
])
def test_cylinder_settings_outside_their_range_name_the_key(updates, key):
    base = _column((0.1, 0.1, 0.1), (0.0, 0.0, 0.0), (0.0, 0.0, -9.81), "linear")
    with pytest.raises(ConfigError) as err:
        cd.with_updates(base, updates)
    assert err.value.key == key


def test_a_diameter_needs_the_cylinder_shape():
    with pytest.raises(ConfigError, match="domain.diameter .* needs domain.shape = cylinder"):
        cd.with_updates(particles_only([(0.5, 0.5, 0.5)]), {"domain.diameter": 0.5})


def test_gradient_through_the_wall_matches_finite_differences():
    # Reverse mode through the cylinder's law (JAX in both paths): d(final x)/d(stiffness) of the
    # resting sphere against central differences, in float64.
    cfg = _column((0.1 + R - RADIUS - 1e-4, 0.1, 0.1), (0.0, 0.0, 0.0), (9.81, 0.0, 0.0), "linear",
                  **{"contact.restitution": 0.3})
    state, params = cd.init(cfg)
    stepper = cd.make_step(cfg)

    def x_end(k):
        p = cd.with_params(params, {"contact.stiffness": k})
        final, _ = cd.rollout(stepper, state, p, n_steps=60, save_every=60)
        return final.particles.position[0, 0]

    k0, h = 1e4, 1.0
    grad = float(jax.jit(jax.grad(x_end))(k0))
    fd = (float(x_end(k0 + h)) - float(x_end(k0 - h))) / (2 * h)
    assert grad == pytest.approx(fd, rel=1e-6)
    assert grad != 0.0


# ---------------------------------------------------------------------------
# the fluid in the cylinder: the cells whose centre lies inside it, closed faces around them


def _pipe(cells_per_diameter, preconditioner="auto", t_end=None):
    """A viscous fluid (rho 1000, mu 1 Pa s) driven along a periodic pipe of diameter 0.1 m by a
    pressure drop of 10 Pa over its 0.02 m, from rest to six viscous times R^2 / nu."""
    d, length, n = 0.1, 0.02, cells_per_diameter
    dt = 0.95 * fluid.viscous_time_step_limit(1e-3, (d / n, d / n, length / 4), CouplingConfig().eps_floor)
    t_end = t_end or 6 * (d / 2) ** 2 / 1e-3
    return cd.with_updates(Config(name="pipe", domain=DomainConfig(size=(d, d, length), cells=(n, n, 4),
                                                                   z_lo="periodic", z_hi="periodic"),
                                  fluid=FluidConfig(rho=1000.0, mu=1.0, preconditioner=preconditioner),
                                  particles=ParticlesConfig(count=0), time=TimeConfig(dt=dt, t_end=t_end),
                                  gravity=(0.0, 0.0, 0.0), precision="float64"),
                           {"domain.shape": "cylinder", "domain.diameter": d, "domain.pressure_difference": 10.0,
                            "output.interval": t_end})


def test_pipe_flow_meets_poiseuille_at_twenty_cells_per_diameter():
    # Hagen-Poiseuille: u(r) = G (R^2 - r^2) / (4 mu), flow rate pi R^4 G / (8 mu), G = 500 Pa/m.
    # The stair-stepped wall (cells whose centre lies inside) at 10, 20 and 40 cells per diameter
    # gives flow rates 1.7%, -0.54% and 0.12% off and centre speeds -2.0%, -0.98%, -0.12%
    # (measured, float64, steady); pinned at 20 cells.
    cfg = _pipe(20)
    state, params = cd.init(cfg)
    final, _ = run(cfg, cfg.n_steps, state=state, params=params)
    u = [np.asarray(c) for c in final.fluid.u]
    n, h, radius, g = 20, 0.1 / 20, 0.05, 10.0 / 0.02
    centres = (np.arange(n) + 0.5) * h - 0.05
    r = np.hypot(*np.meshgrid(centres, centres, indexing="ij"))
    inside = r < radius
    flow = u[2][:, :, 0].sum() * h * h
    assert flow == pytest.approx(math.pi * radius**4 * g / (8 * 1.0), rel=1e-2)
    assert u[2][inside].max() == pytest.approx(g * radius**2 / 4, rel=1.5e-2)
    assert np.all(u[2][~inside] == 0.0)  # no flow in the closed cells' faces
    np.testing.assert_allclose(u[2], u[2][:, :, :1] * np.ones((1, 1, 4)), rtol=1e-10)  # uniform along the pipe
    assert np.abs(u[0]).max() < 1e-10 * u[2].max() and np.abs(u[1]).max() < 1e-10 * u[2].max()


def test_pipe_projection_is_the_same_with_either_preconditioner():
    # The V-cycle's coarse corrections reach the closed cells; kept at zero there, CG with it and
    # with Jacobi solve the same problem (to the CG tolerance).
    results = []
    for name in ("jacobi", "multigrid"):
        cfg = _pipe(16, name, t_end=0.2)
        final, _ = run(cfg, cfg.n_steps)
        results.append(np.asarray(final.fluid.u[2]))
    np.testing.assert_allclose(results[1], results[0], rtol=0, atol=1e-6 * np.abs(results[0]).max())
    assert np.abs(results[0]).max() > 0


def test_a_cloud_in_the_cylinder_keeps_its_volume_in_the_fluid_cells():
    # Two-way coupled, float64: the trilinear weights that would fall on cells outside the
    # cylinder move onto the open ones, so the solid volume the voidage holds is the spheres' to
    # round-off, the closed cells keep eps = 1, and the fluid's mass balance closes on the open
    # cells (CG tolerance).
    cfg = cd.with_updates(cd.cases.get("small-cloud"), {
        "precision": "float64", "domain.shape": "cylinder", "domain.diameter": 0.4,
        "particles.region": ((0.03, 0.03, 0.5), (0.37, 0.37, 0.7)), "particles.count": 400})
    lay = layout(cfg)
    closed = ~lay.open_cells()
    assert closed.sum() == 12 * 16  # per layer, each corner cell and its two neighbours along the sides
    state, params = cd.init(cfg)
    before, _ = run(cfg, 9, state=state, params=params)
    final = cd.make_step(cfg)(before, params)
    volume = float(np.sum(4 / 3 * math.pi * np.asarray(state.particles.radius) ** 3))
    for s in (state, final):
        eps = np.asarray(s.fluid.eps)
        assert np.sum(1.0 - eps) * cfg.domain.cell_volume == pytest.approx(volume, rel=1e-12)
        assert np.all(eps[closed] == 1.0)
    x = np.asarray(final.particles.position)
    reach = np.hypot(x[:, 0] - 0.2, x[:, 1] - 0.2) + np.asarray(final.particles.radius)
    assert reach.max() > 0.2 - 0.05  # some spheres sit in cells the wall cuts
    residual = np.asarray(fluid.continuity_residual(lay, final.fluid.u, before.fluid.eps, final.fluid.eps,
                                                    cfg.time.dt))
    change = np.abs(np.asarray(final.fluid.eps) - np.asarray(before.fluid.eps)).max() / cfg.time.dt
    assert change > 0  # the spheres moved the voidage: the balance has a source to close
    assert np.abs(residual).max() < 1e-7 * change  # measured 2.3e-10 of it


def _coupled_sphere(velocity, **faces):
    # A 5 mm sphere two-way coupled in a 4.5 cm cylinder on 4 x 4 x 6 cells, off the axis so that
    # its trilinear kernel reaches a corner cell outside the cylinder (its weight moved inwards).
    return cd.with_updates(Config(
        name="test", domain=DomainConfig(size=(0.045, 0.045, 0.09), cells=(4, 4, 6)),
        fluid=FluidConfig(rho=1000.0, mu=0.01, cg_tol=1e-13, cg_maxiter=2000),
        particles=ParticlesConfig(positions=((0.0325, 0.0325, 0.06),), velocities=(velocity,), radius=0.005),
        contact=ContactConfig(stiffness=100.0), coupling=CouplingConfig(substeps=20),
        time=TimeConfig(dt=5e-3, t_end=1.0), precision="float64"),
        {"domain.shape": "cylinder", "domain.diameter": 0.045, **faces})


@pytest.mark.parametrize("faces", [{}, {"domain.z_hi": "outlet"}], ids=["closed", "outlet"])
@pytest.mark.parametrize("velocity", [(0.0, 0.0, 0.0), (0.01, 0.0, -0.05)], ids=["zero-slip", "moving"])
def test_gradient_through_the_cylinders_fluid_matches_finite_differences(velocity, faces):
    # Float64, with respect to the drag constant a, against central differences; every constant's
    # cotangent finite, also at zero slip. With an outlet the pressure solve has no mean to remove:
    # its cotangent must still be zero on the closed cells, or the reverse CG cannot converge (it
    # gave NaN).
    cfg = _coupled_sphere(velocity, **{k: v for k, v in faces.items()})
    assert not layout(cfg).open_cells()[3, 3, 0]  # the corner cell the sphere's kernel reaches is closed
    state, params = cd.init(cfg)
    stepper = cd.make_step(cfg)

    def height(p):
        final, _ = cd.rollout(stepper, state, p, n_steps=10, save_every=2)
        return jax.numpy.mean(final.position[:, 2] + final.position[:, 0])

    value, grad_fn = value_and_gradient(height)
    grad = grad_fn(params)
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(grad))
    h = 1e-4
    shifted = [cd.with_params(params, {"drag.a": float(params.drag.a) + s}) for s in (h, -h)]
    fd = (float(value(shifted[0])) - float(value(shifted[1]))) / (2 * h)
    assert abs(fd) > 1e-7
    assert float(grad.drag.a) == pytest.approx(fd, rel=1e-4)


def test_relaxed_packing_fills_the_cylinder_at_its_solid_fraction():
    # particles.packing = relaxed in a cylinder of 10 diameters: as many spheres as fill the
    # cylinder's volume pi R^2 H at the solid fraction, every one inside it and none overlapping.
    radius, diameter, height = 0.0015, 0.03, 0.03
    cfg = cd.with_updates(particles_only([(0.015, 0.015, 0.015)]), {
        "particles.positions": None, "particles.packing": "relaxed", "particles.solid_fraction": 0.5,
        "particles.radius": radius, "domain.size": (diameter, diameter, height), "domain.shape": "cylinder",
        "domain.diameter": diameter, "coupling.substeps": 40, "contact.stiffness": 100.0})
    state, _ = cd.init(cfg)
    x = np.asarray(state.particles.position, float)
    expected = 0.5 * math.pi * (diameter / 2) ** 2 * height / (4 / 3 * math.pi * radius**3)
    assert abs(len(x) - expected) <= 1.0  # 750.0
    assert np.hypot(x[:, 0] - 0.015, x[:, 1] - 0.015).max() <= diameter / 2 - radius + 1e-12
    assert x[:, 2].min() >= radius - 1e-12 and x[:, 2].max() <= height - radius + 1e-12
    d = np.linalg.norm(x[:, None] - x[None], axis=-1) + np.eye(len(x))
    assert d.min() > 2 * radius * (1 - 2e-4)


def test_a_cylinder_run_writes_its_output_and_info_names_the_column(tmp_path, capsys):
    from cfddem_jax import cli

    case = tmp_path / "column.toml"
    case.write_text('[domain]\nsize = [0.2, 0.2, 0.4]\ncells = [10, 10, 20]\nshape = "cylinder"\ndiameter = 0.2\n'
                    '[time]\nt_end = 0.01\n')
    out = tmp_path / "column.h5"
    assert cli.main(["run", str(case), "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    assert cli.main(["info", str(out)]) == 0
    assert "a cylinder of diameter 0.2 m" in capsys.readouterr().out


def test_spheres_by_the_wall_feel_the_fluids_pressure_gradient_not_the_closed_cells():
    # The closed cells keep the pressure they started with, which is no fluid's (in a flow the
    # open cells' pressure moves away from it; the radial gradient across the closed faces came
    # out 12x the axial one in a packed bed before they were left out). Sampled at spheres in the
    # cells the wall cuts, the pressure gradient must not depend on it.
    cfg = _pipe(10, t_end=0.01)
    state, params = cd.init(cfg)
    s = cd.make_step(cfg).static
    closed = jax.numpy.asarray(~layout(cfg).open_cells())
    angles = np.linspace(0.0, 2 * np.pi, 24, endpoint=False)
    points = jax.numpy.asarray(np.stack([0.05 + 0.044 * np.cos(angles), 0.05 + 0.044 * np.sin(angles),
                                         np.full(24, 0.01)], -1))
    samples = []
    for offset in (0.0, 1e4):
        fl = dataclasses.replace(state.fluid, p=state.fluid.p + offset * closed)
        samples.append(np.asarray(s.samples(fl, s.stencil(points), params.domain.outlet_pressure)[2]))
    np.testing.assert_array_equal(samples[1], samples[0])
    stencil = s.stencil(points)
    assert np.all(np.asarray(stencil.weight).sum(axis=1) == pytest.approx(1.0))
