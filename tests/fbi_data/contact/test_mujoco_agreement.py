"""Link-level contact agrees with MuJoCo's contact list.

Self-contained: three capsule "fingers" (a lying one with line contact, a tilted one touching
with its tip, one pressing a side face) driven by position actuators in and out of contact with a
fixed box, simulated in MuJoCo; keypoints are sampled over each capsule surface. A finger "touches"
in MuJoCo when the contact list holds a finger-box contact; in the engine when its link_binary is set.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from fbi_data.contact import ContactMeshes, box_mesh, compute
from tests.fbi_data.contact.conftest import DEVICES

BOX_HALF = (0.04, 0.04, 0.02)
RADIUS, HALF_LEN = 0.008, 0.02
GAP = 0.003  # initial clearance of each finger (m)

MJCF = f"""
<mujoco>
  <option timestep="0.002" gravity="0 0 0"/>
  <worldbody>
    <geom name="object" type="box" size="{BOX_HALF[0]} {BOX_HALF[1]} {BOX_HALF[2]}" pos="0 0 0"/>
    <body name="f0" pos="-0.015 0.02 {BOX_HALF[2] + RADIUS + GAP}">
      <joint name="j0" type="slide" axis="0 0 -1"/>
      <geom name="g0" type="capsule" size="{RADIUS} {HALF_LEN}" euler="0 90 0" mass="0.02"/>
    </body>
    <body name="f1" pos="0.01 -0.02 {BOX_HALF[2] + RADIUS + HALF_LEN * math.cos(math.radians(35)) + GAP}">
      <joint name="j1" type="slide" axis="0 0 -1"/>
      <geom name="g1" type="capsule" size="{RADIUS} {HALF_LEN}" euler="35 0 0" mass="0.02"/>
    </body>
    <body name="f2" pos="{BOX_HALF[0] + RADIUS + GAP} 0 0">
      <joint name="j2" type="slide" axis="-1 0 0"/>
      <geom name="g2" type="capsule" size="{RADIUS} {HALF_LEN}" euler="90 0 0" mass="0.02"/>
    </body>
  </worldbody>
  <actuator>
    <position joint="j0" kp="300"/>
    <position joint="j1" kp="300"/>
    <position joint="j2" kp="300"/>
  </actuator>
</mujoco>
"""


def _capsule_keypoints(n_around: int = 24, n_along: int = 9, n_cap: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) m and outward normals on a capsule along the geom's z axis."""
    phi = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    z = np.linspace(-HALF_LEN, HALF_LEN, n_along)
    P, Z = np.meshgrid(phi, z, indexing="ij")
    n_cyl = np.stack([np.cos(P), np.sin(P), np.zeros_like(P)], -1).reshape(-1, 3)
    p_cyl = n_cyl * RADIUS + np.stack([np.zeros(P.size), np.zeros(P.size), Z.ravel()], -1)
    i = np.arange(n_cap) + 0.5  # Fibonacci hemisphere
    polar = np.arccos(1 - i / n_cap)
    azim = np.pi * (1 + 5**0.5) * i
    n_cap_up = np.stack([np.sin(polar) * np.cos(azim), np.sin(polar) * np.sin(azim), np.cos(polar)], -1)
    n_cap_dn = n_cap_up * [1, 1, -1]
    caps_p = np.concatenate([n_cap_up * RADIUS + [0, 0, HALF_LEN], n_cap_dn * RADIUS - [0, 0, HALF_LEN]])
    return np.concatenate([p_cyl, caps_p]), np.concatenate([n_cyl, n_cap_up, n_cap_dn])


@pytest.fixture(scope="module")
def rollout_frames():
    """MuJoCo frames of the fingers pressing and releasing (targets from 3 mm clear to 2 mm past the surface)."""
    model = mujoco.MjModel.from_xml_string(MJCF)
    data = mujoco.MjData(model)
    geoms = [model.geom(f"g{i}").id for i in range(3)]
    obj = model.geom("object").id
    frames = []
    for step in range(1500):
        t = step * model.opt.timestep
        for j in range(3):
            data.ctrl[j] = GAP - 0.0005 + 0.0025 * math.sin(2 * math.pi * (0.8 + 0.3 * j) * t + j)  # joints point at the box
        mujoco.mj_step(model, data)
        if step % 5 == 0:
            touching = np.zeros(3, np.uint8)
            min_dist = np.full(3, np.inf)
            for c in data.contact[: data.ncon]:
                pair = {c.geom1, c.geom2}
                for j, g in enumerate(geoms):
                    if pair == {g, obj}:
                        touching[j] = 1
                        min_dist[j] = min(min_dist[j], c.dist)
            frames.append((data.geom_xpos[geoms].copy(), data.geom_xmat[geoms].reshape(3, 3, 3).copy(), touching, min_dist))
    return frames


@pytest.mark.parametrize("device", DEVICES)
def test_link_contact_precision_recall(rollout_frames, device):
    kp_geom, n_geom = _capsule_keypoints()
    K1 = len(kp_geom)
    pos = np.array([f[0] for f in rollout_frames])  # (T, 3, 3)
    rot = np.array([f[1] for f in rollout_frames])  # (T, 3, 3, 3)
    mujoco_touch = np.array([f[2] for f in rollout_frames])  # (T, 3)
    kp = (np.einsum("tgij,kj->tgki", rot, kp_geom) + pos[:, :, None]).reshape(len(pos), 3 * K1, 3)
    normals = np.einsum("tgij,kj->tgki", rot, n_geom).reshape(len(pos), 3 * K1, 3)
    kp_link = np.repeat(np.arange(3), K1)
    meshes = ContactMeshes.build([box_mesh(BOX_HALF)], device=device)
    poses = np.tile([0, 0, 0, 1, 0, 0, 0.0], (len(pos), 1, 1))
    # each keypoint's taxel is its share of the capsule's surface (its footprint: ContactConfig.taxel_footprint)
    area = np.full(3 * K1, (4 * np.pi * RADIUS * HALF_LEN + 4 * np.pi * RADIUS**2) / K1)
    res = compute(kp, normals, poses, meshes, kp_link=kp_link, num_links=3, kp_area=area, dt=0.01, device=device)

    ours = res.link_binary.astype(bool)
    theirs = mujoco_touch.astype(bool)
    assert 0.2 < theirs.mean() < 0.8, "the motion must make and break contact"
    assert theirs.any(axis=0).all(), "every finger must touch at some point"
    tp = (ours & theirs).sum()
    precision = tp / ours.sum()
    recall = tp / theirs.sum()
    print(f"link contact vs MuJoCo: precision {precision:.3f}, recall {recall:.3f} over {theirs.size} link-frames")
    assert precision >= 0.95 and recall >= 0.95
