"""Session fixtures shared by the whole suite: small real data made once."""

from __future__ import annotations

import os
import signal
import socket
from pathlib import Path

import pytest

from fbi_data.sim.rollout import RolloutConfig, rollout


class RunsCode:
    """What a hostile pickle holds: unpickling it calls ``os.system("touch MARKER")``, so a test sees
    whether a loader ran it (``MARKER`` exists) or refused it."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.fixture(scope="session")
def runs_code():
    """:class:`RunsCode`: ``runs_code(marker)`` is an object whose unpickling would run a command."""
    return RunsCode


@pytest.fixture(scope="session")
def rollout_file(tmp_path_factory):
    """A small real MuJoCo rollout (Shadow + cube): 2 episodes x 40 frames, full state."""
    path = tmp_path_factory.mktemp("rollout") / "shadow_cube.h5"
    summary = rollout(RolloutConfig(object="cube", episodes=2, steps=40, seed=3), path, progress=False)
    return path, summary


@pytest.fixture(scope="session")
def torus_rollout_file(tmp_path_factory):
    """A small real MuJoCo rollout with a non-convex object (torus, coacd parts)."""
    path = tmp_path_factory.mktemp("rollout") / "shadow_torus.h5"
    summary = rollout(RolloutConfig(object="torus", episodes=1, steps=30, seed=5), path, progress=False)
    return path, summary


@pytest.fixture(scope="session")
def cuda_cubin(tmp_path_factory):
    """Compile a Warp module to CUDA machine code for an H100 (sm_90) with NVRTC, which needs no GPU:
    CPU-only CI still catches kernels that would fail to build on CUDA. Returns the cubin's path."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    out = tmp_path_factory.mktemp("cubin")

    def compile_module(module):
        paths = [p for p in wp.compile_aot_module(module, arch=90, module_dir=out) if str(p).endswith(".cubin")]
        assert len(paths) == 1, paths
        return paths[0]
    return compile_module


# --- a hand none of the toolkit's code knows: the MJCF a user of "bring your own hand" writes.
# Three two-link fingers and a thumb of capsules on a box palm, position actuators, the palm facing
# -y with the fingers along +z (so the toolkit must turn it palm up itself), mounted 0.3 m up.

FINGER = """
      <body name="{n}_proximal" pos="{x} 0 0.045">
        <joint name="{n}_j1" axis="1 0 0" range="-0.1 1.4"/>
        <geom type="capsule" fromto="0 0 0.009 0 0 0.04" size="0.009"/>
        <body name="{n}_distal" pos="0 0 0.045">
          <joint name="{n}_j2" axis="1 0 0" range="-0.1 1.5"/>
          <geom type="capsule" fromto="0 0 0.008 0 0 0.03" size="0.008"/>
        </body>
      </body>"""

USER_HAND_MJCF = """<mujoco model="user_test_hand">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <default>
    <joint damping="0.1" armature="0.002"/>
    <geom condim="4" friction="1 0.005 0.0001" density="800" rgba="0.7 0.7 0.75 1"/>
    <position kp="2" forcerange="-1.5 1.5"/>
  </default>
  <worldbody>
    <body name="mount" pos="0.2 -0.1 0.3">
      <geom name="palm_box" type="box" size="0.04 0.01 0.045"/>{fingers}
      <body name="thumb_proximal" pos="0.045 0 -0.015">
        <joint name="thumb_j1" axis="0 0 -1" range="-0.1 1.3"/>
        <geom type="capsule" fromto="0.009 0 0 0.04 0 0" size="0.009"/>
        <body name="thumb_distal" pos="0.045 0 0">
          <joint name="thumb_j2" axis="0 0 -1" range="-0.1 1.3"/>
          <geom type="capsule" fromto="0.008 0 0 0.03 0 0" size="0.008"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>{actuators}
  </actuator>
</mujoco>
"""

JOINTS = [f"{n}_j{k}" for n in ("index", "middle", "ring", "thumb") for k in (1, 2)]


def user_hand_mjcf() -> str:
    fingers = "".join(FINGER.format(n=n, x=x) for n, x in (("index", -0.025), ("middle", 0.0), ("ring", 0.025)))
    actuators = "".join(f'\n    <position name="A_{j}" joint="{j}" ctrlrange="-0.1 1.3"/>' for j in JOINTS)
    return USER_HAND_MJCF.format(fingers=fingers, actuators=actuators)


