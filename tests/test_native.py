"""The compiled CPU kernels (cfddem_jax.native) against the JAX laws and the neighbour search they replace.

The references are dem.pair_forces + dem.wall_forces (checked against closed-form mechanics in
test_dem.py), their jax.vjp, finite differences, and an O(N^2) search of all pairs: the kernels must
give the same numbers (float64: round-off, 1e-12 of the largest value; float32: 1e-5).
"""

import ctypes
import dataclasses
import os
import shutil
import subprocess
import sys
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from util import particles_only, require, run

import cfddem_jax as cd
from cfddem_jax import _kernel_recipe, config, dem, native, simulation, step
from cfddem_jax.step import chunk_fn

HAVE_COMPILER = _kernel_recipe.compiler() is not None
COMPILER = ("a C++ compiler (c++, g++ or $CXX)", "install g++; without one the JAX version runs, which "
            "test_fallback_* covers")


def test_kernel_builds_where_there_is_a_compiler():
    require(HAVE_COMPILER, *COMPILER)
    assert native.enabled()


@pytest.fixture
def kernel():
    require(HAVE_COMPILER, *COMPILER)
    require(native.enabled(), "the compiled contact kernel", "it did not build: the RuntimeWarning says why")


needs_kernel = pytest.mark.usefixtures("kernel")


def _pile(model, periodic=False, precision="float64"):
    # 4 x 4 x 3 spheres thrown into a box with random spins: sliding and sticking contacts, walls,
    # and (periodic) pairs across the x and y boundaries.
    r = 0.0025
    xs = [(0.0026 + 0.0049 * i, 0.0026 + 0.0049 * j, 0.0024 + 0.0049 * k)  # 0.1 mm overlaps, walls too
          for i in range(4) for j in range(4) for k in range(3)]
    rng = np.random.default_rng(7)
    vel = rng.uniform(-0.3, 0.3, size=(len(xs), 3))
    faces = {f"domain.{f}": "periodic" for f in ("x_lo", "x_hi", "y_lo", "y_hi")} if periodic else {}
    return particles_only(xs, vel, radius=r, size=(0.0196, 0.0196, 0.03), dt=1e-4, substeps=20,
                          **{"contact.model": model, "contact.friction": 0.5, "contact.restitution": 0.5,
                             "precision": precision, **faces})


def _contact_inputs(cfg, seed=0):
    final, _ = run(cfg, 3)
    ps, nb = final.particles, final.neighbors
    rng = np.random.default_rng(seed)
    v = ps.velocity + jnp.asarray(rng.normal(0, 0.3, ps.velocity.shape), ps.velocity.dtype)
    w = ps.omega + jnp.asarray(rng.normal(0, 300, ps.velocity.shape), ps.velocity.dtype)
    return _geometry(cfg), ps, nb, v, w


def _geometry(cfg):
    """(box, contact law) of ``cfg``: what dem.contact_forces takes."""
    return simulation.box(cfg), config.contact_law(cfg, simulation.dtype_of(cfg))


# float64 on both geometries; float32 (the other instantiation of the same kernel) on the periodic
# one, whose image pairs take the most arithmetic.
@needs_kernel
@pytest.mark.parametrize("model", ["hertz", "linear"])
@pytest.mark.parametrize("periodic,precision,tol", [(False, "float64", 1e-12), (True, "float64", 1e-12),
                                                    (True, "float32", 1e-5)])
