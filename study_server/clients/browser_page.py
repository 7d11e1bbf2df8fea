"""A participant's page in a real browser (``browser.launch``), driven as a person would: the
steps that the browser tests and the ``browser`` bench section share. ``running_app`` is the real
``StudyApp`` on a free loopback port; ``modal_text``, ``highlighted`` and ``scroller_top`` read
the dialog on top as the participant sees it."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from study_server.server.protocol import Protocol
from study_server.server.storage import ParticipantStore


def wait_for(
    pred: Callable[[], object],
    timeout: float = 30.0,
    what: str = "condition",
    interval: float = 0.02,
) -> object:
    """Poll ``pred`` until it returns something truthy, and return that; TimeoutError naming
    ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(interval)
    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")


@contextlib.contextmanager
def running_app(protocol: Protocol, data: Path, **limits: object) -> Iterator[object]:
    """A StudyApp on a free loopback port, stopped (sessions closed) on exit; ``limits``: its
    gate's (``GateLimits`` fields), the defaults without."""
    from study_server.web.app import StudyApp
    from study_server.web.gate import GateLimits

    app = StudyApp(
        protocol, ParticipantStore(data), host="127.0.0.1", port=0, limits=GateLimits(**limits)
    )
    try:
        yield app
    finally:
        app.stop()


def open_session(page, app, token: str):
    """Open the participant's link; returns the ClientApp once it is attached to the session."""
    page.goto(app.url(token))
    session = app.registry.get(token)
    return wait_for(lambda: app.client_for(session.participant_id), 60, "the page to attach")


def click(page, name: str, timeout: float = 30.0) -> None:
    """Click the button named exactly ``name``."""
    page.get_by_role("button", name=name, exact=True).click(timeout=timeout * 1e3)


def start_practice(page, app, token: str):
    """Consent, instructions, Space: returns (client, session) with an episode playing."""
    client = open_session(page, app, token)
    session = client.session
    click(page, "I agree")
    wait_for(lambda: session.view().phase == "instructions", what="instructions")
    click(page, "Start practice")
    wait_for(lambda: session.view().can_start, 60, "the first episode to be ready")
    page.keyboard.press("Space")
    wait_for(lambda: session.view().phase == "playing", what="the episode to start")
    return client, session


def modal_text(page) -> str:
    """The text of the dialog on top (a text page, a break, the survey)."""
    page.locator(".mantine-Modal-content").last.wait_for()
    return page.locator(".mantine-Modal-content").last.inner_text()


def answer(page, index: int, value: int) -> None:
    """Click ``value`` on the ``index``-th survey item's scale."""
    page.get_by_role("button", name=str(value), exact=True).nth(index).click()


HIGHLIGHTS_JS = """(args) => {
  const [n, scale] = args;
  const out = [];
  for (let i = 0; i < n; i++) {
    const row = [];
    for (let v = 1; v <= scale; v++) {
      const b = Array.from(document.querySelectorAll("button"))
        .filter((e) => e.textContent.trim() === String(v))[i];
      row.push(b ? [b.getAttribute("aria-pressed"), getComputedStyle(b).backgroundColor] : null);
    }
    out.push(row);
  }
  return out;
}"""


def highlighted(page, items) -> dict[str, int]:
    """The answer shown as chosen for each item: the one button of its scale that is pressed and
    filled with a colour of its own (the others are not)."""
    rows = page.evaluate(HIGHLIGHTS_JS, [len(items), items[0].scale])
    out = {}
    for it, row in zip(items, rows, strict=True):
        pressed = [v for v, cell in enumerate(row, 1) if cell and cell[0] == "true"]
        if not pressed:
            continue
        assert len(pressed) == 1, f"{it.id}: several answers shown as chosen: {pressed}"
        colours = {cell[1] for v, cell in enumerate(row, 1) if v != pressed[0]}
        chosen = row[pressed[0] - 1][1]
        assert chosen not in colours and "0, 0, 0, 0" not in chosen, (it.id, row)
        out[it.id] = pressed[0]
    return out


def scroller_top(page) -> float:
    """How far the dialog on top is scrolled (px)."""
    return page.evaluate(
        "() => { const m = document.querySelectorAll('.mantine-Modal-content');"
        " return m[m.length - 1].scrollTop; }"
    )