@pytest.fixture(scope="session")
def user_hand_file(tmp_path_factory):
    """An MJCF hand written by the tests (``user_hand_mjcf``), not one the toolkit ships."""
    path = tmp_path_factory.mktemp("user_hand") / "my_hand.xml"
    path.write_text(user_hand_mjcf())
    return path


# --- a hand laid out like MuJoCo Menagerie's Allegro (right_hand.xml): collision boxes only, classes with
# childclass defaults, the palm at the world origin turned by quat "0 1 0 1", finger tips as jointless
# bodies. Written from the published v4 kinematics; no file of the toolkit's or Menagerie's is read.

ALLEGRO_FINGER = """
      <body name="{f}_base" pos="{pos}" quat="{q}">
        <joint name="{f}j0" class="{c}base"/>
        <geom class="{c}base_collision"/>
        <body name="{f}_proximal" pos="{p1}">
          <joint name="{f}j1" class="{c}proximal"/>
          <geom class="{c}proximal_collision"/>
          <body name="{f}_medial" pos="0 0 {p2}">
            <joint name="{f}j2" class="{c}medial"/>
            <geom class="{c}medial_collision"/>
            <body name="{f}_distal" pos="0 0 {p3}">
              <joint name="{f}j3" class="{c}distal"/>
              <geom class="{c}distal_collision"/>
              <body name="{f}_tip" pos="0 0 {p4}">
                <geom class="tip_collision"/>
              </body>
            </body>
          </body>
        </body>
      </body>"""
#: name, base pos, base quat, class prefix, link offsets (Allegro v4 right)
ALLEGRO_CHAINS = [
    ("ff", "0 0.0435 0.0007", "0.999048 -0.0436194 0 0", "", "0 0 0.0164", 0.054, 0.0384, 0.0267),
    ("mf", "0 0 0.0007", "1 0 0 0", "", "0 0 0.0164", 0.054, 0.0384, 0.0267),
    ("rf", "0 -0.0435 0.0007", "0.999048 0.0436194 0 0", "", "0 0 0.0164", 0.054, 0.0384, 0.0267),
    ("th", "-0.0182 0.019333 -0.045987", "0.477714 -0.521334 -0.521334 -0.477714", "thumb_", "-0.027 0.005 0.0399",
     0.0177, 0.0514, 0.0423),
]

ALLEGRO_MJCF = """<mujoco model="allegro_right_like_menagerie">
  <compiler angle="radian" autolimits="true"/>
  <option cone="elliptic" impratio="10" integrator="implicitfast"/>
  <default>
    <default class="allegro_right">
      <joint axis="0 1 0" damping="0.1" armature="0.002"/>
      <position kp="2" forcerange="-1.5 1.5"/>
      <geom density="800" condim="4" friction="1 0.005 0.0001"/>
      <default class="collision">
        <geom group="3" type="box" rgba="0.2 0.2 0.2 1"/>
        <default class="palm_collision"><geom size="0.0204 0.0565 0.0475" pos="-0.0093 0 -0.0475"/></default>
        <default class="base_collision"><geom size="0.0098 0.01375 0.0082" pos="0 0 0.0082"/></default>
        <default class="proximal_collision"><geom size="0.0098 0.01375 0.027" pos="0 0 0.027"/></default>
        <default class="medial_collision"><geom size="0.0098 0.01375 0.0192" pos="0 0 0.0192"/></default>
        <default class="distal_collision"><geom size="0.0098 0.01375 0.008" pos="0 0 0.008"/></default>
        <default class="tip_collision"><geom size="0.0098 0.01375 0.0095" pos="0 0 0.0045"/></default>
        <default class="thumb_base_collision"><geom size="0.0179 0.017 0.02275" pos="-0.0179 0.009 0.0145"/></default>
        <default class="thumb_proximal_collision"><geom size="0.0098 0.01375 0.00885" pos="0 0 0.00885"/></default>
        <default class="thumb_medial_collision"><geom size="0.0098 0.01375 0.0257" pos="0 0 0.0257"/></default>
        <default class="thumb_distal_collision"><geom size="0.0098 0.01375 0.0157" pos="0 0 0.0157"/></default>
      </default>
      <default class="base"><joint axis="0 0 1" range="-0.47 0.47"/><position ctrlrange="-0.47 0.47"/></default>
      <default class="proximal"><joint range="-0.196 1.61"/><position ctrlrange="-0.196 1.61"/></default>
      <default class="medial"><joint range="-0.174 1.709"/><position ctrlrange="-0.174 1.709"/></default>
      <default class="distal"><joint range="-0.227 1.618"/><position ctrlrange="-0.227 1.618"/></default>
      <default class="thumb_base"><joint axis="-1 0 0" range="0.263 1.396"/><position ctrlrange="0.263 1.396"/></default>
      <default class="thumb_proximal"><joint axis="0 0 1" range="-0.105 1.163"/><position ctrlrange="-0.105 1.163"/></default>
      <default class="thumb_medial"><joint range="-0.189 1.644"/><position ctrlrange="-0.189 1.644"/></default>
      <default class="thumb_distal"><joint range="-0.162 1.719"/><position ctrlrange="-0.162 1.719"/></default>
    </default>
  </default>
  <worldbody>
    <body name="palm" quat="0 1 0 1" childclass="allegro_right">
      <geom class="palm_collision"/>{fingers}
    </body>
  </worldbody>
  <actuator>{actuators}
  </actuator>
</mujoco>
"""

