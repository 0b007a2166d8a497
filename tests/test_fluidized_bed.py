"""The fluidized bed against references from outside the code: the bed's weight (a momentum
balance), Ergun (1952) for the fixed bed, Wen & Yu (1966) for the minimum fluidization velocity."""

import json
import math

import numpy as np
import pytest

import cfddem_jax as cd
from cfddem_jax import cli, correlations
from cfddem_jax.config import ConfigError
from cfddem_jax.lab import fluidized_bed as sweeps
from cfddem_jax.lab.runs import run_case

G = 9.81


def ergun_gradient(u, eps, d, rho, mu):
    # Ergun (1952), Chem. Eng. Prog. 48, 89: -dp/dz = 150 mu (1-e)^2 U/(e^3 d^2) + 1.75 rho (1-e) U^2/(e^3 d)
    return 150 * mu * (1 - eps) ** 2 * u / (eps**3 * d**2) + 1.75 * rho * (1 - eps) * u**2 / (eps**3 * d)


def test_wen_yu_by_hand():
    # d = 2 mm glass in water: Ar = 8e-9 * 1000 * 1500 * 9.81 / 1e-6 = 117,720;
    # Re_mf = sqrt(33.7^2 + 0.0408 Ar) - 33.7 = 43.36; U_mf = Re_mf mu / (rho d) = 0.02168 m/s.
    ar = 8e-9 * 1000 * 1500 * 9.81 / 1e-6
    assert correlations.archimedes_number(2e-3, 2500.0, 1000.0, 1e-3) == pytest.approx(ar, rel=1e-12)
    re = math.sqrt(33.7**2 + 0.0408 * ar) - 33.7
    assert re == pytest.approx(43.36, abs=0.01)
    assert correlations.wen_yu_minimum_fluidization_velocity(2e-3, 2500.0, 1000.0, 1e-3) == pytest.approx(re * 1e-3 / 2.0,
                                                                                                 rel=1e-12)


def test_terminal_velocity_balances_the_schiller_naumann_drag_and_meets_stokes():
    d, rho_p, rho_f, mu = 2e-3, 2500.0, 1000.0, 1e-3
    u = correlations.terminal_velocity(correlations.schiller_naumann_cd, d, rho_p, rho_f, mu)
    re = rho_f * u * d / mu
    cd_ = 24 / re * (1 + 0.15 * re**0.687)
    # Drag = buoyant weight: C_D rho u^2/2 pi d^2/4 = pi d^3/6 (rho_p - rho_f) g.
    assert cd_ * rho_f * u**2 / 2 * math.pi * d**2 / 4 == pytest.approx(math.pi * d**3 / 6 * (rho_p - rho_f) * G,
                                                                       rel=1e-9)
    assert 0.25 < u < 0.29 and 400 < re < 600  # 2 mm glass beads in water settle at about 0.27 m/s
    # At Re << 1 Schiller-Naumann is Stokes (15% of Re^0.687 apart).
    small = correlations.terminal_velocity(correlations.schiller_naumann_cd, 2e-5, rho_p, rho_f, mu)
    stokes = (rho_p - rho_f) * G * (2e-5) ** 2 / (18 * mu)
    assert small == pytest.approx(stokes, rel=0.01)


def test_richardson_zaki_and_ergun_minimum_fluidization():
    d, rho_p, rho_f, mu = 2e-3, 2500.0, 1000.0, 1e-3
    eps, n, u_t, re_t = correlations.richardson_zaki(0.05, d, rho_p, rho_f, mu)
    assert (5.1 - n) / (n - 2.7) == pytest.approx(0.1 * re_t**0.9, rel=1e-9)  # Garside & Al-Dibouni (1977)
    assert 0.05 / u_t == pytest.approx(eps**n, rel=1e-9)
    for voidage in (0.38, 0.42, 0.5):
        u = correlations.ergun_minimum_fluidization_velocity(voidage, d, rho_p, rho_f, mu)
        assert ergun_gradient(u, voidage, d, rho_f, mu) == pytest.approx((1 - voidage) * (rho_p - rho_f) * G,
                                                                         rel=1e-9)


