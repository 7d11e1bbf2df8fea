"""The tests' fixtures: the real browser and its pages, the ``screenshot`` of the tests that write
docs/screenshots/ (``make screenshots``), and a small played study. What the tests share that is
not a fixture is in helpers.py."""

from __future__ import annotations

import io
import os
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import full_pilot, shipped_smoke

from study_server.clients.browser import chromium_missing, launch
from study_server.copilot.full_pilot import make_pilot
from study_server.experimenter.bot import drive
from study_server.server.game_loop import AcceleratedClock, PilotKeys
from study_server.server.registry import SessionRegistry
from study_server.server.storage import ParticipantStore


def pytest_sessionstart(session):
    """Build (or load) the DQN learner's C++ pass before any test runs: its first build on a
    machine takes ~80 s of one core, which a test waiting on a session's worker must not absorb
    (and the tests' subprocesses then find it built)."""
    from study_server.copilot import native

    native.load()


# Module fixtures that play whole studies (a minute or more each on this machine's two cores).
PLAYED_STUDIES = {"study", "data", "written", "bots", "locked_study"}


def pytest_collection_modifyitems(config, items):
    """Every test marked ``browser`` is skipped, with the reason, where Debian's chromium is
    missing: the mark alone says it, whether or not the test uses the ``browser`` fixture.

    Under pytest-xdist (``make test``: ``--dist loadgroup``) the tests of a module that uses one
    of the ``PLAYED_STUDIES`` run in one process, which plays it once; every other test goes to
    whichever process is free (a browser takes a second or two to start in each). The files'
    order is kept: it mixes the tests that compute (trainings) with those that wait (servers,
    browsers), which share the two cores better than the slow tier first (tried with 6 processes:
    after 20 minutes, at load 15-18, a quarter of the tests had ended, four of them failed)."""
    for item in items:
        if PLAYED_STUDIES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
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
def new_page(browser):
    """``new_page(width=1280, height=720, **options)``: a page in a browser context of its own
    (no cookies or storage shared; ``options`` go to ``browser.new_context``), closed after the
    test, passed or failed. A page left open goes on drawing (software GL) and reconnecting to
    its stopped server for the rest of the module: with five of them on a loaded machine, the
    later tests' pages fell behind their timeouts."""
    contexts = []

    def make(width: int = 1280, height: int = 720, **options):
        viewport = {"width": width, "height": height}
        contexts.append(browser.new_context(viewport=viewport, **options))
        return contexts[-1].new_page()

    yield make
    for context in contexts:
        context.close()


@pytest.fixture
def page(new_page):
    """A fresh 1280 x 720 page in its own context."""
    return new_page()


SCREENSHOTS = Path(__file__).resolve().parents[1] / "docs" / "screenshots"


def _save_png(png: bytes, path: Path) -> None:
    """A small PNG: at most 1280 x 800, 64 colours (the pages are flat colours and text)."""
    from PIL import Image

    img = Image.open(io.BytesIO(png)).convert("RGB")
    img.thumbnail((1280, 800))
    img.quantize(colors=64, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


@pytest.fixture
def screenshot(tmp_path):
    """``screenshot(page, name)`` saves what ``page`` shows as ``name``.png: into docs/screenshots/
    when STUDY_SCREENSHOTS=1 (``make screenshots``), else into a temporary folder, so that the
    test runs, and checks what it photographs, either way. A picture over 1280 x 800, or so small
    a file that the page is nearly empty, fails the test."""
    out = SCREENSHOTS if os.environ.get("STUDY_SCREENSHOTS") == "1" else tmp_path / "shots"
    out.mkdir(parents=True, exist_ok=True)

    def save(page, name: str, settle_s: float = 0.6) -> Path:
        from PIL import Image

        time.sleep(settle_s)  # the page has drawn what it was sent
        path = out / f"{name}.png"
        _save_png(page.screenshot(), path)
        with Image.open(path) as img:
            assert img.size[0] <= 1280 and img.size[1] <= 800, (name, img.size)
        assert 5_000 < path.stat().st_size < 150_000, (name, path.stat().st_size)
        return path

    return save


@pytest.fixture(scope="module")
def protocol():
    """``protocols/smoke.toml`` as shipped (``helpers.shipped_smoke``), loaded once per module."""
    return shipped_smoke()


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """One small study shared by a module's tests (copy it with ``helpers.copy_of`` before
    damaging it): P001 and P002 played to the end by noop bots, P003 created and never opened;
    (the data folder, {participant id: token})."""
    tmp = tmp_path_factory.mktemp("study")
    protocol = shipped_smoke()
    store = ParticipantStore(tmp / "participants")
    registry = SessionRegistry(store, protocol, clock_factory=AcceleratedClock)
    tokens = {}
    try:
        for _ in range(2):
            record, token = store.create(protocol)
            keys = PilotKeys(make_pilot("noop", full_pilot(tmp), seed=0))
            drive(registry.get(token, keys=keys), np.random.default_rng(0), timeout_s=120)
            tokens[record.id] = token
    finally:
        registry.close_all()
    record, tokens["P003"] = store.create(protocol)
    return store.root, tokens
