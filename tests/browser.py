"""Open a page in headless Chromium (Debian's package) and report what a reader would see go wrong."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def require_browser():
    """Skip where no browser is installed, except in CI, which must have one."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        missing = "playwright"
    else:
        missing = None if CHROMIUM else "chromium"
    if missing:
        if os.environ.get("CI"):
            pytest.fail(f"{missing} is not installed; .ci/run must install it")
        pytest.skip(f"{missing} is not installed")


def render(page_path: Path, screenshot: Path | None = None) -> dict:
    """Load a local HTML file; return image load states, console errors, requests that left the
    machine and the text of the first section heading."""
    from playwright.sync_api import sync_playwright

    errors, requests = [], []
    with sync_playwright() as p:
        # Playwright gives the browser a new empty profile of its own.
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        page = browser.new_page(viewport={"width": 1200, "height": 900})
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("request", lambda r: requests.append(r.url))
        page.goto(page_path.resolve().as_uri(), wait_until="load")
        images = page.evaluate("Array.from(document.images).map(i => [i.alt, i.complete, "
                               "i.naturalWidth, i.naturalHeight])")
        heading = page.evaluate("(document.querySelector('h2') || {}).textContent || ''")
        if screenshot is not None:
            page.screenshot(path=str(screenshot), full_page=False)
        browser.close()
    outside = [u for u in requests if not u.startswith(("file:", "data:"))]
    return {"images": images, "errors": errors, "outside_requests": outside,
            "first_heading": heading.strip()}
