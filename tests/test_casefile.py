"""Case files: ``cfddem show CASE`` prints every key as TOML, ``cfddem run FILE.toml`` runs it."""

import json

import pytest

import cfddem_jax as cd
from cfddem_jax import casefile, cli, config


def test_every_key_has_a_comment_with_its_unit_and_allowed_values():
    for key in config.keys():
        k = config.SCHEMA[key]
        assert casefile.comment(key).startswith(k.doc) and casefile.comment(key).endswith(": " + k.allowed), key
        assert (f"[{k.unit}]" in casefile.comment(key)) == (k.unit != "-"), key


def test_the_configuration_names_the_laws_the_physics_has():
    from cfddem_jax import dem, drag

    assert set(config.DRAG_LAWS) == set(drag.LAWS) and set(config.CONTACT_MODELS) == set(dem.LAWS)


@pytest.mark.parametrize("case", cd.cases.names())
def test_show_round_trips_every_case(case, tmp_path, capsys):
    assert cli.main(["show", case]) == 0
    text = capsys.readouterr().out
    for key in config.keys():  # every key is there, set or commented out
        name = key.split(".")[-1]
        assert f"\n{name} = " in text or f"\n# {name} = " in text, key
    path = tmp_path / f"{case}.toml"
    path.write_text(text)
    assert casefile.read_toml(path) == cd.cases.get(case)


@pytest.mark.parametrize("text,line,key", [
    ('[fluid]\nrho = 1000.0\nmuu = 0.01\n', 3, "fluid.muu"),
    ('name = "x"\n\n[partciles]\ncount = 3\n', 4, "partciles.count"),
    ('gravty = [0, 0, -9.81]\n', 1, "gravty"),
])
def test_unknown_keys_name_the_line(tmp_path, text, line, key):
    path = tmp_path / "case.toml"
    path.write_text(text)
    with pytest.raises(cd.ConfigError, match=rf"^{path}, line {line}: {key} = "):
        casefile.read_toml(path)


def test_bad_values_and_files_are_named(tmp_path):
    path = tmp_path / "case.toml"
    path.write_text("[fluid]\nmu = -1.0\n")
    with pytest.raises(cd.ConfigError, match=r"^fluid\.mu = -1\.0: must be a finite number > 0"):
        casefile.read_toml(path)
    path.write_text("[fluid\nmu = 1\n")
    with pytest.raises(cd.ConfigError, match=r"not valid TOML"):
        casefile.read_toml(path)


def test_run_a_case_file_with_overrides(tmp_path, capsys):
    assert cli.main(["show", "single-sphere", "--set", "fluid.mu=0.01"]) == 0
    path = tmp_path / "sphere.toml"
    path.write_text(capsys.readouterr().out)
    out = tmp_path / "sphere.h5"
    code = cli.main(["run", str(path), "--set", "time.t_end=0.02", "--out", str(out), "--json", "--quiet"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads(captured.out.strip().splitlines()[-1])
    assert summary["case"] == "single-sphere" and "terminal_velocity" in summary  # the case's own summary
    from cfddem_jax.output import read_config

    cfg = read_config(str(out))
    assert cfg.fluid.mu == 0.01 and cfg.time.t_end == 0.02
    code = cli.main(["run", str(tmp_path / "missing.toml"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and err.strip().endswith("missing.toml: cannot read the case file: No such file or directory"), err
