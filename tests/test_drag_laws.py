"""The lattice-Boltzmann drag laws (Beetstra, Koch & Hill, Rong): each against its published formula,
written out again here, and against published reference values; finite-difference gradients with
respect to every constant, finite gradients at zero slip, a coupled run and a calibration (float64)."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cfddem_jax as cd
from calibrate import cli as calibrate_cli
from cfddem_jax import calibration as cal, drag, exchange, simulation

RHO, MU, R = 1000.0, 1e-3, 1e-3  # water, a 2 mm sphere
D = 2 * R
LAWS = {"beetstra": drag.Beetstra, "koch_hill": drag.KochHill, "rong": drag.Rong}


def _slip_for(re, eps):
    """The slip speed |u - v| (m/s) at which the superficial Reynolds number eps rho |u - v| d / mu is ``re``."""
    return re * MU / (eps * RHO * D)


def _force(law, speed, eps, direction=(0.3, -0.4, np.sqrt(0.75))):
    """The law's force (N, 3-vector) on one sphere at slip ``speed`` along ``direction``."""
    slip = jnp.asarray(speed * np.asarray(direction))[None]
    return np.asarray(law(slip, jnp.asarray([eps]), jnp.asarray([R]), RHO, MU))[0]


# ---------------------------------------------------------------------------
# the published formulas, written out independently (plain Python); Re superficial, on the diameter


def beetstra_reference(phi, re):
    # Beetstra, van der Hoef & Kuipers (2007), AIChE J. 53:489: F / (3 pi mu d eps |u - v|), the drag
    # without the pressure-gradient force.
    eps = 1 - phi
    stokes = 10 * phi / eps**2 + eps**2 * (1 + 1.5 * math.sqrt(phi))
    if re == 0:
        return stokes
    return stokes + 0.413 * re / (24 * eps**2) * (1 / eps + 3 * phi * eps + 8.4 * re**-0.343) / (
        1 + 10 ** (3 * phi) * re ** (-(1 + 4 * phi) / 2))


def koch_hill_reference(phi, re):
    # Koch & Hill (2001), Annu. Rev. Fluid Mech. 33:619 (Hill, Koch & Ladd 2001, J. Fluid Mech. 448):
    # the whole fluid force on a sphere over 3 pi mu d eps |u - v|, pressure-gradient part included.
    eps = 1 - phi
    if phi < 0.4:
        phi_log_phi = phi * math.log(phi) if phi > 0 else 0.0  # its limit at phi = 0
        f0 = (1 + 3 * math.sqrt(phi / 2) + 135 / 64 * phi_log_phi + 16.14 * phi) / (
            1 + 0.681 * phi - 8.48 * phi**2 + 8.16 * phi**3)
    else:
        f0 = 10 * phi / eps**3
    f3 = 0.0673 + 0.212 * phi + 0.0232 / eps**5
    return f0 + 0.5 * f3 * re


def rong_reference_force(slip, eps):
    # Rong, Dong & Yu (2013), Chem. Eng. Sci. 99:44: F = 1/8 C_D rho pi d^2 eps^2 |u - v| (u - v) eps^-chi,
    # C_D = (0.63 + 4.8 / sqrt(Re))^2, chi = 2.65 (eps + 1) - (5.3 - 3.5 eps) eps^2 exp(-(1.5 - log10 Re)^2 / 2).
    speed = float(np.linalg.norm(slip))
    re = eps * RHO * speed * D / MU
    c_d = (0.63 + 4.8 / math.sqrt(re)) ** 2
    chi = 2.65 * (eps + 1) - (5.3 - 3.5 * eps) * eps**2 * math.exp(-((1.5 - math.log10(re)) ** 2) / 2)
    return 0.125 * c_d * RHO * math.pi * D**2 * eps**2 * speed * slip * eps ** (-chi)


POINTS = [(phi, re) for phi in (0.0, 0.05, 0.2, 0.45, 0.6) for re in (0.01, 3.0, 100.0, 800.0)]


