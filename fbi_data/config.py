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
  option per chosen field, with its type, default and help from the dataclass, and build the
  config from the parsed arguments; a value the dataclass refuses is reported under the option's name.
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
    return cls(**{k: _coerce(hints[k], v, prefix + k, source) for k, v in doc.items()})


def load_config(cls: type, doc: dict[str, Any], source: str = "") -> Any:
    """The dataclass ``cls`` from a JSON-like ``doc`` (missing fields keep their defaults); ``source``
    (a file or store) prefixes every error."""
    if not isinstance(doc, dict):
        raise ValueError(f"{source + ': ' if source else ''}a {cls.__name__} must be a JSON object, got {doc!r}")
    return _build(cls, doc, "", f"{source}: " if source else "")


def apply_overrides(doc: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``section.key=value`` strings to a config document (values parsed as JSON, else text)."""
    out = json.loads(json.dumps(doc))
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects key=value, got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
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
    return "--" + field.replace("_", "-")


def add_config_arguments(parser: argparse.ArgumentParser, cls: type, names: list[str],
                         types_: dict[str, Callable[[str], Any]] | None = None,
                         helps: dict[str, str] | None = None) -> None:
    """One option per field in ``names``: ``--field-name`` (a True-by-default bool becomes
    ``--no-field-name``), typed by the annotation or ``types_[name]`` (a checking type such as
    ``positive_int``), defaulting to the dataclass default, helped by the field's docstring or ``helps``."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    defaults = {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}
    defaults |= {f.name: f.default_factory() for f in dataclasses.fields(cls) if f.default_factory is not dataclasses.MISSING}
    for name in names:
        tp, default = hints[name], defaults.get(name)
        text = (helps or {}).get(name) or docs.get(name, "")
        if tp is bool:
            if default:
                parser.add_argument(option_name("no_" + name), dest=name, action="store_false", help=text)
            else:
                parser.add_argument(option_name(name), dest=name, action="store_true", help=text)
            continue
        kwargs: dict[str, Any] = {"dest": name, "default": default}
        origin, args = typing.get_origin(tp), typing.get_args(tp)
        if origin in (typing.Union, types.UnionType):
            tp = next(a for a in args if a is not type(None))
            origin, args = typing.get_origin(tp), typing.get_args(tp)
        if origin in (tuple, list):
            kwargs["nargs"] = "+"
            tp = args[0] if args else str
        kwargs["type"] = (types_ or {}).get(name) or (tp if tp in (int, float, str) else str)
        shown = " ".join(map(str, default)) if isinstance(default, (tuple, list)) else default
        kwargs["help"] = f"{text.rstrip('.')} (default {shown})" if default not in (None, "") else text
        parser.add_argument(option_name(name), **kwargs)


_FIELD_REF = re.compile(r"\b[A-Z]\w*Config\.(\w+)")


def config_from_arguments(cls: type, args: argparse.Namespace, names: list[str], **fixed: Any) -> Any:
    """``cls`` from the options :func:`add_config_arguments` made (plus ``fixed`` fields); a value the
    dataclass refuses raises ValueError naming the option (``--episodes``, not ``RolloutConfig.episodes``)."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name in names:
        value = getattr(args, name)
        kwargs[name] = tuple(value) if typing.get_origin(hints[name]) is tuple and value is not None else value
    try:
        return cls(**kwargs, **fixed)
    except ValueError as exc:
        raise ValueError(_FIELD_REF.sub(lambda m: option_name(m.group(1)), str(exc))) from None