def test_kernel_gives_the_jax_contact_forces(model, periodic, precision, tol):
    cm, ps, nb, v, w = _contact_inputs(_pile(model, periodic, precision))
    forces = jax.jit(lambda ps, nb, v, w, native_: dem.contact_forces(*cm, ps, nb, v, w, 1e-4, native_),
                     static_argnums=4)
    assert "cfddem_contact" in forces.lower(ps, nb, v, w, True).as_text()  # the kernel is what runs
    fast, ref = forces(ps, nb, v, w, True), forces(ps, nb, v, w, False)
    f_n = np.abs(np.asarray(ref[0])).max()
    # The state has real contacts: pairs and walls pushing, histories held, some at Coulomb's limit
    # (without the limit the histories would differ).
    assert f_n > 0 and np.count_nonzero(np.abs(np.asarray(ref[2])).sum(-1)) >= 20
    assert np.count_nonzero(np.abs(np.asarray(ref[3])).sum(-1)) >= 5
    stuck = dem.contact_forces(cm[0], dataclasses.replace(cm[1], friction=1e9, wall_friction=1e9), ps, nb, v, w, 1e-4,
                               False)
    assert np.abs(np.asarray(stuck[2]) - np.asarray(ref[2])).max() > 1e-3 * np.abs(np.asarray(ref[2])).max()
    for name, a, b in zip(("force", "torque", "history", "wall_history"), fast, ref):
        scale = np.abs(np.asarray(b)).max()
        assert np.abs(np.asarray(a) - np.asarray(b)).max() <= tol * scale, name


@needs_kernel
def test_kernel_split_over_threads_gives_the_jax_contact_forces():
    # 9,216 spheres: 18 blocks of 512 rows for the calling thread and XLA's pool threads, whose
    # reactions are summed separately (on a single core there are no helpers: the same check).
    r, gap = 0.0025, 0.0049  # 0.1 mm overlaps
    xs = [(r + gap * i, r + gap * j, r + gap * k) for i in range(24) for j in range(24) for k in range(16)]
    vel = np.random.default_rng(5).uniform(-0.3, 0.3, size=(len(xs), 3))
    cfg = particles_only(xs, vel, radius=r, size=(24 * gap + 0.0001, 24 * gap + 0.0001, 0.1), dt=1e-4, substeps=20,
                         **{"contact.model": "hertz", "contact.friction": 0.5, "contact.restitution": 0.5})
    final, _ = run(cfg, 1)
    ps, nb = final.particles, final.neighbors
    cm = _geometry(cfg)
    forces = jax.jit(lambda ps, nb, native_: dem.contact_forces(*cm, ps, nb, ps.velocity, ps.omega, 1e-4, native_),
                     static_argnums=2)
    fast, ref = forces(ps, nb, True), forces(ps, nb, False)
    assert np.count_nonzero(np.abs(np.asarray(ref[2])).sum(-1)) > 20000
    for name, a, b in zip(("force", "torque", "history", "wall_history"), fast, ref):
        scale = np.abs(np.asarray(b)).max()
        assert np.abs(np.asarray(a) - np.asarray(b)).max() <= 1e-12 * scale, name


def _build(x, k, reach, size, periodic):
    """(idx, occupancy) of the compiled list of k slots for x: the update, with no skin and a
    reference off the positions, so that it rebuilds."""
    n = x.shape[0]
    out = native.update_neighbours(x, x + 1e-4, jnp.zeros((n, k), jnp.int32), jnp.zeros((n, k, 3), x.dtype), reach,
                                   0.0, size, periodic)
    return out[1], out[4]


@needs_kernel
@pytest.mark.parametrize("periodic,size", [((False, False, False), (0.05, 0.04, 0.03)),
                                           ((True, True, False), (0.05, 0.04, 0.03)),
                                           ((True, False, True), (0.011, 0.05, 0.012))])  # 1-2 cells: wraps
def test_neighbour_build_finds_every_pair_within_reach(periodic, size):
    rng = np.random.default_rng(1)
    n, reach = 400, 0.0055
    x = jnp.asarray(rng.uniform(0.0, 1.0, (n, 3)) * np.asarray(size))
    d = x[None, :, :] - x[:, None, :]
    box = jnp.asarray(size)
    d = jnp.where(jnp.asarray(periodic), d - box * jnp.round(d / box), d)
    close = (jnp.sum(d * d, -1) < reach**2) & ~jnp.eye(n, dtype=bool)  # all pairs, O(N^2)
    most = int(close.sum(1).max())
    idx, occupancy = jax.jit(lambda x: _build(x, most + 2, reach, size, periodic))(x)
    assert int(occupancy) == most
    found = np.zeros((n, n + 1), bool)
    np.put_along_axis(found, np.asarray(idx), True, axis=1)
    np.testing.assert_array_equal(found[:, :n], np.asarray(close))
    # Too small a list: cut rows, and an occupancy that says so.
    idx, occupancy = _build(x, most - 1, reach, size, periodic)
    assert int(occupancy) == most and idx.shape == (n, most - 1)


