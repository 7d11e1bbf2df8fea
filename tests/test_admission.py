"""Admission for personal links (serving/front.py, serving/host.py): a link made with
`participant new` whose session has not begun waits on the front's page while its host is full,
starts when a place frees there, and past the longest wait gets the platform's code, as the open
link does; a participant in session always gets back in, full or not.

In-process and real: a host's entry (web/workers.py's handler with its HostLoad) on a loopback
port answers the real Front over HTTP, and the front's own HTTP handler serves its pages.
"""

from __future__ import annotations

import contextlib
import http.client
import http.server
import threading
import time
import urllib.parse
from collections.abc import Iterator

from helpers import RECRUITMENT, host_entry, in_session, smoke_protocol

from study_server.server.protocol import load_protocol
from study_server.serving.front import WAIT_PARAM, Front, _handler
from study_server.serving.host import participants_in_session

MAX_WAIT_S = 60.0


@contextlib.contextmanager
def front_pages(front: Front, spec) -> Iterator[int]:
    """The front's HTTP handler on a loopback port; yields the port."""
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _handler(front, 1.0, spec))
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    try:
        yield httpd.server_address[1]
    finally:
        httpd.shutdown()
        httpd.server_close()


def get(port: int, query: str) -> tuple[int, str, str | None]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        conn.request("GET", f"/?{query}")
        resp = conn.getresponse()
        return resp.status, resp.read().decode(), resp.getheader("Location")
    finally:
        conn.close()


def test_a_personal_link_not_yet_begun_waits_for_a_place_and_one_in_session_gets_back_in(
    tmp_path,
):
    path = smoke_protocol(tmp_path)
    path.write_text(path.read_text(encoding="utf-8") + RECRUITMENT, encoding="utf-8")
    protocol = load_protocol(path)
    with contextlib.ExitStack() as stack:
        ref_a, a = stack.enter_context(host_entry(tmp_path / "a", "a", 1))
        ref_b, _ = stack.enter_context(host_entry(tmp_path / "b", "b", 1))
        front = Front([ref_a, ref_b], "PROLIFIC_PID", max_wait_s=MAX_WAIT_S)
        port = stack.enter_context(front_pages(front, protocol.recruitment))
        # Two links made on host a, not opened yet: they hold no place.
        (_, first), (_, second) = a.create(protocol), a.create(protocol)
        assert participants_in_session(a) == 0
        playing, token = in_session(a, protocol)  # a's one place taken
        assert front.place({"p": token}, f"p={token}") == "a"
        # Host a full: the links not yet begun wait on the front's page (b has a place, but
        # their folder is on a), and the one in session still gets in.
        assert front.place({"p": first}, f"p={first}") is None
        status, body, _ = get(port, f"p={first}")
        assert status == 200 and "Every place in the study is taken right now" in body
        assert f"p={first}" in body and WAIT_PARAM in body  # it asks again with its own link
        status, _, where = get(port, f"p={token}")
        assert status == 302 and where == f"/s/a/?p={token}"
        # Past the longest wait: the platform's code, as the open link gives.
        since = time.time() - MAX_WAIT_S - 1
        status, body, _ = get(port, urllib.parse.urlencode({"p": second, WAIT_PARAM: since}))
        assert status == 200 and "No place became free in time" in body and "SCREEN01" in body
        # A place frees (the session ends): the first link starts there; the second, asking
        # just after, waits for the place the first was given (its page has not reached a).
        a.withdraw(playing.id, "", False)
        time.sleep(1.1)  # the host counts once a second
        status, _, where = get(port, urllib.parse.urlencode({"p": first, WAIT_PARAM: time.time()}))
        assert status == 302 and where == f"/s/a/?p={first}"
        assert front.place({"p": second}, f"p={second}") is None
        assert front.place({"p": first}, f"p={first}") == "a"  # a second tab of theirs too
