"""Typed configuration dataclasses: one strict loader, and one way from their fields to a command line.

Every configuration of the toolkit (``RolloutConfig``, ``ReplayConfig``, ``VisionConfig``, the
learner's ``RunConfig`` ...) is a dataclass that holds its defaults, once, and documents each field
in the attribute docstring right below it::

    steps: int = 100
    \"\"\"Frames per episode.\"\"\"

- :func:`load_config` builds one from a JSON document (a saved config, a store's attributes, a
  ``--config`` file): unknown fields and wrong types are refused naming the source and the field
  path; lists become tuples, integers floats where the field says so; nested dataclasses recurse.
- :func:`apply_overrides` applies ``section.key=value`` strings (``fbi-learn --set``).
- :func:`add_config_arguments` / :func:`config_from_arguments` give a command one ``--field-name``
  option per chosen field (nested ones too), with its type, choices, default and help from the
  dataclass, and build the config from the parsed arguments over the defaults or a loaded base
  config; a value the dataclass refuses is reported under the option's name.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import json
import re
import textwrap
import types
import typing
from collections.abc import Callable
from typing import Any


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Field name -> its attribute docstring (the string literal right below the field), first paragraph."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
            docs[node.target.id] = " ".join(inspect.cleandoc(nxt.value.value).split("\n\n")[0].split())
    return docs


def _coerce(tp: Any, value: Any, name: str, source: str) -> Any:
    """A JSON value as the annotated field type (lists -> tuples, int -> float), else ValueError."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ValueError(f"{source}config field '{name}' must be an object")
        return _build(tp, value, name + ".", source)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{source}config field '{name}' must be a list")
        item = args[0] if args else Any
        return tuple(_coerce(item, v, name, source) for v in value)
    if origin is list:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{source}config field '{name}' must be a list")
        return [_coerce(args[0] if args else Any, v, name, source) for v in value]
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        return _coerce(next(a for a in args if a is not type(None)), value, name, source)
    if origin is typing.Literal:
        if not any(value == a and type(value) is type(a) for a in args):
            raise ValueError(f"{source}config field '{name}' must be one of {list(args)}, got {value!r}")
        return value
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if tp in (int, float, str, bool) and not (isinstance(value, tp) and not (tp is int and isinstance(value, bool))):
        raise ValueError(f"{source}config field '{name}' must be {tp.__name__}, got {value!r}")
    return value


def _build(cls: type, doc: dict[str, Any], prefix: str, source: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(doc) - set(names))
    if unknown:
        raise ValueError(f"{source}unknown config field '{prefix}{unknown[0]}' (known: {', '.join(names)})")
    values = {k: _coerce(hints[k], v, prefix + k, source) for k, v in doc.items()}
    try:
        return cls(**values)
    except ValueError as exc:  # the dataclass's own checks: name the source too
        if not source or str(exc).startswith(source):
            raise
        raise ValueError(f"{source}{exc}") from None


def load_config(cls: type, doc: dict[str, Any], source: str = "") -> Any:
    """The dataclass ``cls`` from a JSON-like ``doc`` (missing fields keep their defaults); ``source``
    (a file or store) prefixes every error."""
    if not isinstance(doc, dict):
        raise ValueError(f"{source + ': ' if source else ''}a {cls.__name__} must be a JSON object, got {doc!r}")
    return _build(cls, doc, "", f"{source}: " if source else "")


