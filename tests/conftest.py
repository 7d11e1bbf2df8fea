"""Fixtures shared by the real-browser tests (tests/test_web.py, tests/test_browser.py)."""

from __future__ import annotations

import pytest

from study_server.bench.browser import chromium_missing, launch


def pytest_sessionstart(session):
    """Build (or load) the DQN learner's C++ pass before any test runs: its first build on a
    machine takes ~80 s of one core, which a test waiting on a session's worker must not absorb
    (and the tests' subprocesses then find it built)."""
    from study_server.copilot import native

    native.load()


def pytest_collection_modifyitems(config, items):
    """Every test marked ``browser`` is skipped, with the reason, where Debian's chromium is
    missing: the mark alone says it, whether or not the test uses the ``browser`` fixture."""
    missing = chromium_missing()
    if missing is None:
        return
    skip = pytest.mark.skip(reason=str(missing))
    for item in items:
        if item.get_closest_marker("browser") is not None:
            item.add_marker(skip)


@pytest.fixture(scope="module")
def browser():
    """Headless Debian chromium driven by playwright; skips where it is not installed."""
    if chromium_missing() is not None:
        pytest.skip(str(chromium_missing()))
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = launch(pw)
        yield b
        b.close()


@pytest.fixture
def page(browser):
    """A fresh 1280 x 720 page in its own context (no cookies or storage shared)."""
    context = browser.new_context(viewport={"width": 1280, "height": 720})
    p = context.new_page()
    yield p
    context.close()
