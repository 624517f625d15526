"""Experiment TOML in and out: a parsed document checked key by key and resolved
(``experiment_from_dict``, ``loads_experiment``), the config as a dict (``to_dict``) and as TOML
(``to_toml``: a run's record, whose bytes every committed run's config.toml and config digest
rest on), and a copy with some keys replaced (``with_overrides``, the CLI's ``--set``).
"""

import dataclasses
import re
import tomllib
from pathlib import Path
from typing import Any

from evolve.config_checks import check_consistency
from evolve.config_keys import ConfigError, KeySpec, check_value, describe_value, suggest
from evolve.config_schema import (
    FLAT_KEYS,
    SECTIONS,
    TOP_KEYS,
    ExperimentConfig,
    OptimizerConfig,
    map_is_file,
    section_keys,
)
from evolve.optimizer_params import OPTIMIZER_PARAMS, toml_fields
from sitl.settings import dependents

RECORD_HEADER = "# Resolved mavswarm experiment config"  # first line of every run's config.toml

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def _unknown(source: str, dotted: str, key: str, candidates: tuple[str, ...]) -> ConfigError:
    """The error for an unknown key: the closest known one, else its section, else the keys."""
    guess = suggest(key, candidates)
    if guess is not None:
        hint = f"did you mean '{guess}'?"
    elif key in FLAT_KEYS and "." in FLAT_KEYS[key]:
        hint = f"it belongs in [{FLAT_KEYS[key].split('.')[0]}]"
    else:
        hint = "known keys: " + ", ".join(candidates)
    return ConfigError(f"{source}: unknown key '{dotted}' ({hint})")


def _build_section(source: str, section: str, table: Any, record: bool = False) -> Any:
    cls = SECTIONS[section]
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: '{section}' must be a table ([{section}]), got {describe_value(table)}")
    keys = section_keys(section)
    for key in table:
        if key not in keys:
            raise _unknown(source, f"{section}.{key}", key, keys)
    values = {}
    for f in dataclasses.fields(cls):
        spec = f.metadata["spec"]
        if f.name in table:
            values[f.name] = check_value(source, f"{section}.{f.name}", table[f.name], spec)
        elif record and spec.legacy is not None:
            values[f.name] = spec.legacy
    return cls(**values)


def _build_optimizer(source: str, table: Any) -> OptimizerConfig:
    """The ``[optimizer]`` table checked like every other: ``name`` required, then only that
    optimizer's keys (each checked by its ``metadata["toml"]``), absent ones at their defaults."""
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: 'optimizer' must be a table ([optimizer]), got {describe_value(table)}")
    if "name" not in table:
        raise ConfigError(f"{source}: 'optimizer.name' is required (one of {', '.join(OPTIMIZER_PARAMS)})")
    name = check_value(
        source, "optimizer.name", table["name"], KeySpec(str, "optimizer", choices=tuple(OPTIMIZER_PARAMS))
    )
    specs = {f.name: (f.default, KeySpec(**f.metadata["toml"])) for f in toml_fields(OPTIMIZER_PARAMS[name])}
    keys = ("name", *specs)
    for key in table:
        if key not in keys:
            raise _unknown(source, f"optimizer.{key}", key, keys)
    settings = tuple(
        (k, check_value(source, f"optimizer.{k}", table[k], spec) if k in table else default)
        for k, (default, spec) in specs.items()
    )
    return OptimizerConfig(name, settings)


def experiment_from_dict(
    data: dict[str, Any],
    *,
    source: str,
    default_name: str | None = None,
    record: bool = False,
    base_dir: Path | None = None,
) -> ExperimentConfig:
    """Check a parsed TOML document and resolve it; ``source`` names it in error messages and
    ``default_name`` is the name when the document has none (a file's stem). ``record``: the
    document is a run's config.toml, whose absent keys keep their legacy meaning (module docstring).
    ``base_dir``: the folder a relative ``world.map`` path is relative to (the file's)."""
    allowed = (*TOP_KEYS, *SECTIONS, "optimizer")
    for key in data:
        if key not in allowed:
            raise _unknown(source, key, key, allowed)
    name = data.get("name", default_name)
    if name is None:
        raise ConfigError(f"{source}: 'name' is required")
    name = check_value(source, "name", name, KeySpec(str, "experiment name"))
    if not _NAME_RE.match(name):
        raise ConfigError(
            f"{source}: 'name' must be letters, digits, '.', '_' or '-' (a run folder's name), got {name!r}"
        )
    description = check_value(source, "description", data.get("description", ""), KeySpec(str, "description"))
    sections = {sec: _build_section(source, sec, data.get(sec, {}), record) for sec in SECTIONS}
    optimizer = _build_optimizer(source, data["optimizer"]) if "optimizer" in data else None
    cfg = ExperimentConfig(
        name=name, description=description, **sections, base_dir=base_dir, optimizer=optimizer
    )
    check_consistency(source, cfg)
    return cfg


