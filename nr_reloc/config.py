"""One way to declare, check and load a configuration: the :class:`Config` base and :func:`option`.

Every stage configures itself with a dataclass of documented defaults. Each field is declared with
:func:`option`: its default, a one-line description and the rule it must obey (a range, a set of
choices or a predicate). :class:`Config` checks every field on construction against its type hint
and its rule, then calls the class's :meth:`Config.validate` hook for rules that tie several fields
together, so a bad value fails where the config is built (a YAML typo fails before any work, not
hours into training). A YAML file maps onto a config key by key (:meth:`Config.from_yaml`); nested
config fields take nested mappings; a key the dataclass does not define is a user mistake (usually a
typo) and raises :class:`ConfigError` naming the key and the valid ones.

This is our own small base rather than pydantic: pydantic is not among our dependencies, brings a
compiled core, and our configs stay plain dataclasses used with ``dataclasses.replace`` / ``asdict``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import types
import typing
from pathlib import Path
from typing import Any, Callable, ClassVar, TypeVar

from nr_reloc.errors import NrRelocError

C = TypeVar("C", bound="Config")

_MISSING = dataclasses.MISSING


class ConfigError(NrRelocError, ValueError):
    """A configuration dict or file holds an unknown key or a value of the wrong kind."""


class _FieldError(ConfigError):
    """A field value breaks its type or rule; ``path`` is the dotted key from the config checked."""

    def __init__(self, owner: str, path: str, rule: str, value: Any):
        self.owner, self.path, self.rule, self.value = owner, path, rule, value
        super().__init__(f"{owner}.{path} must be {rule}, got {value!r}")

    def within(self, owner: str, name: str) -> "_FieldError":
        """The same error seen from the config ``owner`` whose field ``name`` holds the config checked."""
        return _FieldError(owner, f"{name}.{self.path}", self.rule, self.value)


def yaml_error_line(e: Exception) -> str:
    """A YAML parser error as one line ("line 3, column 7: expected ',' or ']'"), not PyYAML's multi-line text."""
    mark = getattr(e, "problem_mark", None)
    problem = getattr(e, "problem", None) or str(e).splitlines()[0]
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    return f"{where}{problem}"


def option(default: Any = _MISSING, description: str = "", *, ge: float | None = None, gt: float | None = None,
           le: float | None = None, lt: float | None = None, choices: typing.Iterable[Any] | None = None,
           check: tuple[Callable[[Any], bool], str] | None = None, default_factory: Any = _MISSING) -> Any:
    """A config dataclass field: ``dataclasses.field`` with its description and rule in the metadata.

    Args:
        default: the default value (or give ``default_factory`` for a mutable or nested default).
        description: one line saying what the field is, its unit, and what special values mean.
        ge / gt / le / lt: bounds of a number (of every item of a tuple field).
        choices: the allowed values (of every item of a tuple field).
        check: ``(predicate, "what it must be")`` on the whole value, for rules bounds cannot say.
    """
    if not description:
        raise TypeError("option() needs a description")
    meta = {"description": description, "ge": ge, "gt": gt, "le": le, "lt": lt,
            "choices": tuple(choices) if choices is not None else None, "check": check}
    if default_factory is not _MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _bounds_rule(meta: typing.Mapping[str, Any]) -> str | None:
    lo = (meta.get("ge"), "[") if meta.get("ge") is not None else (meta.get("gt"), "(")
    hi = (meta.get("le"), "]") if meta.get("le") is not None else (meta.get("lt"), ")")
    if lo[0] is not None and hi[0] is not None:
        return f"in {lo[1]}{lo[0]}, {hi[0]}{hi[1]}"
    if lo[0] is not None:
        return f"{'>=' if lo[1] == '[' else '>'} {lo[0]}"
    if hi[0] is not None:
        return f"{'<=' if hi[1] == ']' else '<'} {hi[0]}"
    return None


def _in_bounds(v: Any, meta: typing.Mapping[str, Any]) -> bool:
    return ((meta.get("ge") is None or v >= meta["ge"]) and (meta.get("gt") is None or v > meta["gt"])
            and (meta.get("le") is None or v <= meta["le"]) and (meta.get("lt") is None or v < meta["lt"]))


