"""`study-server replay P001 --web` in a real browser: rerun's web viewer, as an analyst on another
machine opens it from the printed URL, shows the project's stored layout (not rerun's automatic
grid), with the world upright (the flags above the pad) and the timing panel on step intervals.

Rerun's viewer draws everything on a canvas (software WebGL here, SwiftShader): the layout is
read back from the viewer itself (its active blueprint, saved as rrd bytes), the world's
orientation from the pixels of the pad and flags.
"""

from __future__ import annotations

import io
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import free_port

from study_server.evaluation.replay import ReplayConfig
from study_server.evaluation.synthetic import protocol_root, write_participant
from study_server.server.protocol import load_protocol
from study_server.server.rrd_format import read_rrd_views
from study_server.server.storage import ParticipantStore

pytestmark = pytest.mark.slow  # the participant's folder: ~10 s on a loaded machine

# Rerun's viewer on a software rasteriser, on a loaded 2-core machine: the wasm takes ~15 s to
# start, the recording a few more to arrive and be drawn.
VIEWER_TIMEOUT_S = 240.0
TOP_BAR_PX = 64  # rerun's menu bar and the views' title rows
ACTIVE_BLUEPRINT_JS = """() => {
    try { return Array.from(window._handle.save_blueprint()); }
    catch (e) { return null; }  // no recording yet, or the page still loading
}"""


@pytest.fixture(scope="module")
def participant(tmp_path_factory):
    """P001: one practice and one copilot episode, with their scenes; (data folder, id)."""
    tmp = tmp_path_factory.mktemp("replay_web")
    protocol = load_protocol(
        protocol_root(tmp / "repo", practice_episodes=1, block_episodes=1, trained=False)
    )
    store = ParticipantStore(tmp / "participants")
    outcomes = {"practice": ["crash"], "emp": ["success"], "noemp": ["crash"]}
    rec = write_participant(store, protocol, outcomes, None, stop_after=2, scene=True)
    return store.root, rec.id


@pytest.fixture(scope="module")
def served(participant):
    """P001 served by `replay --web` on free ports; (the URL it printed, its folder)."""
    data, pid = participant
    web, grpc = free_port(), free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "study_server.cli", "replay", pid, "--data", str(data)]
        + ["--web", "--port", str(web), "--grpc-port", str(grpc)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        lines = []
        for line in proc.stdout:  # the URL line comes once both servers are up
            lines.append(line)
            if line.strip().startswith("http://"):
                break
        assert lines and lines[-1].strip().startswith("http://"), "".join(lines)
        yield lines[-1].strip(), data / pid
    finally:
        proc.terminate()
        proc.wait(timeout=30)


@pytest.fixture(scope="module")
def webgl_browser():
    """Chromium that draws WebGL in software (rerun's viewer needs it; the pages do not)."""
    from playwright.sync_api import sync_playwright

    from study_server.clients.browser import launch

    with sync_playwright() as pw:
        b = launch(pw, extra_args=("--enable-unsafe-swiftshader",))
        yield b
        b.close()


def _active_views(page, tmp_path: Path) -> dict:
    got = page.evaluate(ACTIVE_BLUEPRINT_JS)
    if not got:
        return {}
    saved = tmp_path / "active.rbl"
    saved.write_bytes(bytes(got))
    return read_rrd_views(saved)


def _yellow(png: bytes) -> np.ndarray:
    """(y, x) of the pad's and flags' yellow, (230, 171, 2) blended into the white view by
    the lines' thinness, in the left 60 % of the page below the top bar (the game view's side;
    the time series and the software-rasteriser warning have yellows of their own)."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    r, g, b = (img[TOP_BAR_PX:, : int(img.shape[1] * 0.6), i] for i in range(3))
    found = np.argwhere((r > 180) & (r - b > 60) & (g > 120) & (r - g < 80))
    return found + [TOP_BAR_PX, 0]


@pytest.mark.browser
def test_the_web_viewer_opens_the_stored_layout_upright(
    served, webgl_browser, tmp_path, screenshot
):
    url, pdir = served
    page = webgl_browser.new_context(viewport={"width": 960, "height": 600}).new_page()
    t0 = time.monotonic()
    page.goto(url)
    stored = read_rrd_views(pdir / "session.rrd")
    views: dict = {}
    while time.monotonic() - t0 < VIEWER_TIMEOUT_S and views != stored:
        time.sleep(2)
        views = _active_views(page, tmp_path)
    active_s = time.monotonic() - t0
    # The viewer's active layout is the recording's own, view for view: not rerun's automatic
    # grid (views named after entities: "obs", "world", "timing", ...).
    assert views == stored, views
    assert views["game"] == ("2D", "/", "/world/**")
    assert views["step interval (ms)"][:2] == ("TimeSeries", "/step_interval")
    # Upright: the flags' poles and pennants stand above the pad (the longest yellow row).
    pixels = np.zeros((0, 2), dtype=int)
    while time.monotonic() - t0 < VIEWER_TIMEOUT_S and len(pixels) < 60:
        pixels = _yellow(page.screenshot(timeout=120_000))
        time.sleep(1)
    assert len(pixels) >= 60, f"the game view drew no pad after {time.monotonic() - t0:.0f} s"
    rows, counts = np.unique(pixels[:, 0], return_counts=True)
    pad_row = rows[np.argmax(counts)]
    above = int((pixels[:, 0] < pad_row - 4).sum())
    below = int((pixels[:, 0] > pad_row + 4).sum())
    assert above > 20 and below < above / 4, (pad_row, above, below)
    print(f"layout active after {active_s:.0f} s, drawn after {time.monotonic() - t0:.0f} s")
    screenshot(page, "replay_web")  # what the analyst sees (make screenshots: docs/screenshots/)


def test_an_address_or_port_it_cannot_listen_on_is_one_line(participant):
    # Checked before either of rerun's servers starts (rerun itself panics on a taken port).
    data, pid = participant
    with socket.socket() as taken:
        taken.bind(("0.0.0.0", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cases = [
            ({"port": port}, f"error: cannot listen on 0.0.0.0:{port} (the web viewer, --port)"),
            ({"grpc_port": port}, f"error: cannot listen on 127.0.0.1:{port} (the recording's"),
            ({"host": "192.0.2.1"}, "error: cannot listen on 192.0.2.1:"),  # not this machine's
            ({"host": "no-such-host.invalid"}, "error: --host 'no-such-host.invalid' is no"),
        ]
        for options, message in cases:
            with pytest.raises(SystemExit) as e:
                ReplayConfig(pid, data=data, web=True, **options).run()
            assert str(e.value).startswith(message) and "\n" not in str(e.value), e.value
