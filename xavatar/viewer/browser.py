"""Screenshots of the viewer in headless Chromium (tests, docs, the page-load benchmark).

Chromium is driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``: JSON
messages, each ended by a NUL byte, commands on the child's fd 3, replies on its fd 4), and the
page is captured in wall-clock time until it shows what the caller waits for. An earlier version
used ``--screenshot --virtual-time-budget``; on a fresh CI machine that Chromium never returned
(virtual time need not advance while a page holds a websocket open), so nothing here relies on
virtual time, and every wait is bounded.
"""

import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from xavatar.errors import XAvatarError

CHROMIUM = "/usr/bin/chromium"


def find_chromium() -> str | None:
    """The Chromium binary: /usr/bin/chromium (Debian's package), else one on PATH."""
    if Path(CHROMIUM).is_file():
        return CHROMIUM
    return shutil.which("chromium") or shutil.which("chromium-browser")


class DevToolsPipe:
    """A minimal DevTools-protocol client over Chromium's ``--remote-debugging-pipe``."""

    def __init__(self, chromium: str, args: list[str]):
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()
        # Chromium expects its command pipe on fd 3 and its reply pipe on fd 4. Move both
        # ends above 4 first so the dup2 calls in the child cannot clobber one another.
        high_r = fcntl.fcntl(to_child_r, fcntl.F_DUPFD, 5)
        high_w = fcntl.fcntl(from_child_w, fcntl.F_DUPFD, 5)
        os.close(to_child_r)
        os.close(from_child_w)

        def child_fds():
            os.dup2(high_r, 3)
            os.dup2(high_w, 4)

        self.process = subprocess.Popen(
            [chromium, "--remote-debugging-pipe", *args],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            pass_fds=(3, 4),
            preexec_fn=child_fds,  # noqa: PLW1509 (no threads in play when it runs)
        )
        os.close(high_r)
        os.close(high_w)
        self._buffer = b""
        self._next_id = 0

    def send(self, method: str, params: dict | None = None, session: str | None = None,
             timeout: float = 30.0) -> dict:  # fmt: skip
        """Send one command and wait (≤ ``timeout`` s) for its reply; → its ``result``."""
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params or {}}
        if session is not None:
            message["sessionId"] = session
        os.write(self._to_child, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            reply = self._read(deadline)
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise XAvatarError(f"chromium: {method} failed: {reply['error']}")
                return reply.get("result", {})

    def _read(self, deadline: float) -> dict:
        while b"\0" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                raise XAvatarError("chromium stopped answering (DevTools pipe timed out)")
            ready, _, _ = select.select([self._from_child], [], [], left)
            if ready:
                chunk = os.read(self._from_child, 1 << 20)
                if not chunk:
                    raise XAvatarError(f"chromium exited (code {self.process.poll()})")
                self._buffer += chunk
        message, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(message)

    def close(self) -> None:
        try:
            self.send("Browser.close", timeout=5.0)
        except XAvatarError:
            pass
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        os.close(self._to_child)
        os.close(self._from_child)


def screenshot(
    url: str,
    png: str | Path,
    width: int = 800,
    height: int = 600,
    until: Callable[[np.ndarray], bool] | None = None,
    settle: float = 3.0,
    timeout: float = 120.0,
    interval: float = 1.0,
) -> float:
    """Open ``url`` in headless Chromium (software WebGL, no network beyond ``url``) and write
    a ``width`` × ``height`` PNG screenshot to ``png``.

    Without ``until`` the page is captured ``settle`` s after it loaded. With it, the page is
    captured every ``interval`` s until ``until(image)`` holds for the image (H, W, 3 uint8), or
    ``timeout`` s have passed; the last capture is written either way (the caller checks it).
    → seconds from navigation to the written capture."""
    chromium = find_chromium()
    if chromium is None:
        raise XAvatarError(
            f"{CHROMIUM} not found: install Debian's chromium package "
            "(apt-get install chromium; scripts/test.sh does this)"
        )
    import imageio.v3 as iio

    png = Path(png)
    png.unlink(missing_ok=True)
    # Chromium's helper processes may still write to the profile as it exits: clean up leniently.
    with tempfile.TemporaryDirectory(
        prefix="xavatar-chromium-", ignore_cleanup_errors=True
    ) as profile:
        args = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                "--no-first-run", "--disable-background-networking", "--disable-component-update",
                "--disable-sync", "--disable-dev-shm-usage", f"--user-data-dir={profile}",
                f"--window-size={width},{height}", "about:blank"]  # fmt: skip
        browser = DevToolsPipe(chromium, args)
        try:
            t0 = time.perf_counter()
            deadline = time.monotonic() + timeout
            pages = [t for t in browser.send("Target.getTargets")["targetInfos"]
                     if t["type"] == "page"]  # fmt: skip
            if pages:
                target = pages[0]["targetId"]
            else:
                target = browser.send("Target.createTarget", {"url": "about:blank"})["targetId"]
            session = browser.send(
                "Target.attachToTarget", {"targetId": target, "flatten": True}
            )["sessionId"]
            browser.send("Emulation.setDeviceMetricsOverride",
                         {"width": width, "height": height, "deviceScaleFactor": 1,
                          "mobile": False}, session)  # fmt: skip
            browser.send("Page.navigate", {"url": url}, session, timeout=timeout)
            if until is None:
                time.sleep(settle)
            shot, error = None, None
            while True:
                # right after navigating, the page may still be swapping renderer processes
                # ("Not attached to an active page"): such a capture is retried
                try:
                    data = browser.send("Page.captureScreenshot", {"format": "png"}, session,
                                        timeout=max(deadline - time.monotonic(), 5.0))  # fmt: skip
                    shot = base64.b64decode(data["data"])
                    seconds = time.perf_counter() - t0
                except XAvatarError as exc:
                    error = exc
                if shot is not None and (until is None or until(iio.imread(shot)[..., :3])):
                    break
                if time.monotonic() >= deadline or browser.process.poll() is not None:
                    break
                time.sleep(interval)
            if shot is None:
                raise XAvatarError(f"chromium captured no screenshot of {url}: {error}")
        finally:
            browser.close()
    png.write_bytes(shot)
    return seconds
