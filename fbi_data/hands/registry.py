"""The hands the toolkit knows by name, and hands from files: ``get_hand(name_or_path) -> Hand``.

Built-in hands come from one table (:data:`BUILTIN_HANDS`: name -> ``module:factory``), imported on
first use, so no hand module imports the registry. A path names a user's hand: ``*.xml`` /
``*.mjcf`` / ``*.urdf`` (MuJoCo reads MJCF and URDF) or an official MANO ``*.pkl``.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from pathlib import Path

from fbi_data.hands.base import Hand

#: name -> "module:factory" of the hands shipped with the toolkit
BUILTIN_HANDS = {
    "shadow": "fbi_data.hands.shadow:make_shadow",
    "allegro": "fbi_data.hands.allegro:make_allegro",
    "mano": "fbi_data.hands.mano:ManoHand",
}
#: file endings of hand model files
MODEL_SUFFIXES = (".xml", ".mjcf", ".urdf", ".pkl")

_USER: dict[str, Callable[[], Hand]] = {}
_CACHE: dict[str, Hand] = {}


def register_hand(name: str, factory: Callable[[], Hand]) -> None:
    """Register a hand under ``name``; ``factory`` builds it on first use."""
    _USER[name] = factory
    _CACHE.pop(name, None)


def list_hands() -> list[str]:
    return sorted(set(BUILTIN_HANDS) | set(_USER))


def _factory(name: str) -> Callable[[], Hand]:
    if name in _USER:
        return _USER[name]
    module, attr = BUILTIN_HANDS[name].split(":")
    return getattr(importlib.import_module(module), attr)


def get_hand(name_or_path: str) -> Hand:
    """A hand by registered name, or loaded from a model file (see module docstring)."""
    key = str(name_or_path)
    if key not in BUILTIN_HANDS and key not in _USER and (os.path.sep in key or key.endswith(MODEL_SUFFIXES)):
        key = str(Path(key).resolve())  # one hand however the path is spelt
    if key in _CACHE:
        return _CACHE[key]
    if key in BUILTIN_HANDS or key in _USER:
        hand = _factory(key)()
    elif os.path.sep in key or key.endswith(MODEL_SUFFIXES):
        if key.endswith(".pkl"):
            from fbi_data.hands.mano import ManoHand

            hand = ManoHand.from_pkl(key)
        else:
            from fbi_data.hands.mjcf import hand_from_file

            hand = hand_from_file(Path(key))
    else:
        raise KeyError(f"unknown hand {key!r}; known hands: {', '.join(list_hands())} (or an MJCF / URDF / MANO .pkl path)")
    _CACHE[key] = hand
    return hand