def test_case_configuration():
    cfg = cd.cases.get("fluidized-bed")
    d = cfg.domain
    assert (d.z_lo, d.z_hi) == ("inlet", "outlet") and d.periodic[:2] == (True, True)
    assert cfg.drag.law == "gidaspow" and cfg.gravity == (0.0, 0.0, -G)
    assert d.inlet_velocity == pytest.approx(2 * correlations.wen_yu_minimum_fluidization_velocity(2e-3, 2500, 1000, 1e-3))
    assert min(d.spacing) >= 3 * 2 * cfg.particles.radius * (1 - 1e-9)  # cells of three diameters
    assert cfg.save_every * 10 <= cfg.n_steps // 2  # ten frames or more in the averaged second half
    walled = cd.cases.get("fluidized-bed", {"sides": "wall", "velocity": 0.03, "rho_p": 4000.0})
    assert not any(walled.domain.periodic) and walled.domain.inlet_velocity == 0.03
    with pytest.raises(ConfigError, match=r"^fluidized_bed\.rho_p .*must exceed"):
        cd.cases.get("fluidized-bed", {"rho_p": 900.0})
    with pytest.raises(ConfigError, match=r"^fluidized_bed\.sides"):
        cd.cases.get("fluidized-bed", {"sides": "slip"})


# The default bed fixed and fluidized (weight, Ergun, U_mf, expansion) is judged on the quick
# validation sweep's runs, 0.3 to 3 U_mf (tests/test_validation.py): one set of runs for both.


def test_other_materials_carry_their_weight():
    # Light spheres in a dense, more viscous liquid (rho_p / rho_f = 1.25, mu = 2 mPa s): the
    # balance holds as well (measured 0.997 of the weight).
    s = sweeps.sweep([2.0], rho_p=1500.0, rho_f=1200.0, mu=2e-3)[0]
    assert s["velocity_ratio"] == pytest.approx(2.0)
    assert s["pressure_drop"] == pytest.approx(s["bed_weight_pressure"], rel=0.02)


def test_run_from_the_command_line(tmp_path, capsys):
    code = cli.main(["run", "fluidized-bed", "--out", str(tmp_path / "bed.h5"), "--quiet", "--json",
                     "--t-end", "0.2", "--set", "fluidized_bed.velocity_ratio=0.5"])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0
    for key in ("superficial_velocity", "pressure_drop", "bed_weight_pressure", "bed_height", "voidage",
                "ergun_pressure_drop", "wen_yu_minimum_fluidization_velocity", "richardson_zaki_voidage"):
        assert isinstance(summary[key], float) and np.isfinite(summary[key]), key
    assert summary["velocity_ratio"] == pytest.approx(0.5)


def test_fluidized_bed_in_model_b_carries_its_weight():
    # Above U_mf the whole column's momentum balance makes the pressure drop the bed's buoyant
    # weight over the cross-section whatever the formulation (no closure in it), and the bed
    # expands to the voidage where the drag holds a uniform bed, the same in A and B.
    cfg = cd.with_updates(cd.cases.get("fluidized-bed", {"velocity_ratio": 2.0}), {"coupling.formulation": "B"})
    _, _, s = run_case(cfg)
    assert s["pressure_drop"] == pytest.approx(s["bed_weight_pressure"], rel=0.02)
    assert s["inlet_wall_load_fraction"] < 0.01
    assert s["voidage"] == pytest.approx(s["force_balance_voidage"], abs=0.02)


def test_resting_liquid_bed_is_stable_in_model_b():
    # Below U_mf the bed rests on the inlet wall. Model A with the pressure kick diverges here (the
    # kick feeds the projection's answer back into the bottom layer within the step; the case turns
    # it off); model B has no kick and its exchange is exact, and the drop follows Ergun at the
    # measured voidage (Gidaspow is Ergun below eps = 0.8; measured 3% below, the bed's smeared
    # surface included, as in model A). The bed is packed by 0.1 s and model A diverges by then:
    # 0.6 s is enough.
    cfg = cd.with_updates(cd.cases.get("fluidized-bed", {"velocity_ratio": 0.5}),
                          {"coupling.formulation": "B", "coupling.pressure_kick": True, "time.t_end": 0.6})
    _, _, s = run_case(cfg)
    assert s["inlet_wall_load_fraction"] > 0.5
    assert s["pressure_drop"] == pytest.approx(s["ergun_pressure_drop"], rel=0.05)
