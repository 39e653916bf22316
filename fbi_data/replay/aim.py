"""Where replay's cameras look when none is given a pose: at the hand and the object of the file.

A camera config without ``pose`` or ``position`` / ``look_at`` is aimed once per file, from the first
frame of its first episode: at the middle of the layout's links (the palm and fingers, posed by the
trajectory) and of the object's path through that episode, from the hand's palm side, raised
``ELEVATION_DEG`` above the palm plane towards the fingertips (the Shadow scene's default looks that
way), at the distance that fits them in the field of view (``CameraConfig.aimed_at``). A hand that
declares its own view (the Shadow's gymnasium-robotics scene, ``camera_view``) keeps it. The aimed
cameras are what the store records (attribute ``cameras``).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from fbi_data.vision.config import CameraConfig

#: deg, the aimed camera's elevation above the palm plane (from the fingertip side)
ELEVATION_DEG = 60.0
#: points per link surface used to bound the hand
SURFACE_POINTS = 64


def aim_cameras(cameras: list[CameraConfig], hand, joint_names: list[str], model_xml: str | None, links: list[str],
                hand_qpos: np.ndarray, hand_root: np.ndarray | None, object_path: np.ndarray,
                object_radius: float) -> list[CameraConfig]:
    """``cameras`` with every unaimed one aimed (see module docstring).

    hand_qpos: (J,) the first frame's joints (``joint_names`` order); hand_root: (7,) or None;
    object_path: (T, 3) m world object positions of the first episode; object_radius: m.
    """
    if all(c.aimed for c in cameras):
        return list(cameras)
    if hand.camera_view is not None:
        position, look_at = hand.camera_view
        return [c if c.aimed else replace(c, position=tuple(position), look_at=tuple(look_at)) for c in cameras]
    kin = hand.kinematics(joint_names, links, model_xml)
    link_world = kin.link_poses(hand_qpos[None], None if hand_root is None else hand_root[None])[0].cpu().numpy()
    points = [object_path + s * object_radius for s in np.vstack([np.eye(3), -np.eye(3)])]
    for name, T in zip(links, link_world):
        v = np.asarray(hand.links[name].surface.vertices)
        v = v[np.linspace(0, len(v) - 1, min(len(v), SURFACE_POINTS)).astype(int)]
        points.append(v @ T[:3, :3].T + T[:3, 3])
    toward = _toward(hand, links, link_world)
    return [c if c.aimed else c.aimed_at(np.concatenate(points), toward) for c in cameras]


def _toward(hand, links: list[str], link_world: np.ndarray) -> np.ndarray:
    """(3,) world direction from the hand to the camera: the palm normal tipped towards the fingertips."""
    from fbi_data.hands.geometry import palm_frame

    try:
        palm = palm_frame(hand)
    except ValueError:  # no palm the geometry can find: look down from above, a little from -y
        return np.array([0.0, -np.cos(np.deg2rad(ELEVATION_DEG)), np.sin(np.deg2rad(ELEVATION_DEG))])
    if palm.link not in links:
        R = np.eye(3)
    else:
        R_open = hand.link_transforms(hand.readable_pose(0.0))[palm.link][:3, :3]
        R = link_world[links.index(palm.link)][:3, :3] @ R_open.T  # the palm's turn from the model to this frame
    e = np.deg2rad(ELEVATION_DEG)
    return R @ (np.sin(e) * palm.normal + np.cos(e) * palm.finger_axis)
