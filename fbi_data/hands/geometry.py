"""Where a hand's palm is and which way it faces, found from the hand's own geometry and kinematics.

Scene placement (the object rests on the palm), the scripted exploration and automatic layouts
(keypoints on the contact-facing side of each link) need the palm centre and the palm normal. They
come from the model, not from one hand's numbers, so a user's hand works as the shipped ones do:

- the palm link: a link named ``*palm*`` if the hand has one, else the root-most link with the
  largest contact surface;
- the palm normal: fingers flex towards the palm side, so the mean displacement of the finger
  links between the open pose and a flexed pose (``readable_pose`` curl 0 -> 0.6), with its
  component along the fingers removed, points out of the palm; fingers whose motions cancel
  (a gripper's, closing against each other) stand on the palm's face, and the normal points
  from the palm towards them;
- the palm centre: the palm link's surface point furthest out along that normal, above the
  middle of the palm surface.

All results are world-frame (the hand as its MJCF places it, joints at the open pose).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

#: curl of the flexed pose whose finger motion gives the palm normal (fraction of each flexion range)
FLEX_CURL = 0.6
#: fingers whose mean motion is less than this fraction of their motions close against each other (a gripper)
OPPOSED = 0.25
#: fingers stand on the palm's face when the palm-to-finger direction is within 45 deg of the normal
STANDING_COS = np.cos(np.deg2rad(45.0))


@dataclass(frozen=True)
class PalmFrame:
    """The palm of a hand in world coordinates at its open pose.

    link: name of the palm link.
    centre: (3,) m, point on the palm-side surface of the palm link, at the middle of the palm.
    normal: (3,) unit vector out of the palm side (where a held object lies).
    finger_axis: (3,) unit vector from the palm towards the fingertips, perpendicular to ``normal``; for
        fingers that stand on the palm's face (``fingers_stand``, a gripper), the palm-plane direction
        across their closing motion.
    length: m, extent of the hand (palm centre to the furthest finger link) along ``finger_axis``, or
        along ``normal`` for standing fingers.
    fingers_stand: the fingers rise from the palm's face along ``normal`` (a gripper), rather than
        lying along the palm and flexing towards its side (a hand).
    """

    link: str
    centre: np.ndarray
    normal: np.ndarray
    finger_axis: np.ndarray
    length: float
    fingers_stand: bool = False

    def grasp_point(self, fraction: float = 0.3) -> np.ndarray:
        """(3,) m, a point above the palm a ``fraction`` of the hand's length out along the normal."""
        return self.centre + fraction * self.length * self.normal


def palm_link(hand) -> str:
    """The palm: a link named like ``palm``, else the largest-surface link among the first three."""
    named = [n for n in hand.link_names if "palm" in n.lower().rsplit(":", 1)[-1]]
    if named:
        return named[0]
    candidates = [n for n in hand.link_names[:3] if hand.links[n].contact_surface is not None]
    if not candidates:
        raise ValueError(f"hand {hand.name!r}: no link with geometry to serve as the palm")
    return max(candidates, key=lambda n: hand.links[n].contact_surface.area)


def _link_centroids(T: dict[str, np.ndarray], hand, names: list[str], palm: str) -> np.ndarray:
    """(N, 3) m surface centroids of ``names`` in the palm link's frame, for link poses ``T`` (wrist
    motion cancels out)."""
    to_palm = np.linalg.inv(T[palm])
    out = []
    for n in names:
        c = hand.links[n].contact_surface.centroid
        M = to_palm @ T[n]
        out.append(M[:3, :3] @ c + M[:3, 3])
    return np.asarray(out)


