"""Volume-averaged Navier–Stokes (VANS) on a staggered grid, in model A (default)

    d(eps u)/dt + div(eps u u) = -eps grad p / rho + div(eps tau) / rho + eps g + f_pf / rho
    d(eps)/dt + div(eps u) = 0,        tau = mu (grad u + grad u^T - 2/3 div u I)

or model B, where the pressure gradient and gravity act on the fluid alone (-grad p / rho + g in
place of eps (-grad p / rho + g)) and the particles feel none of it (Zhou et al. 2010, J. Fluid
Mech. 661, "set II"; DPMFoam's form). Model A is written out below; B changes the weights only.

Layout (the jax-cfd convention extended to explicit boundary faces): the
pressure p and voidage eps live at cell centres, shape ``cells``; velocity
component d lives on the faces normal to axis d. Along a periodic axis there
are n faces, face i being the lower face of cell i; along a bounded axis
there are n + 1, so both boundary faces are stored explicitly (wall and
inlet faces are fixed values, outlet faces are solved for).

Time stepping (explicit predictor, incremental projection):

1. Q = eps^k u^k + dt [ -div(eps u u) + div(eps tau)/rho + eps g - eps grad p^k / rho + f_pf / rho ]
2. solve div(eps^{k+1} grad phi) = ( div Q + (eps^{k+1} - eps^k) / dt ) / dt   (matrix-free CG)
3. eps^{k+1} u^{k+1} = Q - dt eps^{k+1} grad phi,      p^{k+1} = p^k + rho phi

so div(eps^{k+1} u^{k+1}) + (eps^{k+1} - eps^k)/dt = 0 to the CG tolerance.
Every term is in flux form, so in a periodic box the fluid momentum changes
only by the body force, the particle source and the pressure term, which
:mod:`cfddem_jax.step` balances exactly with the particles.

The cell centres are ``jax_cfd.base.grids.Grid``'s, (i + 1/2) dx (``simulation.cell_centres``,
built on the host; a test checks them against the Grid); the operators are written here
because jax-cfd has neither a variable-coefficient projection nor wall-bounded limiter
advection (see docs/design.md).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import multigrid
from ._pytree import pytree_dataclass


@pytree_dataclass
class FluidParams:
    """The fluid's constants (traced): density ``rho`` (kg/m^3), dynamic viscosity ``mu`` (Pa s)."""

    rho: jax.Array
    mu: jax.Array


@pytree_dataclass
class DomainParams:
    """The boundaries' constants (traced): the normal fluid velocity at inlet faces
    ``inlet_velocity`` (m/s, into the domain), the pressure at outlet faces ``outlet_pressure``
    (Pa) and the mean pressure drop ``pressure_difference`` (Pa) imposed over a periodic z axis."""

    inlet_velocity: jax.Array
    outlet_pressure: jax.Array
    pressure_difference: jax.Array


@pytree_dataclass
class FluidState:
    """u: 3 face arrays (m/s); p: cell pressure (Pa); eps: cell voidage (-)."""

    u: Tuple[jax.Array, jax.Array, jax.Array]
    p: jax.Array
    eps: jax.Array


@dataclasses.dataclass(frozen=True)
class Layout:
    """Static description of the grid and the boundary kinds (hashable, closed over by jit)."""

    shape: Tuple[int, int, int]
    spacing: Tuple[float, float, float]
    periodic: Tuple[bool, bool, bool]
    kinds: Tuple[Tuple[str, str], Tuple[str, str], Tuple[str, str]]
    cylinder: Optional[float] = None  # radius (m) of a column along z through the box's centre

    @property
    def has_outlet(self) -> bool:
        return any("outlet" in k for k in self.kinds)

    def open_cells(self) -> Optional[np.ndarray]:
        """Which cells hold fluid (cells, bool): around a cylinder those whose centre lies inside it
        (a stair-stepped wall); None in the box (all of them)."""
        return None if self.cylinder is None else cylinder_cells(self.shape, self.spacing, self.cylinder)

    def open_faces(self, d: int) -> Optional[np.ndarray]:
        """Which faces of axis d carry flow (face shape, 0/1): both cells beside them open (a
        boundary face: its one cell); None in the box."""
        cells = self.open_cells()
        if cells is None:
            return None
        if self.periodic[d]:
            return (cells & np.roll(cells, 1, d)).astype(np.float64)
        lo, hi = np.take(cells, [0], d), np.take(cells, [cells.shape[d] - 1], d)
        inner = np.take(cells, range(1, cells.shape[d]), d) & np.take(cells, range(cells.shape[d] - 1), d)
        return np.concatenate([lo, inner, hi], axis=d).astype(np.float64)

    def face_shape(self, d: int) -> Tuple[int, ...]:
        shape = list(self.shape)
        if not self.periodic[d]:
            shape[d] += 1
        return tuple(shape)


