"""What the page reports and what the protocol says about it: the new key-bridge payloads
("shown", "page", "stats", the hello's navigation type) parse, malformed ones are refused;
``PageQuality`` sums one episode's reports; the protocol's limits and quality rules load with
their defaults and refuse bad values, naming the key."""

from __future__ import annotations

import json
import re

import pytest
from helpers import REAL, edited, make_repo

from study_server.lander.keys import ALL_KEYS
from study_server.server.page_quality import FIELDS, PageQuality
from study_server.server.protocol import ProtocolError, QualityRules, load_protocol
from study_server.web.keys import (
    KEYS_JS,
    MAX_BREAK_ID,
    MAX_CLIENT_MS,
    MAX_PAYLOAD_CHARS,
    MAX_SEQ,
    MAX_SPAN_MS,
    MAX_TOKEN_CHARS,
    MAX_UA_CHARS,
    MAX_WINDOW_PX,
    BadPayload,
    parse,
    parse_payload,
)


def _payload(**kw) -> str:
    return json.dumps({"seq": 1, "t": 1.7e12, **kw})


def test_parse_shown_page_stats_and_navigation():
    m = parse_payload(_payload(k="shown", id=3), 0)
    assert (m.kind, m.break_id) == ("shown", 3)
    for state in ("hidden", "visible", "blurred", "focused", "leaving"):
        assert parse_payload(_payload(k="page", state=state), 0).state == state
    s = parse_payload(_payload(k="stats", ep="b1e02a1", frames=50, ms=1000.5, hidden_ms=20), 0)
    assert (s.frames, s.span_ms, s.hidden_ms, s.segment) == (50, 1000.5, 20.0, "b1e02a1")
    assert parse_payload(_payload(k="stats", frames=5, ms=10, hidden_ms=99), 0).hidden_ms == 10
    h = parse_payload(_payload(k="hello", token="x", nav="reload"), 0)
    assert h.extra == {"nav": "reload"}
    assert parse_payload(_payload(k="hello", nav=""), 0).extra == {}  # no navigation entry


@pytest.mark.parametrize(
    "value",
    [
        _payload(k="shown"),
        _payload(k="shown", id=0),
        _payload(k="shown", id="3"),
        _payload(k="shown", id=True),
        _payload(k="page", state="gone"),
        _payload(k="page"),
        _payload(k="stats", frames=-1, ms=10, hidden_ms=0),
        _payload(k="stats", frames=1.5, ms=10, hidden_ms=0),
        _payload(k="stats", frames=1, ms=-10, hidden_ms=0),
        _payload(k="stats", frames=1, ms=10, hidden_ms="no"),
        _payload(k="stats", frames=1, ms=10, hidden_ms=0, ep="../x"),
        _payload(k="stats", frames=1, ms=10, hidden_ms=0, ep="x" * 33),
        '{"k": "stats", "frames": 1, "ms": Infinity, "hidden_ms": 0, "seq": 1, "t": 1.0}',
    ],
)
def test_parse_refuses_malformed_page_reports(value):
    assert parse_payload(value, 0.0) is None


@pytest.mark.parametrize(
    "value",
    [
        _payload(k="keys", mask=1, seq=10**20),  # JSON.stringify(1e20): an int to json.loads
        _payload(k="keys", mask=1, seq=MAX_SEQ + 1),
        _payload(k="keys", mask=1, seq=-1),
        _payload(k="keys", mask=1, t=1e300),
        _payload(k="keys", mask=1, t=10**400),  # float() of it would itself overflow
        _payload(k="keys", mask=1, t=-5),
        _payload(k="keys", mask=1, te=MAX_CLIENT_MS * 2),
        _payload(k="keys", mask=1, te="now"),
        _payload(k="keys", mask=8),
        _payload(k="keys", mask=-1),
        _payload(k="keys"),
        _payload(k="pong", sent=1e20),
        _payload(k="pong"),
        _payload(k="hello", width=10**9),
        _payload(k="hello", height=-1),
        _payload(k="hello", width=800.5),
        _payload(k="hello", ua="x" * (MAX_UA_CHARS + 1)),
        _payload(k="hello", ua={"nested": [1, 2]}),
        _payload(k="hello", nav="<script>"),
        _payload(k="hello", token=["a"]),
        _payload(k="hello", token="x" * (MAX_TOKEN_CHARS + 1)),
        _payload(k="shown", id=MAX_BREAK_ID + 1),
        _payload(k="stats", frames=10**6, ms=1000, hidden_ms=0),  # 1000 fps at most
        _payload(k="stats", frames=1, ms=MAX_SPAN_MS * 2, hidden_ms=0),
        _payload(k="stats", frames=1, ms=10, hidden_ms=10**30),
        _payload(k="stats", frames=1, ms=10, hidden_ms=0, ep=5),
        _payload(k="page", state="hidden", pad="x" * MAX_PAYLOAD_CHARS),
        "[" * 100_000 + "]" * 100_000,  # too long, and nested past the parser's recursion
        "[" * 2000 + "]" * 2000,
        None,
    ],
)
def test_parse_drops_what_does_not_fit(value):
    assert parse_payload(value, 0.0) is None
    with pytest.raises(BadPayload):
        parse(value, 0.0)


