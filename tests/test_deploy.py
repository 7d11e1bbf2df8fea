"""docs/deployment.md, for real: Debian's nginx with TLS in front of `study-server serve`.

The test installs what ``study-server deploy-nginx`` writes (``deploy/nginx-study.conf``
filled in, as the recipe installs it) in a throw-away nginx of its own on free loopback ports,
with a self-signed certificate made by the ``openssl`` command; starts the real server with the
recipe's command line on loopback behind it; and takes headless Chromium through ``https://``
(and the game's websocket through ``wss://``) from consent to a finished smoke session; and,
written for `serve --workers 2`, sends two participants through the entry to a worker each, by
path (``/s/a1/``, ``/s/a2/``). It installs nothing: ``make test`` installs nginx first
(scripts/ensure-nginx.sh); where nginx is not there, the test says so and skips.
"""

from __future__ import annotations

import contextlib
import dataclasses
import http.client
import signal
import subprocess
import sys
import time
import urllib.parse
from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers import (
    SMOKE,
    answer_group,
    click,
    free_port,
    nginx_missing,
    running_nginx,
    self_signed_certificate,
    shipped_smoke,
    site,
    wait_for,
)

from study_server.rigs.nginx_rig import wait_listening
from study_server.server.recorder import read_events
from study_server.server.storage import ParticipantStore
from study_server.web.serve import ServeConfig

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(nginx_missing() is not None, reason=str(nginx_missing())),
]


@contextlib.contextmanager
def serving(
    folder: Path, data: Path, port: int, public_url: str, workers: int = 0
) -> Iterator[None]:
    """`study-server serve` as the recipe runs it: bound to loopback behind the proxy (with
    ``workers``, the entry on ``port`` and its workers on the ports after it), listening."""
    args = ["serve", "--host", "127.0.0.1", "--port", str(port)]
    args += ["--protocol", str(SMOKE), "--data", str(data)]
    if workers:
        args += ["--workers", str(workers)]
    if "base_url" in {f.name for f in dataclasses.fields(ServeConfig)}:
        args += ["--base-url", public_url]
    with open(folder / "serve.log", "wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "study_server.cli", *args],
            stdout=log, stderr=subprocess.STDOUT, cwd=folder,
        )  # fmt: skip
        try:
            ports = [(port + i, "127.0.0.1") for i in range(workers + 1)]  # workers too
            wait_listening(ports, [proc], 300, folder / "serve.log")
            yield
        finally:
            proc.send_signal(signal.SIGTERM)  # as a service manager stops it: sessions closed
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def get(port: int, path: str) -> http.client.HTTPResponse:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", path)
    return conn.getresponse()


def test_a_session_through_nginx_with_tls(new_page, tmp_path):
    protocol = shipped_smoke()
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(protocol)
    upstream, https, plain = free_port(), free_port(), free_port()
    public = f"https://127.0.0.1:{https}"
    cert, key = self_signed_certificate(tmp_path)
    conf = site(tmp_path, https, plain, cert, key, entry=f"127.0.0.1:{upstream}")
    with running_nginx(tmp_path, conf, (https, plain)), serving(tmp_path, data, upstream, public):
        # Plain http is sent to https.
        moved = get(plain, f"/?p={token}")
        assert moved.status == 301 and moved.getheader("Location") == f"{public}/?p={token}"

        page = new_page(ignore_https_errors=True)  # the test's own self-signed certificate
        page.goto(f"{public}/?p={token}")
        page.get_by_role("button", name="I agree").wait_for(timeout=120_000)
        click(page, "I agree")
        click(page, "Start practice")
        # Every episode starts on Space (ignored while one plays or the pause runs).
        questionnaire = page.get_by_text("Questionnaire").first

        def survey_shown() -> bool:
            if questionnaire.is_visible():
                return True
            page.keyboard.press("Space")
            time.sleep(0.2)
            return False

        wait_for(survey_shown, 300, "the survey after every episode")
        items = protocol.survey_items(record.labels)
        for n in range(len(items)):
            answer_group(page, n, 1 + n % 7)
        time.sleep(0.3)
        click(page, "Submit answers")
        page.get_by_text("Thank you").first.wait_for(timeout=30_000)

    # The server's record of it, read back after both stopped.
    store = ParticipantStore(data)
    assert store.status(record.id) == "done"
    events = read_events(store.dir(record.id))
    ends = [e for e in events if e["type"] == "episode_end"]
    assert len(ends) == protocol.practice.episodes + 2 * protocol.condition_block.episodes
    assert any(e["type"] == "browser_connected" for e in events)
    # Every request went through nginx: the page, its files, the websocket upgrade (101); the
    # access log keeps no participant code.
    log = (tmp_path / "access.log").read_text()
    assert '"GET /" 200' in log and '"GET /" 101' in log, log
    assert token not in log


def test_serve_workers_through_nginx_with_tls(new_page, tmp_path):
    """docs/deployment.md's `serve --workers` recipe: `deploy-nginx --workers 2` routes each
    worker's path to its port on loopback, the entry redirects each participant to their
    worker's path on the one public address (`https://<front>/s/a<n>/`), and the page's
    websocket (`wss://<front>/s/a<n>`) reaches the same worker through nginx. No worker port
    is exposed, and serve prints one link whatever the number of workers."""
    protocol = shipped_smoke()
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    (first, token1), (second, token2) = (store.create(protocol) for _ in range(2))
    entry, https, plain = free_port(), free_port(), free_port()
    public = f"https://127.0.0.1:{https}"
    cert, key = self_signed_certificate(tmp_path)
    conf = site(tmp_path, https, plain, cert, key, entry=f"127.0.0.1:{entry}", workers=2,
                port=entry)  # fmt: skip
    # nginx outermost, so that it stops last: stopped while the pages' websockets are open, its
    # graceful stop waited 30 s for them.
    with (
        running_nginx(tmp_path, conf, (plain, https)),
        serving(tmp_path, data, entry, public, workers=2),
    ):
        pages = {}
        for record, token in ((first, token1), (second, token2)):
            page = new_page(ignore_https_errors=True)  # the test's own self-signed certificate
            page.goto(f"{public}/?p={token}")
            page.get_by_role("button", name="I agree").wait_for(timeout=120_000)
            click(page, "I agree")
            wait_for(lambda r=record: store.status(r.id) == "instructions", 30, "consent")
            pages[record.id] = page.url
    # Each participant was sent to a worker of their own, by path on the one public address.
    where = sorted(urllib.parse.urlsplit(u)[:3] for u in pages.values())
    assert where == [("https", f"127.0.0.1:{https}", f"/s/a{n}/") for n in (1, 2)], pages
    log = (tmp_path / "access.log").read_text()
    assert log.count('"GET /" 302') == 2, log
    assert '"GET /s/a1" 101' in log and '"GET /s/a2" 101' in log, log
    assert token1 not in log and token2 not in log
    # One link printed, on the public address; no worker's own.
    out = (tmp_path / "serve.log").read_text()
    assert out.count("Open ") == 1 and f"Open {public}/?p=<token>" in out, out
