"""Headless chromium as sitelens drives it (Playwright, Debian's package): for the pictures of
the live page and of the model viewer. WebGL works through SwiftShader with these flags."""
from __future__ import annotations

from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
