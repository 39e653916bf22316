"""Scrubbing ``fbi-data view`` with the keyboard in headless Chromium, against the previous viewer, in the same run.

Store: ``examples/shadow_cube.h5`` replayed with the defaults (Shadow 456, 1024 points), or ``--store``.
For each viewer a fresh page (1400 x 850, Debian chromium, software WebGL) opens episode 0, focuses the
frame slider and presses ArrowRight ``--steps`` times, each press after the previous frame is shown.
A step's time runs in the page, from the key's ``keydown`` to the moment the page's text says the new
frame number (a MutationObserver), so it holds the round trip to Python, the frame's update and the
page's rendering of it. Also reported: whether the camera moved over the steps.

* ours: ``fbi_data.viewer.app.StoreViewer`` (this tree), and the same with every layer of the 3D view
  hidden (the rest is the browser drawing the 3D view in software);
* peer: the viewer of commit 79db959 (``fbi_data/viewer/app.py`` read from git), the one issue 36 timed.

Run: ``python benchmarks/viewer_scrub.py [--store S] [--steps 15]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PEER_COMMIT = "79db959"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking"]
WATCH = """() => {
  window.__shown = -1; window.__times = {}; window.__keys = [];
  window.addEventListener("keydown", () => window.__keys.push(performance.now()), true);
  const look = () => {
    const m = /frame (\\d+)\\s*\\/\\s*\\d+:/.exec(document.body.textContent);
    if (m && +m[1] !== window.__shown) { window.__shown = +m[1]; window.__times[m[1]] = performance.now(); }
  };
  new MutationObserver(look).observe(document.body, {subtree: true, childList: true, characterData: true});
  look();
}"""


def peer_viewer_class():
    """``StoreViewer`` of the peer commit, loaded from git as a module."""
    source = subprocess.run(["git", "show", f"{PEER_COMMIT}:fbi_data/viewer/app.py"], cwd=ROOT, check=True,
                            capture_output=True, text=True).stdout
    module = types.ModuleType("peer_viewer_app")
    exec(compile(source, f"{PEER_COMMIT}:fbi_data/viewer/app.py", "exec"), module.__dict__)
    return module.StoreViewer


def scrub(page, viewer, steps: int, scene_off: bool = False) -> tuple[list[float], bool]:
    """Step times (s) of ``steps`` ArrowRight presses on the frame slider, and whether the camera moved;
    ``scene_off``: every layer of the 3D view hidden first (what a step costs the page without drawing it)."""
    page.goto(f"http://127.0.0.1:{viewer.port}")
    page.get_by_role("button", name="reload store").wait_for()
    page.wait_for_timeout(4000)
    notice = page.locator(".mantine-Notification-closeButton")  # "software WebGL rendering detected"
    if notice.count():
        notice.first.click()
    if scene_off:
        view = next(iter(viewer.views.values()))
        for box in view.g_layers.values():
            box.value = False
        view.set_frame(view.frame)
        page.wait_for_timeout(2000)
    page.evaluate(WATCH)
    page.wait_for_function("window.__shown === 0", polling=50)
    clients = viewer.server.get_clients()
    camera = next(iter(clients.values())).camera
    before = (np.array(camera.position), np.array(camera.wxyz))
    slider = page.get_by_role("slider").first
    slider.focus()
    for k in range(1, steps + 1):
        slider.press("ArrowRight")
        page.wait_for_function(f"window.__shown === {k}", polling=20, timeout=120_000)
    page.wait_for_timeout(1000)  # camera messages are throttled
    times = page.evaluate("[window.__keys, window.__times]")
    keys, shown = times
    step = [(shown[str(k)] - keys[k - 1]) / 1e3 for k in range(1, steps + 1)]
    moved = not (np.allclose(before[0], camera.position) and np.allclose(before[1], camera.wxyz))
    return step, moved


def main() -> None:
    from playwright.sync_api import sync_playwright

    from fbi_data.viewer.app import StoreViewer

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--store", type=Path, help="a replay store (default: examples/shadow_cube.h5 replayed)")
    p.add_argument("--steps", type=int, default=15)
    args = p.parse_args()
    store = args.store
    if store is None:
        store = Path(tempfile.mkdtemp(prefix="scrub-bench-")) / "cube.zarr"
        subprocess.run([sys.executable, "-m", "fbi_data.cli", "replay", "--traj", str(ROOT / "examples/shadow_cube.h5"),
                        "--out", str(store), "--quiet"], check=True)
    rows = {}
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        runs = (("ours", StoreViewer, False), ("ours, 3D layers hidden", StoreViewer, True),
                (f"previous viewer ({PEER_COMMIT})", peer_viewer_class(), False))
        for name, cls, scene_off in runs:
            viewer = cls(store, port=0)
            page = browser.new_page(viewport={"width": 1400, "height": 850})
            page.set_default_timeout(120_000)
            try:
                t0 = time.perf_counter()
                rows[name] = (*scrub(page, viewer, args.steps, scene_off), time.perf_counter() - t0)
            finally:
                page.close()
                viewer.stop()
        browser.close()
    print(f"\n{args.steps} ArrowRight steps, {os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.1f}")
    print("| viewer | median step (s) | 90th percentile (s) | max (s) | camera moved | vs previous (median) |")
    print("| --- | ---: | ---: | ---: | --- | ---: |")
    base = float(np.median(rows[f"previous viewer ({PEER_COMMIT})"][0]))
    for name, (step, moved, _) in rows.items():
        med = float(np.median(step))
        print(f"| {name} | {med:.3f} | {np.percentile(step, 90):.3f} | {max(step):.3f} | {'yes' if moved else 'no'} | "
              f"{base / med:.1f}x faster |")


if __name__ == "__main__":
    main()