@pytest.mark.parametrize("phi,re", POINTS)
def test_lattice_boltzmann_laws_match_their_published_formulas(phi, re):
    # float64 round-off: the same formula computed two ways, to 1e-12 relative.
    eps = 1 - phi
    speed = _slip_for(re, eps)
    direction = np.array([0.3, -0.4, np.sqrt(0.75)])
    stokes = 3 * math.pi * MU * D * eps * speed * direction  # the superficial Stokes drag
    np.testing.assert_allclose(_force(drag.Beetstra(), speed, eps), beetstra_reference(phi, re) * stokes,
                               rtol=1e-12)
    # Koch & Hill's F counts the pressure-gradient force; the drag beside -V grad p is eps F.
    np.testing.assert_allclose(_force(drag.KochHill(), speed, eps), eps * koch_hill_reference(phi, re) * stokes,
                               rtol=1e-12)
    np.testing.assert_allclose(_force(drag.Rong(), speed, eps), rong_reference_force(speed * direction, eps),
                               rtol=1e-12)


def test_constants_are_the_published_ones_and_the_configuration_defaults():
    published = {"beetstra": (10.0, 1.5, 0.413), "koch_hill": (10.0, 0.0673, 0.212, 0.0232),
                 "rong": (2.65, 5.3, 3.5, 1.5, 0.63, 4.8)}
    for name, values in published.items():
        names = drag.constants(name)
        assert tuple(getattr(LAWS[name](), k) for k in names) == values
        assert tuple(getattr(cd.Config().drag, k) for k in names) == values  # drag.<name> keys
        assert all(k.startswith(name + "_") for k in names)


# ---------------------------------------------------------------------------
# published values


def _bed_pressure_gradient(law, eps, superficial_velocity):
    """-dp/dx (Pa/m) of a uniform fixed bed of the law's spheres: the fluid's balance in this code's
    model A, eps (-dp/dx) = n F_drag, with n = (1 - eps) / V spheres per volume."""
    n = (1 - eps) / (4 / 3 * math.pi * R**3)
    return n * np.linalg.norm(_force(law, superficial_velocity / eps, eps)) / eps


def _carman_kozeny(eps, superficial_velocity):
    # Carman (1937), Trans. Inst. Chem. Eng. 15:150: -dp/dx = 180 mu U (1 - eps)^2 / (d^2 eps^3).
    return 180 * MU * superficial_velocity * (1 - eps) ** 2 / (D**2 * eps**3)


def test_beetstra_published_limits():
    # Stokes (1851): an isolated sphere at Re -> 0 feels 3 pi mu d |u - v| (to round-off).
    tiny = _slip_for(1e-9, 1.0)
    assert np.linalg.norm(_force(drag.Beetstra(), tiny, 1.0)) == pytest.approx(3 * math.pi * MU * D * tiny, rel=1e-7)
    # Carman-Kozeny's packed bed, which van der Hoef et al. (2005) found their Stokes-flow arrays to
    # follow at high solid fraction: at eps = 0.4, Re = 1e-6 the law's pressure drop is within 1.5%
    # (10 phi / eps^2 is Carman's 180 / 18; the dilute term adds 0.9%). This also checks the
    # conversion to the drag beside -V grad p: taking F for the whole fluid force would be 60% off.
    u = 1e-6 * MU / (RHO * D)
    assert _bed_pressure_gradient(drag.Beetstra(), 0.4, u) == pytest.approx(_carman_kozeny(0.4, u), rel=0.015)


def test_koch_hill_published_limits():
    # Kim & Russel (1985), J. Fluid Mech. 154:269, a dilute random array in Stokes flow:
    # F = 1 + (3 / sqrt 2) phi^1/2 + (135/64) phi ln phi + 16.456 phi + O(phi^3/2), the whole force
    # over Stokes' drag on the superficial velocity. Koch & Hill's F0 follows it within 1% at phi = 0.01.
    phi, eps = 0.01, 0.99
    kim_russel = 1 + 3 / math.sqrt(2) * math.sqrt(phi) + 135 / 64 * phi * math.log(phi) + 16.456 * phi
    speed = _slip_for(1e-9, eps)
    total = np.linalg.norm(_force(drag.KochHill(), speed, eps)) / eps  # the drag is eps times the whole force
    assert total / (3 * math.pi * MU * D * eps * speed) == pytest.approx(kim_russel, rel=0.01)
    # Carman-Kozeny for phi >= 0.4 (F0 = 10 phi / eps^3 is Carman's 180 / 18): exact at Re -> 0.
    u = 1e-9 * MU / (RHO * D)
    assert _bed_pressure_gradient(drag.KochHill(), 0.4, u) == pytest.approx(_carman_kozeny(0.4, u), rel=1e-6)


