"""The Shadow Hand of gymnasium-robotics (MJCF + STL meshes loaded from the installed package)."""

from __future__ import annotations

from fbi_data.hands.mjcf import MjcfHand
from fbi_data.mjmodel.files import gymnasium_robotics_assets
from fbi_data.vision.config import DEFAULT_CAMERA_POSITION, DEFAULT_CAMERA_TARGET

ROOT_BODY = "robot0:hand mount"


def shadow_mjcf() -> str:
    """MJCF of the Shadow Hand alone, in the gymnasium-robotics world (palm up), absolute paths."""
    assets = gymnasium_robotics_assets()
    hand = assets / "hand"
    return f"""<mujoco model="shadow_hand">
  <compiler angle="radian" coordinate="local" meshdir="{assets / 'stls' / 'hand'}" texturedir="{assets / 'textures'}"/>
  <option timestep="0.002" iterations="20"/>
  <include file="{hand / 'shared.xml'}"/>
  <asset><include file="{hand / 'shared_asset.xml'}"/></asset>
  <worldbody><include file="{hand / 'robot.xml'}"/></worldbody>
</mujoco>"""


def make_shadow() -> MjcfHand:
    return MjcfHand(
        name="shadow",
        mjcf=shadow_mjcf(),
        root_body=ROOT_BODY,
        description="Shadow Dexterous Hand (gymnasium-robotics MJCF, 24 joints, 20 actuators)",
        object_rest=(1.0, 0.87, 0.2),  # the object body of gymnasium-robotics' manipulate scenes (PPO agents trained there)
        default_layout="shadow_456",
        default_sensor_layout="shadow_sensor_148",
        group_labels={"th": "thumb", "ff": "index", "mf": "middle", "rf": "ring", "lf": "little"},
        camera_view=(DEFAULT_CAMERA_POSITION, DEFAULT_CAMERA_TARGET),
    )