@functools.lru_cache(maxsize=16)
def cylinder_cells(shape, spacing, radius) -> np.ndarray:
    """The cells of grid ``shape`` x ``spacing`` (m) whose centre lies within ``radius`` (m) of the
    z axis through the box's centre (read-only bool array)."""
    centres = [(np.arange(n) + 0.5) * h for n, h in zip(shape[:2], spacing[:2])]
    x, y = np.meshgrid(centres[0] - 0.5 * shape[0] * spacing[0], centres[1] - 0.5 * shape[1] * spacing[1],
                       indexing="ij")
    inside = np.hypot(x, y) < radius
    cells = np.broadcast_to(inside[:, :, None], tuple(shape)).copy()
    cells.flags.writeable = False
    return cells


def masked(lay: Layout, faces):
    """A face vector field with the closed faces (outside a cylinder) set to zero."""
    if lay.cylinder is None:
        return tuple(faces)
    return tuple(f * jnp.asarray(lay.open_faces(d), f.dtype) for d, f in enumerate(faces))


def viscous_time_step_limit(nu: float, spacing, eps_floor: float) -> float:
    """Explicit stability limit of the eps-weighted viscous term (s), nu = mu / rho (m^2/s).

    Normal stresses carry 4/3 mu, and eps_edge/eps_face can reach 1/eps_floor,
    hence dt <= eps_floor / (2 * 4/3 * nu * sum 1/dx_i^2).
    """
    inverse_squares = sum(1.0 / h**2 for h in spacing)
    return eps_floor / (2.0 * (4.0 / 3.0) * nu * inverse_squares)


# ---------------------------------------------------------------------------
# staggered-grid primitives


def _sl(a, start, stop, axis):
    return lax.slice_in_dim(a, start, stop if stop is not None else a.shape[axis], axis=axis)


def _lo(a, axis):
    return _sl(a, 0, a.shape[axis] - 1, axis)


def _hi(a, axis):
    return _sl(a, 1, None, axis)


def face_to_cell(f, d, periodic):
    """Average a face field of axis d to cell centres."""
    if periodic:
        return 0.5 * (f + jnp.roll(f, -1, d))
    return 0.5 * (_lo(f, d) + _hi(f, d))


def _c2f_interior(a, d, periodic):
    """Average a cell field to the interior faces of axis d."""
    if periodic:
        return 0.5 * (a + jnp.roll(a, 1, d))
    return 0.5 * (_lo(a, d) + _hi(a, d))


def cell_to_face(a, d, periodic):
    """Average a cell field to all faces of axis d (zero-gradient at boundaries)."""
    inner = _c2f_interior(a, d, periodic)
    if periodic:
        return inner
    n = a.shape[d]
    return jnp.concatenate([_sl(a, 0, 1, d), inner, _sl(a, n - 1, n, d)], axis=d)


def _diff_c2f(a, d, periodic):
    """a[i] - a[i-1] on the interior faces of axis d."""
    if periodic:
        return a - jnp.roll(a, 1, d)
    return _hi(a, d) - _lo(a, d)


def _diff_f2c(f, d, periodic):
    """f[i+1] - f[i] at cell centres."""
    if periodic:
        return jnp.roll(f, -1, d) - f
    return _hi(f, d) - _lo(f, d)


