"""Building configuration dataclasses from plain dicts (YAML), rejecting unknown keys.

Every stage configures itself with a dataclass of documented defaults; a YAML file maps onto it
key by key. Nested dataclass fields take nested dicts. A key the dataclass does not define is a
user mistake (usually a typo) and raises :class:`ConfigError` naming the key and where it was.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, TypeVar

from nr_reloc.errors import NrRelocError

T = TypeVar("T")


class ConfigError(NrRelocError, ValueError):
    """A configuration dict or file holds an unknown key or a value of the wrong kind."""


def config_from_dict(cls: type[T], data: dict[str, Any] | None, where: str = "config") -> T:
    """Build dataclass ``cls`` from ``data``; missing keys keep their defaults.

    Args:
        cls: a dataclass type whose fields may themselves be dataclasses (nested dicts).
        data: mapping of field name to value, or None for all defaults.
        where: name of the source shown in error messages (e.g. ``"relocalizer.yaml: ransac"``).
    Raises:
        ConfigError: for unknown keys or a non-mapping where a mapping is expected.
    """
    if data is None:
        return cls()
    if isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping of {cls.__name__} options, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {', '.join(map(repr, unknown))} for {cls.__name__}; "
            f"valid keys: {', '.join(sorted(fields))}"
        )
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        ftype = hints.get(name)
        if isinstance(ftype, type) and dataclasses.is_dataclass(ftype):
            kwargs[name] = config_from_dict(ftype, value, f"{where}.{name}")
        elif isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: invalid {cls.__name__}: {e}") from None


def config_to_dict(config: Any) -> dict[str, Any]:
    """Plain dict (JSON/YAML-able) of a configuration dataclass, tuples as lists."""

    def conv(v: Any) -> Any:
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return v

    return conv(dataclasses.asdict(config))


def yaml_error_line(e: Exception) -> str:
    """A YAML parser error as one line ("line 3, column 7: expected ',' or ']'"), not PyYAML's multi-line text."""
    mark = getattr(e, "problem_mark", None)
    problem = getattr(e, "problem", None) or str(e).splitlines()[0]
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    return f"{where}{problem}"


def config_from_yaml(cls: type[T], path, what: str = "config") -> T:
    """Build dataclass ``cls`` from a YAML file (see :func:`config_from_dict`).

    Raises:
        ConfigError: the file is missing, not valid YAML, or holds unknown keys.
    """
    from pathlib import Path

    import yaml

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what} {p} does not exist")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"{what} {p} is not valid YAML: {yaml_error_line(e)}") from None
    return config_from_dict(cls, data or {}, str(p))
