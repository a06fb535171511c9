"""Typed configs from YAML files and `key=value` overrides, for curate and train alike.

A config is a tree of dataclasses with typed fields (bool, int, float, str, `Literal[...]` choices,
lists, tuples, mappings, optional values, nested dataclasses). `build(cls, values)` makes one from
nested plain values, taking the defaults for missing keys and checking every key and type;
`read_yaml_mapping` reads a file, `apply_overrides` sets `a.b.c=value` overrides (values parsed as
YAML) and `deep_merge` layers mappings. Every mistake is one `ConfigError` line naming the key
(`config key search.d_max: expected a number, got str 'far'`, `config key data.oversize: must be one
of crop, skip, got 'drop'`) or the file.

A component's dataclass validates its own values in `__post_init__` with `check(condition, field,
message, error)`; `build` prefixes the section's path to the field (`config key optim.matrix_lr: ...`)
and keeps the error's class. Each package has its own subclass of `ConfigError` (curate's
`CurateConfigError` is also a `CurationError`, train's `TrainConfigError`); `errors_as(cls)` turns
the others into it at the package's boundary. This module imports nothing of the project, and yaml
only when it parses text.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import types
import typing
from pathlib import Path
from typing import Any, Literal


class ConfigError(ValueError):
    """A configuration file, override or value that cannot be used; the message names the key."""


def check(condition: bool, key: str, message: str, error: type[ConfigError] = ConfigError) -> None:
    """Raise `error("config key KEY: MESSAGE")` unless `condition` (a dataclass's `__post_init__`
    check of its field KEY; `build` puts the section's path in front)."""
    if not condition:
        raise error(f"config key {key}: {message}")


def check_choices(instance, error: type[ConfigError] = ConfigError) -> None:
    """Check that every `Literal[...]` field of dataclass `instance` holds one of its choices.

    `build` checks values as it reads them; this covers instances made in code (call it from
    `__post_init__`)."""
    for name, choices, optional in _literal_fields(type(instance)):
        value = getattr(instance, name)
        if not (optional and value is None) and not _is_choice(value, choices):
            raise error(f"config key {name}: {_not_a_choice(choices, value)}")


@contextlib.contextmanager
def errors_as(error: type[ConfigError]):
    """Inside, a `ConfigError` that is not an `error` is raised again as one, with the same message."""
    try:
        yield
    except ConfigError as raised:
        if isinstance(raised, error):
            raise
        raise error(str(raised)) from None


def plain(value):
    """Plain YAML/JSON values: tuples as lists, mappings and lists copied."""
    if isinstance(value, dict):
        return {key: plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(item) for item in value]
    return value


# --------------------------------------------------------------------------------------------------
# Building dataclasses from nested dicts, with the key path in every error


def build(cls, values, path: str = ""):
    """An instance of dataclass `cls` from nested plain values; missing keys take the defaults."""
    if not isinstance(values, dict):
        raise ConfigError(f"config key {path or '<root>'}: expected a mapping, got {_describe(values)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in values:
        if key not in fields:
            raise ConfigError(f"config key {_join(path, key)}: unknown; known keys here: {', '.join(fields)}")
    kwargs = {key: _convert(hints[key], value, _join(path, key)) for key, value in values.items()}
    missing = [name for name, f in fields.items() if name not in kwargs
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError(f"config key {_join(path, missing[0])}: required")
    try:
        return cls(**kwargs)
    except ConfigError as error:  # raised by `check` with the field's own name: prefix the section
        message = str(error).removeprefix("config key ")
        raise type(error)(f"config key {_join(path, message)}") from None
    except ValueError as error:  # a dataclass's own validation that names no key
        raise ConfigError(f"config key {path or '<root>'}: {error}") from None


def _convert(hint, value, path: str):
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _convert(inner, value, path)
    if origin is Literal:
        if not _is_choice(value, args):
            raise ConfigError(f"config key {path}: {_not_a_choice(args, value)}")
        return value
    if dataclasses.is_dataclass(hint):
        return build(hint, value, path)
    if origin is list:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key {path}: expected a list, got {_describe(value)}")
        return [_convert(args[0], item, f"{path}[{i}]") for i, item in enumerate(value)]
    if origin is tuple:
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            raise ConfigError(f"config key {path}: expected a list of {len(args)} values, got {_describe(value)}")
        return tuple(_convert(arg, item, f"{path}[{i}]") for i, (arg, item) in enumerate(zip(args, value)))
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"config key {path}: expected a mapping, got {_describe(value)}")
        return dict(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key {path}: expected true or false, got {_describe(value)}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key {path}: expected an integer, got {_describe(value)}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config key {path}: expected a number, got {_describe(value)}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key {path}: expected a string, got {_describe(value)}")
        return value
    if hint is Any:
        return value
    raise TypeError(f"config key {path}: unsupported field type {hint!r}")  # a bug in the dataclasses above


def _is_choice(value, choices: tuple) -> bool:
    # By type as well: YAML's `1` is no `true`, and `True == 1` in Python.
    return any(type(value) is type(choice) and value == choice for choice in choices)


def _not_a_choice(choices: tuple, value) -> str:
    return f"must be one of {', '.join(map(str, choices))}, got {value!r}"


@functools.cache
def _literal_fields(cls) -> tuple[tuple[str, tuple, bool], ...]:
    """(name, choices, None allowed) of the `Literal[...]` and `Literal[...] | None` fields of `cls`."""
    found = []
    for name, hint in typing.get_type_hints(cls).items():
        args = typing.get_args(hint)
        optional = typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args
        if optional:
            (hint,) = [a for a in args if a is not type(None)]
        if typing.get_origin(hint) is Literal:
            found.append((name, typing.get_args(hint), optional))
    return tuple(found)


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _describe(value) -> str:
    return "null" if value is None else f"{type(value).__name__} {value!r}"


# --------------------------------------------------------------------------------------------------
# Files and overrides


_LOADER = None


def load_yaml(text: str):
    """YAML with the 1.2 booleans and floats: only true/false are booleans, so `deskew.mode=off` or `mode: on`
    stay the strings a config means, and `optim.matrix_lr=5e-4` is a number (PyYAML alone follows YAML 1.1,
    where on/off/yes/no are booleans and 5e-4 is a string)."""
    global _LOADER
    import re

    import yaml

    if _LOADER is None:
        bool_tag = "tag:yaml.org,2002:bool"

        class Loader(yaml.SafeLoader):
            pass

        Loader.yaml_implicit_resolvers = {first: [(tag, rx) for tag, rx in resolvers if tag != bool_tag]
                                          for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}
        Loader.add_implicit_resolver(bool_tag, re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"), list("tTfF"))
        # YAML 1.2 floats such as 5e-4 and 1.5e3, which YAML 1.1 reads as strings (integers still match first).
        Loader.add_implicit_resolver("tag:yaml.org,2002:float",
                                     re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?$"),
                                     list("-+0123456789."))
        _LOADER = Loader
    return yaml.load(text, Loader=_LOADER)


def parse_override(text: str) -> tuple[list[str], Any]:
    """`a.b.c=value` -> (["a", "b", "c"], YAML-parsed value)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"override {text!r}: expected key=value, e.g. a.b=1")
    parts = key.strip().split(".")
    if any(not part for part in parts):
        raise ConfigError(f"override {text!r}: empty part in the key {key!r}")
    import yaml

    try:
        value = load_yaml(raw) if raw.strip() else None
    except yaml.YAMLError as error:
        raise ConfigError(f"config key {key.strip()}: value {raw!r} is not valid YAML ({_first_line(error)})") from None
    return parts, value


def apply_overrides(values: dict, overrides: list[str]) -> dict:
    """A copy of nested `values` with each `a.b=v` override set (intermediate mappings are created)."""
    values = _plain_copy(values)
    for text in overrides:
        parts, value = parse_override(text)
        node = values
        for depth, part in enumerate(parts[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"config key {'.'.join(parts[:depth + 1])}: is a value, cannot set "
                                  f"{'.'.join(parts)} inside it")
            node = child
        node[parts[-1]] = value
    return values


def _plain_copy(values: dict) -> dict:
    return {key: _plain_copy(item) if isinstance(item, dict) else item for key, item in values.items()}


def read_yaml_mapping(path: str | Path) -> dict:
    """The mapping a YAML config file holds ({} for an empty file)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise ConfigError(f"config file {path}: cannot read it ({error.strerror})") from None
    import yaml

    try:
        values = load_yaml(text)
    except yaml.YAMLError as error:
        raise ConfigError(f"config file {path}: not valid YAML ({_first_line(error)})") from None
    if values is None:
        return {}
    if not isinstance(values, dict):
        raise ConfigError(f"config file {path}: expected a mapping at the top level, got {type(values).__name__}")
    return values


def deep_merge(base: dict, extra: dict) -> dict:
    """`base` with `extra` laid over it: mappings merged key by key, anything else replaced."""
    out = dict(base)
    for key, value in extra.items():
        out[key] = deep_merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def _first_line(error: Exception) -> str:
    return " ".join(str(error).split())
