"""``mi-nerf view`` in a real browser: Debian's Chromium driven by playwright.

One test, bounded in time: it starts the viewer on a small trained run, waits for the first
fully refined frame, checks the screenshot shows the render (not a blank page), moves the
camera with the mouse and checks the frame changes, switches to the depth error at a test
camera and checks the panel's AbsRel is depth-eval's for that view (after clicking a
camera's frustum moved the tab to that camera), then stops the server
with Ctrl-C and checks the port is free. Without Chromium it fails (scripts/setup.sh
installs it). The viewer is started and driven with scripts/reports/viewer_screenshot.py's
functions."""

import io
import re
import time

import numpy as np
import pytest
from support import NO_VALIDATION, load_script, run_cli

VIEWPORT = {"width": 640, "height": 400}
REGION = (slice(185, 345), slice(150, 470))  # rows, columns of the screenshot below the notice and the panel
TIMEOUT_MS = 60_000  # per wait: frames take seconds on 2 busy cores


def _screenshot(page) -> np.ndarray:
    from PIL import Image

    picture = Image.open(io.BytesIO(page.screenshot(timeout=TIMEOUT_MS))).convert("RGB")
    return np.asarray(picture, dtype=np.float64)[REGION] / 255.0


def _screenshot_once(page, shown, timeout: float = TIMEOUT_MS) -> np.ndarray:
    """The render region once ``shown(region)`` holds, or the last one taken at ``timeout`` ms.
    The readout's text is set synchronously, but the browser decodes the frame's JPEG and
    uploads it as a texture asynchronously, so on busy cores the picture lags the text."""
    deadline = time.monotonic() + timeout / 1000
    while True:
        region = _screenshot(page)
        if shown(region) or time.monotonic() > deadline:
            return region
        page.wait_for_timeout(250)


def _not_blank(region: np.ndarray) -> bool:
    return region.std(axis=(0, 1)).max() > 0.03


def _frustum_on_page(run) -> tuple[str, str, tuple[float, float]]:
    """(a dataset camera, another one whose frustum image's centre the page shows from the
    first, away from the panel and not hidden as too near, and that page pixel)."""
    from mi_nerf.training import run_folder
    from mi_nerf.viewer import session, viewpoints

    _, dataset = run_folder.open_run(run)
    cameras = session.dataset_cameras(dataset)
    box = session.splits.scene_bounds(dataset).box
    diagonal = float(np.linalg.norm(box[1] - box[0]))
    depth = session.FRUSTUM_SCALE * diagonal
    width, height = VIEWPORT["width"], VIEWPORT["height"]
    for viewer in cameras:
        focal = 0.5 * height / np.tan(0.5 * viewpoints.vertical_fov(viewer.intrinsics))
        for camera in cameras:
            centre = camera.camera_to_world[:3, 3] - camera.camera_to_world[:3, 2] * depth
            x, y, z, _ = np.linalg.inv(viewer.camera_to_world) @ np.append(centre, 1.0)
            apart = np.linalg.norm(camera.camera_to_world[:3, 3] - viewer.camera_to_world[:3, 3])
            if camera is viewer or z >= 0 or apart < session.HIDE_WITHIN * diagonal:
                continue  # behind, or hidden from there
            column, row = width / 2 + focal * x / -z, height / 2 - focal * y / -z
            if 20 < column < width - 20 and 20 < row < height - 20 and (column < width - 340 or row > 200):  # not
                # under the panel (top right)
                return viewer.name, camera.name, (float(column), float(row))
    pytest.fail("no dataset camera's frustum is on the page from another")


def _scored(camera: str) -> str:
    """A pattern of the panel's depth-error line for dataset camera ``camera``: (AbsRel, δ<1.01)."""
    return re.escape(camera) + r"\s*\(expected depth\): AbsRel (\S+) · δ<1.01 (\S+)"


def _wait_for_text(page, pattern: str, timeout: float = TIMEOUT_MS) -> None:
    """Wait until the page's text matches the regular expression ``pattern``."""
    page.wait_for_function("pattern => new RegExp(pattern).test(document.body.innerText)", arg=pattern,
                           timeout=timeout)


