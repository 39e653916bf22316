"""Hands: the :class:`Hand` protocol, its implementations and the registry.

``get_hand("shadow")`` (or ``"allegro"``, ``"mano"``, a path to an MJCF / URDF / MANO ``.pkl``)
returns a :class:`Hand`; stage code asks the protocol, never the type.
"""

from fbi_data.hands.base import PALM_GROUP, Hand, Kinematics, LinkGeometry
from fbi_data.hands.mjcf import MjcfHand
from fbi_data.hands.registry import get_hand, list_hands, register_hand

__all__ = ["PALM_GROUP", "Hand", "Kinematics", "LinkGeometry", "MjcfHand", "get_hand", "list_hands", "register_hand"]
