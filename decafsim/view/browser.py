"""A headless Chromium page of a viser server: ``decafsim view --screenshot`` and the browser tests.

playwright's Python wheel drives the system's Chromium (Debian's ``chromium`` package) through
``executable_path``; playwright's own browser downloads are never used. WebGL runs on
SwiftShader (Chromium's CPU renderer), so no GPU or display is needed.
"""

import io
import os
import shutil
import time

import numpy as np

from .server import ViewerError

__all__ = ["INSTALL_HINT", "chromium_path", "HeadlessPage", "image_of", "scene_region", "head_drawn"]

INSTALL_HINT = ("the browser view needs Debian's chromium and playwright: `apt-get install -y chromium` and "
                "`pip install 'decafsim[view]'` (or `make install`)")

_CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
_CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                  "--disable-dev-shm-usage"]


def chromium_path() -> str:
    """The Chromium executable: ``$DECAFSIM_CHROMIUM``, else the first of chromium / chromium-browser /
    google-chrome on PATH. Raises ViewerError with :data:`INSTALL_HINT` when there is none."""
    explicit = os.environ.get("DECAFSIM_CHROMIUM")
    if explicit:
        if not os.access(explicit, os.X_OK):
            raise ViewerError(f"DECAFSIM_CHROMIUM={explicit} is not an executable; {INSTALL_HINT}")
        return explicit
    for name in _CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    raise ViewerError(f"no Chromium on PATH ({', '.join(_CHROMIUM_NAMES)}); {INSTALL_HINT}")


def image_of(png: bytes) -> np.ndarray:
    """uint8 RGB [H, W, 3] of PNG bytes."""
    from .._optional import require

    Image = require("PIL.Image")
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def scene_region(rgb: np.ndarray) -> np.ndarray:
    """The part of a page picture where viser draws the scene and no panel lies over it: the left 62 %
    of the width below the top 20 % (the control panel is on the right, notifications at the top left)."""
    H, W = rgb.shape[:2]
    return rgb[int(0.2 * H):, : int(0.62 * W)]


def head_drawn(rgb: np.ndarray, *, min_fraction: float = 0.03) -> bool:
    """Whether the scene region of a page picture (uint8 RGB [H, W, 3]) shows a coloured object: at least
    ``min_fraction`` of its pixels differ from the background (its top-left pixel) by more than 40 of 255 in
    some channel and have a saturation (max - min channel) above 40."""
    region = scene_region(rgb).astype(np.int16)
    background = region[0, 0]
    differs = np.abs(region - background).max(axis=2) > 40
    saturated = (region.max(axis=2) - region.min(axis=2)) > 40
    return float((differs & saturated).mean()) >= min_fraction


class HeadlessPage:
    """The page at ``url`` in headless Chromium, ``width`` x ``height`` CSS pixels (a context manager).

    ``screenshot()`` -> PNG bytes of the page; ``canvas()`` -> RGB array of the page.
    """

    def __init__(self, url: str, *, width: int = 1200, height: int = 800, timeout_s: float = 60.0):
        try:
            from playwright.sync_api import sync_playwright
        except ImportError:
            raise ViewerError(f"playwright is not installed; {INSTALL_HINT}") from None
        executable = chromium_path()
        self._pw = sync_playwright().start()
        try:
            self.browser = self._pw.chromium.launch(executable_path=executable, headless=True, args=_CHROMIUM_ARGS)
            self.page = self.browser.new_page(viewport={"width": int(width), "height": int(height)})
            self.page.goto(url, timeout=timeout_s * 1e3)
        except Exception as exc:  # playwright's errors carry the browser's own explanation
            self.close()
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ViewerError(f"headless Chromium ({executable}) could not open {url}: {first}") from None

    def goto(self, url: str, *, timeout_s: float = 60.0):
        """Open another page in the same browser."""
        self.page.goto(url, timeout=timeout_s * 1e3)

    def hide_notifications(self):
        """Hide viser's notifications (e.g. "Software WebGL rendering detected") from the pictures."""
        self.page.add_style_tag(content='[class*="Notification"], [class*="notification"] { display: none !important; }')

    def screenshot(self, path=None) -> bytes:
        return self.page.screenshot(path=None if path is None else os.fspath(path))

    def canvas(self) -> np.ndarray:
        """The page as uint8 RGB [H, W, 3]."""
        return image_of(self.screenshot())

    def wait_until(self, ready, *, timeout_s: float = 60.0, what: str = "the scene") -> np.ndarray:
        """Screenshots every 0.3 s until ``ready(rgb)`` is true; returns that picture.

        Raises:
            ViewerError: not ready within ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            rgb = self.canvas()
            if ready(rgb):
                return rgb
            if time.monotonic() > deadline:
                raise ViewerError(f"headless Chromium did not show {what} within {timeout_s:.0f} s")
            time.sleep(0.3)

    def close(self):
        browser = getattr(self, "browser", None)
        if browser is not None:
            browser.close()
        self._pw.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
