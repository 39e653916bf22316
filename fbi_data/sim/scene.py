"""Scene builder: places a hand, an object and an optional table with MjSpec and compiles.

The object is a free body named ``object`` whose body frame is the object frame
of its mesh, so its qpos (position + w-x-y-z quaternion) is the ``object_pose``
of the ``fbi-rl`` format.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from fbi_data.hands import Hand
from fbi_data.mjmodel.bodies import OBJECT_BODY, TABLE_GEOM
from fbi_data.objects.registry import ObjectAsset

#: rad, a palm normal further than this from +z is turned up (``SceneConfig.palm_up``)
PALM_UP_TOL = np.deg2rad(30.0)
#: m, gap between the palm surface and the object's bounding sphere at the start
OBJECT_CLEARANCE = 0.005
#: m, the table sits at least this far below every moving part of the hand (a hand whose file places it
#: at the world origin would otherwise stand in the table, and its links would touch it in every frame)
TABLE_CLEARANCE = 0.02


@dataclass
class SceneConfig:
    """Physical parameters of a scene."""

    object_pos: tuple[float, float, float] | None = None
    """Initial object position (m, world); None: the hand's ``object_rest`` where it defines one (the
    Shadow's gymnasium-robotics scene), else above its palm as the hand's geometry finds it
    (``hands.geometry.palm_frame``), clear of the palm by the object's size; for a gripper, whose fingers
    stand on the palm's face, on that face between them."""
    object_quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    """Initial object orientation (w, x, y, z), world."""
    object_density: float = 463.0
    """Object density (kg/m^3; the paper's objects average 463)."""
    friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)
    """Sliding, torsional and rolling friction coefficients of the object geoms."""
    table: bool = True
    """Add a ground plane at ``table_height``."""
    table_height: float = 0.0
    """Height (m, world z) of the ground plane; lowered to ``TABLE_CLEARANCE`` below the hand's palm and
    fingers (open and flexed) where the hand reaches lower."""
    timestep: float = 0.002
    """Physics step (s)."""
    palm_normal: tuple[float, float, float] | None = None
    """World direction out of the palm at the hand's open pose, for a hand whose geometry does not give it
    (``hands.geometry.palm_frame``); None: found from the geometry."""
    palm_up: bool = True
    """Turn a hand whose palm (at the open pose) faces more than ``PALM_UP_TOL`` away from +z about its palm
    centre, so that it faces up and holds the object against gravity."""

    def __post_init__(self):
        if self.object_density <= 0:
            raise ValueError(f"SceneConfig.object_density must be positive, got {self.object_density}")
        if self.timestep <= 0:
            raise ValueError(f"SceneConfig.timestep must be positive, got {self.timestep}")


@dataclass
class Scene:
    """A compiled scene with the indices the simulator and replay need.

    hand_qpos_adr: (J,) qpos addresses of the hand joints in ``hand.joint_names`` order.
    object_qpos_adr: first of the 7 qpos entries of the object's free joint (None without object).
    """

    spec: mujoco.MjSpec
    model: mujoco.MjModel
    hand: Hand
    obj: ObjectAsset | None
    config: SceneConfig
    hand_qpos_adr: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    hand_dof_adr: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    object_qpos_adr: int | None = None
    object_dof_adr: int | None = None

    @property
    def xml(self) -> str:
        """Full MJCF of the scene (stored as ``model_xml`` in trajectory files)."""
        return self.spec.to_xml()


def build_scene(hand: Hand, obj: ObjectAsset | None, config: SceneConfig | None = None) -> Scene:
    """Hand (as its MJCF places it) + free object + optional table, compiled."""
    config = config or SceneConfig()
    if hand.mjcf is None:
        raise ValueError(
            f"hand {hand.name!r} has no MuJoCo model (MANO is a skinned mesh, not an MJCF): simulate with an "
            "MJCF hand (shadow, allegro); MANO trajectories come from files and replay with --hand mano"
        )
    spec = hand.spec()
    spec.option.timestep = config.timestep
    world = spec.worldbody
    palm = None
    if (config.object_pos is None and hand.object_rest is None and obj is not None) or config.palm_up:
        from fbi_data.hands.geometry import palm_frame

        palm = palm_frame(hand, normal=config.palm_normal)
        if config.palm_up and np.arccos(np.clip(palm.normal[2], -1, 1)) > PALM_UP_TOL:
            palm = _turn_palm_up(spec, hand, palm)
    if config.table:
        world.add_geom(
            name=TABLE_GEOM,
            type=mujoco.mjtGeom.mjGEOM_PLANE,
            size=[2.0, 2.0, 0.05],
            pos=[0.0, 0.0, min(config.table_height, _lowest_moving_point(spec, hand) - TABLE_CLEARANCE)],
            rgba=[0.8, 0.8, 0.8, 1.0],
        )
    if obj is not None:
        body = world.add_body(name=OBJECT_BODY, pos=list(_object_start(config, hand, obj, palm)), quat=list(config.object_quat))
        body.add_freejoint(name="object:joint")
        vis = spec.add_mesh(name="object_visual", uservert=obj.mesh.vertices.ravel().tolist(), userface=obj.mesh.faces.ravel().tolist())
        body.add_geom(
            name="object_visual",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=vis.name,
            contype=0,
            conaffinity=0,
            group=1,
            density=0,
            rgba=[0.9, 0.5, 0.2, 1.0],
        )
        for i, part in enumerate(obj.convex_parts):
            m = spec.add_mesh(name=f"object_part{i}", uservert=part.vertices.ravel().tolist(), userface=part.faces.ravel().tolist())
            body.add_geom(
                name=f"object_col{i}",
                type=mujoco.mjtGeom.mjGEOM_MESH,
                meshname=m.name,
                density=config.object_density,
                friction=list(config.friction),
                condim=4,
                group=3,
                rgba=[0.9, 0.5, 0.2, 0.0],
            )
    model = spec.compile()
    return _index(Scene(spec=spec, model=model, hand=hand, obj=obj, config=config))


