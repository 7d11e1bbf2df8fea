"""The web layer: key-bridge parsing, scene geometry, pages, the serve command, and the key
bridge's promises checked in a real browser against the real in-process server.

The browser tests (``@pytest.mark.browser``) drive headless Debian Chromium through playwright;
the full study walk-through is in ``test_browser.py``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest
from helpers import REPO, click, open_session, running_app, wait_for

from study_server.lander.env import OUTCOMES, AveLunarLander, H, W
from study_server.lander.keys import (
    ALL_KEYS,
    KEY_CODES,
    KEY_LEFT,
    KEY_RIGHT,
    KEY_UP,
    keys_to_action,
)
from study_server.server.protocol import SurveyItem
from study_server.server.storage import ParticipantStore
from study_server.web.keys import KEYS_JS, parse_payload
from study_server.web.pages import OUTCOME_TEXT, hud_text, missing_items, outcome_text
from study_server.web.scene import CAMERA_Z, MIN_FOV, fit_fov, ground_mesh, quat_z

# ---------------------------------------------------------------- key payloads


def _payload(**kw) -> str:
    return json.dumps({"seq": 1, "t": 1.7e12, **kw})


def test_parse_keys_and_hello():
    m = parse_payload(_payload(k="keys", mask=5, te=1.7e12 - 3), server_ms=1.7e12 + 2)
    assert (m.kind, m.mask, m.seq, m.client_ms, m.server_ms) == ("keys", 5, 1, 1.7e12, 1.7e12 + 2)
    assert m.event_ms == 1.7e12 - 3
    assert parse_payload(_payload(k="keys", mask=ALL_KEYS), 0).mask == ALL_KEYS
    assert parse_payload(_payload(k="keys", mask=0xFF), 0) is None  # only 3 bits: not ours
    h = parse_payload(_payload(k="hello", token="  abc-_  ", width=800), 0)
    assert (h.kind, h.token, h.extra) == ("hello", "abc-_", {"width": 800})
    assert len(parse_payload(_payload(k="hello", token="x" * 200), 0).token) == 200
    assert parse_payload(_payload(k="hello", token="x" * 201), 0) is None  # not a code
    p = parse_payload(_payload(k="pong", sent=123.5), 130.0)
    assert p.sent_ms == 123.5


@pytest.mark.parametrize(
    "value",
    [
        "",
        "not json",
        "[1, 2]",
        json.dumps({"k": "keys", "mask": 1, "t": 1.0}),  # no seq
        _payload(k="nope"),
        _payload(k="keys", mask=True),
        json.dumps({"k": "keys", "mask": 1, "seq": True, "t": 1.0}),
        json.dumps({"k": "keys", "mask": 1, "seq": 1, "t": "soon"}),
        '{"k": "keys", "mask": 1, "seq": 1, "t": NaN}',
    ],
)
def test_parse_rejects_what_is_not_ours(value):
    assert parse_payload(value, 0.0) is None


def test_keys_js_promises():
    js = KEYS_JS.read_text()
    assert "if (window.__aveKeys) return;" in js  # one set of listeners per page
    assert js.count("{ capture: true }") >= 2  # keydown / keyup before viser's listeners
    for needle in ("ev.repeat", '"blur"', "visibilitychange", "preventDefault", "location.search"):
        assert needle in js


def test_keys_js_takes_its_key_bits_from_the_server():
    """One definition of the key bits (lander.keys): keys.js holds none, the attach call brings
    them, and they are the ones KeyboardPilot decodes."""
    js = KEYS_JS.read_text()
    assert not re.search(r"Arrow(Up|Left|Right)\W{0,3}\s*:\s*\d", js), "keys.js defines key bits"
    assert "state.bits = cfg.bits" in js
    assert KEY_CODES == {"ArrowUp": KEY_UP, "ArrowLeft": KEY_LEFT, "ArrowRight": KEY_RIGHT}
    for code, bit in KEY_CODES.items():
        assert keys_to_action(bit) == {"ArrowUp": 4, "ArrowLeft": 0, "ArrowRight": 2}[code]


# ---------------------------------------------------------------- scene


def test_ground_mesh_fills_below_the_terrain():
    env = AveLunarLander()
    env.reset(seed=4)
    v, f = ground_mesh(env.terrain)
    assert f.shape == (2 * (len(env.terrain) - 1), 3)
    tri = v[f][:, :, :2]
    a, b = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    area = 0.5 * np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum()
    xs, ys = np.array(env.terrain).T
    assert area == pytest.approx(np.trapezoid(ys, xs), rel=1e-5)


@pytest.mark.parametrize("aspect", [0.5, 1.0, 4 / 3, 16 / 9, 3.0])
def test_the_whole_world_is_in_view(aspect):
    fov = fit_fov(aspect)
    half_h = CAMERA_Z * math.tan(fov / 2)
    assert half_h >= H / 2 and half_h * aspect >= W / 2
    assert fov >= MIN_FOV


def test_quat_z_rotates_in_the_plane():
    w, x, y, z = quat_z(math.pi / 2)
    assert (x, y) == (0.0, 0.0) and w == pytest.approx(z) == pytest.approx(math.sqrt(0.5))


# ---------------------------------------------------------------- pages


def test_every_outcome_has_participant_text():
    assert set(OUTCOME_TEXT) == set(OUTCOMES)
    assert outcome_text("crash") == "Crashed" and outcome_text(None) == ""


def test_missing_items_are_named_by_number():
    items = tuple(
        SurveyItem(f"q{i}", f"Question {i}", about="A" if i < 3 else None) for i in (1, 2, 3)
    )
    assert missing_items(items, {"q1": 3}) == "2 (copilot A: Question 2), 3 (Question 3)"
    assert missing_items(items, {"q1": 1, "q2": 2, "q3": 7}) == ""
    many = tuple(SurveyItem(f"q{i}", "Same text") for i in range(1, 7))
    assert missing_items(many, {"q2": 1}) == "1, 3, 4, 5 and 6"


def test_hud_never_names_a_condition(protocol, tmp_path):
    from study_server.server.registry import SessionRegistry

    store = ParticipantStore(tmp_path)
    _, token = store.create(protocol)
    registry = SessionRegistry(store, protocol)
    session = registry.get(token)
    try:
        session.accept_consent()
        session.finish_instructions()
        view = session.view()
        text = hud_text(view)
        assert "Practice" in text and "flying alone" in text and "Episode 1 of 2" in text
        block = dataclasses.replace(view, block_title="Block 1 of 2", copilot_label="B")
        text = hud_text(block)
        assert "copilot **B**" in text
        for name in protocol.conditions:
            assert name not in text.replace("Episode", "")
    finally:
        registry.close_all()


# ---------------------------------------------------------------- serve command


@pytest.mark.slow
def test_serve_is_a_command_with_the_default_protocol():
    out = subprocess.run(
        [sys.executable, "-m", "study_server.cli", "serve", "--help"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
        # Wide enough that the default's absolute path is not wrapped (a clone's path can be long).
        env={**os.environ, "COLUMNS": "400"},
    )
    assert out.returncode == 0, out.stderr
    for flag in ("--protocol", "--data", "--host", "--port"):
        assert flag in out.stdout
    assert "ave_lunar_lander.toml" in out.stdout


def test_server_serves_the_viser_page(protocol, tmp_path):
    with running_app(protocol, tmp_path / "participants") as app:
        assert app.url("tok").endswith(f":{app.port}/?p=tok")
        html = urllib.request.urlopen(app.url(), timeout=10).read().decode()
        assert "<html" in html.lower()


# ---------------------------------------------------------------- the bridge in a browser


CAMERA_JS = """() => { const c = window.__viserMutable.camera;
  return [...c.position.toArray(), ...c.quaternion.toArray(), window.scrollY]; }"""


@pytest.mark.browser
def test_keys_never_move_the_camera_and_repeat_and_blur(protocol, page, tmp_path):
    data = tmp_path / "participants"
    _, token = ParticipantStore(data).create(protocol)
    with running_app(protocol, data) as app:
        client = open_session(page, app, token)
        session = client.session
        page.wait_for_function("() => window.__viserMutable && window.__viserMutable.camera")
        time.sleep(0.5)
        before = page.evaluate(CAMERA_JS)
        for key in ("ArrowUp", "ArrowLeft", "ArrowRight", "ArrowDown", "KeyW", "KeyA", "KeyS"):
            page.keyboard.down(key)
            time.sleep(0.15)
            page.keyboard.up(key)
        box = page.locator("canvas").first.bounding_box()
        cx, cy = box["x"] + box["width"] / 3, box["y"] + box["height"] / 2
        page.mouse.move(cx, cy)
        page.mouse.down()
        page.mouse.move(cx + 200, cy + 80, steps=8)
        page.mouse.up()
        page.mouse.wheel(0, 600)
        time.sleep(0.5)
        after = page.evaluate(CAMERA_JS)
        assert after == pytest.approx(before, abs=1e-6), "camera moved (or the page scrolled)"

        # Auto-repeat is ignored: a second keydown of a held key sends nothing.
        n = len(client.key_log)
        page.keyboard.down("ArrowLeft")
        page.keyboard.down("ArrowLeft")  # playwright marks this one repeat=true
        wait_for(lambda: len(client.key_log) >= n + 1, 10, "the keydown")
        time.sleep(0.3)
        assert len(client.key_log) == n + 1
        assert session.keys.read(None).mask == 2
        # Losing focus releases every key, whatever keyup never arrives.
        page.evaluate("() => window.dispatchEvent(new Event('blur'))")
        wait_for(lambda: session.keys.read(None).mask == 0, 10, "the release on blur")
        page.keyboard.up("ArrowLeft")  # nothing held any more: no payload
        time.sleep(0.3)
        assert len(client.key_log) == n + 2


@pytest.mark.browser
def test_reconnect_keeps_one_set_of_listeners_and_resumes(protocol, page, tmp_path):
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(protocol)
    with running_app(protocol, data) as app:
        port = app.port
        open_session(page, app, token)
        click(page, "I agree")
        wait_for(lambda: app.registry.live()[0].view().phase == "instructions")
    # The server is gone (sessions closed, data on disk); the same page stays open and viser's
    # client reconnects to the new server on the same port by itself, re-running keys.js.
    from study_server.web.app import StudyApp

    app2 = StudyApp(protocol, ParticipantStore(data), host="127.0.0.1", port=port)
    try:
        assert app2.port == port
        client = wait_for(lambda: app2.client_for(record.id), 90, "the page to reconnect")
        assert client.session.view().phase == "instructions"  # resumed from disk
        page.get_by_role("button", name="Start practice").wait_for(timeout=30_000)
        n = len(client.key_log)
        page.keyboard.down("ArrowRight")
        time.sleep(0.2)
        page.keyboard.up("ArrowRight")
        wait_for(lambda: len(client.key_log) >= n + 2, 10, "the tap")
        time.sleep(0.3)
        assert len(client.key_log) == n + 2, "duplicate key listeners after the reconnect"
    finally:
        app2.stop()


@pytest.mark.browser
def test_each_browser_sees_only_its_own_game(protocol, browser, tmp_path):
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    (ra, ta), (rb, tb) = store.create(protocol), store.create(protocol)
    with running_app(protocol, data) as app:
        pa, pb = browser.new_page(), browser.new_page()
        try:
            ca, cb = open_session(pa, app, ta), open_session(pb, app, tb)
            assert ca.session.participant_id == ra.id and cb.session.participant_id == rb.id
            click(pa, "I agree")
            click(pa, "Start practice")
            wait_for(lambda: ca.renderer.terrain_key is not None, 60, "A's terrain")
            has_ground = "() => !!window.__viserMutable.nodeRefFromName['/ground']"
            pa.wait_for_function(has_ground, timeout=30_000)
            time.sleep(0.5)
            assert not pb.evaluate(has_ground), "B (still at consent) sees A's terrain"
            assert cb.renderer.terrain_key is None and cb.session.view().phase == "consent"
        finally:
            pa.close()
            pb.close()
