"""Drag laws: each is a pytree whose fields are its constants (traced, differentiable).

A law is called as ``law(slip, eps, radius, rho, mu) -> force``: ``slip = u_fluid - v_particle``
(interstitial, m/s, shape (N, 3)), ``eps`` the voidage at each particle (N,), ``radius`` (m,
(N,)), the fluid density ``rho`` (kg/m^3) and viscosity ``mu`` (Pa s), which may be traced
scalars; the force (N, shape (N, 3)) acts on the particle. Every law here is a friction
coefficient times the slip, F = beta (u - v): ``law.coefficient(...)`` gives beta (kg/s, (N,)),
which the semi-implicit coupling treats implicitly and the explicit step's stability bound uses.
All of them are safe at zero slip: value and gradient are finite (the "double where" form of
``_safe``).

A new law is a new class here, registered under its ``drag.law`` name by ``@register("name")``,
with its constants as fields (the published values as defaults), and each constant declared once
in the configuration (``config.DragConfig``: unit, range, doc; the rest is generated from that).
Non-traced choices (Di Felice's slip convention) are static metadata of the law, so changing them
recompiles, changing a constant does not. A field's name is its configuration key under
``drag.`` (``drag.a``, ``drag.beetstra_a``), so the laws that share the ``[drag]`` section name
their constants after themselves.

The force is the drag alone: the pressure-gradient force -V grad p is applied separately (the
"model A" split of the fluid equations), so correlations published for the whole fluid force on
a particle are converted (Koch & Hill's F times eps; see ``KochHill``).
"""

from __future__ import annotations

import math
import dataclasses
from typing import Dict, Tuple

import jax
import jax.numpy as jnp

from ._pytree import pytree_dataclass
from ._safe import safe_norm, safe_pow


def sphere_volume(radius):
    """4/3 pi r^3 (m^3); works on floats and arrays."""
    return (4.0 / 3.0) * math.pi * radius**3


def reynolds(speed, radius, rho, mu):
    """Particle Reynolds number Re_p = 2 rho r |U| / mu."""
    return 2.0 * rho * radius * speed / mu


# The configuration's drag.law names; each law's fields are the drag.* keys it takes.
LAWS: Dict[str, type] = {}


def register(name: str):
    """Class decorator: the law is ``drag.law = name`` (its entry in ``LAWS``)."""
    def add(cls):
        LAWS[name] = cls
        return cls
    return add


class Law:
    """F = beta (u - v): subclasses define ``coefficient``, beta in kg/s."""

    def coefficient(self, slip, eps, radius, rho, mu):
        raise NotImplementedError

    def __call__(self, slip, eps, radius, rho, mu):
        return self.coefficient(slip, eps, radius, rho, mu)[:, None] * slip


def _log_gaussian(re, centre):
    """exp(-(centre - log10 Re)^2 / 2), the dip of Di Felice-type exponents around Re = 10^centre;
    0 at Re = 0 (its limit), with a finite gradient there."""
    pos = re > 0
    log_re = jnp.log10(jnp.where(pos, re, 1.0))
    return jnp.where(pos, jnp.exp(-0.5 * (centre - log_re) ** 2), 0.0)


def _voidage_function_coefficient(speed, eps, chi, d, e, radius, rho, mu):
    """1/2 rho C_D pi r^2 |U| eps^-chi (kg/s), C_D = (d + e / sqrt(Re))^2 (Dallavalle's form), Re =
    2 rho r |U| / mu, |U| = ``speed`` (m/s): the single-sphere drag times a voidage function."""
    # C_D |U| = (d sqrt|U| + e sqrt(mu / (2 rho r)))^2: finite as |U| -> 0.
    cd_speed = (d * safe_pow(speed, 0.5) + e * jnp.sqrt(mu / (2.0 * rho * radius))) ** 2
    return 0.5 * rho * math.pi * radius**2 * cd_speed * eps ** (-chi)