def _pad(a, axis, lo_ghost, hi_ghost):
    n = a.shape[axis]
    return jnp.concatenate([lo_ghost(_sl(a, 0, 1, axis)), a, hi_ghost(_sl(a, n - 1, n, axis))], axis=axis)


def _tangential_ghost(kind):
    # Wall and inlet: tangential velocity is zero on the face; outlet: zero gradient.
    return (lambda v: -v) if kind in ("wall", "inlet") else (lambda v: v)


def _edge_pairs(a, j, lay: Layout, ghost):
    """Values on both sides of each face of axis j for a field cell-centred along j."""
    if lay.periodic[j]:
        return jnp.roll(a, 1, j), a
    lo_kind, hi_kind = lay.kinds[j]
    padded = _pad(a, j, ghost(lo_kind), ghost(hi_kind))
    return _lo(padded, j), _hi(padded, j)


def divergence(lay: Layout, f):
    """div of a face vector field at cell centres (1/s for velocity)."""
    return sum(_diff_f2c(f[d], d, lay.periodic[d]) / lay.spacing[d] for d in range(3))


def interior_faces(f, d, lay: Layout):
    """The faces of axis d that the momentum equation updates."""
    return f if lay.periodic[d] else _sl(f, 1, f.shape[d] - 1, d)


def _with_boundary_faces(inner, d, lay: Layout, lo_value, hi_value):
    if lay.periodic[d]:
        return inner
    return jnp.concatenate([lo_value, inner, hi_value], axis=d)


def gradient(lay: Layout, phi, boundary_value, fixed_faces="zero"):
    """Face gradient of a cell field (units of phi per metre).

    ``boundary_value``: the Dirichlet value on outlet faces. On wall and inlet
    faces the gradient is 0 (``fixed_faces="zero"``, the projection's Neumann
    condition) or copied from the neighbouring interior face
    (``fixed_faces="extrapolate"``, what particles next to a wall feel).
    """
    faces = []
    for d in range(3):
        spacing = lay.spacing[d]
        inner = _diff_c2f(phi, d, lay.periodic[d]) / spacing
        if lay.periodic[d]:
            faces.append(inner)
            continue
        n_cells = phi.shape[d]
        sides = []
        for side, kind in enumerate(lay.kinds[d]):
            if kind == "outlet":
                cell = _sl(phi, 0, 1, d) if side == 0 else _sl(phi, n_cells - 1, n_cells, d)
                half = 0.5 * spacing
                boundary = (cell - boundary_value) / half if side == 0 else (boundary_value - cell) / half
            elif fixed_faces == "extrapolate":
                n_inner = inner.shape[d]
                boundary = _sl(inner, 0, 1, d) if side == 0 else _sl(inner, n_inner - 1, n_inner, d)
            else:
                boundary = jnp.zeros_like(_sl(phi, 0, 1, d))
            sides.append(boundary)
        faces.append(jnp.concatenate([sides[0], inner, sides[1]], axis=d))
    return tuple(faces)


def face_voidage(lay: Layout, eps):
    return tuple(cell_to_face(eps, d, lay.periodic[d]) for d in range(3))


# ---------------------------------------------------------------------------
# the particles' force on the faces
#
# A face's control volume is half of each neighbouring cell. In steady state model A balances
# eps grad p = f in each half, so the pressure gradient in a half is that cell's force per unit
# fluid volume, f / eps, and between the two centres p_hi - p_lo = dx mean(f / eps). The face's
# balance eps_f (p_hi - p_lo) / dx = face force therefore needs face force = eps_f mean(f / eps).
# The plain average mean(f) falls short wherever eps jumps at the face: at a bed's end (eps = 1
# beside eps_b, f = 0 beside f_b) it gives the end face the gradient f_b / (1 + eps_b) in place of
# f_b / (2 eps_b), and a bed n cells long loses (1 - eps_b) / ((1 + eps_b) n) of its drop (4% at
# eps_b = 0.4, n = 10).
#
# eps_f mean(f / eps) = mean(f) + D, D = -(e_hi - e_lo)(f_hi / e_hi - f_lo / e_lo) / 4: the drag
# itself (summed over the faces it is the sum over the cells) and D, the share of the pressure
# force int(eps grad p) over the control volume that eps_f times the mean gradient misses where
# eps and grad p vary together. The particles must feel the same sub-cell gradient or the fluid
# gains momentum they do not lose: their pressure gradient, their cell's average face gradient,
# gains f / eps - face_to_cell(cell_to_face(f / eps)) (``pressure_gradient_correction``). Over a periodic
# box the two cancel exactly (the cell-face-cell average is symmetric): the momentum balance
# between particles and fluid stays at round-off.


