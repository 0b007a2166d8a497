"""One declaration per configuration key (``config.SCHEMA``): validate's per-key checks, the traced
constants' ranges, the case file's comments and the reference all follow it."""

import dataclasses
import math

import pytest

import cfddem_jax as cd
from cfddem_jax import calibration, casefile, config, dem, drag, simulation
from cfddem_jax.config import SCHEMA, ConfigError, Range


def test_every_key_is_declared_once_with_a_doc():
    assert list(SCHEMA) == config.keys()
    for name, k in SCHEMA.items():
        assert k.doc and k.unit and k.allowed, name
        assert k.default == config.get(cd.Config(), name), name


def test_a_field_without_a_declaration_is_refused():
    @dataclasses.dataclass(frozen=True)
    class Section:
        rate: float = 1.0

    with pytest.raises(TypeError, match=r"Section\.rate is declared without config\.key"):
        config.schema(Section)


def test_the_traced_keys_are_the_params():
    traced = set()
    for law in drag.LAWS:
        for model in dem.LAWS:
            cfg = dataclasses.replace(cd.Config(), drag=config.DragConfig(law=law),
                                      contact=config.ContactConfig(model=model))
            traced |= set(simulation.param_keys(simulation.params_of(cfg)))
    assert traced == {k for k, s in SCHEMA.items() if s.traced} == set(config.PHYSICAL)


@pytest.mark.parametrize("law", drag.LAWS)
def test_every_drag_law_constant_is_a_declared_key(law):
    # A new law's constants need their declaration in DragConfig; its default is the law's own.
    for f in dataclasses.fields(drag.LAWS[law]):
        k = SCHEMA[f"drag.{f.name}"]
        assert k.default == f.default, f.name
        assert k.traced == (f.name in drag.constants(law)), f.name
    assert config.DRAG_LAWS == tuple(drag.LAWS)


def _outside(k: config.Key):
    """A value just outside ``k``'s range: below it where it has a lower end."""
    r = k.range
    if math.isfinite(r.lo):
        return r.lo if r.lo_open else r.lo - 1
    return r.hi if r.hi_open else r.hi + 1


@pytest.mark.parametrize("name", [n for n, k in SCHEMA.items() if k.range is not None])
def test_every_declared_range_is_checked(name):
    k = SCHEMA[name]
    integer = config._kind(k.type)[2 if not k.scalar else 1] is int
    bad = _outside(k)
    bad = int(bad) if integer else float(bad)
    value = bad if k.scalar else tuple([bad] * (len(k.default) if k.default else 2))
    section, _, field = name.rpartition(".")
    cfg = cd.Config()
    cfg = dataclasses.replace(cfg, **({field: value} if not section else
                                      {section: dataclasses.replace(getattr(cfg, section), **{field: value})}))
    with pytest.raises(ConfigError) as err:
        config.validate(cfg)
    assert str(err.value).startswith(f"{name} = ") and err.value.allowed.endswith(k.range.rule(integer)), err.value


@pytest.mark.parametrize("name", [n for n, k in SCHEMA.items() if k.choices])
def test_every_declared_choice_is_checked(name):
    with pytest.raises(ConfigError, match=rf"^{name} = 'nonsense': must be one of {', '.join(SCHEMA[name].choices)}$"):
        cd.with_updates(cd.Config(), {name: "nonsense"})


def test_the_texts_are_the_schemas():
    toml = casefile.to_toml(cd.Config()).splitlines()
    reference = casefile.reference_markdown()
    for name, k in SCHEMA.items():
        field = name.rpartition(".")[2]
        assert any(line.startswith((f"{field} = ", f"# {field} = ")) and line.endswith(f"# {casefile.comment(name)}"
                   + (" (not set)" if k.default is None else "")) for line in toml), name
        assert k.doc in casefile.comment(name) and k.allowed in casefile.comment(name)
        doc, allowed = (text.replace("|", "\\|") for text in (k.doc, k.allowed))
        assert f"| `{name}` | {doc} | `{k.default!r}` | {k.unit} | {allowed} |" in reference, name


def test_changing_one_range_changes_the_check_the_comment_and_the_reference(monkeypatch):
    cfg = cd.cases.get("single-sphere")
    before_toml, before_reference = casefile.to_toml(cfg), casefile.reference_markdown()
    assert "[0, 100]" in casefile.comment("drag.b")
    cd.with_updates(cfg, {"drag.b": "3.0"})
    monkeypatch.setitem(SCHEMA, "drag.b", dataclasses.replace(SCHEMA["drag.b"], range=Range(0.0, 2.0)))

    with pytest.raises(ConfigError, match=r"^drag\.b = 3\.0: must be in \[0\.0, 2\.0\]$"):
        cd.with_updates(cfg, {"drag.b": "3.0"})
    params = simulation.params_of(cfg)
    with pytest.raises(ConfigError, match=r"^drag\.b = 3\.0: must be in \[0\.0, 2\.0\]$"):
        simulation.with_params(params, {"drag.b": 3.0})
    assert config.PHYSICAL["drag.b"] == config.physical_range("drag.b") == Range(0.0, 2.0)
    assert calibration.bounds(["drag.b"])[1].tolist() == [2.0]

    toml, reference = casefile.to_toml(cfg), casefile.reference_markdown()
    changed = [(a, b) for a, b in zip(before_toml.splitlines(), toml.splitlines()) if a != b]
    line = f"b = {cfg.drag.b!r}  # {SCHEMA['drag.b'].doc}: "
    assert changed == [(line + "[0, 100]", line + "[0, 2]")]
    changed = [(a, b) for a, b in zip(before_reference.splitlines(), reference.splitlines()) if a != b]
    assert len(changed) == 1 and changed[0][0].startswith("| `drag.b` |") and changed[0][1].endswith("| [0, 2] |")


def test_the_error_keeps_naming_the_key_and_the_range():
    for updates, message in [
        ({"fluid.mu": "-1"}, "fluid.mu = -1.0: must be a finite number > 0 Pa s (at most 1e8)"),
        ({"contact.poisson": "0.5"}, "contact.poisson = 0.5: must be in (-1.0, 0.5)"),
        ({"coupling.substeps": "0"}, "coupling.substeps = 0: must be an integer >= 1"),
        ({"domain.cells": "(1, 8, 16)"}, "domain.cells = (1, 8, 16): each must be an integer >= 2"),
        ({"domain.size": "(0.4, 0.4)"}, "domain.size = (0.4, 0.4): must be a tuple of 3 numbers"),
        ({"gravity": "(0, 0, -2000)"}, "gravity = (0, 0, -2000): each must be in [-1000.0, 1000.0]"),
        ({"particles.radii": "(-0.001,)"}, "particles.radii = (-0.001,): each must be a finite number > 0 m"),
        ({"particles.fixed": "maybe"}, "particles.fixed = 'maybe': must be true or false"),
    ]:
        with pytest.raises(ConfigError) as err:
            cd.with_updates(cd.Config(), updates)
        assert str(err.value) == message