def _superficial_stokes(eps, radius, mu):
    """3 pi mu d eps (kg/s): the Stokes drag coefficient of the superficial slip eps (u - v), by
    which the lattice-Boltzmann correlations (Beetstra, Koch & Hill) normalise their force."""
    return 6.0 * math.pi * mu * radius * eps


@register("di_felice")
@pytree_dataclass(meta=("slip",))
class DiFelice(Law):
    """Di Felice (1994): F = 1/2 rho C_D pi r^2 |U| U eps^-chi, C_D = (d + e/sqrt(Re))^2,
    chi = a - b exp(-(c - log10 Re)^2 / 2), Re = 2 rho r |U| / mu.

    ``slip``: ``superficial`` (U = eps (u - v) in force and Re, Di Felice's original and
    CFDEMcoupling's form) or ``interstitial`` (U = u - v, the reference paper's form). Defaults:
    Di Felice's published 3.7, 0.65, 1.5 and Dallavalle's 0.63, 4.8.
    """

    a: jax.Array = 3.7
    b: jax.Array = 0.65
    c: jax.Array = 1.5
    d: jax.Array = 0.63
    e: jax.Array = 4.8
    slip: str = "superficial"

    def chi(self, re):
        """chi = a - b exp(-(c - log10 Re)^2 / 2); chi -> a as Re -> 0."""
        return self.a - self.b * _log_gaussian(re, self.c)

    def coefficient(self, slip, eps, radius, rho, mu):
        superficial = self.slip == "superficial"
        speed = safe_norm(slip) * eps if superficial else safe_norm(slip)
        re = reynolds(speed, radius, rho, mu)
        coeff = _voidage_function_coefficient(speed, eps, self.chi(re), self.d, self.e, radius, rho, mu)
        return coeff * eps if superficial else coeff  # F = coeff U, U = eps (u - v) when superficial


@register("stokes")
@pytree_dataclass
class Stokes(Law):
    """Stokes drag F = 6 pi mu r (u - v) (no voidage correction, no constants)."""

    def coefficient(self, slip, eps, radius, rho, mu):
        return 6.0 * math.pi * mu * radius * jnp.ones_like(eps)


def _schiller_naumann_cd_speed(speed, radius, rho, mu):
    """C_D |U| for Schiller–Naumann (1933): C_D = 24/Re (1 + 0.15 Re^0.687) for Re < 1000, else 0.44."""
    re = reynolds(speed, radius, rho, mu)
    low = 24.0 * mu / (2.0 * rho * radius) * (1.0 + 0.15 * safe_pow(re, 0.687))
    return jnp.where(re < 1000.0, low, 0.44 * speed)


@register("schiller_naumann")
@pytree_dataclass
class SchillerNaumann(Law):
    """Schiller–Naumann single-sphere drag, F = 1/2 rho C_D pi r^2 |U| U (no voidage correction)."""

    def coefficient(self, slip, eps, radius, rho, mu):
        speed = safe_norm(slip)
        return 0.5 * rho * math.pi * radius**2 * _schiller_naumann_cd_speed(speed, radius, rho, mu)


@register("gidaspow")
@pytree_dataclass
class Gidaspow(Law):
    """Gidaspow (1994): Ergun for eps < 0.8, Wen–Yu above; F = V_p beta (u - v) / (1 - eps).

    Ergun:  beta = 150 (1-eps)^2 mu / (eps d^2) + 1.75 (1-eps) rho |u-v| / d
    Wen–Yu: beta = 3/4 C_D eps (1-eps) rho |u-v| / d eps^-2.65,
            C_D = 24/(eps Re)(1 + 0.15 (eps Re)^0.687) (eps Re < 1000), 0.44 above.
    Dividing by (1 - eps) first keeps the single-particle limit eps -> 1 finite.
    """

    def coefficient(self, slip, eps, radius, rho, mu):
        d = 2.0 * radius
        speed = safe_norm(slip)
        beta_ergun = 150.0 * (1.0 - eps) * mu / (eps * d**2) + 1.75 * rho * speed / d
        cd_speed = _schiller_naumann_cd_speed(eps * speed, radius, rho, mu) / eps  # C_D(eps Re) |u - v|
        beta_wen_yu = 0.75 * cd_speed * eps * rho / d * eps ** (-2.65)
        beta = jnp.where(eps < 0.8, beta_ergun, beta_wen_yu)  # both already divided by (1 - eps)
        return sphere_volume(radius) * beta