def drag_to_faces(lay: Layout, force, eps):
    """The particles' force on the fluid, ``force`` at cell centres (cells + (3,), N/m^3), on the
    faces of each axis: eps_f times the face average of the force per unit fluid volume, f / eps.
    ``eps``: the cell voidage of the pressure term (the step's eps^k). Boundary faces, as in
    :func:`cell_to_face`, carry the outermost cell's force."""
    faces = []
    for d in range(3):
        periodic = lay.periodic[d]
        faces.append(cell_to_face(eps, d, periodic) * cell_to_face(force[..., d] / eps, d, periodic))
    return tuple(faces)


def pressure_gradient_correction(lay: Layout, force, eps):
    """What the particles' pressure gradient (the cell average of the face gradients) lacks in each
    cell for the face forces of :func:`drag_to_faces` (cells + (3,), Pa/m): f / eps minus its
    cell-to-face-to-cell average. A particle of volume V gets the force -V times it, interpolated
    with the kernel that deposited ``force`` and gave ``eps``."""
    components = []
    for d in range(3):
        periodic = lay.periodic[d]
        per_fluid_volume = force[..., d] / eps
        components.append(per_fluid_volume - face_to_cell(cell_to_face(per_fluid_volume, d, periodic), d, periodic))
    return jnp.stack(components, axis=-1)


# ---------------------------------------------------------------------------
# momentum


def momentum_tendency(lay: Layout, u, eps, eps_f, nu, scheme="upwind"):
    """-div(eps u u) + div(eps tau)/rho on the interior faces of each axis (m/s^2)."""
    div_u = divergence(lay, u)
    tendencies = []
    for d in range(3):
        periodic_d = lay.periodic[d]
        spacing_d = lay.spacing[d]
        u_d = u[d]
        # flux of d-momentum through cell centres (direction d)
        centre_flux = face_to_cell(eps_f[d] * u_d, d, periodic_d)
        if scheme == "central":
            advected = face_to_cell(u_d, d, periodic_d)
        else:
            lower = u_d if periodic_d else _lo(u_d, d)
            upper = jnp.roll(u_d, -1, d) if periodic_d else _hi(u_d, d)
            advected = jnp.where(centre_flux > 0, lower, upper)
        normal_strain = _diff_f2c(u_d, d, periodic_d) / spacing_d
        flux = centre_flux * advected - eps * nu * (2.0 * normal_strain - (2.0 / 3.0) * div_u)
        tendency = -_diff_c2f(flux, d, periodic_d) / spacing_d

        u_inner = interior_faces(u_d, d, lay)
        open_inner = None if lay.cylinder is None else interior_faces(jnp.asarray(lay.open_faces(d), u_d.dtype), d, lay)
        eps_inner = _c2f_interior(eps, d, periodic_d)
        for j in range(3):
            if j == d:
                continue
            periodic_j = lay.periodic[j]
            spacing_j = lay.spacing[j]
            edge_flux = _c2f_interior(eps_f[j] * u[j], d, periodic_d)
            left, right = _edge_pairs(u_inner, j, lay, _tangential_ghost)
            if open_inner is not None:
                # No slip on the stair-stepped wall between an open face and a closed one: the
                # closed side's value is the mirror of the open one (zero midway, as at a box wall).
                open_left, open_right = _edge_pairs(open_inner, j, lay, lambda kind: (lambda v: v))
                left, right = (jnp.where((open_left == 0) & (open_right == 1), -right, left),
                               jnp.where((open_right == 0) & (open_left == 1), -left, right))
            central = 0.5 * (left + right)
            if scheme == "central":
                edge_value = central
            else:
                edge_value = jnp.where(edge_flux > 0, left, right)
                if not periodic_j:
                    # On a boundary edge the value is the boundary value itself.
                    n_edges = edge_value.shape[j]
                    edge = jnp.arange(n_edges).reshape([-1 if a == j else 1 for a in range(3)])
                    edge_value = jnp.where((edge == 0) | (edge == n_edges - 1), central, edge_value)
            eps_left, eps_right = _edge_pairs(eps_inner, j, lay, lambda kind: (lambda v: v))
            eps_edge = 0.5 * (eps_left + eps_right)
            shear = (right - left) / spacing_j + _diff_c2f(u[j], d, periodic_d) / spacing_d
            flux_j = edge_flux * edge_value - eps_edge * nu * shear
            tendency = tendency - _diff_f2c(flux_j, j, periodic_j) / spacing_j
        tendencies.append(tendency)
    return tuple(tendencies)