ALLEGRO_CLASSES = {"j0": "base", "j1": "proximal", "j2": "medial", "j3": "distal"}


def allegro_like_mjcf() -> str:
    """A Menagerie-style Allegro right hand (see the comment above)."""
    fingers = "".join(ALLEGRO_FINGER.format(f=f, pos=pos, q=q, c=c, p1=p1, p2=p2, p3=p3, p4=p4)
                      for f, pos, q, c, p1, p2, p3, p4 in ALLEGRO_CHAINS)
    actuators = "".join(f'\n    <position name="{f}a{k}" joint="{f}j{k}" class="{"thumb_" if f == "th" else ""}'
                        f'{ALLEGRO_CLASSES["j" + k]}"/>' for f in ("ff", "mf", "rf", "th") for k in "0123")
    return ALLEGRO_MJCF.format(fingers=fingers, actuators=actuators)


# --- a parallel gripper: two fingers that stand on the palm's face (+z) and close along x on slide joints

GRIPPER_MJCF = """<mujoco model="test_gripper">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <default>
    <joint damping="2" armature="0.01"/>
    <geom condim="4" friction="1.2 0.005 0.0001" density="800" rgba="0.6 0.6 0.65 1"/>
    <position kp="300" forcerange="-20 20"/>
  </default>
  <worldbody>
    <body name="base" pos="0 0 0.2">
      <geom name="base_box" type="box" size="0.06 0.02 0.01"/>
      <body name="left_finger" pos="-0.05 0 0.01">
        <joint name="left_slide" type="slide" axis="1 0 0" range="0 0.04"/>
        <geom type="box" size="0.006 0.012 0.035" pos="0 0 0.035"/>
      </body>
      <body name="right_finger" pos="0.05 0 0.01">
        <joint name="right_slide" type="slide" axis="-1 0 0" range="0 0.04"/>
        <geom type="box" size="0.006 0.012 0.035" pos="0 0 0.035"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="left" joint="left_slide" ctrlrange="0 0.04"/>
    <position name="right" joint="right_slide" ctrlrange="0 0.04"/>
  </actuator>
</mujoco>
"""


@pytest.fixture(scope="session")
def test_hands(tmp_path_factory):
    """The hands the tests write (not the toolkit's): name -> MJCF file, in one folder."""
    folder = tmp_path_factory.mktemp("test_hands")
    files = {"user": user_hand_mjcf(), "allegro_like": allegro_like_mjcf(), "gripper": GRIPPER_MJCF}
    out = {}
    for name, text in files.items():
        out[name] = folder / f"{name}.xml"
        out[name].write_text(text)
    return out