def _optional_args(kind: Any) -> tuple[Any, ...] | None:
    """The non-None members of a union hint, or None when ``kind`` is not a union."""
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        return tuple(a for a in typing.get_args(kind) if a is not type(None))
    return None


def _type_problem(value: Any, kind: Any) -> str | None:
    """What ``value`` must be to have type ``kind`` (a hint), or None when it has it."""
    if kind is Any:
        return None
    members = _optional_args(kind)
    if members is not None:
        if value is None and len(members) < len(typing.get_args(kind)):
            return None
        problems = [_type_problem(value, m) for m in members]
        if all(problems):
            return " or ".join(problems) + (" or null" if len(members) < len(typing.get_args(kind)) else "")
        return None
    origin = typing.get_origin(kind) or kind
    if kind is bool:
        return None if isinstance(value, bool) else "true or false"
    if kind is int:
        return None if isinstance(value, numbers.Integral) and not isinstance(value, bool) else "an integer"
    if kind is float:
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
        return None if ok else "a finite number"
    if kind is str:
        return None if isinstance(value, str) else "a string"
    if origin is tuple:
        return None if isinstance(value, tuple) else "a list"
    if origin is dict:
        if not isinstance(value, dict):
            return "a mapping"
        args = typing.get_args(kind)
        if args and any(_type_problem(k, args[0]) or _type_problem(v, args[1]) for k, v in value.items()):
            return f"a mapping of {getattr(args[0], '__name__', args[0])} to {getattr(args[1], '__name__', args[1])}"
        return None
    if isinstance(kind, type):
        return None if isinstance(value, kind) else f"a {kind.__name__}"
    return None


def _tuple_items(kind: Any) -> tuple[Any, ...] | None:
    """For a tuple hint (or an Optional one), the hint of every item: ``(X, Ellipsis)`` for
    ``tuple[X, ...]``, ``(X, Y)`` for ``tuple[X, Y]``, ``(Any, Ellipsis)`` for a bare tuple; None otherwise."""
    members = _optional_args(kind)
    kind = members[0] if members and len(members) == 1 else kind
    if typing.get_origin(kind) is not tuple and kind is not tuple:
        return None
    return typing.get_args(kind) or (Any, Ellipsis)


