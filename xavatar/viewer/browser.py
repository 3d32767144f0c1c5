"""Screenshots of the viewer in headless Chromium (tests, docs, the page-load benchmark)."""

import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from xavatar.errors import XAvatarError

CHROMIUM = "/usr/bin/chromium"


def find_chromium() -> str | None:
    """The Chromium binary: /usr/bin/chromium (Debian's package), else one on PATH."""
    if Path(CHROMIUM).is_file():
        return CHROMIUM
    return shutil.which("chromium") or shutil.which("chromium-browser")


def screenshot(
    url: str,
    png: str | Path,
    width: int = 800,
    height: int = 600,
    budget_ms: int = 8000,
    timeout: float = 120.0,
) -> float:
    """Open ``url`` in headless Chromium (software WebGL, no network beyond ``url``) and write a
    ``width`` × ``height`` screenshot to ``png`` after ``budget_ms`` of virtual time; → seconds."""
    chromium = find_chromium()
    if chromium is None:
        raise XAvatarError(
            f"{CHROMIUM} not found: install Debian's chromium package "
            "(apt-get install chromium; scripts/test.sh does this)"
        )
    png = Path(png)
    png.unlink(missing_ok=True)
    # Chromium's helper processes may still write to the profile as it exits: clean up leniently.
    with tempfile.TemporaryDirectory(
        prefix="xavatar-chromium-", ignore_cleanup_errors=True
    ) as profile:
        cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
               "--no-first-run", "--disable-background-networking", "--disable-component-update",
               "--disable-sync", f"--user-data-dir={profile}", f"--screenshot={png}",
               f"--window-size={width},{height}", f"--virtual-time-budget={budget_ms}",
               url]  # fmt: skip
        t0 = time.perf_counter()
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        seconds = time.perf_counter() - t0
    if not png.is_file():
        tail = (result.stderr or result.stdout).strip().splitlines()[-3:]
        raise XAvatarError(f"chromium wrote no screenshot (exit {result.returncode}): {tail}")
    return seconds
