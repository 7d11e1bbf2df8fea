"""The page's per-episode measurements (``server/page_quality.py``): an episode too short for the
page's first frame report records that its frame rate is unknown (``fps_ms`` 0 beside a null
``fps``), told apart from an episode no page measured at all (every field null)."""

from __future__ import annotations

from study_server.server.page_quality import FIELDS, PageQuality


def test_an_episode_too_short_to_measure_records_its_frame_rate_as_unknown():
    q = PageQuality()
    q.begin("b1e01a1")
    q.rtt(25.0)  # the page answered a ping and sent keys, but no frame report came in time
    q.key_message()
    short = q.finish()
    assert short["fps"] is None and short["fps_ms"] == 0, short
    assert short["rtt_samples"] == 1 and short["key_messages"] == 1

    q.begin("b1e02a1")
    q.frames(40, 1000.0, 0.0, "b1e02a1")
    measured = q.finish()
    assert measured["fps"] == 40.0 and measured["fps_ms"] == 1000.0

    q.begin("b1e03a1")  # a bot: no page at all
    assert q.finish() == dict.fromkeys(FIELDS)
