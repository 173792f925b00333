"""Fixtures for the browser tests: real headless Chromium (Debian's package) via Playwright.

Skips cleanly, with the reason, when ``/usr/bin/chromium`` or the ``playwright`` package is
missing (install with ``apt-get install -y chromium``; never ``playwright install``). CI
installs both, so these tests run there.

Screenshots are kept under ``web/artifacts/`` (gitignored; the ``WORKBENCH_ARTIFACTS``
environment variable moves it), and each test prints where.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")
# From the project notes: software WebGL (SwiftShader) without a GPU, no network chatter.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]


def _skip_reason() -> str | None:
    if not CHROMIUM.exists():
        return (
            f"{CHROMIUM} not found: install Debian's chromium (apt-get install -y chromium) "
            "to run the browser tests; CI installs it"
        )
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright Python package is not installed (pip install playwright)"
    return None


def pytest_collection_modifyitems(config, items):
    reason = _skip_reason()
    here = Path(__file__).parent
    for item in items:
        if Path(str(item.fspath)).parent == here:
            item.add_marker(pytest.mark.browser)
            if reason is not None:
                item.add_marker(pytest.mark.skip(reason=reason))


@pytest.fixture(scope="session")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        yield b
        b.close()


@pytest.fixture
def page(browser):
    context = browser.new_context(viewport={"width": 1000, "height": 700})
    pg = context.new_page()
    pg.set_default_timeout(120_000)
    yield pg
    context.close()


@pytest.fixture(scope="session")
def artifacts() -> Path:
    d = Path(os.environ.get("WORKBENCH_ARTIFACTS", Path(__file__).parents[1] / "artifacts"))
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    print(f"\nbrowser test screenshots: {d}")
    return d