def _jump_by_frustum(page, driver, start: str, name: str, pixel: tuple[float, float]) -> None:
    """With the depth error shown, stand at dataset camera ``start`` and click camera ``name``'s
    frustum at ``pixel`` until the tab jumps there and scores it. The panel scores a dataset
    camera only once the browser's camera has reached it, so each click waits for that, and a
    missed one is tried again (on 2 busy cores a camera's move takes seconds)."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    deadline = time.monotonic() + TIMEOUT_MS / 1000
    while True:
        if page.locator(f'input[value="{start}"]').count() == 0:  # the first try, or a click on another frustum
            driver.pick(page, "dataset camera", start)
        _wait_for_text(page, _scored(start))
        page.mouse.click(*pixel)
        try:
            _wait_for_text(page, _scored(name), timeout=5000)
            return
        except PlaywrightTimeout:
            if time.monotonic() > deadline:
                raise


@pytest.fixture(scope="module")
def viewed_dataset(make_dataset):
    """The sphere at 24 x 16 with 16 training cameras: enough that one's frustum is in view from another."""
    return make_dataset("sphere", 24, 16, (16, 1, 2), spp=8)


@pytest.fixture(scope="module")
def viewed_run(viewed_dataset, tmp_path_factory):
    """A tiny run trained long enough (60 steps) to render the sphere's colours."""
    run = tmp_path_factory.mktemp("viewer") / "run"
    assert run_cli(["train", viewed_dataset, "--out", run, "--preset", "tiny", *NO_VALIDATION, "--iters", "60"]) == 0
    return run


@pytest.mark.slow
def test_the_viewer_in_chromium(viewed_run, viewed_dataset, tmp_path):
    from playwright.sync_api import sync_playwright

    from mi_nerf.data import files
    from mi_nerf.evaluation import depth_eval
    from mi_nerf.viewer import serve

    driver = load_script("reports/viewer_screenshot.py")
    try:
        chromium = driver.chromium()
    except SystemExit as missing:
        pytest.fail(str(missing))
    port = driver.free_port()
    viewer, line = driver.start_viewer(viewed_run, port)
    try:
        assert f"http://127.0.0.1:{port}" in line and "this machine only" in line
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=chromium, args=driver.CHROMIUM_OPTIONS)
            try:
                page = browser.new_page(viewport=VIEWPORT)
                page.goto(f"http://127.0.0.1:{port}")
                readout = page.get_by_text(driver.FINISHED)
                readout.wait_for(timeout=TIMEOUT_MS)
                truth = files.read_png(viewed_dataset / "test" / "r_0.png")
                sphere = truth[truth[..., 3] > 0.5][:, :3].mean(axis=0)  # the sphere's mean colour

                def near_sphere(region: np.ndarray) -> float:
                    """The fraction of the region's pixels within 0.08 of the sphere's colour."""
                    return float((np.abs(region - sphere).max(axis=-1) < 0.08).mean())

                first = _screenshot_once(page, lambda region: _not_blank(region) and near_sphere(region) > 0.02)
                assert _not_blank(first), "the render region is blank"
                assert near_sphere(first) > 0.02, f"the sphere's colour {sphere} is not on the page"

                before = readout.inner_text()
                page.mouse.move(200, 200)
                page.mouse.down()
                page.mouse.move(280, 215, steps=6)
                page.mouse.up()
                page.wait_for_function("text => !document.body.innerText.includes(text)", arg=before,
                                       timeout=TIMEOUT_MS)
                readout.wait_for(timeout=TIMEOUT_MS)
                moved = _screenshot_once(page, lambda region: np.abs(region - first).mean() > 0.005)
                assert np.abs(moved - first).mean() > 0.005, "the frame did not change with the camera"

                notice = page.locator(f"#{driver.SOFTWARE_WEBGL_NOTICE} .mantine-Notification-closeButton")
                if notice.count():
                    notice.click()
                driver.pick(page, "output", "depth error")
                _jump_by_frustum(page, driver, *_frustum_on_page(viewed_run))
                driver.pick(page, "dataset camera", "test r_0")
                _wait_for_text(page, _scored("test r_0"))
                shown = re.search(_scored("test r_0"), page.inner_text("body"))
            finally:
                browser.close()
        assert run_cli(["render", viewed_run, "--split", "test", "--out", tmp_path / "test"]) == 0
        scored = depth_eval.evaluate(tmp_path / "test", viewed_dataset / "test").report["views"][0]
        assert scored["file"] == "r_0_depth.exr"
        assert shown.groups() == (f"{scored['abs_rel']:.6f}", f"{scored['delta_1.01']:.6f}")
    finally:
        status = driver.stop_viewer(viewer)
    assert status == 0
    serve.check_address("127.0.0.1", port)  # the port is free again
