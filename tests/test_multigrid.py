"""The multigrid preconditioner of the pressure CG: its operator is the projection's, its coarse
levels are Galerkin's, its V-cycle is symmetric positive definite, and CG with it converges in a
few tens of iterations where Jacobi needs hundreds."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfddem_jax import fluid, multigrid

# jitted: eagerly, each of the hierarchy's small operations is dispatched (and compiled) alone
solve = jax.jit(fluid.solve_pressure, static_argnums=(0, 3, 4, 5))

LAYOUTS = {
    # Goldschmidt's column: periodic across, walls, inlet below, outlet above
    "column": ((2, 30, 90), (True, False, False), (("p", "p"), ("wall", "wall"), ("inlet", "outlet"))),
    # odd counts, outlets at both ends, one periodic axis
    "odd": ((5, 6, 7), (False, True, False), (("wall", "wall"), ("p", "p"), ("outlet", "outlet"))),
    # all periodic: L singular on the constants
    "periodic": ((6, 8, 10), (True, True, True), (("p", "p"),) * 3),
}

def _problem(name, seed=0):
    shape, periodic, kinds = LAYOUTS[name]
    lay = fluid.Layout(shape=shape, spacing=(0.0075, 0.005, 0.006), periodic=periodic, kinds=kinds)
    rng = np.random.default_rng(seed)
    eps = jnp.asarray(rng.uniform(0.35, 1.0, shape))
    eps_f = fluid.face_voidage(lay, eps)
    return lay, eps_f, fluid.face_conductances(lay, eps_f), rng

@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_operator_is_the_projections(name):
    lay, eps_f, c, rng = _problem(name)
    phi = jnp.asarray(rng.normal(size=lay.shape))
    expected = -fluid._poisson_operator(lay, eps_f)(phi)
    got = multigrid.apply(c, phi, lay.periodic)
    assert float(jnp.max(jnp.abs(got - expected)) / jnp.max(jnp.abs(expected))) < 1e-13
    unit = jnp.zeros(lay.shape).at[1, 2, 3].set(1.0)
    assert float(multigrid.apply(c, unit, lay.periodic)[1, 2, 3]) == pytest.approx(
        float(multigrid.diagonal(c, lay.shape, lay.periodic)[1, 2, 3]), rel=1e-13)

@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_coarse_operator_is_galerkins(name):
    """L_coarse = P^T L P for the piecewise-constant P, boundary faces included, at every level
    (odd counts, periodic ones among them, appear only on the coarser levels)."""
    lay, _, c, rng = _problem(name)
    shape = lay.shape
    while any(n > 1 for n in shape):
        coarse, coarse_shape = multigrid.coarsen(c, shape, lay.periodic)
        e = jnp.asarray(rng.normal(size=coarse_shape))
        r = multigrid.restrict(multigrid.apply(c, multigrid.prolong(e, shape), lay.periodic), shape)
        expected = multigrid.apply(coarse, e, lay.periodic)
        assert float(jnp.max(jnp.abs(r - expected))) <= 1e-12 * float(jnp.max(jnp.abs(expected))) + 1e-300, shape
        c, shape = coarse, coarse_shape

@pytest.mark.parametrize("outlet", [True, False])
def test_preconditioner_matrix_is_symmetric_positive_definite(outlet):
    """The preconditioner CG gets, as a dense matrix on a 3 x 4 x 5 grid: symmetric, and positive
    definite (with an outlet) or positive definite on the zero-mean fields with the constants as
    its null space (closed box)."""
    kinds = (("wall", "wall"), ("p", "p"), ("inlet", "outlet") if outlet else ("wall", "wall"))
    lay = fluid.Layout(shape=(3, 4, 5), spacing=(0.01, 0.012, 0.009), periodic=(False, True, False), kinds=kinds)
    eps_f = fluid.face_voidage(lay, jnp.asarray(np.random.default_rng(3).uniform(0.35, 1.0, lay.shape)))
    precondition = fluid.pressure_preconditioner(lay, eps_f, "multigrid")
    n = 60
    m = np.asarray(jax.vmap(lambda e: precondition(e.reshape(lay.shape)).ravel())(jnp.eye(n)))
    assert np.max(np.abs(m - m.T)) < 1e-12 * np.max(np.abs(m))
    w = np.linalg.eigvalsh(0.5 * (m + m.T))
    if outlet:
        assert w[0] > 1e-6 * w[-1]
    else:
        assert abs(w[0]) < 1e-12 * w[-1] and w[1] > 1e-6 * w[-1]
        assert np.max(np.abs(m @ np.ones(n))) < 1e-12 * np.max(np.abs(m))


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_v_cycle_is_symmetric_positive(name):
    lay, _, c, rng = _problem(name)
    levels = multigrid.hierarchy(c, lay.shape, lay.periodic)
    assert levels[-1].shape == (1, 1, 1)
    x, y = (jnp.asarray(rng.normal(size=lay.shape)) for _ in range(2))
    if not lay.has_outlet:
        x, y = x - x.mean(), y - y.mean()
    mx, my = (multigrid.v_cycle(levels, v, lay.periodic) for v in (x, y))
    assert float(jnp.vdot(y, mx)) == pytest.approx(float(jnp.vdot(x, my)), rel=1e-12)
    assert float(jnp.vdot(x, mx)) > 0 and float(jnp.vdot(y, my)) > 0

@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_multigrid_cg_converges_in_few_iterations(name):
    """40 iterations bring the residual to 1e-10 with the V-cycle; Jacobi is far from it then (it
    needs about 10x as many on the column)."""
    lay, eps_f, _, rng = _problem(name)
    rhs = jnp.asarray(rng.normal(size=lay.shape))
    target = rhs if lay.has_outlet else rhs - rhs.mean()
    residual = {}
    for pre in ("multigrid", "jacobi"):
        phi = solve(lay, eps_f, rhs, 1e-12, 40, pre)
        r = fluid._poisson_operator(lay, eps_f)(phi) - target
        residual[pre] = float(jnp.linalg.norm(r) / jnp.linalg.norm(target))
    assert residual["multigrid"] < 1e-10
    if name == "column":
        assert residual["jacobi"] > 1e-3
    converged = solve(lay, eps_f, rhs, 1e-12, 2000, "jacobi")
    mg = solve(lay, eps_f, rhs, 1e-12, 40, "multigrid")
    assert float(jnp.max(jnp.abs(mg - converged)) / jnp.max(jnp.abs(converged))) < 1e-8


def test_closed_column_in_float32_stays_finite():
    """A closed 2 x 2 x 8 column at rest in float32, with the right-hand side a single settling
    sphere gave it (one value per layer, their mean as large as their spread). The round-off that
    removing the mean leaves must not reach the search directions (it did: NaN within ten
    iterations)."""
    lay = fluid.Layout(shape=(2, 2, 8), spacing=(0.04, 0.04, 0.04), periodic=(False,) * 3,
                       kinds=(("wall", "wall"),) * 3)
    column = np.array([-2.3842e-4, -4.5300e-4, -1.4305e-4, -3.8147e-4, -2.6226e-4, -3.7710e-4, -2.4410e-4,
                       -2.8479e-4], np.float32)
    rhs = jnp.asarray(np.broadcast_to(column, lay.shape))
    eps_f = fluid.face_voidage(lay, jnp.ones(lay.shape, jnp.float32))
    phi = solve(lay, eps_f, rhs, 1e-6, 400, "multigrid")
    assert phi.dtype == jnp.float32 and bool(jnp.isfinite(phi).all())
    target = rhs - jnp.mean(rhs)
    r = fluid._poisson_operator(lay, eps_f)(phi) - target
    assert float(jnp.linalg.norm(r) / jnp.linalg.norm(target)) < 1e-5


def test_unknown_preconditioner_is_refused():
    lay, eps_f, _, _ = _problem("odd")
    with pytest.raises(ValueError, match="preconditioner = 'ilu'"):
        fluid.pressure_preconditioner(lay, eps_f, "ilu")


def test_auto_is_multigrid_from_4096_cells():
    def lay(shape):
        return fluid.Layout(shape=shape, spacing=(0.01,) * 3, periodic=(False,) * 3, kinds=(("wall", "wall"),) * 3)

    assert fluid.preconditioner_for(lay((2, 30, 90)), "auto") == "multigrid"  # Goldschmidt, 5,400 cells
    assert fluid.preconditioner_for(lay((16, 16, 16)), "auto") == "multigrid"
    assert fluid.preconditioner_for(lay((16, 16, 15)), "auto") == "jacobi"
    assert fluid.preconditioner_for(lay((8, 8, 16)), "auto") == "jacobi"  # the small cloud
    for name in ("multigrid", "jacobi"):
        assert fluid.preconditioner_for(lay((2, 2, 2)), name) == name == fluid.preconditioner_for(lay((64,) * 3), name)
    # "auto" on a small grid applies exactly the diagonal.
    small = lay((3, 4, 5))
    eps_f = fluid.face_voidage(small, jnp.asarray(np.random.default_rng(2).uniform(0.4, 1.0, small.shape)))
    r = jnp.asarray(np.random.default_rng(3).normal(size=small.shape))
    np.testing.assert_array_equal(fluid.pressure_preconditioner(small, eps_f, "auto")(r),
                                  fluid.pressure_preconditioner(small, eps_f, "jacobi")(r))
