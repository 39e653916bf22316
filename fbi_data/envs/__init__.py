"""Gymnasium environments on the toolkit's scenes: in-hand reorientation and push on
the Shadow Hand, and the Adroit Door / Hammer / Pen tasks; see docs/pipelines.md."""

from fbi_data.envs.registry import ENVS, list_envs, make_env

__all__ = ["ENVS", "list_envs", "make_env"]