@register("beetstra")
@pytree_dataclass
class Beetstra(Law):
    """Beetstra, van der Hoef & Kuipers (2007), AIChE J. 53:489, monodisperse form, fitted to
    lattice-Boltzmann simulations of random arrays of spheres:

        F / (3 pi mu d eps |u - v|) = A phi / eps^2 + eps^2 (1 + B sqrt(phi))
            + C Re / (24 eps^2) (1 / eps + 3 phi eps + 8.4 Re^-0.343) / (1 + 10^(3 phi) Re^-(1 + 4 phi)/2)

    with phi = 1 - eps, d = 2 r, Re = eps rho |u - v| d / mu (superficial slip) and A, B, C =
    ``beetstra_a``, ``beetstra_b``, ``beetstra_c`` (published 10, 1.5, 0.413); the Stokes part is
    van der Hoef, Beetstra & Kuipers (2005), J. Fluid Mech. 528:233. F is the drag without the
    pressure-gradient force, the force this code needs beside its own -V grad p (OpenFOAM's and
    CFDEMcoupling's Beetstra models apply it that way): in a uniform bed the whole fluid force per sphere
    F_total carries the pressure drop, n F_total = -dp/dx, and the drag is eps F_total, so the
    dense Stokes term A phi / eps^2 is Carman-Kozeny's bed, -dp/dx = 180 mu U (1 - eps)^2 /
    (d^2 eps^3) with U = eps |u - v|, times eps. At eps = 1 the Stokes part is Stokes' drag.
    """

    beetstra_a: jax.Array = 10.0
    beetstra_b: jax.Array = 1.5
    beetstra_c: jax.Array = 0.413

    def normalised(self, re, eps):
        """F / (3 pi mu d eps |u - v|) (dimensionless) at superficial ``re`` and voidage ``eps``."""
        phi = 1.0 - eps
        viscous = self.beetstra_a * phi / eps**2 + eps**2 * (1.0 + self.beetstra_b * safe_pow(phi, 0.5))
        # The inertial term with numerator and denominator multiplied by Re^s, s = (1 + 4 phi)/2:
        # every power of Re is then positive, so value and gradient stay finite at Re = 0.
        s = 0.5 * (1.0 + 4.0 * phi)
        re_s = safe_pow(re, s)
        numerator = (1.0 / eps + 3.0 * phi * eps) * re * re_s + 8.4 * safe_pow(re, 1.0 + s - 0.343)
        inertial = self.beetstra_c / (24.0 * eps**2) * numerator / (re_s + 10.0 ** (3.0 * phi))
        return viscous + inertial

    def coefficient(self, slip, eps, radius, rho, mu):
        re = reynolds(eps * safe_norm(slip), radius, rho, mu)
        return _superficial_stokes(eps, radius, mu) * self.normalised(re, eps)


