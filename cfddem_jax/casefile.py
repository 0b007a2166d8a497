"""Case files: a configuration as TOML, every key with its doc, unit and allowed values.

``cfddem show CASE`` prints :func:`to_toml` of a built-in case; ``cfddem run FILE.toml`` reads
one with :func:`read_toml` (the standard library's ``tomllib``; the ``tomli`` backport on Python
< 3.11). Unknown or misspelled keys are errors naming the key and its line. The comments, like
docs/config-reference.md (:func:`reference_markdown`), are generated from ``config.SCHEMA``, the
keys as the configuration's dataclasses declare them.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
from typing import Optional

from . import cases, config
from .config import Config, ConfigError, keys, with_updates


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def comment(key: str) -> str:
    """The case file's comment on dotted ``key``: ``doc [unit]: allowed values``."""
    k = config.SCHEMA[key]
    return f"{k.doc}{f' [{k.unit}]' if k.unit != '-' else ''}: {k.allowed}"


def _line(name: str, key: str, value, unused: str = "") -> str:
    if value is None:
        return f"# {name} =  # {comment(key)} (not set)"
    if unused:
        return f"# {name} = {_toml_value(value)}  # {comment(key)} (not used: {unused})"
    return f"{name} = {_toml_value(value)}  # {comment(key)}"


def _unused(cfg: Config, key: str) -> str:
    """Why ``key`` has no effect in ``cfg`` ('' where it has): written commented out, so that the
    file does not seem to set what it does not."""
    p = cfg.particles
    if key == "particles.radius" and p.radius_range is not None and p.positions is None:
        return "particles.radius_range is set"
    if key == "particles.count" and p.positions is None and p.packing in ("bcc", "relaxed"):
        return f"the {p.packing} packing fills particles.region at particles.solid_fraction"
    return ""


def to_toml(cfg: Config, case: Optional[str] = None, case_parameters: Optional[dict] = None,
            overrides=frozenset()) -> str:
    """``cfg`` as a case file: every key, with its doc, unit and allowed values as comments; keys
    that are not set (None) or have no effect are commented out.

    With ``case`` (a built-in case with parameters of its own, ``case_parameters`` their values),
    the file holds those in the case's section and every other key commented out: reading it
    builds the case from its parameters, as ``--set NAMESPACE.KEY`` does (the box, the stiffness
    and dt follow them), and a key uncommented overrides what the case builds; the keys in
    ``overrides`` (those ``cfddem show --set`` gave) are written uncommented.
    """
    namespace = cases.namespace(case) if case is not None else ""
    out = [f"# cfddem case file ({cfg.name}): cfddem run FILE.toml [--set KEY=VALUE ...]", "# SI units.", ""]
    if namespace:
        values = {**cases.parameters(case), **(case_parameters or {})}
        out += [f"# {case} is built from its own parameters, [{namespace}] below; the other sections show what",
                "# it builds from them, commented out: uncomment a key to override what the case builds.", "",
                f'name = "{cfg.name}"', "", f"[{namespace}]"]
        out += [f"# {k} =  # case parameter (not set: follows from the others)" if v is None else
                f"{k} = {_toml_value(v)}  # case parameter" for k, v in values.items()]
    sections = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            sections.append(f.name)
        elif not namespace:
            out.append(_line(f.name, f.name, value))
        elif f.name != "name":
            line = _line(f.name, f.name, value)
            out.append(line if f.name in overrides or line.startswith("#") else "# " + line)
    for sec in sections:
        out += ["", f"[{sec}]"]
        section = getattr(cfg, sec)
        for g in dataclasses.fields(section):
            key, value = f"{sec}.{g.name}", getattr(section, g.name)
            line = _line(g.name, key, value, _unused(cfg, key))
            out.append(line if not namespace or line.startswith("#") or key in overrides else "# " + line)
    return "\n".join(out) + "\n"


def _tuples(value):
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


def _line_of(text: str, section: str, name: str) -> int:
    """The line number of ``name = ...`` inside ``[section]`` ('' for the top level), else 0."""
    current = ""
    for number, line in enumerate(text.splitlines(), 1):
        stripped = line.strip()
        header = re.match(r"^\[\s*([^\]]+?)\s*\]", stripped)
        if header:
            current = header.group(1)
        elif current == section and re.match(rf"^{re.escape(name)}\s*=", stripped):
            return number
    return 0


class CaseFileError(ConfigError):
    """A case file that cannot be read at all; the message is ``FILE: what is wrong``."""

    def __init__(self, path: str, problem: str):
        ValueError.__init__(self, f"{path}: {problem}")
        self.key, self.value, self.allowed = path, None, problem


