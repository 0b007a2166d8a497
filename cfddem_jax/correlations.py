"""Reference formulas from the literature, in plain Python floats: the one copy of each.

The cases, the validation, the calibration and the plots compare the simulator with these; none
of them calls the simulator's drag laws (:mod:`cfddem_jax.drag`), so a comparison with them is a
comparison with a number from outside the code. This module imports nothing of the project.

Units: SI throughout. ``d`` a sphere diameter (m), ``rho``, ``rho_f`` the fluid's density and
``rho_p`` the solid's (kg/m^3), ``mu`` the viscosity (Pa s), ``u`` a superficial velocity (m/s),
``eps`` a voidage (-), ``g`` the magnitude of gravity (m/s^2).
"""

from __future__ import annotations

import math
from typing import Callable

GRAVITY = 9.81  # m/s^2, standard gravity as the built-in cases and the reference data use it


def bisect(f: Callable[[float], float], lo: float, hi: float, *, grow: bool = False, iterations: int = 200,
           rtol: float = 1e-12) -> float:
    """A root of ``f`` in [lo, hi] by bisection, ``f(lo)`` and ``f(hi)`` of opposite signs.

    With ``grow`` the upper end is doubled until the sign changes (for a root known only to lie
    above ``lo``). Stops after ``iterations`` halvings or when the bracket is within ``rtol`` of
    its upper end. Raises ValueError when the ends do not bracket a root.
    """
    f_lo = f(lo)
    if f_lo == 0.0:
        return lo
    below = f_lo < 0.0
    if grow:
        for _ in range(2000):
            if (f(hi) < 0.0) != below:
                break
            hi *= 2.0
    if (f(hi) < 0.0) == below:
        raise ValueError(f"bisect: f({lo:g}) = {f_lo:g} and f({hi:g}) = {f(hi):g} have one sign; no root between")
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if (f(mid) < 0.0) == below:
            lo = mid
        else:
            hi = mid
        if hi - lo <= rtol * abs(hi):
            break
    return 0.5 * (lo + hi)


# ---------------------------------------------------------------------------
# packed beds


def ergun_coefficients(eps: float, d: float, rho: float, mu: float):
    """(A, B) of Ergun (1952), -dp/dz = A U + B U |U|: A = 150 mu (1-eps)^2 / (eps^3 d^2) (Pa s/m^2),
    B = 1.75 rho (1-eps) / (eps^3 d) (Pa s^2/m^3)."""
    return 150.0 * mu * (1.0 - eps) ** 2 / (eps**3 * d**2), 1.75 * rho * (1.0 - eps) / (eps**3 * d)


def ergun_pressure_gradient(u: float, eps: float, d: float, rho: float, mu: float) -> float:
    """Ergun's pressure gradient -dp/dz (Pa/m) through a fixed bed at superficial velocity ``u``."""
    a, b = ergun_coefficients(eps, d, rho, mu)
    return a * u + b * u * abs(u)


def ergun_velocity(gradient: float, eps: float, d: float, rho: float, mu: float) -> float:
    """The superficial velocity (m/s, >= 0) at which Ergun's -dp/dz equals ``gradient`` (Pa/m, >= 0):
    the positive root of A U + B U^2 = gradient."""
    a, b = ergun_coefficients(eps, d, rho, mu)
    return 2.0 * gradient / (a + math.sqrt(a * a + 4.0 * b * gradient))


def ergun_drag_slope(slip: float, eps: float, d: float, rho: float, mu: float) -> float:
    """d(F/V)/d(slip) (kg/(m^3 s)) of the drag per sphere volume that Ergun's gradient implies in a
    uniform bed, F/V = eps/(1-eps) (-dp/dz) at U = eps slip: how fast that drag relaxes a slip
    (``slip`` the interstitial slip, m/s)."""
    a, b = ergun_coefficients(eps, d, rho, mu)
    return eps * eps / (1.0 - eps) * (a + 2.0 * b * eps * abs(slip))


def kozeny_carman_pressure_gradient(u: float, eps: float, d: float, mu: float, k: float = 5.0) -> float:
    """Kozeny–Carman: -dp/dz = k S_v^2 mu U (1-eps)^2 / eps^3 (Pa/m), S_v = 6/d, Kozeny's constant k = 5."""
    return k * (6.0 / d) ** 2 * mu * u * (1.0 - eps) ** 2 / eps**3