@register("koch_hill")
@pytree_dataclass
class KochHill(Law):
    """Koch & Hill (2001), Annu. Rev. Fluid Mech. 33:619, from the lattice-Boltzmann arrays of Hill,
    Koch & Ladd (2001), J. Fluid Mech. 448:213 and 448:243, in the form CFDEMcoupling and Lethe use:

        F_total / (3 pi mu d eps |u - v|) = F0 + F3 Re / 2,
        F0 = (1 + 3 sqrt(phi / 2) + 135/64 phi ln phi + 16.14 phi)
             / (1 + 0.681 phi - 8.48 phi^2 + 8.16 phi^3)               phi < 0.4,
        F0 = A phi / eps^3                                             phi >= 0.4,
        F3 = B + C phi + D / eps^5,

    phi = 1 - eps, d = 2 r, Re = eps rho |u - v| d / mu (superficial slip; Hill et al.'s Re is
    on the radius, hence the 1/2) and A, B, C, D = ``koch_hill_a`` ... ``koch_hill_d`` (published
    10, 0.0673, 0.212, 0.0232). F_total is the whole fluid force on a sphere of the array, the
    pressure-gradient part included (the dense F0 is Carman-Kozeny's bed, n F_total = -dp/dx); the
    drag beside -V grad p is eps F_total (the uniform bed's balance), so beta = 3 pi mu d eps^2
    (F0 + F3 Re / 2), as in CFDEMcoupling's KochHillDrag. The two F0 differ by 1% at phi = 0.4.
    """

    koch_hill_a: jax.Array = 10.0
    koch_hill_b: jax.Array = 0.0673
    koch_hill_c: jax.Array = 0.212
    koch_hill_d: jax.Array = 0.0232

    def normalised(self, re, eps):
        """F_total / (3 pi mu d eps |u - v|) (dimensionless, pressure-gradient part included)."""
        phi = 1.0 - eps
        pos = phi > 0
        phi_log_phi = jnp.where(pos, phi * jnp.log(jnp.where(pos, phi, 1.0)), 0.0)
        dilute = ((1.0 + 3.0 * safe_pow(0.5 * phi, 0.5) + 135.0 / 64.0 * phi_log_phi + 16.14 * phi)
                  / (1.0 + 0.681 * phi - 8.48 * phi**2 + 8.16 * phi**3))
        f0 = jnp.where(phi < 0.4, dilute, self.koch_hill_a * phi / eps**3)
        f3 = self.koch_hill_b + self.koch_hill_c * phi + self.koch_hill_d / eps**5
        return f0 + 0.5 * f3 * re

    def coefficient(self, slip, eps, radius, rho, mu):
        re = reynolds(eps * safe_norm(slip), radius, rho, mu)
        return _superficial_stokes(eps, radius, mu) * eps * self.normalised(re, eps)


@register("rong")
@pytree_dataclass
class Rong(Law):
    """Rong, Dong & Yu (2013), Chem. Eng. Sci. 99:44: Di Felice's form (superficial slip) with an
    exponent that depends on the voidage, from lattice-Boltzmann packed beds:

        F = 1/2 rho C_D pi r^2 |U| U eps^-chi,   U = eps (u - v),   Re = 2 rho r |U| / mu,
        C_D = (E + F / sqrt(Re))^2,
        chi = A (1 + eps) - (B - C eps) eps^2 exp(-(D - log10 Re)^2 / 2),

    A ... F = ``rong_a`` ... ``rong_f`` (published 2.65, 5.3, 3.5, 1.5, 0.63, 4.8). Like Di Felice's,
    the drag without the pressure-gradient force (as Lethe applies it beside -V grad p).
    """

    rong_a: jax.Array = 2.65
    rong_b: jax.Array = 5.3
    rong_c: jax.Array = 3.5
    rong_d: jax.Array = 1.5
    rong_e: jax.Array = 0.63
    rong_f: jax.Array = 4.8

    def chi(self, re, eps):
        """chi = A (1 + eps) - (B - C eps) eps^2 exp(-(D - log10 Re)^2 / 2); A (1 + eps) as Re -> 0."""
        return self.rong_a * (1.0 + eps) - (self.rong_b - self.rong_c * eps) * eps**2 * _log_gaussian(re, self.rong_d)

    def coefficient(self, slip, eps, radius, rho, mu):
        speed = safe_norm(slip) * eps
        re = reynolds(speed, radius, rho, mu)
        coeff = _voidage_function_coefficient(speed, eps, self.chi(re, eps), self.rong_e, self.rong_f, radius, rho, mu)
        return coeff * eps  # F = coeff U, U = eps (u - v)


def constants(name: str) -> Tuple[str, ...]:
    """The constants of the law ``name`` in ``LAWS`` (its traced fields, also its ``drag.*`` keys)."""
    return tuple(f.name for f in dataclasses.fields(LAWS[name]) if f.name != "slip")