# ---------------------------------------------------------------------------
# projection


def _poisson_operator(lay: Layout, eps_f):
    def operator(phi):
        grad_phi = gradient(lay, phi, 0.0)
        return divergence(lay, tuple(eps_f[d] * grad_phi[d] for d in range(3)))

    return operator


def face_conductances(lay: Layout, eps_f):
    """The projection's face conductances, eps_f / h^2 (1/m^2 per unit weight), on the faces of each
    axis: 0 on wall and inlet faces (no gradient there) and on the closed faces outside a cylinder,
    doubled on outlet faces (half a cell from phi = 0). div(eps_f grad phi) = -L phi for the
    operator L of :mod:`cfddem_jax.multigrid`."""
    conductances = []
    for d in range(3):
        conductance = eps_f[d] / lay.spacing[d] ** 2
        if not lay.periodic[d]:
            n_cells = lay.shape[d]
            face = jnp.arange(n_cells + 1).reshape([-1 if a == d else 1 for a in range(3)])
            lo_scale, hi_scale = (2.0 if kind == "outlet" else 0.0 for kind in lay.kinds[d])
            scale = jnp.where(face == 0, lo_scale, jnp.where(face == n_cells, hi_scale, 1.0))
            conductance = conductance * scale.astype(conductance.dtype)
        conductances.append(conductance)
    return masked(lay, conductances)


# From this many cells "auto" picks the V-cycle: from there the time its solves save pays for its
# longer compilation within about a thousand steps, and the saving grows with the grid. Below it
# the particles set the cost of a coupled step, and the V-cycle only adds compilation
# (docs/performance.md, "The pressure preconditioner").
MULTIGRID_FROM_CELLS = 4096


def preconditioner_for(lay: Layout, name: str) -> str:
    """The preconditioner ``name`` stands for on this grid: ``"auto"`` is ``"multigrid"`` from
    :data:`MULTIGRID_FROM_CELLS` cells on, ``"jacobi"`` below; other names are themselves."""
    if name != "auto":
        return name
    return "multigrid" if math.prod(lay.shape) >= MULTIGRID_FROM_CELLS else "jacobi"


def pressure_preconditioner(lay: Layout, eps_f, name="auto"):
    """The approximate inverse of the positive operator -div(eps_f grad .) that the pressure CG
    uses: ``"jacobi"`` (its diagonal), ``"multigrid"`` (one V-cycle of
    :mod:`cfddem_jax.multigrid`: fewer and dearer iterations) or ``"auto"`` (by the grid's size,
    :func:`preconditioner_for`). Symmetric positive definite (on the zero-mean fields where no
    face is an outlet)."""
    name = preconditioner_for(lay, name)
    conductances = face_conductances(lay, eps_f)
    if name == "jacobi":
        inv_diag = multigrid.inverse_diagonal(conductances, lay.shape, lay.periodic)
        return lambda r: inv_diag * r
    if name != "multigrid":
        raise ValueError(f"preconditioner = {name!r}: must be 'auto', 'multigrid' or 'jacobi'")
    levels = multigrid.hierarchy(conductances, lay.shape, lay.periodic)
    cells = lay.open_cells()
    if cells is not None:
        # The coarse corrections reach the closed cells outside a cylinder, which the operator does
        # not couple: kept at zero there, the preconditioner and CG stay on the open cells.
        keep = jnp.asarray(cells)

        def cycle(r):
            return jnp.where(keep, multigrid.v_cycle(levels, r, lay.periodic), 0.0)
    else:
        def cycle(r):
            return multigrid.v_cycle(levels, r, lay.periodic)
    if lay.has_outlet:
        return cycle

    def projected(r):
        # All-Neumann: the residual keeps the round-off of the mean removal, a constant the
        # operator cannot reduce. Passed through the V-cycle it enters the search directions and
        # their curvature p.Ap falls to round-off (0/0 in float32); projected out on both sides,
        # the preconditioner stays symmetric.
        return _without_mean(lay, cycle(_without_mean(lay, r)))

    return projected


