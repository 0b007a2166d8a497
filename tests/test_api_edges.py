"""The Python API's and the data files' edges: each wrong input is refused with a message naming
what is wrong, instead of a traceback from deep inside or a silently different run."""

import numpy as np
import pytest

import cfddem_jax as cd
from cfddem_jax import calibration as cal, case_calibration as cc, cli

SPHERE = "single-sphere"


def test_numpy_and_jax_scalars_are_numbers_and_stay_plain():
    import jax.numpy as jnp

    for value in (np.float32(0.02), np.float64(0.02), jnp.array(0.02)):
        cfg = cd.with_updates(cd.cases.get(SPHERE), {"fluid.mu": value})
        assert type(cfg.fluid.mu) is float and cfg.fluid.mu == pytest.approx(0.02, rel=1e-6)
        hash(cfg)  # a configuration stays hashable (its static part is a compile key)


def test_a_key_that_is_not_text_is_named():
    with pytest.raises(cd.ConfigError, match=r"^1 = 2: a key is a dotted name as text"):
        cd.with_updates(cd.cases.get(SPHERE), {1: 2})


@pytest.mark.parametrize("key,value", [("particles.positions", ((0.04, 0.04),)),
                                       ("particles.velocities", ((0.0, 0.0),))])
def test_positions_and_velocities_need_three_components(key, value):
    with pytest.raises(cd.ConfigError, match=rf"^{key} = 'entry 0: .*': must be 3 finite numbers"):
        cd.with_updates(cd.cases.get(SPHERE), {key: value})


def test_a_constant_float32_cannot_hold_is_refused_unless_float64():
    with pytest.raises(cd.ConfigError, match=r"^fluid.mu = 1e-300: float32 cannot hold it .*precision = float64"):
        cd.with_updates(cd.cases.get(SPHERE), {"fluid.mu": 1e-300})
    assert cd.with_updates(cd.cases.get(SPHERE), {"fluid.mu": 1e-300, "precision": "float64"}).fluid.mu == 1e-300


def test_a_state_of_another_configuration_is_refused_by_name():
    sphere = cd.cases.get(SPHERE)
    cloud_state, _ = cd.init(cd.with_updates(cd.cases.get("small-cloud"), {"particles.count": 20}))
    _, params = cd.init(sphere)
    with pytest.raises(ValueError, match=r"the state's fluid grid \(8, 8, 16\) is not this step's \(2, 2, 8\)"):
        cd.rollout(cd.make_step(sphere), cloud_state, params, n_steps=2, save_every=1)


def test_a_data_file_that_names_a_column_twice_is_refused(tmp_path):
    path = tmp_path / "twice.csv"
    path.write_text("voidage,voidage,settling_velocity,radius,rho_p,rho_f,mu\n"
                    "0.6,0.7,0.0395,0.0005,2500,1000,0.001\n")
    with pytest.raises(cal.DataError, match="voidage.*named twice in the header"):
        cal.read_csv(str(path))


@pytest.mark.parametrize("fit,runs,words", [
    ("fluid.mu", [cc.Run(sets=(), measured=(("terminal_velocity", 0.07),))], "fit = 'fluid.mu': a list of keys"),
    (["fluid.mu"], [], "runs = \\(\\): no runs to fit"),
    (["fluid.mu"], [{"terminal_velocity": 0.07}], "each run must be a cfddem_jax.case_calibration.Run"),
])
def test_calibrate_refuses_what_it_cannot_fit(fit, runs, words):
    with pytest.raises(cd.ConfigError, match=words):
        cd.calibrate(SPHERE, fit, runs)


def test_a_tcp_port_out_of_range_is_refused(capsys):
    code = cli.main(["dem-serve", "--bind", "tcp://127.0.0.1:99999"])
    err = capsys.readouterr().err
    assert code == 1 and err.strip() == "cfddem: error: tcp://127.0.0.1:99999: port 99999 is not in 1..65535"


def test_a_float64_neighbour_list_prints_no_warning_of_jax_md():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", FutureWarning)
        cfg = cd.with_updates(cd.cases.get("small-cloud"), {"particles.count": 20, "precision": "float64"})
        state, _ = cd.init(cfg)
        assert state.position.dtype == np.float64