def test_rong_published_limits():
    # At Re -> 0 Rong's exponent is 2.65 (1 + eps); in a packed bed (eps = 0.4) that is Di Felice's
    # (1994, Int. J. Multiphase Flow 20:153) published low-Reynolds exponent 3.7, within 0.3%.
    assert float(drag.Rong().chi(jnp.asarray(0.0), 0.4)) == pytest.approx(3.7, rel=0.003)
    # At eps = 1 the law is Dallavalle's (1948) single-sphere drag, C_D = (0.63 + 4.8 / sqrt(Re))^2.
    for re in (0.5, 20.0, 500.0):
        speed = _slip_for(re, 1.0)
        c_d = np.linalg.norm(_force(drag.Rong(), speed, 1.0)) / (0.5 * RHO * math.pi * R**2 * speed**2)
        assert c_d == pytest.approx((0.63 + 4.8 / math.sqrt(re)) ** 2, rel=1e-12)


# ---------------------------------------------------------------------------
# gradients


STATES = (np.array([[0.002, -0.001, 0.004], [0.05, 0.01, -0.03], [0.0, 0.3, 0.1]]),  # slip, m/s
          np.array([0.45, 0.7, 0.93]))  # voidage (Koch & Hill's branches both, away from phi = 0.4)


def _weighted_force(law, slip, eps):
    weights = jnp.asarray([[1.0, -0.5, 2.0], [0.3, 1.0, -1.0], [-2.0, 0.7, 1.5]])
    return jnp.sum(weights * law(slip, eps, jnp.full(3, R), RHO, MU))


@pytest.mark.parametrize("name", LAWS)
def test_gradients_match_central_differences(name):
    # d(sum w . F) with respect to every constant, the slip and the voidage, float64, against central
    # differences with a step of 1e-6 relative; agreement to 1e-6.
    law = jax.tree_util.tree_map(jnp.asarray, LAWS[name]())
    slip, eps = (jnp.asarray(x) for x in STATES)
    g_law, g_slip, g_eps = jax.grad(_weighted_force, argnums=(0, 1, 2))(law, slip, eps)

    def central(f, x, i=None):
        x = np.asarray(x, float)
        h = 1e-6 * max(abs(float(x.flat[i if i is not None else 0])), 1e-2)  # slip components can be 0
        up, down = x.copy(), x.copy()
        if i is None:
            up, down = x + h, x - h
        else:
            up.flat[i] += h
            down.flat[i] -= h
        return (float(f(jnp.asarray(up))) - float(f(jnp.asarray(down)))) / (2 * h)

    for k in drag.constants(name):
        fd = central(lambda v: _weighted_force(law.__class__(**{**vars(law), k: v}), slip, eps), getattr(law, k))
        assert float(getattr(g_law, k)) == pytest.approx(fd, rel=1e-6), k
        assert fd != 0.0, k  # every constant acts somewhere in these states
    for i in range(slip.size):
        fd = central(lambda s: _weighted_force(law, s, eps), slip, i)
        assert float(g_slip.ravel()[i]) == pytest.approx(fd, rel=1e-6, abs=1e-12), ("slip", i)
    for i in range(eps.size):
        fd = central(lambda e: _weighted_force(law, slip, e), eps, i)
        assert float(g_eps[i]) == pytest.approx(fd, rel=1e-6, abs=1e-12), ("eps", i)


