"""The cylindrical column's DEM wall (``domain.shape = cylinder``) against rigid-body mechanics and
the contact laws' closed forms, on both contact paths (the compiled kernels and the JAX laws)."""

import math

import jax
import numpy as np
import pytest

import cfddem_jax as cd
from cfddem_jax import native, step
from cfddem_jax.config import ConfigError
from util import particles_only, run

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
    ({"domain.x_lo": "periodic", "domain.x_hi": "periodic"}, "domain.x_lo"),
    ({"coupling.fluid_forces": True}, "domain.shape"),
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
