"""What the pages say, without a browser: time left, the survey's scale rows, the edge marker's
geometry. (The pages in a real browser: test_participant_pages.py.)"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from study_server.server.plan import Slot
from study_server.server.progress import time_left_s
from study_server.server.protocol import SurveyItem
from study_server.web.pages import likert_html, time_left_text
from study_server.web.scene import CAMERA_Z, CENTER, fit_fov, view_top


def _slots(n: int, max_steps: int = 500) -> list[Slot]:
    return [Slot(i, 1, i + 1, n, max_steps, "emp", "A") for i in range(n)]


def test_time_left_follows_the_participants_own_pace():
    # Before any pace: half the time limit plus the pause and a short rest per episode.
    first = time_left_s([], _slots(10), pause_s=1.5)
    assert first == pytest.approx(10 * (5.0 + 1.5 + 4.0))
    # Then the median gap between episode ends: one long rest does not swing it.
    ends = [0.0, 12.0, 24.0, 36.0, 400.0, 412.0]
    assert time_left_s(ends, _slots(10), 1.5) == pytest.approx(10 * 12.0)
    assert time_left_s([5.0], _slots(3), 1.5) == pytest.approx(3 * 10.5)  # one end: no gap


def test_the_last_break_of_the_smoke_protocol_does_not_promise_minutes():
    """Reported: "About 4 minutes left" with 35 s to go, at the smoke protocol's last break (a
    15 s allowance per survey item made 240 of those seconds). The time comes from the
    protocol's own episode lengths; the survey is named by its number of questions."""
    from study_server.server.protocol import load_protocol

    protocol = load_protocol(Path(__file__).parent.parent / "protocols" / "smoke.toml")
    last = _slots(1, max_steps=protocol.condition_block.max_steps)
    labels = dict(zip(protocol.condition_names, protocol.labels, strict=True))
    questions = len(protocol.survey_items(labels))
    text = time_left_text(time_left_s([], last, protocol.pause_s), questions)
    assert text == f"under a minute of play left, then {questions} short questions"


@pytest.mark.parametrize(
    ("seconds", "text"),
    [
        (30, "under a minute of play left"),
        (60, "about a minute of play left"),
        (200, "about 3 minutes of play left"),
        (590, "about 10 minutes of play left"),
        (1500, "about 25 minutes of play left"),
        (2600, "about 45 minutes of play left"),
    ],
)
def test_time_left_is_rough_on_purpose(seconds, text):
    assert time_left_text(seconds) == text
    assert time_left_text(seconds, 1) == f"{text}, then 1 short question"


def test_a_scale_row_shows_exactly_the_chosen_answer_and_both_anchors():
    item = SurveyItem("A.x", "t", scale=7, anchors=("strongly disagree", 'very "much" <so>'))
    row = likert_html(item, 5)
    pressed = re.findall(r'aria-pressed="(true|false)"[^>]*>(\d)</button>', row)
    assert [v for p, v in pressed if p == "true"] == ["5"] and len(pressed) == 7
    assert "1 = strongly disagree" in row and "7 = very &quot;much&quot; &lt;so&gt;" in row
    assert "window.__aveSurvey(&quot;A.x&quot;, 3)" in row  # the id as a JS string
    assert 'aria-pressed="true"' not in likert_html(item, None)


@pytest.mark.parametrize("aspect", [0.8, 1.0, 1.3, 16 / 9, 3.0])
def test_the_view_top_is_where_the_camera_shows_it(aspect):
    import math

    top = view_top(aspect)
    assert top == pytest.approx(CENTER[1] + CAMERA_Z * math.tan(fit_fov(aspect) / 2))
    assert top > 13.3  # the world's top edge is always in view
