"""``mi-nerf view`` in a real browser: Debian's Chromium driven by playwright.

One test, bounded in time: it starts the viewer on a small trained run, waits for the first
fully refined frame, checks the screenshot shows the render (not a blank page), moves the
camera with the mouse and checks the frame changes, switches to the depth error at a test
camera and checks the panel's AbsRel is depth-eval's for that view, then stops the server
with Ctrl-C and checks the port is free. Without Chromium it fails (scripts/setup.sh
installs it)."""

import io
import re
import shutil
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from support import NO_VALIDATION, run_cli

VIEWPORT = {"width": 640, "height": 400}
REGION = (slice(40, 380), slice(40, 360))  # rows, columns of the screenshot left of the panel
FINISHED = re.compile(r"frame: \d+ ms at \d+x\d+ \(level (\d+)/\1\)")  # the last level of a frame
TIMEOUT_MS = 25_000


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _screenshot(page) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB"), dtype=np.float64)[REGION] / 255.0


def _pick(page, label: str, option: str) -> None:
    """Choose ``option`` in the panel's dropdown ``label`` (a Mantine select)."""
    page.get_by_label(label, exact=True).click()
    page.get_by_role("option", name=option, exact=True).click()


@pytest.fixture(scope="module")
def viewed_run(sphere_dataset, tmp_path_factory):
    """A tiny run trained long enough (60 steps) to render the sphere's colours."""
    run = tmp_path_factory.mktemp("viewer") / "run"
    assert run_cli(["train", sphere_dataset, "--out", run, "--preset", "tiny", *NO_VALIDATION, "--iters", "60"]) == 0
    return run


@pytest.mark.slow
def test_the_viewer_in_chromium(viewed_run, sphere_dataset, tmp_path):
    from playwright.sync_api import sync_playwright

    from mi_nerf.data import files
    from mi_nerf.evaluation import depth_eval
    from mi_nerf.viewer import serve

    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.fail("Chromium is missing: run scripts/setup.sh as root, or apt-get install -y chromium")
    port = _free_port()
    viewer = subprocess.Popen([sys.executable, "-m", "mi_nerf.cli", "view", str(viewed_run), "--port", str(port)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        started = time.monotonic()
        for line in viewer.stdout:
            if line.startswith("viewer at"):
                break
            assert time.monotonic() - started < 30, "the viewer did not start in 30 s"
        assert f"http://127.0.0.1:{port}" in line and "this machine only" in line
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=chromium,
                                                 args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
            try:
                page = browser.new_page(viewport=VIEWPORT)
                page.goto(f"http://127.0.0.1:{port}")
                readout = page.get_by_text(FINISHED)
                readout.wait_for(timeout=TIMEOUT_MS)
                first = _screenshot(page)
                assert first.std(axis=(0, 1)).max() > 0.03, "the render region is blank"
                truth = files.read_png(sphere_dataset / "test" / "r_0.png")
                sphere = truth[truth[..., 3] > 0.5][:, :3].mean(axis=0)  # the sphere's mean colour
                near = np.abs(first - sphere).max(axis=-1) < 0.08
                assert near.mean() > 0.02, f"the sphere's colour {sphere} is not on the page"

                before = readout.inner_text()
                page.mouse.move(200, 200)
                page.mouse.down()
                page.mouse.move(280, 215, steps=6)
                page.mouse.up()
                page.wait_for_function("text => !document.body.innerText.includes(text)", arg=before,
                                       timeout=TIMEOUT_MS)
                readout.wait_for(timeout=TIMEOUT_MS)
                moved = _screenshot(page)
                assert np.abs(moved - first).mean() > 0.005, "the frame did not change with the camera"

                _pick(page, "dataset camera", "test r_0")
                _pick(page, "output", "depth error")
                metrics = page.get_by_text(re.compile(r"AbsRel \S+"))
                metrics.wait_for(timeout=TIMEOUT_MS)
                shown = re.search(r"test r_0\s*\(expected depth\): AbsRel (\S+) · δ<1.01 (\S+)", metrics.inner_text())
                assert shown is not None, metrics.inner_text()
            finally:
                browser.close()
        assert run_cli(["render", viewed_run, "--split", "test", "--out", tmp_path / "test"]) == 0
        scored = depth_eval.evaluate(tmp_path / "test", sphere_dataset / "test").report["views"][0]
        assert scored["file"] == "r_0_depth.exr"
        assert shown.groups() == (f"{scored['abs_rel']:.6f}", f"{scored['delta_1.01']:.6f}")
    finally:
        if viewer.poll() is None:
            viewer.send_signal(signal.SIGINT)
        try:
            viewer.wait(timeout=15)
        except subprocess.TimeoutExpired:
            viewer.kill()
            viewer.wait()
    assert viewer.returncode == 0
    serve.check_address("127.0.0.1", port)  # the port is free again