def override_value(raw: str) -> Any:
    """The value of a ``key=value`` override: parsed as JSON, else the text itself."""
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def apply_overrides(doc: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``section.key=value`` strings to a config document (values: :func:`override_value`)."""
    out = json.loads(json.dumps(doc))
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects key=value, got {item!r}")
        value = override_value(raw)
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise ValueError(f"unknown config field '{key}'")
            node = node[p]
        if parts[-1] not in node:
            raise ValueError(f"unknown config field '{key}'")
        node[parts[-1]] = value
    return out


def option_name(field: str) -> str:
    """``--field-name`` of a field path (``vision.num_points`` -> ``--vision-num-points``)."""
    return "--" + field.replace("_", "-").replace(".", "-")


def _options(cls: type, options: list[str] | dict[str, str]) -> dict[str, str]:
    """Field path -> option name (a list: each field's :func:`option_name`, ``--no-...`` for a bool that
    defaults to True)."""
    if isinstance(options, dict):
        return dict(options)
    return {path: option_name(f"no_{path}" if _default(cls, path) is True else path) for path in options}


def _owner(cls: type, path: str) -> tuple[type, str]:
    """The dataclass that declares the last field of ``path``, and that field's name."""
    *sections, leaf = path.split(".")
    for section in sections:
        cls = typing.get_type_hints(cls)[section]
    return cls, leaf


_NO_DEFAULT = object()


def _default(cls: type, path: str) -> Any:
    """The default of a field path (a nested field's from its section's default), or ``_NO_DEFAULT``."""
    head, _, rest = path.partition(".")
    f = {f.name: f for f in dataclasses.fields(cls)}[head]
    value = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
    if value is dataclasses.MISSING:
        return _NO_DEFAULT
    return _default(type(value), rest) if rest else value


def add_config_arguments(parser: argparse.ArgumentParser | argparse._ActionsContainer, cls: type,
                         options: list[str] | dict[str, str],
                         types_: dict[str, Callable[[str], Any]] | None = None,
                         helps: dict[str, str] | None = None) -> None:
    """One option per field path in ``options`` (``vision.num_points``: a field of a section, one level down):
    ``--field-name`` or the name ``options`` maps it to; a bool that defaults to True becomes
    ``--no-field-name`` (or the mapped name) and sets it False. Typed by the annotation (a ``Literal``
    gives the choices, a tuple several values) or ``types_[path]`` (a checking type such as
    ``positive_int``); helped by the field's docstring (or ``helps[path]``) and its default.

    The defaults stay in the dataclass: an option not given is absent from the parsed namespace
    (``argparse.SUPPRESS``), so :func:`config_from_arguments` keeps the dataclass's (or a base config's)
    value. A field without a default is a required option."""
    for path, flag in _options(cls, options).items():
        owner, name = _owner(cls, path)
        tp, default = typing.get_type_hints(owner)[name], _default(cls, path)
        text = ((helps or {}).get(path) or field_docs(owner).get(name, "")).replace("``", "")
        common: dict[str, Any] = {"dest": path, "default": argparse.SUPPRESS}
        if tp is bool:
            parser.add_argument(flag, action="store_false" if default is True else "store_true", help=text, **common)
            continue
        origin, args = typing.get_origin(tp), typing.get_args(tp)
        if origin in (typing.Union, types.UnionType):
            tp = next(a for a in args if a is not type(None))
            origin, args = typing.get_origin(tp), typing.get_args(tp)
        if origin in (tuple, list):
            common["nargs"] = "+"
            tp = args[0] if args else str
        if typing.get_origin(tp) is typing.Literal:
            common["choices"] = typing.get_args(tp)
            tp = type(common["choices"][0])
        common["type"] = (types_ or {}).get(path) or (tp if tp in (int, float, str) else str)
        if "choices" not in common:
            common["metavar"] = flag.lstrip("-").replace("-", "_").upper()
        if default is _NO_DEFAULT:
            common["required"] = True
        elif default not in (None, ""):
            shown = " ".join(map(str, default)) if isinstance(default, (tuple, list)) else default
            text = f"{text.rstrip('.')} (default {shown})"
        parser.add_argument(flag, help=text, **common)


def config_from_arguments(cls: type, args: argparse.Namespace, options: list[str] | dict[str, str],
                          base: Any = None, **fixed: Any) -> Any:
    """``cls`` from the options :func:`add_config_arguments` made: the fields given on the command line,
    ``fixed`` fields, and every other from ``base`` (a ``cls``, such as a loaded ``--config`` file) or the
    dataclass defaults. A value the dataclass refuses raises ValueError naming the option (``--episodes``,
    not ``RolloutConfig.episodes``)."""
    flags = _options(cls, options)
    top: dict[str, Any] = {}
    sections: dict[str, dict[str, Any]] = {}
    for path in flags:
        if not hasattr(args, path):
            continue
        owner, name = _owner(cls, path)
        value = getattr(args, path)
        if typing.get_origin(typing.get_type_hints(owner)[name]) is tuple and value is not None:
            value = tuple(value)
        section, _, leaf = path.rpartition(".")
        (sections.setdefault(section, {}) if section else top)[leaf] = value
    by_field = {(_owner(cls, path)[0].__name__, _owner(cls, path)[1]): flag for path, flag in flags.items()}
    try:
        for section, values in sections.items():
            current = getattr(base, section) if base is not None else _default(cls, section)
            top[section] = dataclasses.replace(current, **values)
        top.update(fixed)
        return dataclasses.replace(base, **top) if base is not None else cls(**top)
    except ValueError as exc:  # "Owner.field ..." -> "--option ...", for the classes of the options given
        owners = "|".join(sorted({owner for owner, _ in by_field} | {cls.__name__}))
        text = re.sub(rf"\b({owners})\.(\w+)", lambda m: by_field.get((m.group(1), m.group(2)), option_name(m.group(2))),
                      str(exc))
        raise ValueError(text) from None