def _lowest_moving_point(spec: mujoco.MjSpec, hand: Hand) -> float:
    """m, the lowest world z of the palm's and fingers' geoms (their boxes), open and flexed: the links
    that can touch a table (a forearm welded to the world cannot)."""
    from fbi_data.hands.geometry import FLEX_CURL, links_above, palm_link

    m = spec.compile()
    d = mujoco.MjData(m)
    above = links_above(hand, palm_link(hand))
    bodies = [m.body(n).id for n in hand.link_names if n not in above]
    geoms = np.concatenate([np.arange(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b]) for b in bodies])
    low = np.inf
    for curl in (0.0, FLEX_CURL):
        for name, q in zip(hand.joint_names, hand.readable_pose(curl)):
            d.qpos[m.jnt_qposadr[m.joint(name).id]] = q
        mujoco.mj_kinematics(m, d)
        aabb = m.geom_aabb[geoms].reshape(-1, 2, 3)  # centre and half sizes, geom frame
        rz = d.geom_xmat[geoms].reshape(-1, 3, 3)[:, 2]  # world z row of each geom's rotation
        z = d.geom_xpos[geoms, 2] + np.sum(rz * aabb[:, 0], axis=1) - np.sum(np.abs(rz) * aabb[:, 1], axis=1)
        low = min(low, float(z.min()))
    return low


def _object_start(config: SceneConfig, hand: Hand, obj: ObjectAsset, palm) -> np.ndarray:
    """(3,) m world start of the object: given, the hand's own, or over the palm towards the fingers."""
    if config.object_pos is not None:
        return np.asarray(config.object_pos, dtype=np.float64)
    if hand.object_rest is not None:
        return np.asarray(hand.object_rest, dtype=np.float64)
    radius = float(np.max(np.linalg.norm(obj.mesh.vertices, axis=1)))
    if palm.fingers_stand:  # a gripper: on the palm's face, between the fingers that rise from it
        return palm.centre + (radius + OBJECT_CLEARANCE) * palm.normal
    # over the palm between its centre and the finger bases, where the fingers close on it
    return palm.centre + 0.25 * palm.length * palm.finger_axis + (radius + OBJECT_CLEARANCE) * palm.normal


def _turn_palm_up(spec: mujoco.MjSpec, hand: Hand, palm):
    """Rotate the hand's root body about the palm centre so the palm normal is +z; the new frame."""
    from dataclasses import replace

    from fbi_data.transforms import quat_from_axis_angle, quat_mul, quat_to_matrix

    n, z = palm.normal, np.array([0.0, 0.0, 1.0])
    axis = np.cross(n, z)
    s, c = np.linalg.norm(axis), float(n @ z)
    if s < 1e-9:  # palm straight down: turn about the finger axis
        axis, s = palm.finger_axis, 0.0
    turn = quat_from_axis_angle(axis, np.arctan2(s, c))
    R = quat_to_matrix(turn)
    m = hand.model  # the root hangs from the world: its compiled pose is its pose in the spec
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    rid = m.body(hand.root_body).id
    root = spec.body(hand.root_body)
    root.pos = (R @ (d.xpos[rid] - palm.centre) + palm.centre).tolist()
    root.quat = quat_mul(turn, d.xquat[rid]).tolist()
    root.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT  # the quat wins over an euler / axis-angle of the file
    return replace(palm, normal=R @ palm.normal, finger_axis=R @ palm.finger_axis)


def _index(scene: Scene) -> Scene:
    m = scene.model
    scene.hand_qpos_adr = np.array([m.jnt_qposadr[m.joint(n).id] for n in scene.hand.joint_names], dtype=int)
    scene.hand_dof_adr = np.array([m.jnt_dofadr[m.joint(n).id] for n in scene.hand.joint_names], dtype=int)
    if scene.obj is not None:
        j = m.body(OBJECT_BODY).jntadr[0]
        scene.object_qpos_adr = int(m.jnt_qposadr[j])
        scene.object_dof_adr = int(m.jnt_dofadr[j])
    return scene