def palm_frame(hand, palm: str | None = None, normal=None) -> PalmFrame:
    """The :class:`PalmFrame` of ``hand``; ``palm`` and ``normal`` (world, at the open pose) override
    what the geometry gives (for a hand whose fingers do not flex towards its palm). A given normal is
    kept as it is; the finger axis is made perpendicular to it."""

    palm = palm or palm_link(hand)
    if palm not in hand.links:
        raise ValueError(f"hand {hand.name!r} has no link {palm!r}; links: {', '.join(hand.link_names)}")
    links = [n for n in hand.link_names if hand.links[n].contact_surface is not None]
    chain = links_above(hand, palm)
    fingers = [n for n in links if n != palm and n not in chain]
    if not fingers:
        raise ValueError(f"hand {hand.name!r}: no finger links below the palm {palm!r}")
    # work in the palm link's frame, return world vectors at the open pose
    T_open = hand.link_transforms(hand.readable_pose(0.0))
    R, p = T_open[palm][:3, :3], T_open[palm][:3, 3]
    # surface samples, not vertices: a box palm has only its 8 corners
    verts = np.asarray(trimesh.sample.sample_surface(hand.links[palm].contact_surface, 4000, seed=0)[0])
    mid = verts.mean(axis=0)
    open_c = _link_centroids(T_open, hand, fingers, palm)
    out = open_c.mean(axis=0) - mid  # from the palm's middle towards the fingers
    out /= np.linalg.norm(out)
    flexed = hand.link_transforms(hand.readable_pose(FLEX_CURL))
    moves = _link_centroids(flexed, hand, fingers, palm) - open_c  # (N, 3) each finger link's motion
    if normal is not None:
        n = R.T @ np.asarray(normal, dtype=np.float64)
        n /= np.linalg.norm(n)
    else:
        n = _flex_normal(hand, moves, out)
        if n is out:  # standing fingers: the palm face they stand on, its area-weighted normal
            n = _face_normal(hand.links[palm].contact_surface, out)
    stand = abs(out @ n) > STANDING_COS
    if stand:  # fingers on the palm face: the palm's in-plane axis is across their closing motion
        close = moves - np.outer(moves @ n, n)
        spread = np.linalg.svd(close if np.abs(close).max() > 1e-6 else open_c - open_c.mean(axis=0))[2][0]
        axis = np.cross(n, spread)
    else:
        axis = out - (out @ n) * n
    axis /= np.linalg.norm(axis)
    # the palm-side surface above the palm's middle: the furthest vertex along n within the middle band
    along = (verts - mid) @ axis
    band = np.abs(along) <= 0.25 * np.ptp(along) + 1e-9
    top = float(np.max(verts[band] @ n))
    centre = mid + (top - mid @ n) * n
    length = float(np.max((open_c - centre) @ (n if stand else axis)))
    return PalmFrame(link=palm, centre=R @ centre + p, normal=R @ n, finger_axis=R @ axis, length=length,
                     fingers_stand=bool(stand))


def _face_normal(surface, direction: np.ndarray) -> np.ndarray:
    """Unit area-weighted normal of the faces of ``surface`` within 45 deg of ``direction`` (else it)."""
    normals, areas = np.asarray(surface.face_normals), np.asarray(surface.area_faces)
    facing = normals @ direction > STANDING_COS
    if not facing.any():
        return direction
    n = (areas[facing, None] * normals[facing]).sum(axis=0)
    return n / np.linalg.norm(n)


def _flex_normal(hand, moves: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Unit palm normal (palm frame) from the fingers' flexing motion ``moves (N, 3)``: fingers flex towards
    the palm side; fingers that close against each other (a gripper's, whose motions cancel) stand on the
    palm's face, and the normal is the direction ``out`` towards them."""
    move = moves.mean(axis=0)
    move -= (move @ out) * out
    size = float(np.mean(np.linalg.norm(moves, axis=1)))
    if size < 1e-4:
        raise ValueError(f"hand {hand.name!r}: its fingers do not move between its open and flexed poses; "
                         "give the palm normal (--palm-normal x,y,z)")
    if np.linalg.norm(move) < OPPOSED * size:
        return out
    return move / np.linalg.norm(move)


def links_above(hand, palm: str) -> set[str]:
    """Links of the palm's group other than the palm: those above it (forearm, wrist), not fingers."""
    from fbi_data.hands.base import PALM_GROUP

    return {n for n, g in hand.link_groups.items() if g == PALM_GROUP and n != palm}
