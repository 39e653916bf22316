"""The Allegro Hand v4 (right), an MJCF written by the project from the published kinematics.

Kinematics (NOTES §6): finger bases at y = +0.0435 (index, rolled -5 deg about x), 0 (middle),
-0.0435 (ring, rolled +5 deg); base -> proximal joint 0.0164 m, proximal 0.054, medial 0.0384,
tip 0.0267; thumb base at (-0.0182, 0.019333, -0.045987). Joint ranges as published.
Link geometry: rounded boxes (convex meshes written inline), 0.0196 m wide and thick, with
hemispherical fingertips; one mesh per link serves as visual (group 2, no contact) and
collision geom (group 3). Hand frame: fingers along +z, palm side +x (Allegro convention);
the root body ``palm`` is mounted palm-up (+x -> world +z) 0.1 m above the origin.

The MJCF is produced by :func:`allegro_mjcf` and shipped as ``assets/allegro_right.xml``
(tests check the two agree). A user's own Allegro MJCF or URDF (e.g. a Menagerie checkout) loads
with ``get_hand(path)`` / ``hand_from_file``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from fbi_data.hands.mjcf import MjcfHand

ASSET = Path(__file__).resolve().parent / "assets" / "allegro_right.xml"
ROOT_BODY = "palm"
WIDTH = 0.0196  # m, link width and thickness

_FINGER_RANGES = [(-0.47, 0.47), (-0.196, 1.61), (-0.174, 1.709), (-0.227, 1.618)]
_THUMB_RANGES = [(0.263, 1.396), (-0.105, 1.163), (-0.189, 1.644), (-0.162, 1.719)]
_FINGERS = {  # name: (base position in palm frame, base quaternion w-x-y-z)
    "ff": ((0.0, 0.0435, -0.001542), (0.999048, -0.0436194, 0.0, 0.0)),
    "mf": ((0.0, 0.0, 0.0007), (1.0, 0.0, 0.0, 0.0)),
    "rf": ((0.0, -0.0435, -0.001542), (0.999048, 0.0436194, 0.0, 0.0)),
}
_TIP = 0.0267  # m, distal joint to fingertip centre
_THUMB_TIP = 0.0423


def rounded_box(lo, hi, radius: float, tip_radius: float | None = None, n: int = 7) -> trimesh.Trimesh:
    """Convex rounded box spanning [lo, hi] (m); ``tip_radius`` rounds the +z end more (fingertips)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    # odd n and a multiple of 4 around: the samples include the poles and the +-x, +-y equator points,
    # so the hull reaches the box's full extent
    th, ph = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, 4 * (n // 2), endpoint=False))
    sphere = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    pts = []
    for cx in (0, 1):
        for cy in (0, 1):
            for cz in (0, 1):
                r = tip_radius if (cz == 1 and tip_radius) else radius
                c = np.array([lo[0] + r if cx == 0 else hi[0] - r, lo[1] + r if cy == 0 else hi[1] - r, lo[2] + r if cz == 0 else hi[2] - r])
                pts.append(c + r * sphere)
    return trimesh.convex.convex_hull(np.round(np.concatenate(pts), 7))


def _link_box(length: float, tip: bool = False) -> trimesh.Trimesh:
    h = WIDTH / 2
    if tip:  # hemispherical fingertip
        return rounded_box([-h, -h, 0.0], [h, h, length + h], 0.003, tip_radius=h * 0.999)
    return rounded_box([-h, -h, 0.0], [h, h, length], 0.003)


def _meshes() -> dict[str, trimesh.Trimesh]:
    palm_c, palm_h = np.array([-0.0093, 0.0, -0.0475]), np.array([0.0204, 0.0565, 0.0475])
    thb_c, thb_h = np.array([-0.0179, 0.009, 0.0145]), np.array([0.0179, 0.017, 0.02275])
    return {
        "palm": rounded_box(palm_c - palm_h, palm_c + palm_h, 0.006),
        "base": _link_box(0.0164),
        "proximal": _link_box(0.054),
        "medial": _link_box(0.0384),
        "distal": _link_box(_TIP, tip=True),
        "thumb_base": rounded_box(thb_c - thb_h, thb_c + thb_h, 0.005),
        "thumb_proximal": _link_box(0.0177),
        "thumb_medial": _link_box(0.0514),
        "thumb_distal": _link_box(_THUMB_TIP, tip=True),
    }


def _fmt(a) -> str:
    return " ".join(f"{x:.7g}" for x in np.asarray(a).ravel())


def allegro_mjcf() -> str:
    """MJCF text of the Allegro Hand v4 right (deterministic; what ``assets/allegro_right.xml`` holds)."""
    meshes = _meshes()
    assets = "\n".join(f'    <mesh name="{k}" vertex="{_fmt(m.vertices)}" face="{_fmt(m.faces)}"/>' for k, m in meshes.items())

    def link(name, mesh, joint, rng, axis, pos, quat=None, inner="", ind="      "):
        q = f' quat="{_fmt(quat)}"' if quat is not None else ""
        return (
            f'{ind}<body name="{name}" pos="{_fmt(pos)}"{q}>\n'
            f'{ind}  <joint name="{joint}" axis="{axis}" range="{rng[0]} {rng[1]}"/>\n'
            f'{ind}  <geom class="visual" mesh="{mesh}"/>\n{ind}  <geom class="collision" mesh="{mesh}"/>\n'
            f"{inner}{ind}</body>\n"
        )

    bodies = ""
    actuators = []
    for f, (pos, quat) in _FINGERS.items():
        names = [f"{f}_base", f"{f}_proximal", f"{f}_medial", f"{f}_distal"]
        offs = [pos, (0, 0, 0.0164), (0, 0, 0.054), (0, 0, 0.0384)]
        kinds = ["base", "proximal", "medial", "distal"]
        axes = ["0 0 1", "0 1 0", "0 1 0", "0 1 0"]
        inner = ""
        for i in reversed(range(4)):
            ind = "      " + "  " * i
            inner = link(names[i], kinds[i], f"{f}j{i}", _FINGER_RANGES[i], axes[i], offs[i], quat if i == 0 else None, inner, ind)
        bodies += inner
        actuators += [(f"{f}a{i}", f"{f}j{i}", _FINGER_RANGES[i]) for i in range(4)]
    names = ["th_base", "th_proximal", "th_medial", "th_distal"]
    offs = [(-0.0182, 0.019333, -0.045987), (-0.027, 0.005, 0.0399), (0, 0, 0.0177), (0, 0, 0.0514)]
    kinds = ["thumb_base", "thumb_proximal", "thumb_medial", "thumb_distal"]
    axes = ["-1 0 0", "0 0 1", "0 1 0", "0 1 0"]
    inner = ""
    for i in reversed(range(4)):
        ind = "      " + "  " * i
        inner = link(names[i], kinds[i], f"thj{i}", _THUMB_RANGES[i], axes[i], offs[i], (0.477714, -0.521334, -0.521334, -0.477714) if i == 0 else None, inner, ind)
    bodies += inner
    actuators += [(f"tha{i}", f"thj{i}", _THUMB_RANGES[i]) for i in range(4)]
    act = "\n".join(f'    <position name="{n}" joint="{j}" ctrlrange="{r[0]} {r[1]}"/>' for n, j, r in actuators)
    return f"""<mujoco model="allegro_right">
  <!-- Allegro Hand v4 (right), written by fbi_data.hands.allegro from the published kinematics. Do not edit: regenerate. -->
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <default>
    <joint damping="0.1" armature="0.002" frictionloss="0.001"/>
    <position kp="2" forcerange="-1.5 1.5"/>
    <geom type="mesh" density="700" friction="1 0.005 0.0001"/>
    <default class="visual"><geom contype="0" conaffinity="0" group="2" rgba="0.25 0.25 0.27 1" mass="0"/></default>
    <default class="collision"><geom group="3" rgba="0.8 0.3 0.3 0.4"/></default>
  </default>
  <asset>
{assets}
  </asset>
  <worldbody>
    <body name="{ROOT_BODY}" pos="0 0 0.1" quat="0.7071068 0 -0.7071068 0">
      <geom class="visual" mesh="palm"/>
      <geom class="collision" mesh="palm"/>
{bodies}    </body>
  </worldbody>
  <contact>
    <exclude body1="palm" body2="ff_base"/>
    <exclude body1="palm" body2="mf_base"/>
    <exclude body1="palm" body2="rf_base"/>
    <exclude body1="palm" body2="th_base"/>
    <exclude body1="palm" body2="th_proximal"/>
  </contact>
  <actuator>
{act}
  </actuator>
</mujoco>
"""


def write_asset(path: Path = ASSET) -> Path:
    """Regenerate the shipped MJCF file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(allegro_mjcf())
    return path


def make_allegro() -> MjcfHand:
    return MjcfHand(
        name="allegro",
        mjcf=ASSET.read_text(),
        root_body=ROOT_BODY,
        description="Allegro Hand v4 right (project MJCF from published kinematics, 16 joints, 16 position actuators)",
        default_layout="allegro_558",
        group_labels={"th": "thumb", "ff": "index", "mf": "middle", "rf": "ring"},
    )


if __name__ == "__main__":
    print(write_asset())