def _without_mean(lay: Layout, x):
    """``x`` less its mean over the open cells (all of them in the box; zero on the closed ones)."""
    cells = lay.open_cells()
    if cells is None:
        return x - jnp.mean(x)
    keep = jnp.asarray(cells)
    return jnp.where(keep, x - jnp.sum(jnp.where(keep, x, 0.0)) / int(cells.sum()), 0.0)


def solve_pressure(lay: Layout, eps_f, rhs, tol, maxiter, preconditioner="auto"):
    """Solve div(eps_f grad phi) = rhs by CG (phi = 0 on outlets), preconditioned as
    :func:`pressure_preconditioner` ``preconditioner`` says. Around a cylinder the closed cells
    keep phi = 0 and carry no flux (``rhs`` must be 0 on them)."""
    eps_f = masked(lay, eps_f)
    if lay.cylinder is not None:
        rhs = jnp.where(jnp.asarray(lay.open_cells()), rhs, 0.0)
    if not lay.has_outlet:
        rhs = _without_mean(lay, rhs)  # the all-Neumann problem is solvable for zero-mean rhs only
    operator = _poisson_operator(lay, eps_f)
    precondition = pressure_preconditioner(lay, eps_f, preconditioner)

    def positive(x):
        return -operator(x)

    def cg(matvec, b):
        # CG sums squares of the residual: in float32 a right-hand side below ~1e-15 (the
        # cotangents of a gradient, for one) underflows into a wrong answer or 0/0 = NaN. So
        # solve for b / max|b| and scale back; as the solve of a custom_linear_solve, this also
        # runs for the transposed solve of reverse mode.
        scale = jnp.max(jnp.abs(b))
        scale = jnp.where(scale > 0, scale, 1.0)
        x, _ = jax.scipy.sparse.linalg.cg(matvec, b / scale, x0=jnp.zeros_like(b), tol=tol, maxiter=maxiter,
                                          M=precondition)
        return x * scale

    phi = jax.lax.custom_linear_solve(positive, -rhs, solve=cg, symmetric=True)
    if not lay.has_outlet:
        phi = _without_mean(lay, phi)
    elif lay.cylinder is not None:
        # Zero on the closed cells by construction; said so, the cotangent that reverse mode
        # solves for is zero there too (the operator cannot reduce a residual on them).
        phi = jnp.where(jnp.asarray(lay.open_cells()), phi, 0.0)
    return phi


def _boundary_momentum(lay: Layout, d, inner, eps_f_new, inlet_velocity):
    """Q on the boundary faces of axis d: walls 0, inlets U_in (the superficial velocity, the volume
    flux per area, whatever the voidage at the face: a bed resting on the inlet gets the flow the
    user set), outlets copied."""
    if lay.periodic[d]:
        return inner
    n_inner = inner.shape[d]
    faces = []
    for side, kind in enumerate(lay.kinds[d]):
        if kind == "wall":
            face = jnp.zeros_like(_sl(inner, 0, 1, d))
        elif kind == "inlet":
            face = jnp.ones_like(_sl(inner, 0, 1, d)) * (inlet_velocity if side == 0 else -inlet_velocity)
        else:  # outlet
            face = _sl(inner, 0, 1, d) if side == 0 else _sl(inner, n_inner - 1, n_inner, d)
        faces.append(face)
    return _with_boundary_faces(inner, d, lay, faces[0], faces[1])