@pytest.fixture(scope="session")
def small_store(tmp_path_factory):
    """A small real replay store to look at (pictures, video, viewer): Shadow + cube, 2 episodes x 12 frames,
    a 160 x 144 camera and 256 points; returns its path."""
    import json

    from fbi_data.cli import main as cli_main

    work = tmp_path_factory.mktemp("small_store")
    traj = work / "cube.h5"
    rollout(RolloutConfig(object="cube", episodes=2, steps=12, seed=11), traj, progress=False)
    camera = json.dumps({"width": 160, "height": 144, "fx": 126.0, "fy": 126.0, "cx": 80.0, "cy": 72.0})
    out = work / "cube.zarr"
    assert cli_main(["replay", "--traj", str(traj), "--out", str(out), "--camera", camera, "--points", "256",
                     "--quiet"]) == 0
    return out


# --- browser tests: headless Debian Chromium driven by Playwright (software WebGL)

CHROMIUM = Path("/usr/bin/chromium")


@pytest.fixture
def free_port():
    """A function returning a free TCP port on 127.0.0.1 for a test server."""
    def pick() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]
    return pick


@pytest.fixture
def handshake():
    """A function making a real websocket handshake to a viser server on 127.0.0.1:``port`` as a browser page of
    ``origin`` would (``host``: the name in the URL, so in the ``Host`` header): returns (messages received in
    3 s, the close code the server sent, or None while it stays open)."""
    import viser
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    def shake(port: int, origin: str | None, host: str = "127.0.0.1") -> tuple[int, int | None]:
        received = 0
        sock = socket.create_connection(("127.0.0.1", port))  # whatever name the URL gives, reach this server
        with connect(f"ws://{host}:{port}", sock=sock, origin=origin, subprotocols=[f"viser-v{viser.__version__}"],
                     open_timeout=20, close_timeout=5) as ws:
            try:
                while True:
                    ws.recv(timeout=3)
                    received += 1
            except TimeoutError:
                return received, None
            except ConnectionClosed as exc:
                return received, exc.rcvd.code if exc.rcvd else None
    return shake


@pytest.fixture(scope="session")
def artifacts() -> Path:
    """tests/artifacts/: screenshots kept after the run (git-ignored)."""
    path = Path(__file__).resolve().parent / "artifacts"
    path.mkdir(exist_ok=True)
    return path


@pytest.fixture
def chromium_page():
    """A 1100 x 700 page of headless Chromium (skipped where Debian's chromium is not installed)."""
    if not CHROMIUM.exists():
        pytest.skip("Debian chromium not installed (apt-get install -y chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=str(CHROMIUM),
            args=["--headless", "--no-sandbox", "--disable-gpu", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
                  "--disable-background-networking"],
        )
        try:
            page = browser.new_page(viewport={"width": 1100, "height": 700})
            page.set_default_timeout(90_000)  # software WebGL on a busy 2-core machine is slow
            yield page
        finally:
            browser.close()


@pytest.fixture(scope="session")
def local_ray():
    """A real local Ray of 2 CPUs, joined by this process once for the whole session (starting one takes
    seconds). Yields the cluster's address, for drivers run in subprocesses (``--ray-address``)."""
    import logging

    ray = pytest.importorskip("ray", reason="Ray is the optional extra [ray] (part of [test])")
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


@pytest.fixture
def read_only_dir(tmp_path):
    """A folder this process cannot write into: a chmod 555 folder, or for root (whom permissions do
    not stop) a folder of the read-only sysfs."""
    import os
    from pathlib import Path

    if os.geteuid() == 0:
        yield Path("/sys/kernel")
        return
    folder = tmp_path / "read_only"
    folder.mkdir()
    folder.chmod(0o555)
    yield folder
    folder.chmod(0o755)


@pytest.fixture
def interruptible_children():
    """Children started during the test get SIGINT at its default, as from a terminal, so that Python in
    them turns a SIGINT into KeyboardInterrupt. A pytest run as a background job of a shell (``cmd &``,
    ``nohup``) has SIGINT ignored, and children inherit an ignored signal across exec: Python then
    installs no handler, and a Ctrl-C test's SIGINT would be dropped."""
    old = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)  # a handler: reset to the default by exec
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old if old is not None else signal.SIG_DFL)
