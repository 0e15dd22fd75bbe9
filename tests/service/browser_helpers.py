"""Debian's headless Chromium driven by selenium through Debian's chromedriver, for the tests that need a browser.

Chromium missing: those tests fail under CI (CI=true), where .ci/browser installs it; elsewhere they skip, saying
so. Selenium's own driver manager (which would download a driver) is never run: the driver is named.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.remote.webdriver import WebDriver

CHROMIUM = shutil.which("chromium")
CHROMEDRIVER = shutil.which("chromedriver")
IN_CI = os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def require_browser() -> None:
    """Return where Chromium and its driver are installed; else fail under CI and skip elsewhere, saying why."""
    if CHROMIUM and CHROMEDRIVER:
        return
    missing = " and ".join(n for n, p in (("chromium", CHROMIUM), ("chromedriver", CHROMEDRIVER)) if not p)
    message = f"{missing} not found: bash .ci/browser installs Debian's chromium and chromium-driver"
    if IN_CI:
        pytest.fail(message)
    pytest.skip(message)


@contextmanager
def chromium(camera_clip: Path | None = None) -> Iterator[WebDriver]:
    """A headless Chromium (camera and autoplay granted); with ``camera_clip``, its fake camera plays that Y4M."""
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM or ""
    for arg in (
        "--headless=new",
        "--no-sandbox",  # CI runs as root
        "--disable-dev-shm-usage",
        "--disable-gpu",
        "--window-size=900,1000",
        "--use-fake-ui-for-media-stream",  # grant the camera without a prompt
        "--use-fake-device-for-media-stream",
        "--autoplay-policy=no-user-gesture-required",
    ):
        options.add_argument(arg)
    if camera_clip is not None:
        options.add_argument(f"--use-file-for-fake-video-capture={camera_clip}")
    # Debian's driver, named: selenium's own driver manager (which would download one) is never run
    driver = webdriver.Chrome(options=options, service=Service(executable_path=CHROMEDRIVER))
    try:
        driver.set_script_timeout(30)
        yield driver
    finally:
        driver.quit()


