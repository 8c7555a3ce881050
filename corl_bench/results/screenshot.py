"""A picture of the HTML leaderboard page, taken by headless Chromium (`corl-report --screenshot`)."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from corl_bench.fsutil import atomic_write_bytes

#: The window the picture is taken in: the width the page is laid out for, and the top of the page.
WIDTH, HEIGHT = 1400, 1800
# the virtual time budget lets the page (and its script) finish before the picture on a busy machine
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-sync",
         "--disable-background-networking", "--disable-component-update", "--hide-scrollbars",
         "--virtual-time-budget=10000"]


class ScreenshotError(RuntimeError):
    """No Chromium, or it failed: the message says which and what to do."""


def chromium() -> str | None:
    """The Chromium executable on PATH ($CORL_BENCH_CHROMIUM first), or None."""
    env = os.environ.get("CORL_BENCH_CHROMIUM")
    if env:
        return shutil.which(env)
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        found = shutil.which(name)
        if found:
            return found
    return None


def screenshot(page: str, png: Path, width: int = WIDTH, height: int = HEIGHT, timeout: float = 180.0) -> Path:
    """The top `width` x `height` pixels of the HTML `page` (its text) as a PNG at `png`, written atomically."""
    exe = chromium()
    if exe is None:
        raise ScreenshotError("no Chromium found (install it, e.g. apt-get install chromium, or set "
                              "CORL_BENCH_CHROMIUM to its path)")
    with tempfile.TemporaryDirectory(prefix="corl-report-shot-") as tmp:
        html = Path(tmp) / "index.html"
        html.write_text(page, encoding="utf-8")
        out = Path(tmp) / "page.png"
        try:
            p = subprocess.run([exe, *FLAGS, f"--user-data-dir={Path(tmp) / 'profile'}",
                                f"--window-size={width},{height}", f"--screenshot={out}", html.as_uri()],
                               capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            raise ScreenshotError(f"Chromium took over {timeout:.0f} s") from None
        if p.returncode != 0 or not out.is_file():
            last = (p.stderr.strip().splitlines() or ["no output"])[-1]
            raise ScreenshotError(f"Chromium failed (exit {p.returncode}): {last}")
        png.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(png, out.read_bytes())
    return png
