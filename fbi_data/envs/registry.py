"""Registry of the toolkit's environments: ``make_env(name, **options)``."""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym


def _inhand(task: str) -> Callable[..., gym.Env]:
    def make(**options) -> gym.Env:
        from fbi_data.envs.inhand import InHandConfig, InHandEnv

        return InHandEnv(InHandConfig(task=task, **options))

    return make


def _adroit(task: str) -> Callable[..., gym.Env]:
    def make(**options) -> gym.Env:
        from fbi_data.envs.adroit import AdroitConfig, AdroitEnv

        return AdroitEnv(AdroitConfig(task=task, **options))

    return make


ENVS: dict[str, Callable[..., gym.Env]] = {
    "inhand-reorient": _inhand("reorient"),
    "inhand-push": _inhand("push"),
    "adroit-door": _adroit("door"),
    "adroit-hammer": _adroit("hammer"),
    "adroit-pen": _adroit("pen"),
}


def list_envs() -> list[str]:
    return list(ENVS)


def make_env(name: str, **options) -> gym.Env:
    """A fresh environment; ``options`` are fields of its config dataclass
    (:class:`~fbi_data.envs.inhand.InHandConfig` or :class:`~fbi_data.envs.adroit.AdroitConfig`)."""
    if name not in ENVS:
        raise KeyError(f"unknown environment {name!r}; known: {', '.join(ENVS)}")
    try:
        return ENVS[name](**options)
    except TypeError as exc:  # an option that is not a config field
        raise ValueError(f"environment {name!r}: bad options {sorted(options)}: {exc}") from None
