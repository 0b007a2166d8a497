"""The neighbour list's rebuild in JAX (cfddem_jax.neighbours, the GPU's path) against a search of
all pairs: every j != i within reach, nothing else, rows filled from the front, and overflows of
the rows and of the cells reported."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cfddem_jax as cd
from cfddem_jax import dem

jax.config.update("jax_enable_x64", True)


def _all_pairs(x, box: dem.Box):
    d = x[None, :, :] - x[:, None, :]
    size = np.asarray(box.size)
    d = np.where(np.asarray(box.periodic), d - size * np.round(d / size), d)
    return (np.sum(d * d, -1) < box.reach**2) & ~np.eye(len(x), dtype=bool)


def _found(idx, n):
    found = np.zeros((n, n + 1), bool)
    np.put_along_axis(found, np.asarray(idx), True, axis=1)
    return found[:, :n]


def _update(box, nbrs, x, history):
    return jax.jit(lambda nb, x, h: dem._update_in_jax(box, nb, x, h))(nbrs, x, history)


@pytest.mark.parametrize("periodic,size", [((False, False, False), (0.05, 0.04, 0.03)),
                                           ((True, True, False), (0.05, 0.04, 0.03)),
                                           ((True, True, True), (0.05, 0.04, 0.03)),
                                           ((True, False, True), (0.011, 0.05, 0.012))])  # 2 cells: no cell list
def test_rebuild_finds_every_pair_within_reach(periodic, size):
    rng = np.random.default_rng(1)
    n, r = 400, 0.0022
    box = dem.Box(size=size, periodic=periodic, cutoff=2 * r, skin=0.5 * r)
    x0 = rng.uniform(0.0, 1.0, (n, 3)) * np.asarray(size)
    nbrs = dem._allocate(box, jnp.asarray(x0))
    assert (nbrs.cell_list_capacity is None) == (size[0] < 3 * box.reach)
    x1 = np.asarray(dem.wrap_positions(box, jnp.asarray(x0 + rng.normal(scale=0.4 * box.skin, size=(n, 3)))))
    new, _ = _update(box, nbrs, jnp.asarray(x1), jnp.zeros(nbrs.idx.shape + (3,)))
    assert not bool(new.did_buffer_overflow)
    np.testing.assert_array_equal(_found(new.idx, n), _all_pairs(x1, box))
    np.testing.assert_array_equal(np.asarray(new.reference_position), x1)
    filled = np.asarray(new.idx) < n
    assert np.all(filled[:, 1:] <= filled[:, :-1])  # each row's partners first (the kernels rely on it)


def test_no_rebuild_within_half_the_skin_and_histories_follow_their_pairs():
    rng = np.random.default_rng(2)
    n, r = 300, 0.0022
    box = dem.Box(size=(0.04, 0.04, 0.04), periodic=(True, False, False), cutoff=2 * r, skin=0.5 * r)
    x0 = jnp.asarray(rng.uniform(0.0, 0.04, (n, 3)))
    nbrs = dem._allocate(box, x0)
    hist = jnp.asarray(rng.normal(size=nbrs.idx.shape + (3,))) * (nbrs.idx < n)[..., None]
    still = x0.at[5, 1].add(0.45 * box.skin)
    same, h = _update(box, nbrs, still, hist)
    np.testing.assert_array_equal(np.asarray(same.idx), np.asarray(nbrs.idx))
    np.testing.assert_array_equal(np.asarray(h), np.asarray(hist))
    np.testing.assert_array_equal(np.asarray(same.reference_position), np.asarray(x0))
    moved = still.at[5, 1].add(0.1 * box.skin)  # one particle past skin / 2: a rebuild
    new, h = _update(box, nbrs, moved, hist)
    assert np.any(np.asarray(new.idx) != np.asarray(nbrs.idx))
    np.testing.assert_array_equal(np.asarray(h), np.asarray(dem.remap_history(nbrs.idx, new.idx, hist, n)))
    # Every pair of the old list still within reach carries its history.
    old, idx = np.asarray(nbrs.idx), np.asarray(new.idx)
    for i in range(n):
        for s, j in enumerate(old[i]):
            if j < n and j in idx[i]:
                np.testing.assert_array_equal(np.asarray(h)[i, list(idx[i]).index(j)], np.asarray(hist)[i, s])


def test_overflows_of_the_rows_and_of_the_cells_are_reported():
    rng = np.random.default_rng(3)
    n, r = 400, 0.0022
    box = dem.Box(size=(0.05, 0.04, 0.03), periodic=(False, False, False), cutoff=2 * r, skin=0.5 * r)
    x0 = jnp.asarray(rng.uniform(0.0, 1.0, (n, 3)) * np.asarray(box.size))
    nbrs = dem._allocate(box, x0)
    # Too few slots a row: a rebuild that needs more says so.
    short = dataclasses.replace(nbrs, idx=nbrs.idx[:, :2], max_occupancy=2)
    new, _ = _update(box, short, x0 + 0.01 * box.skin + 0.5 * box.skin, jnp.zeros((n, 2, 3)))
    assert bool(new.did_buffer_overflow)
    # A cell holding more particles than the cell list's capacity: some candidates would be missed.
    crammed = x0.at[: nbrs.cell_list_capacity + 1].set(jnp.asarray(box.size) * 0.5)
    new, _ = _update(box, nbrs, crammed, jnp.zeros(nbrs.idx.shape + (3,)))
    assert bool(new.did_buffer_overflow)
    # The same move without the crowding: no overflow.
    new, _ = _update(box, nbrs, x0 + 0.6 * box.skin, jnp.zeros(nbrs.idx.shape + (3,)))
    assert not bool(new.did_buffer_overflow)


def test_extra_slots_do_not_enlarge_the_cells():
    rng = np.random.default_rng(4)
    n, r = 400, 0.0022
    box = dem.Box(size=(0.05, 0.04, 0.03), periodic=(False, False, False), cutoff=2 * r, skin=0.5 * r)
    x0 = jnp.asarray(rng.uniform(0.0, 1.0, (n, 3)) * np.asarray(box.size))
    plain, wide = dem._allocate(box, x0), dem._allocate(box, x0, extra_capacity=10)
    assert wide.idx.shape[1] == plain.idx.shape[1] + 10 == wide.max_occupancy
    assert wide.cell_list_capacity == plain.cell_list_capacity
    np.testing.assert_array_equal(np.asarray(wide.idx[:, : plain.idx.shape[1]]), np.asarray(plain.idx))
    assert np.all(np.asarray(wide.idx[:, plain.idx.shape[1]:]) == n)
    # jax-md's own rebuild of the widened list keeps its width.
    assert wide.update(x0 + 0.6 * box.skin).idx.shape == wide.idx.shape


# jax-md's own allocation writes int64 indices into its int32 list under x64 (the values fit).
@pytest.mark.filterwarnings("ignore:scatter inputs have incompatible types:FutureWarning")
@pytest.mark.parametrize("periodic,size,precision", [((False, False, False), (0.05, 0.04, 0.03), "float64"),
                                                     ((True, True, False), (0.05, 0.04, 0.03), "float32"),
                                                     ((True, False, True), (0.011, 0.05, 0.012), "float64")])
def test_allocation_on_the_host_is_jax_mds(periodic, size, precision):
    # The same rows and the same capacities (slots a row, cell capacity) as jax-md's own allocation.
    rng = np.random.default_rng(5)
    n, r = 600, 0.0022
    box = dem.Box(size=size, periodic=periodic, cutoff=2 * r, skin=0.5 * r)
    x = jnp.asarray(rng.uniform(0.0, 1.0, (n, 3)) * np.asarray(size), precision)
    ours = dem._allocate(box, x)
    theirs = dem._neighbour_fn(box.sides(), box.cutoff, box.skin, 1.5).allocate(x)
    assert (ours.max_occupancy, ours.cell_list_capacity) == (theirs.max_occupancy, theirs.cell_list_capacity)
    assert ours.idx.shape == theirs.idx.shape and ours.cell_size == theirs.cell_size
    np.testing.assert_array_equal(_found(ours.idx, n), _found(theirs.idx, n))
    np.testing.assert_array_equal(_found(ours.idx, n), _all_pairs(np.asarray(x, float), box))
    assert not bool(ours.did_buffer_overflow)
    # jax-md's rebuild of our list is its own rebuild.
    moved = dem.wrap_positions(box, x + jnp.asarray(rng.normal(scale=box.skin, size=(n, 3)), precision))
    np.testing.assert_array_equal(_found(ours.update(moved).idx, n), _found(theirs.update(moved).idx, n))
    # Given capacities that are too small, the list says it overflows.
    assert bool(dem._allocate(box, x, capacities=(2, ours.cell_list_capacity)).did_buffer_overflow)


def test_history_cotangent_goes_back_through_the_remap():
    # The JAX update's derivative is by hand (it keeps the two lists, not the remap's gathers):
    # through a rebuild that moved slots, the transpose of remap_history; without one, the
    # cotangent itself.
    rng = np.random.default_rng(3)
    n, r = 300, 0.0022
    box = dem.Box(size=(0.04, 0.04, 0.04), periodic=(True, False, True), cutoff=2 * r, skin=0.5 * r)
    x0 = jnp.asarray(rng.uniform(0.0, 0.04, (n, 3)))
    nbrs = dem._allocate(box, x0)
    h = jnp.asarray(rng.normal(size=nbrs.idx.shape + (3,)))
    w = jnp.asarray(rng.normal(size=nbrs.idx.shape + (3,)))

    def loss(h, x):
        return jnp.sum(dem._update_in_jax(box, nbrs, x, h)[1] * w)

    grad = jax.jit(jax.grad(loss))
    np.testing.assert_array_equal(np.asarray(grad(h, x0.at[7, 0].add(0.45 * box.skin))), np.asarray(w))
    moved = dem.wrap_positions(box, x0 + jnp.asarray(rng.normal(scale=0.5 * box.skin, size=(n, 3))))
    new = _update(box, nbrs, moved, h)[0].idx
    assert np.any(np.asarray(new) != np.asarray(nbrs.idx))
    expected = jax.grad(lambda h: jnp.sum(dem.remap_history(nbrs.idx, new, h, n) * w))(h)
    np.testing.assert_array_equal(np.asarray(grad(h, moved)), np.asarray(expected))
    assert np.abs(np.asarray(expected) - np.asarray(w)).max() > 0.1
    # The positions get no cotangent from the update (they only decide when to rebuild).
    assert not np.any(np.asarray(jax.grad(loss, argnums=1)(h, moved)))


def test_forward_mode_goes_through_the_update_and_a_rollout_with_contacts(monkeypatch):
    # jax.jvp through the JAX update: the history's tangent remapped as the history is; and
    # through a rollout of a pile with contacts and rebuilds (the path CFDDEM_NATIVE=0 and a GPU
    # run), d(final height)/d(stiffness) against central differences in float64.
    rng = np.random.default_rng(4)
    n, r = 300, 0.0022
    box = dem.Box(size=(0.04, 0.04, 0.04), periodic=(True, False, True), cutoff=2 * r, skin=0.5 * r)
    x0 = jnp.asarray(rng.uniform(0.0, 0.04, (n, 3)))
    nbrs = dem._allocate(box, x0)
    h, t = (jnp.asarray(rng.normal(size=nbrs.idx.shape + (3,))) for _ in range(2))
    moved = dem.wrap_positions(box, x0 + jnp.asarray(rng.normal(scale=0.5 * box.skin, size=(n, 3))))
    new, _ = _update(box, nbrs, moved, h)
    _, tangent = jax.jvp(lambda h: dem._update_in_jax(box, nbrs, moved, h)[1], (h,), (t,))
    np.testing.assert_array_equal(np.asarray(tangent), np.asarray(dem.remap_history(nbrs.idx, new.idx, t, n)))

    from cfddem_jax import native, step
    from util import particles_only

    monkeypatch.setattr(native, "usable", lambda dtype, dt: False)
    monkeypatch.setattr(step, "_CHUNKS", {})
    spheres = [(0.1 + 0.002 * (i % 2), 0.05, 0.0105 + 0.0199 * i) for i in range(5)]  # a touching stack
    cfg = particles_only(spheres, radius=0.01, size=(0.2, 0.1, 0.3), **{"contact.stiffness": 1e4, "contact.skin": 1e-5,
                                                                         "coupling.substeps": 20})
    state, params = cd.init(cfg)
    stepper = cd.make_step(cfg)

    def height(k):
        final, _ = cd.rollout(stepper, state, cd.with_params(params, {"contact.stiffness": k}), n_steps=40,
                              save_every=40)
        return jnp.mean(final.particles.position[:, 2])

    final, _ = cd.rollout(stepper, state, params, n_steps=40, save_every=40)
    assert np.any(np.asarray(final.neighbors.reference_position) != np.asarray(state.neighbors.reference_position))
    _, slope = jax.jit(lambda k: jax.jvp(height, (k,), (jnp.ones_like(k),)))(jnp.asarray(1e4))
    fd = (float(height(1e4 + 1.0)) - float(height(1e4 - 1.0))) / 2.0
    assert abs(fd) > 0
    assert float(slope) == pytest.approx(fd, rel=1e-5)