@needs_kernel
@pytest.mark.parametrize("periodic", [(False, False, False), (True, False, True)])
def test_in_place_update_rebuilds_and_remaps_as_jax_does(periodic):
    # The substep's compiled update against its definition: a rebuild exactly when a particle has
    # moved more than skin / 2, the list of the new positions, each history carried to its pair's
    # new slot (dem.remap_history); and with no rebuild, its inputs back, bit for bit.
    rng = np.random.default_rng(2)
    n, reach, skin, size, k = 400, 0.0055, 0.001, (0.05, 0.04, 0.03), 40
    x0 = jnp.asarray(rng.uniform(0.0, 1.0, (n, 3)) * np.asarray(size))
    idx0, _ = _build(x0, k, reach, size, periodic)
    hist = jnp.asarray(rng.normal(size=(n, k, 3)))
    given = [np.array(a) for a in (x0, idx0, hist)]
    update = jax.jit(lambda x, ref, idx, h: native.update_neighbours(x, ref, idx, h, reach, skin, size,
                                                                           periodic))
    shift = jnp.zeros((n, 3)).at[7, 1].set(0.45 * skin)  # one particle, just inside skin / 2
    ref, idx, h, rebuilt, occupancy = update(x0 + shift, x0, idx0, hist)
    assert int(rebuilt) == 0 and int(occupancy) == 0
    for a, b in ((ref, x0), (idx, idx0), (h, hist)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    jiggle = np.clip(rng.normal(scale=0.1 * skin, size=(n, 3)), -0.25 * skin, 0.25 * skin)  # < skin / 2
    x1 = x0 + jnp.asarray(jiggle).at[7].set((0.0, 0.55 * skin, 0.0))
    ref, idx, h, rebuilt, occupancy = update(x1, x0, idx0, hist)
    new, most = _build(x1, k, reach, size, periodic)
    assert int(rebuilt) == 1 and 0 < int(occupancy) == int(most) <= k
    assert np.any(np.asarray(new) != np.asarray(idx0))  # the slots moved: the remap has work to do
    np.testing.assert_array_equal(np.asarray(idx), np.asarray(new))
    np.testing.assert_array_equal(np.asarray(h), np.asarray(dem.remap_history(idx0, new, hist, n)))
    np.testing.assert_array_equal(np.asarray(ref), np.asarray(x1))
    # Too few slots for the new positions: the occupancy says so (an overflow).
    _, _, _, rebuilt, occupancy = native.update_neighbours(x1, x0, idx0[:, :3], hist[:, :3], reach, skin, size,
                                                           periodic)
    assert int(rebuilt) == 1 and int(occupancy) == int(most) > 3
    for a, b in zip((x0, idx0, hist), given):  # the outputs share buffers with the kernel's, not the caller's
        np.testing.assert_array_equal(np.asarray(a), b)


def _without_kernel(monkeypatch):
    monkeypatch.setattr(native, "usable", lambda dtype, dt: False)
    # Compiled chunks are shared by equal static parts: without a cache of its own, a rollout would
    # run the chunk compiled with the kernels again (and one compiled here would outlive the test).
    monkeypatch.setattr(step, "_CHUNKS", {})


def _partners_first(idx, n) -> bool:
    filled = np.asarray(idx) < n
    return bool(np.all(filled[:, 1:] <= filled[:, :-1]))


@needs_kernel
def test_every_list_holds_each_rows_partners_first():
    # The kernels end a row's walk, and the search for a pair's back slot, at the row's first empty
    # slot: every list a run hands them must hold each row's partners before its empty slots.
    # Spheres of r = 2.5 mm at random places, overlapping (rows of 1-20 partners in 30 slots).
    rng = np.random.default_rng(4)
    n, r = 500, 0.0025
    box = dem.Box(size=(0.04, 0.04, 0.04), periodic=(True, False, False), cutoff=2 * r, skin=0.5 * r)
    x = jnp.asarray(rng.uniform(r, 0.04 - r, (n, 3)))
    first = dem._allocate(box, x)
    counts = (np.asarray(first.idx) < n).sum(axis=1)
    assert counts.min() < counts.max() // 4  # rows of very different lengths
    moved = x + jnp.asarray(rng.normal(scale=0.3 * r, size=(n, 3)))
    lists = {"jax-md's allocation": first.idx,
             "the allocation for packing": dem.allocate_for_packing(box, x, r).idx,
             "jax-md's rebuild": first.update(moved).idx,
             "a regrown list (step.grow_neighbours)": dem.reallocate_neighbours(first, moved, 8).idx,
             "the compiled rebuild": _build(moved, 40, box.reach, box.size, box.periodic)[0]}
    for name, idx in lists.items():
        assert _partners_first(idx, n), name


@needs_kernel
def test_simulation_with_kernels_follows_the_jax_one(monkeypatch):
    # 60 substeps of the pile with a skin so thin that the list is rebuilt almost every substep
    # (the compiled rebuild and the history remap, against jax-md's rebuild).
    cfg = cd.with_updates(_pile("hertz", periodic=True), {"contact.skin": 1e-6})
    fast, _ = run(cfg, 3)
    _without_kernel(monkeypatch)
    ref, _ = run(cfg, 3)
    scale = np.abs(np.asarray(ref.particles.velocity)).max()
    assert np.abs(np.asarray(fast.particles.velocity) - np.asarray(ref.particles.velocity)).max() < 1e-10 * scale
    assert np.abs(np.asarray(fast.particles.position) - np.asarray(ref.particles.position)).max() < 1e-12


@needs_kernel
def test_update_passes_the_history_cotangent_back_through_the_remap():
    # The compiled update has a custom_vjp: through a rebuild that moves slots, the history's
    # cotangent must be the transpose of dem.remap_history for the lists it went between; without
    # a rebuild, the cotangent itself.
    (box, _), ps, nb, _, _ = _contact_inputs(_pile("hertz"))
    rng = np.random.default_rng(6)
    h = jnp.asarray(rng.normal(size=ps.history.shape))
    w = jnp.asarray(rng.normal(size=ps.history.shape))
    n = h.shape[0]

    def loss(h, x):
        return jnp.sum(dem.update_neighbours(box, nb, x, h)[1] * w)

    still = ps.position + 0.2 * box.skin
    np.testing.assert_array_equal(np.asarray(jax.grad(loss)(h, still)), np.asarray(w))
    moved = ps.position + jnp.asarray(np.clip(rng.normal(scale=box.skin, size=ps.position.shape), -box.skin,
                                              box.skin))
    new = dem.update_neighbours(box, nb, moved, h)[0].idx
    assert np.any(np.asarray(new) != np.asarray(nb.idx))  # a rebuild that moved slots
    expected = jax.grad(lambda h: jnp.sum(dem.remap_history(nb.idx, new, h, n) * w))(h)
    np.testing.assert_array_equal(np.asarray(jax.grad(loss)(h, moved)), np.asarray(expected))
    assert np.abs(np.asarray(expected) - np.asarray(w)).max() > 0.1  # not the cotangent passed through


@needs_kernel
def test_gradient_through_rebuilds_is_the_jax_gradient(monkeypatch):
    # Reverse mode through the same 60 substeps (a rebuild almost every substep), the compiled
    # kernels and update against the JAX path: the custom_vjp's wiring (positions and the list
    # carry no cotangent through the update). Slots rarely move here; the remap's transpose is
    # checked above.
    cfg = cd.with_updates(_pile("hertz", periodic=True), {"contact.skin": 1e-6})
    u = jnp.asarray(np.random.default_rng(5).normal(size=(len(cfg.particles.positions), 3)))

    def gradient():
        state, params = cd.init(cfg)
        advance = chunk_fn(cd.make_step(cfg), 3)

        def loss(v0):
            start = dataclasses.replace(state, particles=dataclasses.replace(state.particles, velocity=v0))
            return jnp.sum(advance(start, params).particles.position * u)

        return np.asarray(jax.jit(jax.grad(loss))(state.particles.velocity))

    fast = gradient()
    _without_kernel(monkeypatch)
    ref = gradient()
    assert np.abs(ref).max() > 0
    assert np.abs(fast - ref).max() < 1e-8 * np.abs(ref).max()


@needs_kernel
@pytest.mark.parametrize("model,periodic", [("hertz", False), ("linear", True)])
def test_kernel_gradient_is_the_jax_gradient(model, periodic):
    # Reverse mode through the compiled backward pass against jax.vjp of the JAX version, for every
    # input and with cotangents on all four outputs (float64, 1e-12 of the largest entry).
    cm, ps, nb, v, w = _contact_inputs(_pile(model, periodic))
    rng = np.random.default_rng(2)
    weights = [jnp.asarray(rng.normal(size=a.shape)) for a in (v, v, ps.history, ps.wall_history)]
    scales = (1.0, 1e3, 1e4, 1e4)  # N, N m, m: comparable terms

    def loss(x, v, w, h, wh, r, m, law, native_):
        p = dataclasses.replace(ps, position=x, history=h, wall_history=wh, radius=r, mass=m)
        outs = dem.contact_forces(cm[0], law, p, nb, v, w, 1e-4, native_)
        return sum(s * jnp.sum(o * c) for s, o, c in zip(scales, outs, weights))

    args = (ps.position, v, w, ps.history, ps.wall_history, ps.radius, ps.mass, cm[1])
    grad = jax.jit(jax.grad(loss, argnums=tuple(range(8))), static_argnums=8)
    assert "cfddem_contact_vjp" in grad.lower(*args, True).as_text()
    # The law's constants (stiffness or modulus, restitution, friction ...): the same cotangents.
    assert float(getattr(grad(*args, False)[7], "restitution")) != 0.0
    for key in (f.name for f in dataclasses.fields(cm[1])):
        a, b = getattr(grad(*args, True)[7], key), getattr(grad(*args, False)[7], key)
        assert float(a) == pytest.approx(float(b), rel=1e-10, abs=1e-300), key
    fast, ref = grad(*args, True), grad(*args, False)
    # The kernel evaluates a pair from the history in the slot of its smaller index (the other slot
    # holds minus it); the JAX version reads both. So the history's cotangent goes to that slot, and
    # equals the JAX one's difference of the two slots.
    idx, n = np.asarray(nb.idx), nb.idx.shape[0]
    h_ref = np.asarray(ref[3])
    folded = np.zeros_like(h_ref)
    for i, s in zip(*np.nonzero((idx < n) & (idx > np.arange(n)[:, None]))):
        j = idx[i, s]
        folded[i, s] = h_ref[i, s] - h_ref[j, list(idx[j]).index(i)]
    ref = (*ref[:3], folded, *ref[4:7])
    for name, a, b in zip(("position", "velocity", "omega", "history", "wall_history", "radius", "mass"), fast[:7], ref):
        scale = np.abs(np.asarray(b)).max()
        assert scale > 0 and np.abs(np.asarray(a) - np.asarray(b)).max() <= 1e-12 * scale, name


@needs_kernel
def test_kernel_gradient_against_finite_differences():
    # d(sum of force . u + torque . u) / d(position, velocity) along a random direction, by central
    # differences in float64 (step 1e-9 m and 1e-7 m/s: overlaps are ~1e-4 m), to 1e-5.
    cm, ps, nb, v, w = _contact_inputs(_pile("hertz"))
    rng = np.random.default_rng(4)
    u = jnp.asarray(rng.normal(size=v.shape))

    def loss(x, v):
        f, t, _, _ = dem.contact_forces(*cm, dataclasses.replace(ps, position=x), nb, v, w, 1e-4)
        return jnp.sum(f * u) + 1e3 * jnp.sum(t * u)

    g_x, g_v = jax.grad(loss, argnums=(0, 1))(ps.position, v)
    for g, arg, h in ((g_x, 0, 1e-9), (g_v, 1, 1e-7)):
        d = jnp.asarray(rng.normal(size=v.shape))
        plus = [ps.position, v]
        minus = [ps.position, v]
        plus[arg] = plus[arg] + h * d
        minus[arg] = minus[arg] - h * d
        fd = (loss(*plus) - loss(*minus)) / (2 * h)
        assert float(jnp.sum(g * d)) == pytest.approx(float(fd), rel=1e-5)


@needs_kernel
def test_kernel_gradient_is_finite_at_zero_slip():
    # Every relative velocity zero (all particles at rest, no spin) and zero histories: the tangential
    # law sits at its 0/0 points (|xi| = 0, |f_t| = 0), where the gradient must stay finite.
    cm, ps, nb, v, w = _contact_inputs(_pile("hertz"))
    ps = dataclasses.replace(ps, history=jnp.zeros_like(ps.history), wall_history=jnp.zeros_like(ps.wall_history))

    def loss(x, v, w):
        f, t, h, wh = dem.contact_forces(*cm, dataclasses.replace(ps, position=x), nb, v, w, 1e-4)
        return jnp.sum(f) + jnp.sum(t) + jnp.sum(h) + jnp.sum(wh)

    grads = jax.grad(loss, argnums=(0, 1, 2))(ps.position, jnp.zeros_like(v), jnp.zeros_like(w))
    assert all(np.isfinite(np.asarray(g)).all() for g in grads)
    assert np.abs(np.asarray(grads[0])).max() > 0


_SCRIPT = """
import warnings, jax, numpy as np
import cfddem_jax as cd
from cfddem_jax import dem, native
native.installed = lambda stem="contact": None  # as where the install compiled nothing: it must build
cfg = cd.with_updates(cd.cases.get("small-cloud"), {"particles.count": 40})
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    state, params = cd.init(cfg)
    final, _ = cd.rollout(cd.make_step(cfg), state, params, n_steps=2)
print("enabled", native.enabled(), "finite", bool(np.isfinite(np.asarray(final.particles.position)).all()))
print("warned", any("compiled contact kernel is not available" in str(w.message) for w in caught))
"""


@pytest.mark.parametrize("env,expect", [({"CXX": "/bin/false"}, "enabled False finite True\nwarned True"),
                                        ({"CFDDEM_NATIVE": "0"}, "enabled False finite True\nwarned False")])
def test_fallback_to_the_jax_version(tmp_path, env, expect):
    # No working compiler (an empty cache, so it must build): one warning, and the JAX version runs.
    # CFDDEM_NATIVE=0: no build, no warning.
    full = {**os.environ, "CFDDEM_CACHE": str(tmp_path / "cache"), **env}
    out = subprocess.run([sys.executable, "-c", _SCRIPT], env=full, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert expect in out.stdout


@needs_kernel
def test_kernels_are_built_under_the_temporary_directory_where_the_cache_cannot_be_made(tmp_path, monkeypatch):
    # A cache folder that cannot be made (/proc): the build goes to cfddem-jax-<uid> under the
    # temporary directory. The compiler is a stand-in that copies the library already built (a
    # real build's command is what every other test here loads), so that no second build runs.
    built = native.build()
    monkeypatch.setattr(native, "installed", lambda stem="contact": None)  # none from the install: it must build
    cxx = tmp_path / "cxx"
    cxx.write_text(f'#!/bin/sh\nwhile [ "$1" != "-o" ]; do shift; done\ncp "{built}" "$2"\n')
    cxx.chmod(0o755)
    (tmp_path / "tmp").mkdir()
    monkeypatch.setenv("CXX", str(cxx))
    monkeypatch.setenv("CFDDEM_CACHE", "/proc/cfddem-jax")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    path = native.build()
    assert path.parent == tmp_path / "tmp" / f"cfddem-jax-{os.getuid()}"
    assert path.read_bytes() == built.read_bytes() and list(path.parent.iterdir()) == [path]  # no temporary left
    assert path.parent.stat().st_mode & 0o077 == 0  # made private: a library loaded from it runs in the process
    assert native.build() == path  # found there the next time
    # A cache that can be written is where the library goes, though the temporary folder holds one.
    monkeypatch.setenv("CFDDEM_CACHE", str(tmp_path / "cache"))
    assert native.build() == tmp_path / "cache" / path.name
    # A temporary folder others may write is not loaded from: a library someone put there would run here.
    monkeypatch.setenv("CFDDEM_CACHE", "/proc/cfddem-jax")
    path.parent.chmod(0o777)
    with pytest.raises(RuntimeError, match="others may write it; set CFDDEM_CACHE"):
        native.build()


@pytest.mark.parametrize("value", ["two", "0", "-1"])
def test_thread_cap_must_be_a_whole_number(monkeypatch, value):
    monkeypatch.setenv("CFDDEM_NATIVE_THREADS", value)
    with pytest.raises(ValueError, match="CFDDEM_NATIVE_THREADS"):
        native.threads()


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _setup_build_ext(out, env=None):
    """``setup.py build_ext`` (what pip's install runs) into ``out``: ``(status, stderr)``."""
    res = subprocess.run([sys.executable, "setup.py", "-q", "build_ext", "-b", str(out)], cwd=ROOT, text=True,
                         capture_output=True, env={**os.environ, **(env or {})}, timeout=600)
    return res.returncode, res.stderr


@needs_kernel
def test_the_install_compiles_the_kernels_under_the_name_they_are_looked_for(tmp_path, monkeypatch):
    # The install step compiles each library into _native/ under the name `installed` looks for, and
    # a library found there is used without a compiler; an edited source no longer finds it.
    status, err = _setup_build_ext(tmp_path)
    assert status == 0, err[-3000:]
    folder = tmp_path / "cfddem_jax" / "_native"
    monkeypatch.setattr(native, "FOLDER", folder)
    monkeypatch.setenv("CXX", "/bin/false")
    monkeypatch.setenv("CFDDEM_CACHE", str(tmp_path / "empty-cache"))
    for stem in ("contact", "exit-note"):
        path = native.build(stem)
        assert path.parent == folder and path.name.startswith(stem.replace("-", "_") + "_"), path
        assert f"compiled {path.name}" in err
    lib = ctypes.cdll.LoadLibrary(str(native.build("contact")))
    assert all(hasattr(lib, symbol) for _, symbol in native.TARGETS.values())
    assert not (tmp_path / "empty-cache").exists()  # nothing compiled at first use
    # Sources edited since the install (an editable install's developer): the library is not theirs.
    sources = tmp_path / "sources"
    shutil.copytree(os.path.join(ROOT, "cfddem_jax", "_native"), sources, ignore=shutil.ignore_patterns("*.so"))
    (sources / "law.h").write_text((sources / "law.h").read_text() + "\n// edited\n")
    monkeypatch.setattr(_kernel_recipe, "FOLDER", sources)
    assert native.installed("contact") is None and native.installed("exit-note") is not None


def test_an_install_without_a_working_compiler_goes_on(tmp_path):
    # A compiler that fails: the install step says so and succeeds, leaving no library behind (the
    # kernels are then compiled at first use, or the JAX version runs: test_fallback_to_the_jax_version).
    status, err = _setup_build_ext(tmp_path, {"CXX": "/bin/false"})
    assert status == 0, err[-3000:]
    assert "compiling contact failed; it is tried again at first use" in err
    assert not list(tmp_path.rglob("*.so"))