def read_toml(path) -> Config:
    """The validated configuration of a case file; keys it leaves out keep ``Config()``'s defaults.

    Raises ConfigError for an unknown key (naming the file, line and key), a malformed file or a
    value out of range (naming the key).
    """
    try:
        import tomllib
    except ModuleNotFoundError:  # Python < 3.11
        import tomli as tomllib

    path = str(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
        text = raw.decode("utf-8")
        data = tomllib.loads(text)
    except OSError as err:
        raise CaseFileError(path, f"cannot read the case file: {err.strerror}") from None
    except UnicodeDecodeError:
        raise CaseFileError(path, "not a text file (a TOML case file was expected)") from None
    except tomllib.TOMLDecodeError as err:
        raise CaseFileError(path, f"not valid TOML: {err}") from None
    if not data:
        raise CaseFileError(path, "no keys in it (cfddem show CASE > FILE writes a complete case file)")
    known = set(keys())
    updates = {}
    base, case = Config(), None
    for name, value in data.items():
        if isinstance(value, dict) and cases.cases_of_namespace(name):
            if case is not None:
                raise CaseFileError(path, f"[{name}] and [{cases.namespace(case)}]: the parameters of two cases")
            candidates = cases.cases_of_namespace(name)
            named = data.get("name")
            case = named if named in candidates else candidates[0] if len(candidates) == 1 else None
            if case is None:
                raise ConfigError(f"{path}, line {_line_of(text, '', 'name')}: name", named,
                                  f"[{name}] holds the parameters of {' or '.join(candidates)}: name one of them")
            params, _ = cases.split_parameters(case, [(f"{name}.{k}", _tuples(v)) for k, v in value.items()])
            base = cases.get(case, params)
            continue
        if isinstance(value, dict):
            for sub, v in value.items():
                key = f"{name}.{sub}"
                if key not in known:
                    line = _line_of(text, name, sub)
                    raise ConfigError(f"{path}, line {line}: {key}", v, "unknown key; known keys in this section: "
                                      + ", ".join(k for k in keys() if k.startswith(name + ".")) if any(
                                          k.startswith(name + ".") for k in known) else "unknown section")
                updates[key] = _tuples(v)
        elif name in known:
            updates[name] = _tuples(value)
        else:
            raise ConfigError(f"{path}, line {_line_of(text, '', name)}: {name}", value, "unknown key")
    if "particles.radius" in updates and "particles.radius_range" in updates:
        raise ConfigError(f"{path}, line {_line_of(text, 'particles', 'radius')}: particles.radius",
                          updates["particles.radius"], "not used while particles.radius_range is set (spheres of "
                          "several radii): keep one of the two")
    if case is not None and updates.get("name", cases.get(case).name) != cases.get(case).name:
        raise ConfigError(f"{path}, line {_line_of(text, '', 'name')}: name", updates["name"],
                          f"the file builds {case} from its [{cases.namespace(case)}] section: name it {case!r}")
    return with_updates(base, updates)


def reference_markdown() -> str:
    """The configuration reference (docs/config-reference.md), generated from ``config.SCHEMA``."""
    def cell(text):
        return text.replace("|", r"\|")  # a bare | would split the table's cell

    def row(name):
        k = config.SCHEMA[name]
        return f"| `{name}` | {cell(k.doc)} | `{k.default!r}` | {k.unit} | {cell(k.allowed)} |"

    lines = ["# Configuration reference", "",
             "Generated from the declarations in `cfddem_jax/config.py` (`config.SCHEMA`) by",
             "`cfddem reference > docs/config-reference.md`; a test fails when this file and the declarations",
             "disagree. Every key can be set with `cfddem run --set KEY=VALUE`,",
             "`cfddem_jax.with_updates(cfg, {KEY: VALUE})` or in a case file (`cfddem show CASE > my.toml`,",
             "then `cfddem run my.toml`). SI units.", ""]
    cfg = Config()
    head = ["| key | meaning | default | unit | allowed |", "| --- | --- | --- | --- | --- |"]
    top = [f.name for f in dataclasses.fields(cfg) if not dataclasses.is_dataclass(getattr(cfg, f.name))]
    lines += ["## Top level", "", *head, *(row(name) for name in top)]
    for f in dataclasses.fields(cfg):
        section = getattr(cfg, f.name)
        if not dataclasses.is_dataclass(section):
            continue
        doc = inspect.cleandoc(type(section).__doc__ or "")
        lines += ["", f"## `{f.name}`", "", doc, "", *head]
        lines += [row(f"{f.name}.{g.name}") for g in dataclasses.fields(section)]
    return "\n".join(lines) + "\n"