def loads_experiment(
    text: str,
    *,
    source: str = "<string>",
    default_name: str | None = None,
    record: bool | None = None,
    base_dir: Path | None = None,
) -> ExperimentConfig:
    """Parse and resolve experiment TOML text. ``record``: the text is a run's config.toml (absent
    keys keep their legacy meaning); None: it is one if it starts with ``RECORD_HEADER``, as every
    config.toml that ``to_toml`` wrote does. ``base_dir``: the folder of the file the text is from
    (a relative ``world.map`` path is relative to it; None: to the working directory)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    if record is None:
        record = text.startswith(RECORD_HEADER)
    return experiment_from_dict(
        data, source=source, default_name=default_name, record=record, base_dir=base_dir
    )


def to_dict(cfg: ExperimentConfig) -> dict[str, Any]:
    """The config as a TOML-shaped dict (sections as sub-dicts); unset optional keys are left out."""
    out: dict[str, Any] = {"name": cfg.name, "description": cfg.description}
    for sec in SECTIONS:
        out[sec] = {k: v for k, v in dataclasses.asdict(getattr(cfg, sec)).items() if v is not None}
    if cfg.optimizer is not None:
        out["optimizer"] = {"name": cfg.optimizer.name, **dict(cfg.optimizer.settings)}
    return out


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # shortest round-tripping form, always with '.' or an exponent
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"')
        escaped = "".join(c if (ord(c) >= 0x20 and ord(c) != 0x7F) else f"\\u{ord(c):04x}" for c in escaped)
        return f'"{escaped}"'
    raise TypeError(f"no TOML form for {value!r}")


def to_toml(cfg: ExperimentConfig, *, every_key: bool = False) -> str:
    """The resolved config as TOML with every key written (an unset evader divisor as a comment;
    a key marked ``omit_default`` only when it is not at its default, one with a ``legacy`` value
    only when it is not at that value); ``loads_experiment(to_toml(cfg)) == cfg`` (the text is a
    record). This is what a run directory saves. ``every_key``: write those keys too, under a
    header that is not a record's (``mav-gs experiments show``: the text reads back as the same
    experiment, every key explicit)."""
    header = (
        f"# Experiment {cfg.name}, resolved: every key, defaults included, as a run would use it."
        if every_key
        else f"{RECORD_HEADER}: every key written, as the run used it."
    )
    lines = [
        header,
        f"name = {_toml_value(cfg.name)}",
        f"description = {_toml_value(cfg.description)}",
    ]
    for sec, cls in SECTIONS.items():
        lines += ["", f"[{sec}]"]
        part = getattr(cfg, sec)
        for f in dataclasses.fields(cls):
            value = getattr(part, f.name)
            spec = f.metadata["spec"]
            doc = spec.doc
            if not every_key and (
                (spec.omit_default and value == f.default)
                or (spec.legacy is not None and value == spec.legacy)
            ):
                continue
            if value is None:
                lines.append(f"# {f.name} = (not set)  # {doc}")
            else:
                lines.append(f"{f.name} = {_toml_value(value)}  # {doc}")
    if cfg.optimizer is not None:  # absent for the GA: every earlier record keeps its bytes
        lines += ["", "[optimizer]", f"name = {_toml_value(cfg.optimizer.name)}"]
        docs = {f.name: f.metadata["toml"]["doc"] for f in toml_fields(OPTIMIZER_PARAMS[cfg.optimizer.name])}
        lines += [f"{k} = {_toml_value(v)}  # {docs[k]}" for k, v in cfg.optimizer.settings]
    return "\n".join(lines) + "\n"


def with_overrides(cfg: ExperimentConfig, **overrides: Any) -> ExperimentConfig:
    """A copy of ``cfg`` with some keys replaced, checked like a file. Keys are bare names
    (``generations=10``; every key name is unique across sections) or dotted ones passed as
    ``**{"budget.generations": 10}``. A value of None leaves the key as it is (so CLI flags that
    were not given can be passed straight through). Overriding ``target="fixed"`` also drops the
    evader divisor, which a fixed target does not have; overriding the fitness ``kind`` without
    ``beta_of`` gives the new kind's default beta. A relative map path given here is relative to
    the working directory (made absolute), not to the experiment file; so is one in ``world.maps``."""
    data = to_dict(cfg)
    source = f"{cfg.name} (overrides)"
    given = {k: v for k, v in overrides.items() if v is not None}
    for key, value in given.items():
        dotted = key if key in FLAT_KEYS.values() else FLAT_KEYS.get(key)
        if dotted is None:
            guess = suggest(key, list(FLAT_KEYS))
            hint = f"did you mean '{guess}'?" if guess else "known: " + ", ".join(FLAT_KEYS)
            raise ConfigError(f"{source}: unknown key '{key}' ({hint})")
        if dotted == "world.map" and isinstance(value, str) and map_is_file(value):
            value = str(Path(value).expanduser().absolute())
        if dotted == "world.maps" and isinstance(value, (list, tuple)):
            value = [
                str(Path(v).expanduser().absolute()) if isinstance(v, str) and v and map_is_file(v) else v
                for v in value
            ]
        if "." in dotted:
            sec, k = dotted.split(".")
            data[sec][k] = value
        else:
            data[dotted] = value
    if data["world"].get("target") == "fixed" and given.keys() & {"target", "world.target"}:
        for key in dependents("target"):  # the evader's keys, unless given with the fixed target
            if not given.keys() & {key, f"world.{key}"}:
                data["world"].pop(key, None)
    if given.keys() & {"kind", "fitness.kind"} and not given.keys() & {"beta_of", "fitness.beta_of"}:
        data["fitness"].pop("beta_of", None)
    return experiment_from_dict(data, source=source, base_dir=cfg.base_dir)
