"""Look at a report the way a user does: open ``index.html`` in headless Chromium, read back
how many figures decoded (the page's inline script writes the count into ``<body>``) and keep
a screenshot of the first screen."""

from __future__ import annotations

import logging
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from lunarsim.datasets.atomic import write_bytes
from lunarsim.errors import BackendError

log = logging.getLogger(__name__)

#: Executable names tried, in order.
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
#: What to tell a user who has none.
INSTALL_HINT = "chromium not installed: apt-get install chromium"

_LOADED = re.compile(r'data-figures-loaded="(\d+)"')
_TOTAL = re.compile(r'data-figures-total="(\d+)"')


def find_browser() -> str | None:
    """Path of a Chromium-family browser on ``PATH``, or None."""
    return next((p for name in BROWSERS if (p := shutil.which(name))), None)


@dataclass(frozen=True)
class BrowserCheck:
    """What the browser saw.

    Attributes
    ----------
    loaded, total : int
        Images that decoded, and images on the page.
    screenshot : Path or None
        The screenshot written (PNG), if one was asked for.
    """

    loaded: int
    total: int
    screenshot: Path | None

    @property
    def ok(self) -> bool:
        return self.loaded == self.total


def _run(cmd: list[str], timeout_s: float) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired:
        raise BackendError(f"{cmd[0]}: no answer within {timeout_s:.0f} s") from None


def check_in_browser(index_html: str | Path, *, screenshot: str | Path | None = None, browser: str | None = None,
                     width: int = 1280, height: int = 2000, timeout_s: float = 120.0) -> BrowserCheck:
    """Render ``index_html`` in headless Chromium; count the figures that loaded.

    Parameters
    ----------
    index_html : path-like
        The report page.
    screenshot : path-like, optional
        Where to write a ``width`` x ``height`` screenshot (PNG, written atomically).
    browser : str, optional
        The browser executable (default: :func:`find_browser`).
    timeout_s : float
        Limit for each browser run [s].

    Raises
    ------
    BackendError
        No browser, or it did not render the page.
    """
    browser = browser or find_browser()
    if browser is None:
        raise BackendError(INSTALL_HINT)
    url = Path(index_html).absolute().as_uri()
    with tempfile.TemporaryDirectory(prefix="lunarsim-chromium-") as tmp:
        base = [browser, "--headless", "--disable-gpu", "--no-sandbox", "--no-first-run", "--hide-scrollbars",
                f"--user-data-dir={tmp}", "--virtual-time-budget=10000"]
        r = _run([*base, "--dump-dom", url], timeout_s)
        loaded, total = _LOADED.search(r.stdout), _TOTAL.search(r.stdout)
        if loaded is None or total is None:
            tail = (r.stderr or "").strip().splitlines()[-3:]
            raise BackendError(f"{browser} did not run the report's check script on {url} "
                               f"(exit {r.returncode}): {' | '.join(tail)}")
        shot = None
        if screenshot is not None:
            png = Path(tmp) / "shot.png"
            r = _run([*base, f"--screenshot={png}", f"--window-size={width},{height}", url], timeout_s)
            if not png.is_file():
                raise BackendError(f"{browser} wrote no screenshot of {url} (exit {r.returncode})")
            shot = Path(screenshot)
            write_bytes(shot, png.read_bytes())
    res = BrowserCheck(int(loaded.group(1)), int(total.group(1)), shot)
    log.info("%s: %d of %d figures loaded in %s", index_html, res.loaded, res.total, browser)
    return res
