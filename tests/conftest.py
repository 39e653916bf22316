"""Session fixtures shared by the whole suite: small real data made once."""

from __future__ import annotations

import signal
import socket
from pathlib import Path

import pytest

from fbi_data.sim.rollout import RolloutConfig, rollout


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