# ---------------------------------------------------------------------------
# fluidization


def archimedes_number(d: float, rho_p: float, rho_f: float, mu: float, g: float = GRAVITY) -> float:
    """Ar = d^3 rho_f (rho_p - rho_f) g / mu^2 (-)."""
    return d**3 * rho_f * (rho_p - rho_f) * g / mu**2


def wen_yu_minimum_fluidization_velocity(d: float, rho_p: float, rho_f: float, mu: float, g: float = GRAVITY) -> float:
    """Minimum fluidization velocity (m/s) of Wen & Yu (1966, AIChE J. 12, 610):
    Re_mf = sqrt(33.7^2 + 0.0408 Ar) - 33.7, U_mf = Re_mf mu / (rho_f d)."""
    re = math.sqrt(33.7**2 + 0.0408 * archimedes_number(d, rho_p, rho_f, mu, g)) - 33.7
    return re * mu / (rho_f * d)


def ergun_minimum_fluidization_velocity(eps: float, d: float, rho_p: float, rho_f: float, mu: float,
                                        g: float = GRAVITY) -> float:
    """The superficial velocity (m/s) at which Ergun's gradient through a bed of voidage ``eps``
    equals its buoyant weight per volume, (1 - eps)(rho_p - rho_f) g: where the fixed-bed branch
    of the pressure-drop curve meets the plateau."""
    return ergun_velocity((1.0 - eps) * (rho_p - rho_f) * g, eps, d, rho_f, mu)


# ---------------------------------------------------------------------------
# single spheres and suspensions


def schiller_naumann_cd(re: float) -> float:
    """Schiller & Naumann (1933): C_D = 24/Re (1 + 0.15 Re^0.687) for Re < 1000, 0.44 above."""
    return 24.0 / re * (1.0 + 0.15 * re**0.687) if re < 1000.0 else 0.44


def brown_lawler_cd(re: float) -> float:
    """The standard drag curve of a sphere, Brown & Lawler (2003), Re < 2e5:
    C_D = 24/Re (1 + 0.150 Re^0.681) + 0.407 / (1 + 8710/Re), fitted to 480 corrected experiments."""
    return 24.0 / re * (1.0 + 0.150 * re**0.681) + 0.407 / (1.0 + 8710.0 / re)


def dallavalle_cd(re: float) -> float:
    """Dallavalle (1948): C_D = (0.63 + 4.8 / sqrt(Re))^2, the single-sphere drag in Di Felice's law."""
    return (0.63 + 4.8 / math.sqrt(re)) ** 2


def terminal_velocity(cd: Callable[[float], float], d: float, rho_p: float, rho_f: float, mu: float,
                      g: float = GRAVITY) -> float:
    """Terminal velocity (m/s) of one sphere in unbounded fluid on the drag curve ``cd(Re)``: the
    root of 3 rho_f C_D(rho_f v d / mu) v^2 = 4 g d (rho_p - rho_f), by :func:`bisect`."""
    def excess(v):  # drag minus buoyant weight, times a positive factor
        return 3.0 * rho_f * cd(rho_f * v * d / mu) * v * v - 4.0 * g * d * abs(rho_p - rho_f)

    return bisect(excess, 1e-12, 1.0, grow=True)


def garside_al_dibouni_n(re: float) -> float:
    """Richardson & Zaki's exponent n from Garside & Al-Dibouni (1977): (5.1 - n) / (n - 2.7) = 0.1 Re^0.9,
    ``re`` the terminal Reynolds number rho_f u_t d / mu."""
    k = 0.1 * re**0.9
    return (5.1 + 2.7 * k) / (1.0 + k)


def richardson_zaki(u: float, d: float, rho_p: float, rho_f: float, mu: float, g: float = GRAVITY):
    """Richardson & Zaki (1954) expansion at superficial velocity ``u`` (m/s): U / u_t = eps^n, u_t
    on Schiller & Naumann's curve and n from :func:`garside_al_dibouni_n`. Returns (voidage, n,
    u_t m/s, Re_t)."""
    u_t = terminal_velocity(schiller_naumann_cd, d, rho_p, rho_f, mu, g)
    re_t = rho_f * u_t * d / mu
    n = garside_al_dibouni_n(re_t)
    return (u / u_t) ** (1.0 / n), n, u_t, re_t