@pytest.mark.parametrize("name", LAWS)
@pytest.mark.parametrize("eps", [0.4, 0.75, 1.0])
def test_value_and_gradient_are_finite_at_zero_slip(name, eps):
    # Zero slip (a particle at rest in still fluid) and eps = 1 (clear fluid) are ordinary states of a
    # run: the force and its derivatives (reverse and forward mode) must be finite, not NaN.
    def total(slip, law, e, radius, rho, mu):
        return jnp.sum(law(slip, e, radius, rho, mu))

    law = jax.tree_util.tree_map(jnp.asarray, LAWS[name]())
    args = (jnp.zeros((1, 3)), law, jnp.asarray([eps]), jnp.asarray([R]), jnp.asarray(RHO), jnp.asarray(MU))
    assert float(total(*args)) == 0.0
    grads = jax.grad(total, argnums=(0, 1, 2, 3, 4, 5))(*args)
    forward = jax.jacfwd(total, argnums=(0, 2, 3, 4, 5))(*args)
    for leaf in jax.tree_util.tree_leaves((grads, forward)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    # d F / d slip at rest is the friction coefficient at Re = 0, finite and positive.
    beta = float(law.coefficient(jnp.zeros((1, 3)), jnp.asarray([eps]), jnp.asarray([R]), RHO, MU)[0])
    assert 0.0 < beta < math.inf
    np.testing.assert_allclose(np.asarray(grads[0])[0], beta, rtol=1e-12)


# ---------------------------------------------------------------------------
# through the public API


def test_configuration_keys_ranges_and_params():
    cfg = cd.with_updates(cd.cases.get("single-sphere"), {"drag.law": "koch_hill", "drag.koch_hill_d": 0.03})
    state, params = cd.init(cfg)
    assert isinstance(params.drag, cd.KochHill) and float(params.drag.koch_hill_d) == pytest.approx(0.03)
    assert [k for k in simulation.param_keys(params) if k.startswith("drag.")] == [
        "drag.koch_hill_a", "drag.koch_hill_b", "drag.koch_hill_c", "drag.koch_hill_d"]
    assert float(cd.with_params(params, {"drag.koch_hill_a": 9.0}).drag.koch_hill_a) == 9.0
    with pytest.raises(cd.ConfigError, match=r"^drag\.a = .*not a traced constant of these params"):
        cd.with_params(params, {"drag.a": 3.0})
    with pytest.raises(cd.ConfigError, match=r"^drag\.beetstra_b = -1\.0: must be in \[0\.0, 100\.0\]"):
        cd.with_updates(cfg, {"drag.beetstra_b": -1.0})
    with pytest.raises(cd.ConfigError, match=r"^drag\.rong_e = 0\.0: must be a finite number > 0"):
        cd.with_updates(cfg, {"drag.rong_e": 0.0})


def _dallavalle_terminal_velocity(r, rho_p, rho_f, mu, g=9.81):
    # v_t = sqrt(4 g d (rho_p - rho_f) / (3 rho_f C_D)), C_D = (0.63 + 4.8 / sqrt(Re))^2 (Dallavalle 1948).
    v = 0.01
    for _ in range(500):
        c_d = (0.63 + 4.8 / math.sqrt(rho_f * v * 2 * r / mu)) ** 2
        v = math.sqrt(8 * g * r * (rho_p - rho_f) / (3 * rho_f * c_d))
    return v


# The sphere's own solid fraction in its cells (6.5e-5 of one cell, spread over several) enters
# Beetstra's and Koch & Hill's drag through their sqrt(phi) terms and slows it: measured 0.40% and 0.58%
# below the clear-fluid balance (their balance at that voidage is 0.5-1.1% and 0.8-1.5% below it);
# Rong's eps^-chi barely moves (4.9e-5, float32). Tolerances 5-6 times those.
SINGLE_SPHERE_TOLERANCE = {"beetstra": 0.02, "koch_hill": 0.03, "rong": 3e-4}


@pytest.mark.parametrize("name", LAWS)
def test_single_sphere_settles_at_the_laws_terminal_velocity(name):
    # The built-in single-sphere case (float32, Re ~ 1) with the law set like any other key: the
    # sphere reaches the law's own terminal velocity (its force balance at eps = 1); for Rong that is
    # Dallavalle's drag, solved here without the package.
    cfg = cd.with_updates(cd.cases.get("single-sphere"), {"fluid.mu": 0.073, "time.t_end": 0.3, "drag.law": name})
    state, params = cd.init(cfg)
    final, frames = cd.rollout(cd.make_step(cfg), state, params, n_steps=cfg.n_steps, save_every=cfg.n_steps)
    summary = cd.cases.summarize(cfg, final, frames)
    expected = simulation.terminal_velocity(cfg)
    assert summary["terminal_velocity"] == pytest.approx(expected, rel=SINGLE_SPHERE_TOLERANCE[name])
    # drag.law = name is the law with its default constants (the same balance, to round-off).
    assert expected == pytest.approx(exchange.settling_velocity(LAWS[name](), 1e-3, 2500.0, 1000.0, 0.073, 9.81),
                                     rel=1e-12)
    if name == "rong":
        assert expected == pytest.approx(_dallavalle_terminal_velocity(1e-3, 2500.0, 1000.0, 0.073), rel=1e-12)


# ---------------------------------------------------------------------------
# calibration


PROPS = ["--radius", "5e-4", "--rho-p", "2500", "--rho-f", "1000", "--mu", "0.02"]


def test_calibration_fits_a_beetstra_constant(tmp_path):
    # Data no box made: the Beetstra law's uniform-suspension force balance at beetstra_a = 8 (the
    # published value is 10), at two voidages, Re ~ 0.01-0.1; the coupled boxes fit it back from 10.
    data, out = tmp_path / "beetstra.csv", tmp_path / "fit.json"
    assert calibrate_cli.main(["synth", "--law", "beetstra", "--reference", "balance", "--set", "drag.beetstra_a=8",
                               "--voidage", "0.6,0.75", *PROPS, "--out", str(data)]) == 0
    assert "drag law beetstra" in data.read_text()
    assert calibrate_cli.main(["fit", "--law", "beetstra", "--data", str(data), "--fit", "beetstra_a",
                               "--spheres", "8", "--replicas", "1", "--starts", "1", "--out", str(out),
                               "--quiet"]) == 0
    result = json.loads(out.read_text())
    assert result["law"] == "beetstra" and result["fitted"] == ["beetstra_a"] and result["converged"]
    assert result["params"]["beetstra_a"] == pytest.approx(8.0, rel=0.01)
    assert {k: result["params"][k] for k in ("beetstra_b", "beetstra_c")} == dict(beetstra_b=1.5, beetstra_c=0.413)
    assert max(abs(x) for x in result["row_residuals"]) < 0.01


@pytest.mark.parametrize("args,words", [
    (["fit", "--data", "DATA", *PROPS, "--law", "beetstra", "--fit", "a"],
     "--fit = 'a': must be among beetstra_a, beetstra_b, beetstra_c (the constants of drag law beetstra)"),
    (["fit", "--data", "DATA", *PROPS, "--law", "rong", "--fit", "rong_a", "--init", "koch_hill_a=9"],
     "--init koch_hill_a = 9.0: must be among rong_a, rong_b, rong_c, rong_d, rong_e, rong_f"),
    (["fit", "--data", "DATA", *PROPS, "--law", "koch_hill"],
     "--fit: name the constants of drag law koch_hill to fit, among koch_hill_a, koch_hill_b, koch_hill_c"),
    (["fit", "--data", "DATA", *PROPS, "--law", "stokes", "--fit", "a"], "--law = 'stokes': has no constants"),
    (["fit", "--data", "DATA", *PROPS, "--law", "ergun", "--fit", "a"], "--law = 'ergun': must be one of"),
    (["synth", "--voidage", "0.7", "--law", "rong", "--set", "drag.a=3", "--out", "OUT"],
     "expected drag.K=VALUE with K among rong_a, rong_b, rong_c, rong_d, rong_e, rong_f"),
])
def test_calibration_names_the_constants_of_the_law(tmp_path, capsys, monkeypatch, args, words):
    data = tmp_path / "data.csv"
    data.write_text("voidage,settling_velocity\n0.7,0.03\n")
    args = [{"DATA": str(data), "OUT": str(tmp_path / "out.csv")}.get(a, a) for a in args]
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cal, "problem", lambda *a, **k: pytest.fail("computing started"))
    assert calibrate_cli.main(args) == 2
    err = capsys.readouterr().err
    assert words in err and len(err.strip().splitlines()) == 1, err