def advance(lay: Layout, state: FluidState, eps_new, force, dt, fp: FluidParams, dp: DomainParams, gravity,
            scheme="upwind", cg_tol=1e-6, cg_maxiter=400, formulation="A", preconditioner="auto"):
    """One fluid step.

    ``force``: particle source f_pf on the faces (N/m^3), a 3-tuple of face
    arrays (:func:`drag_to_faces` of the cell source). ``eps_new``: voidage at
    the end of the step. ``gravity``: the body force per mass (3 values, m/s^2).
    ``formulation``: ``"A"`` weights the pressure gradient and the body force by
    eps (the equations above); ``"B"`` gives the fluid the whole -grad p / rho + g,
    for particles that feel no pressure gradient (their drag carries it), so the
    projection solves div(grad phi) and eps^{k+1} u^{k+1} = Q - dt grad phi.
    Returns the new state and phi (the pressure increment over rho, m^2/s^2) for
    the particles' pressure correction.
    """
    rho = fp.rho
    nu = fp.mu / rho
    eps_f = face_voidage(lay, state.eps)
    eps_f_new = face_voidage(lay, eps_new)
    # The pressure term's weight on the faces, before and after the step: eps (model A) or 1 (B).
    if formulation == "B":
        weight, weight_new = (tuple(jnp.ones_like(e) for e in faces) for faces in (eps_f, eps_f_new))
    else:
        weight, weight_new = eps_f, eps_f_new
    tendency = momentum_tendency(lay, state.u, state.eps, eps_f, nu, scheme)
    grad_p = gradient(lay, state.p, dp.outlet_pressure)
    predicted = []  # Q of the module's step 1, on every face
    for d in range(3):
        weight_inner = interior_faces(weight[d], d, lay)
        inner = (interior_faces(eps_f[d] * state.u[d], d, lay)
                 + dt * (tendency[d] + weight_inner * (gravity[d] - interior_faces(grad_p[d], d, lay) / rho)
                         + interior_faces(force[d], d, lay) / rho))
        predicted.append(_boundary_momentum(lay, d, inner, eps_f_new[d], dp.inlet_velocity))
    predicted = masked(lay, predicted)  # no flow through the closed faces outside a cylinder
    rhs = (divergence(lay, predicted) + (eps_new - state.eps) / dt) / dt
    phi = solve_pressure(lay, weight_new, rhs, cg_tol, cg_maxiter, preconditioner)
    grad_phi = gradient(lay, phi, 0.0)
    u_new = masked(lay, tuple((predicted[d] - dt * weight_new[d] * grad_phi[d]) / eps_f_new[d] for d in range(3)))
    return FluidState(u=u_new, p=state.p + rho * phi, eps=eps_new), phi


def continuity_residual(lay: Layout, u_new, eps_old, eps_new, dt):
    """div(eps^{k+1} u^{k+1}) + (eps^{k+1} - eps^k)/dt at cell centres (1/s)."""
    eps_f = face_voidage(lay, eps_new)
    return divergence(lay, tuple(eps_f[d] * u_new[d] for d in range(3))) + (eps_new - eps_old) / dt


def cfl_number(lay: Layout, u, dt):
    """dt * sum_d max|u_d| / dx_d."""
    return dt * sum(jnp.max(jnp.abs(u[d])) / lay.spacing[d] for d in range(3))


def zero_faces(lay: Layout, dtype):
    return tuple(jnp.zeros(lay.face_shape(d), dtype) for d in range(3))


def fluid_momentum(lay: Layout, state: FluidState, rho):
    """Total fluid momentum sum(rho eps u dV) per component (kg m/s)."""
    cell_volume = math.prod(lay.spacing)
    eps_f = face_voidage(lay, state.eps)
    return jnp.stack([jnp.sum(rho * eps_f[d] * state.u[d]) * cell_volume for d in range(3)])
