"""DEM against closed-form mechanics (no fluid)."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from util import particles_only, run

import cfddem_jax as cd
from cfddem_jax import dem, simulation, step


def test_free_fall_matches_half_g_t_squared():
    # s = g t^2 / 2 exactly for constant gravity; velocity Verlet is exact for constant force,
    # so only round-off remains: tolerance 1e-6 relative (float64).
    g = 9.81
    cfg = particles_only([(0.5, 0.5, 4.5)], size=(1.0, 1.0, 5.0), **{"contact.stiffness": 10.0})
    n_steps = 500
    final, frames = run(cfg, n_steps, save_every=100)
    t = np.asarray(frames.time)
    drop = 4.5 - np.asarray(frames.position)[:, 0, 2]
    expected = 0.5 * g * t**2
    np.testing.assert_allclose(drop, expected, rtol=1e-6)
    assert t[-1] == pytest.approx(0.5)


@pytest.mark.parametrize("e", [0.5, 0.9])
def test_head_on_collision_restitution(e):
    # Two equal spheres, linear spring-dashpot: e_measured = |v_rel after| / |v_rel before|.
    # The damping formula is exact for the linear model; 2% covers the O(dt) of evaluating the
    # dashpot at half-step velocities with dt = t_c / 46.
    r, v0 = 0.01, 0.5
    cfg = particles_only([(0.485, 0.5, 0.5), (0.515, 0.5, 0.5)], [(v0, 0, 0), (-v0, 0, 0)],
                         radius=r, gravity=(0.0, 0.0, 0.0), dt=1e-3, substeps=20,
                         **{"contact.stiffness": 1e4, "contact.restitution": e, "contact.friction": 0.0})
    final, _ = run(cfg, 30)
    v = np.asarray(final.particles.velocity)
    measured = (v[1, 0] - v[0, 0]) / (2 * v0)
    assert measured == pytest.approx(e, rel=0.02)
    # Momentum: pair forces are equal and opposite.
    assert abs(v[0, 0] + v[1, 0]) < 1e-12


def test_resting_sphere_linear_overlap():
    # Static equilibrium on the floor: k_n delta = m g  ->  delta = m g / k_n (within 2%).
    r, rho, k, g = 0.01, 2500.0, 1e4, 9.81
    m = rho * 4.0 / 3.0 * math.pi * r**3
    cfg = particles_only([(0.5, 0.5, r)], radius=r, **{"contact.stiffness": k, "contact.restitution": 0.3})
    final, _ = run(cfg, 400)
    overlap = r - float(final.particles.position[0, 2])
    assert overlap == pytest.approx(m * g / k, rel=0.02)


def test_resting_sphere_hertz_overlap():
    # Hertz on a wall of the same material: m g = 4/3 E* sqrt(R) delta^1.5, E* = E / (2 (1 - nu^2)).
    r, rho, E, nu, g = 0.0025, 2500.0, 5e6, 0.45, 9.81
    m = rho * 4.0 / 3.0 * math.pi * r**3
    e_star = E / (2.0 * (1.0 - nu**2))
    delta = (3.0 * m * g / (4.0 * e_star * math.sqrt(r))) ** (2.0 / 3.0)
    cfg = particles_only([(0.5, 0.5, r)], radius=r, dt=1e-3, substeps=100,
                         **{"contact.model": "hertz", "contact.youngs_modulus": E, "contact.poisson": nu,
                            "contact.restitution": 0.3})
    final, _ = run(cfg, 200)
    overlap = r - float(final.particles.position[0, 2])
    assert overlap == pytest.approx(delta, rel=0.02)


@pytest.mark.parametrize("model", ["linear", "hertz"])
def test_sliding_sphere_ends_rolling_at_five_sevenths(model):
    # A sphere launched sliding without spin on a rough floor: friction slows it and spins it up
    # until v = omega r; angular momentum about the contact point gives v_final = 5/7 v0 (2%).
    r, v0 = 0.01, 1.0
    k, m = 1e4, 2500.0 * 4.0 / 3.0 * math.pi * r**3
    z0 = r - m * 9.81 / k if model == "linear" else r
    cfg = particles_only([(0.1, 0.5, z0)], [(v0, 0.0, 0.0)], radius=r, dt=1e-3, substeps=50,
                         **{"contact.model": model, "contact.stiffness": k, "contact.wall_friction": 0.3,
                            "contact.restitution": 0.3, "contact.youngs_modulus": 5e7})
    final, _ = run(cfg, 300)
    v = float(final.particles.velocity[0, 0])
    w = float(final.particles.omega[0, 1])
    # What a failure needs to be told apart: spin, height and the wall's tangential history (one
    # sphere has no neighbour list, so its walls are the JAX wall forces on every platform).
    seen = (f"v {v:.5f}, omega r {w * r:.5f}, z {float(final.particles.position[0, 2]):.6e}, wall history "
            f"{np.asarray(final.particles.wall_history[0]).tolist()}, list {final.neighbors is not None}")
    assert v == pytest.approx(5.0 / 7.0 * v0, rel=0.02), seen
    assert w * r == pytest.approx(v, rel=0.02), seen  # rolling without slip


def test_history_remap_follows_pairs():
    # Slots are permuted on a rebuild; each pair's history must follow its partner index.
    n = 5
    old = jnp.array([[1, 2, 5], [0, 5, 5], [0, 3, 5], [2, 5, 5], [5, 5, 5]])
    new = jnp.array([[2, 3, 1], [5, 0, 5], [3, 0, 5], [5, 2, 4], [3, 5, 5]])
    hist = jnp.arange(n * 3 * 3, dtype=jnp.float64).reshape(n, 3, 3) + 1.0
    out = np.asarray(dem.remap_history(old, new, hist, n))
    for i in range(n):
        for k_new, j in enumerate(np.asarray(new[i])):
            where = np.nonzero(np.asarray(old[i]) == j)[0]
            expected = np.asarray(hist[i, where[0]]) if (j < n and len(where)) else np.zeros(3)
            np.testing.assert_array_equal(out[i, k_new], expected)


def _pile(skin, model="hertz"):
    # 3 x 3 x 3 spheres dropped into a box: many sliding contacts with friction.
    r = 0.0025
    xs = [(0.01 + 0.0052 * i, 0.01 + 0.0052 * j, 0.004 + 0.0052 * k)
          for i in range(3) for j in range(3) for k in range(3)]
    rng = np.random.default_rng(3)
    vel = rng.uniform(-0.3, 0.3, size=(len(xs), 3))
    return particles_only(xs, vel, radius=r, size=(0.03, 0.03, 0.03), dt=1e-4, substeps=20,
                          **{"contact.model": model, "contact.skin": skin, "contact.friction": 0.5,
                             "contact.restitution": 0.5})


def test_history_survives_neighbour_rebuild(monkeypatch):
    # Same pile with a skin so small that the list is rebuilt nearly every substep, and with a
    # skin so large that it never is: with the remap the trajectories agree to round-off.
    far, _ = run(_pile(skin=0.004), 20)
    near, _ = run(_pile(skin=1e-6), 20)
    diff = np.abs(np.asarray(far.position) - np.asarray(near.position)).max()
    assert diff < 1e-10
    # Control: dropping the histories on rebuild changes the result by far more (the remap of
    # the JAX path, and the compiled update's, which remaps in place).
    monkeypatch.setattr(dem, "remap_history", lambda old, new, h, n: jnp.zeros(new.shape + (3,), h.dtype))
    in_place = dem._in_place_update

    def dropping(box, x, reference, idx, h):
        reference, idx, h, rebuilt, occupancy = in_place(box, x, reference, idx, h)
        return reference, idx, jnp.where(rebuilt > 0, 0.0, h), rebuilt, occupancy

    monkeypatch.setattr(dem, "_in_place_update", dropping)
    monkeypatch.setattr(step, "_CHUNKS", {})  # compiled chunks are shared by equal static parts: trace anew
    lost, _ = run(_pile(skin=1e-6), 20)
    assert np.abs(np.asarray(far.position) - np.asarray(lost.position)).max() > 1e3 * max(diff, 1e-14)


def test_neighbour_overflow_is_reallocated_not_dropped(monkeypatch):
    # A loose lattice falls into a dense pile: a list allocated for the loose start alone (not
    # for the densest packing, as init does) overflows. The rollout must reallocate and redo the
    # chunk, matching a run that had room from the start.
    cfg = _pile(skin=1e-4, model="linear")
    cfg = cd.with_updates(cfg, {"contact.stiffness": 2e3})
    monkeypatch.setattr(dem, "allocate_for_packing", lambda box, position, radius: dem._allocate(box, position))
    state, params = cd.init(cfg)
    monkeypatch.undo()
    k0 = state.neighbors.idx.shape[1]
    grown, _ = run(cfg, 40, save_every=10, state=state, params=params)
    roomy_state, roomy_params = cd.init(cfg, capacity=26)
    roomy, _ = run(cfg, 40, save_every=10, state=roomy_state, params=roomy_params)
    assert grown.neighbors.idx.shape[1] > k0
    assert not bool(grown.diagnostics.overflow)
    np.testing.assert_allclose(np.asarray(grown.position), np.asarray(roomy.position), atol=1e-12)


def test_random_sequential_addition_packs_without_overlap():
    # 300 spheres, r uniform in 5-25 mm, in a 0.3 m cube: no two overlap, all centres in the region.
    from cfddem_jax.config import Config, DomainConfig, ParticlesConfig

    region = ((0.1, 0.1, 0.5), (0.4, 0.4, 0.8))
    cfg = cd.validate(Config(domain=DomainConfig(size=(0.5, 0.5, 1.0), cells=(5, 5, 10)),
                             particles=ParticlesConfig(count=300, radius_range=(0.005, 0.025), packing="rsa",
                                                       region=region)))
    pos, vel, rad = simulation.initial_particles(cfg)
    assert len(pos) == 300 and np.all(vel == 0)
    assert rad.min() >= 0.005 and rad.max() <= 0.025
    assert np.all(pos >= np.array(region[0]) - 1e-12) and np.all(pos <= np.array(region[1]) + 1e-12)
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    gap = dist - (rad[:, None] + rad[None])
    np.fill_diagonal(gap, 1.0)
    assert gap.min() >= -1e-12


def test_a_column_that_packs_keeps_its_neighbour_list_and_compiled_step():
    # 100 spheres of 5 mm, three diameters apart (no neighbour within reach at the start), fall
    # 0.4 m and pack at the floor of a 6-diameter-wide column over 0.5 s (50,000 DEM steps). The
    # list allocated for the densest packing (dem.allocate_for_packing) neither overflows nor
    # regrows, so nothing is compiled after the first chunk (a list sized for the start has no
    # slot at all and regrew as the column packed).
    import logging

    import jax

    from cfddem_jax.dem import neighbour_capacity
    from cfddem_jax.step import advance_chunk

    a = 0.015
    g = np.stack(np.meshgrid(np.arange(2), np.arange(2), np.arange(25), indexing="ij"), -1).reshape(-1, 3)
    jitter = np.random.default_rng(0).uniform(-0.004, 0.004, g.shape) * [1, 1, 0]  # the lattice breaks on landing
    cfg = particles_only((g + 0.5) * a + jitter, radius=0.0025, size=(0.03, 0.03, 0.4), substeps=100,
                         precision="float32",
                         **{"contact.model": "hertz", "contact.youngs_modulus": 5e6, "contact.poisson": 0.45,
                            "contact.restitution": 0.3, "contact.friction": 0.5, "contact.wall_friction": 0.5})
    state, params = cd.init(cfg)
    step = cd.make_step(cfg)
    capacity, z0 = neighbour_capacity(state.neighbors), float(state.particles.position[:, 2].mean())
    state = advance_chunk(step, state, params, 50)  # compiles
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    try:
        with jax.log_compiles():
            for _ in range(9):
                state = advance_chunk(step, state, params, 50)
    finally:
        logger.removeHandler(handler)
    compiled = [r.getMessage() for r in records if "ompil" in r.getMessage()]
    assert not compiled, compiled[:3]
    assert neighbour_capacity(state.neighbors) == capacity
    # It did pack: the mean height fell to under 0.4 of the start's (25 layers stacked: 1 / 3) and
    # the spheres are nearly at rest.
    assert float(state.particles.position[:, 2].mean()) < 0.4 * z0
    assert float(np.abs(state.particles.velocity).max()) < 0.05
