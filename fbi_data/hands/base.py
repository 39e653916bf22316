"""What every hand is to the toolkit: the :class:`Hand` protocol, its link geometry and its kinematics.

Stage code (replay, layouts, vision, scenes) asks these, never a hand's type. Two families
implement them: :class:`~fbi_data.hands.mjcf.MjcfHand` (a rigid body tree from MJCF or URDF:
Shadow, Allegro, a user's file) and :class:`~fbi_data.hands.mano.ManoHand` (a skinned mesh).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch
import trimesh

#: the group of the palm (and of the links above it, forearm and wrist) in ``Hand.link_groups``
PALM_GROUP = "palm"
#: fraction of each flexion range of the readable pose (open, slightly curled) the layout tools draw
READABLE_CURL = 0.25


@dataclass
class LinkGeometry:
    """Geometry of one link (MuJoCo body, MANO joint segment), all in the link frame, metres.

    visual: the link's visual meshes merged (None when the link has none).
    collision: the link's collision geoms meshed (capsules/boxes tessellated).
    """

    name: str
    visual: trimesh.Trimesh | None
    collision: trimesh.Trimesh | None

    @property
    def surface(self) -> trimesh.Trimesh | None:
        """The mesh cameras see: visual if any, else collision."""
        return self.visual if self.visual is not None else self.collision

    @property
    def contact_surface(self) -> trimesh.Trimesh | None:
        """The surface that touches in simulation, where keypoints belong: collision if any, else visual.

        Replayed states come from MuJoCo's collision geometry; keypoints on a visual mesh that
        lies millimetres inside or outside it would miss or invent contacts."""
        return self.collision if self.collision is not None else self.visual


class Kinematics(Protocol):
    """Batched forward kinematics of one hand for one trajectory's joint columns."""

    link_names: list[str]

    def link_poses(self, hand_qpos, hand_root: np.ndarray | None = None) -> torch.Tensor:
        """(T, L, 4, 4) world transforms of ``link_names`` for ``hand_qpos (T, J)`` and the root's
        world pose ``hand_root (T, 7)`` (None: the model's own placement)."""
        ...

    def keypoints(self, layout, hand_qpos, hand_root: np.ndarray | None = None,
                  link_world: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """kp_world (T, K, 3) m and outward unit normals (T, K, 3) of ``layout``; ``link_world``:
        the link poses already computed for these frames (rigid hands reuse them)."""
        ...


@runtime_checkable
class Hand(Protocol):
    """A hand model: joints, links and their surfaces, groups, layouts and kinematics.

    joint_names / joint_limits: (J,) names and (J, 2) limits (rad or m; +-inf when unlimited).
    link_names / links: the links that carry geometry and their :class:`LinkGeometry`.
    contact_links: links that get a sparse link-wise contact reading (moved by a joint).
    link_groups: link -> group: ``PALM_GROUP`` for the palm and the links above it, else the finger.
    default_layout / default_sensor_layout: shipped layout names (None: give one, e.g. from
        ``fbi-data layout auto``).
    mjcf: the hand's MJCF (mesh paths absolute), None for a hand with no MuJoCo model.
    camera_view: (camera position, look-at point) m of the hand's own scene, or None (replay aims its cameras).
    identity: what layouts and stores record to name this hand whatever the path was spelt: the
        registry name, or ``sha256:<hex>`` of a hand loaded from a model file (its bytes).
    skinned: keypoints live on a deforming mesh (face ids + barycentric coordinates), not on rigid links;
        such a hand also gives ``faces (F, 3)``, ``vertices(q (T, J)) -> (T, V, 3)`` m and
        ``link_face_ids`` (link -> the mesh faces of its ``links[link].surface``).
    """

    name: str
    description: str
    default_layout: str | None
    default_sensor_layout: str | None

    @property
    def joint_names(self) -> list[str]: ...

    @property
    def joint_limits(self) -> np.ndarray: ...

    @property
    def link_names(self) -> list[str]: ...

    @property
    def links(self) -> dict[str, LinkGeometry]: ...

    @property
    def contact_links(self) -> list[str]: ...

    @property
    def link_groups(self) -> dict[str, str]: ...

    @property
    def link_parents(self) -> dict[str, str | None]:
        """Body (MANO: joint) -> its parent in the kinematic tree (None at the root); every body, not
        only the links with geometry."""
        ...

    @property
    def mjcf(self) -> str | None: ...

    @property
    def identity(self) -> str: ...

    @property
    def camera_view(self) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None: ...

    @property
    def skinned(self) -> bool: ...

    def readable_pose(self, curl: float = READABLE_CURL) -> np.ndarray:
        """(J,) an open, slightly curled pose: each flexion joint ``curl`` of the way into its range."""
        ...

    def link_transforms(self, q: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """(4, 4) world transform of every link for joint vector ``q`` (J,) (None: zeros)."""
        ...

    def kinematics(self, joint_names: list[str], link_names: list[str] | None = None, model_xml: str | None = None,
                   device: str = "cpu") -> Kinematics:
        """Batched FK for trajectories whose ``hand_qpos`` columns are ``joint_names``; ``model_xml``:
        the scene the trajectory was simulated in (it places the root)."""
        ...


def group_by_prefix(chains: list[list[str]], labels: dict[str, str] | None = None) -> dict[str, str]:
    """Finger groups from the link chains below the palm: each chain is named by the common prefix of
    its link names (after a ``namespace:``), stripped of ``_``/``-``, then mapped through ``labels``
    (e.g. Shadow's ``th`` -> ``thumb``); ``finger<i>`` when the names share nothing."""
    out = {}
    for i, chain in enumerate(chains):
        short = [n.rsplit(":", 1)[-1] for n in chain]
        prefix = short[0]
        for s in short[1:]:
            while not s.startswith(prefix):
                prefix = prefix[:-1]
        prefix = prefix.rstrip("_-0123456789") or f"finger{i}"
        for n in chain:
            out[n] = (labels or {}).get(prefix, prefix)
    return out