def test_parse_keeps_the_edges_of_every_range():
    m = parse_payload(_payload(k="keys", mask=ALL_KEYS, seq=MAX_SEQ, t=MAX_CLIENT_MS, te=0), 0)
    assert (m.mask, m.seq, m.client_ms, m.event_ms) == (ALL_KEYS, MAX_SEQ, MAX_CLIENT_MS, 0.0)
    h = parse_payload(
        _payload(k="hello", width=MAX_WINDOW_PX, height=0, ua="u" * MAX_UA_CHARS, nav=""), 0
    )
    assert h.extra == {"width": MAX_WINDOW_PX, "height": 0, "ua": "u" * MAX_UA_CHARS}
    s = parse_payload(_payload(k="stats", frames=1000, ms=1000, hidden_ms=0, ep=""), 0)
    assert (s.frames, s.span_ms) == (1000, 1000.0)
    assert parse_payload(_payload(k="shown", id=MAX_BREAK_ID), 0).break_id == MAX_BREAK_ID
    with pytest.raises(BadPayload, match=r"^seq: not an integer in \[0, 2147483646\]$"):
        parse(_payload(k="keys", mask=1, seq=10**20), 0)


def test_keys_js_reports_visibility_focus_unload_frames_and_breaks():
    js = KEYS_JS.read_text()
    for needle in ('"blurred"', '"focused"', '"hidden"', '"leaving"', "pagehide"):
        assert needle in js
    for needle in ("requestAnimationFrame", "confirmShown", 'k: "shown"', 'k: "stats"', "segment"):
        assert needle in js


def test_page_quality_sums_one_episode():
    q = PageQuality()
    q.frames(60, 1000, 0, "")  # before any episode: nothing
    q.begin("b1e01a1")
    q.frames(30, 1000, 0, "")  # the page's report of the time before the episode
    q.frames(45, 1000, 0, "b1e01a1")
    q.frames(55, 1000, 100, "b1e01a1")
    for ms in (10, 20, 30, 40, 100):
        q.rtt(ms)
    for _ in range(7):
        q.key_message()
    got = q.finish()
    assert list(got) == list(FIELDS)
    assert got["fps"] == 50.0 and got["hidden_ms"] == 100.0
    assert got["rtt_median_ms"] == 30.0 and got["rtt_p95_ms"] == 88.0 and got["rtt_samples"] == 5
    assert (got["key_messages"], got["disconnects"]) == (7, 0)
    q.rtt(5)  # after the end: not this episode's
    q.begin("b1e02a1")
    assert q.finish() == dict.fromkeys(FIELDS)  # nothing measured: all None (bots)


def test_protocol_limits_and_quality_rules(tmp_path):
    p = load_protocol(REAL, check_files=False)
    assert (p.max_break_s, p.max_session_s, p.quality) == (1200.0, 14400.0, QualityRules())
    text = edited("pause_s = ", "max_break_s = 600\nmax_session_s = 7200\npause_s = ")
    text += "\n[quality]\nmin_fps = 30\nmax_aborted_episodes = 3\n"
    p = load_protocol(make_repo(tmp_path / "ok", text))
    assert (p.max_break_s, p.max_session_s) == (600.0, 7200.0)
    assert p.estimated_session_s is None and load_protocol(REAL).estimated_session_s is None
    text = edited("pause_s = ", "max_session_s = 7200\nestimated_session_s = 2700\npause_s = ")
    assert load_protocol(make_repo(tmp_path / "est", text)).estimated_session_s == 2700.0
    assert p.quality == QualityRules(min_fps=30.0, max_aborted_episodes=3)
    bad = {
        "max_break_s = 0.5\npause_s = ": "max_break_s: must be in [1, inf], got 0.5",
        "max_break_s = 1.0\npause_s = 2.0\n#": "max_break_s: must be longer than pause_s (2)",
        "max_session_s = nan\npause_s = ": "max_session_s: must be a finite number",
        "max_session_s = 3600\nestimated_session_s = 4000\npause_s = ": (
            "estimated_session_s: must be in [1, 3600], got 4000"
        ),
    }
    for i, (new, message) in enumerate(bad.items()):
        path = make_repo(tmp_path / f"bad{i}", edited("pause_s = ", new))
        with pytest.raises(ProtocolError, match=re.escape(message)):
            load_protocol(path, check_files=False)
    for i, (extra, message) in enumerate(
        {
            "[quality]\nmax_fps = 1\n": "quality.max_fps: unknown key",
            "[quality]\nmax_excluded_pct = 120\n": "quality.max_excluded_pct: must be in",
            "[quality]\nmax_aborted_episodes = -1\n": "quality.max_aborted_episodes: must be >= 0",
        }.items()
    ):
        path = make_repo(tmp_path / f"q{i}", REAL.read_text() + "\n" + extra)
        with pytest.raises(ProtocolError, match=message):
            load_protocol(path, check_files=False)
