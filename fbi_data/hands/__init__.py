"""Hand registry: MuJoCo models of the hands the toolkit replays.

``get_hand("shadow")`` returns a :class:`HandModel`; a path to an MJCF file is
accepted too. ``allegro`` and ``mano`` register themselves here as well.
"""

from fbi_data.hands.registry import HandModel, LinkGeometry, get_hand, list_hands, register_hand

__all__ = ["HandModel", "LinkGeometry", "get_hand", "list_hands", "register_hand"]
