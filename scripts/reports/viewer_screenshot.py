"""A screenshot of ``mi-nerf view`` in headless Chromium (Debian's ``chromium``, driven by
playwright): the viewer is started on a free loopback port, the page opened at the run's
first test camera, and the PNG written once its frame is refined to the page's size. It prints the seconds from
opening the page to its first frame, the refined frame's readout, and the viewer process's
peak memory (Linux's VmHWM).

    .venv/bin/python scripts/reports/viewer_screenshot.py RUN --out docs/viewer.png
        [--width 800] [--height 500] [--output colour]

The browser test (tests/test_viewer_browser.py) starts and drives the viewer with the
functions of this script.
"""

from __future__ import annotations

import argparse
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

FRAME = re.compile(r"frame: \d+ ms at \d+x\d+")  # the readout of any frame
FINISHED = re.compile(r"frame: \d+ ms at \d+x\d+ \(level (\d+)/\1\)")  # the readout of a frame's last level
SOFTWARE_WEBGL_NOTICE = "webgl-software-rendering"  # viser's notice, closed before the screenshot
CHROMIUM_OPTIONS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader"]  # software WebGL, no GPU


def free_port() -> int:
    """A loopback port nothing listens on now."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def chromium() -> str:
    """The path of Debian's Chromium; SystemExit with the fix when it is missing."""
    path = shutil.which("chromium")
    if path is None:
        raise SystemExit("Chromium is missing: run scripts/setup.sh as root, or apt-get install -y chromium")
    return path


def start_viewer(run, port: int, timeout: float = 30.0) -> tuple[subprocess.Popen, str]:
    """``mi-nerf view RUN --port PORT`` in a new process, once it says where it listens:
    (the process, that line)."""
    viewer = subprocess.Popen([sys.executable, "-m", "mi_nerf.cli", "view", str(run), "--port", str(port)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    started, said = time.monotonic(), []
    for line in viewer.stdout:
        if line.startswith("viewer at"):
            return viewer, line
        said.append(line)
        if time.monotonic() - started > timeout:
            break
    status = stop_viewer(viewer)
    raise RuntimeError(f"mi-nerf view did not start in {timeout:.0f} s (exit status {status}): {''.join(said[-5:])}")


def stop_viewer(viewer: subprocess.Popen, timeout: float = 15.0) -> int:
    """Ctrl-C the viewer (killed if it does not end in ``timeout`` s); its exit status."""
    if viewer.poll() is None:
        viewer.send_signal(signal.SIGINT)
    try:
        return viewer.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        viewer.kill()
        return viewer.wait()


def peak_memory_gb(pid: int) -> float:
    """The peak resident memory (GB) of process ``pid`` so far (Linux's VmHWM; NaN elsewhere)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return float("nan")
    found = re.search(r"VmHWM:\s+(\d+) kB", status)
    return int(found.group(1)) / 1e6 if found else float("nan")


def pick(page, label: str, option: str) -> None:
    """Choose ``option`` in the viewer panel's dropdown ``label``."""
    page.get_by_label(label, exact=True).click()
    page.get_by_role("option", name=option, exact=True).click()


def settled_screenshot(page, timeout: float, interval_ms: int = 500) -> bytes:
    """A PNG of the page once two screenshots ``interval_ms`` apart are the same, or the last
    one after ``timeout`` s. The readout's text shows at once, but the browser decodes a
    frame's JPEG and uploads it as a texture afterwards, so the picture can lag the text."""
    deadline = time.monotonic() + timeout
    shot = page.screenshot(timeout=1000 * timeout)
    while time.monotonic() < deadline:
        page.wait_for_timeout(interval_ms)
        previous, shot = shot, page.screenshot(timeout=1000 * timeout)
        if shot == previous:
            break
    return shot


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run")
    parser.add_argument("--out", required=True, help="the PNG to write")
    parser.add_argument("--width", type=int, default=800)
    parser.add_argument("--height", type=int, default=500)
    parser.add_argument("--output", default="colour", help="the viewer's output to show")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the refined frame")
    arguments = parser.parse_args()
    from playwright.sync_api import sync_playwright

    from mi_nerf.data import files

    path, port = chromium(), free_port()
    viewer, _ = start_viewer(arguments.run, port)
    try:
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=path, args=CHROMIUM_OPTIONS)
            try:
                page = browser.new_page(viewport={"width": arguments.width, "height": arguments.height})
                opened = time.monotonic()
                page.goto(f"http://127.0.0.1:{port}")
                page.get_by_text(FRAME).wait_for(timeout=1000 * arguments.timeout)
                first = time.monotonic() - opened
                page.get_by_text(FINISHED).wait_for(timeout=1000 * arguments.timeout)
                if arguments.output != "colour":
                    pick(page, "output", arguments.output)
                    page.wait_for_timeout(500)
                    page.get_by_text(FINISHED).wait_for(timeout=1000 * arguments.timeout)
                notice = page.locator(f"#{SOFTWARE_WEBGL_NOTICE} .mantine-Notification-closeButton")
                if notice.count():
                    notice.click()
                picture = settled_screenshot(page, arguments.timeout)  # also waits out the notice's closing
                readout = page.get_by_text(FINISHED).inner_text()
            finally:
                browser.close()
        peak = peak_memory_gb(viewer.pid)
    finally:
        stop_viewer(viewer)
    print(f"first frame {first:.1f} s after opening the page; refined: {readout}; viewer peak memory "
          f"{peak:.2f} GB")
    Path(arguments.out).parent.mkdir(parents=True, exist_ok=True)
    with files.atomic_path(arguments.out) as temporary:
        Path(temporary).write_bytes(picture)
    print(f"wrote {arguments.out}")


if __name__ == "__main__":
    main()