class Config:
    """Base of the configuration dataclasses: field checks on construction, dict / YAML loading.

    A subclass is a ``@dataclass`` whose fields are declared with :func:`option`. On construction
    every field is checked against its type hint (int; float, ints accepted, finite; bool, which is
    not an int; str; ``tuple[...]``, lists becoming tuples; Optional; dict; a nested Config) and
    its bounds, choices and check; then :meth:`validate` runs the class's cross-field rules.
    """

    #: what the config is called in error messages of :meth:`from_dict` / :meth:`from_yaml`
    config_name: ClassVar[str] = "config"

    def __post_init__(self) -> None:
        self._check_fields()
        self.validate()

    def validate(self) -> None:
        """Rules that tie several fields together (override; raise ConfigError). Runs after the field checks."""

    def _check_fields(self) -> None:
        owner = type(self).__name__
        hints = _hints(type(self))
        for f in dataclasses.fields(self):
            kind = hints.get(f.name, Any)
            value = getattr(self, f.name)
            items = _tuple_items(kind)
            if items is not None and isinstance(value, list):
                value = tuple(value)
                object.__setattr__(self, f.name, value)  # frozen configs too
            problem = _type_problem(value, kind)
            if problem:
                raise _FieldError(owner, f.name, problem, value)
            if isinstance(value, Config):
                try:
                    value._check_fields()
                    value.validate()
                except _FieldError as e:
                    raise e.within(owner, f.name) from None
                continue
            if value is None:
                continue
            if items is not None:
                variadic = len(items) == 2 and items[1] is Ellipsis
                if not variadic and len(value) != len(items):
                    raise _FieldError(owner, f.name, f"a list of {len(items)} values", value)
                for i, item in enumerate(value):
                    problem = _type_problem(item, items[0] if variadic else items[i])
                    if problem:
                        raise _FieldError(owner, f"{f.name}[{i}]", problem, item)
                    _check_rule(owner, f"{f.name}[{i}]", item, f.metadata, with_check=False)
                _check_rule(owner, f.name, value, f.metadata, with_bounds=False)
            else:
                _check_rule(owner, f.name, value, f.metadata)

    @classmethod
    def from_dict(cls: type[C], data: dict[str, Any] | None, where: str | None = None) -> C:
        """Build from a plain (YAML) mapping; missing keys keep their defaults.

        Args:
            data: mapping of field name to value (nested mappings for nested configs), None for all defaults.
            where: name of the source shown in error messages (default :attr:`config_name`).
        Raises:
            ConfigError: for unknown keys, a non-mapping where a mapping is expected, or a bad value.
        """
        return _from_dict(cls, data, cls.config_name if where is None else where, "")

    @classmethod
    def from_yaml(cls: type[C], path: str | Path) -> C:
        """Build from a YAML file (see :meth:`from_dict`).

        Raises:
            ConfigError: the file is missing, not valid YAML, or holds unknown keys or bad values.
        """
        import yaml

        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"{cls.config_name} {p} does not exist")
        try:
            data = yaml.safe_load(p.read_text())
        except yaml.YAMLError as e:
            raise ConfigError(f"{cls.config_name} {p} is not valid YAML: {yaml_error_line(e)}") from None
        return _from_dict(cls, data or {}, str(p), "")

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON/YAML-able) of the config, nested configs as dicts, tuples as lists."""

        def conv(v: Any) -> Any:
            if isinstance(v, (tuple, list)):
                return [conv(x) for x in v]
            if isinstance(v, dict):
                return {k: conv(x) for k, x in v.items()}
            return v

        return conv(dataclasses.asdict(self))


def _hints(cls: type) -> dict[str, Any]:
    hints = _HINTS.get(cls)
    if hints is None:
        hints = _HINTS[cls] = typing.get_type_hints(cls)
    return hints


_HINTS: dict[type, dict[str, Any]] = {}


def _check_rule(owner: str, path: str, value: Any, meta: typing.Mapping[str, Any], *,
                with_bounds: bool = True, with_check: bool = True) -> None:
    """Bounds, choices and check of one value (a field's, or an item of a tuple field)."""
    if with_bounds:
        rule = _bounds_rule(meta)
        if rule is not None and not _in_bounds(value, meta):
            raise _FieldError(owner, path, rule, value)
        if meta.get("choices") is not None and value not in meta["choices"]:
            raise _FieldError(owner, path, f"one of {', '.join(map(repr, meta['choices']))}", value)
    if with_check and meta.get("check") is not None:
        predicate, what = meta["check"]
        if not predicate(value):
            raise _FieldError(owner, path, what, value)


def _from_dict(cls: type[C], data: Any, where: str, keys: str) -> C:
    """``cls`` from ``data``; ``keys`` is the dotted key of ``data`` within the source (``""`` at its top)."""
    if data is None:
        return cls()
    if isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        what = f"'{keys}' must be" if keys else "expected"
        raise ConfigError(f"{where}: {what} a mapping of {cls.__name__} options, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {', '.join(repr(keys + '.' + str(k) if keys else k) for k in unknown)} "
            f"for {cls.__name__}; valid keys: {', '.join(sorted(fields))}"
        )
    hints = _hints(cls)
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        ftype = hints.get(name)
        if isinstance(ftype, type) and issubclass(ftype, Config):
            kwargs[name] = _from_dict(ftype, value, where, f"{keys}.{name}" if keys else name)
        elif isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    try:
        return cls(**kwargs)
    except _FieldError as e:
        path = f"{keys}.{e.path}" if keys else e.path
        raise ConfigError(f"{where}: {path} must be {e.rule}, got {e.value!r} ({e.owner}.{e.path})") from None
    except (TypeError, ValueError) as e:
        at = f" at '{keys}'" if keys else ""
        raise ConfigError(f"{where}: invalid {cls.__name__}{at}: {e}") from None
