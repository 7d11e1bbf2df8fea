"""Issue 27: ``participant new`` printed links for port 8080 whatever port ``serve`` used. Now
``serve`` records the address it serves a data folder at (``serving.json``), ``participant new``
builds its links on it, and a ``--base-url`` that differs gets a warning."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import pytest
from helpers import REPO, SMOKE

from study_server.experimenter.commands import ParticipantNew
from study_server.server import serve_address


def new(data: Path, capsys, **kw) -> tuple[str, str]:
    ParticipantNew(data=data, protocol=SMOKE, allow_missing_checkpoints=True, **kw).run()
    out = capsys.readouterr()
    return out.out, out.err


def test_links_follow_the_address_serve_recorded_and_a_different_one_is_warned(tmp_path, capsys):
    data = tmp_path / "data"
    out, err = new(data, capsys)  # no serve has run on this folder: serve's own default
    assert out.startswith("P001 http://127.0.0.1:8080/?p=") and "warning: the link" not in err
    serve_address.record(data, "http://127.0.0.1:8123")
    out, err = new(data, capsys)
    assert out.startswith("P002 http://127.0.0.1:8123/?p="), out
    assert "warning: the link" not in err
    out, err = new(data, capsys, base_url="http://127.0.0.1:8080")
    assert out.startswith("P003 http://127.0.0.1:8080/?p="), out
    warn = [ln for ln in err.splitlines() if ln.startswith("warning: the link")]
    assert len(warn) == 1 and "serve last served" in warn[0] and "127.0.0.1:8123/" in warn[0]
    out, err = new(data, capsys, base_url="http://127.0.0.1:8123/")  # the same, written so
    assert out.startswith("P004 http://127.0.0.1:8123/?p=") and "warning: the link" not in err


def test_an_unreadable_record_is_as_none(tmp_path):
    (tmp_path / serve_address.SERVING).write_text('{"base_url": "javascript:x"}')
    assert serve_address.served_at(tmp_path) is None
    (tmp_path / serve_address.SERVING).write_text("{")
    assert serve_address.link_base(tmp_path, None) == (serve_address.DEFAULT_BASE_URL, None)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # a real serve process (imports torch): about 20 s on the shared machine
def test_participant_new_prints_a_link_to_the_port_serve_really_uses(tmp_path, capsys):
    data, port = tmp_path / "data", free_port()
    serve = subprocess.Popen(
        [sys.executable, "-m", "study_server.cli", "serve", "--protocol", str(SMOKE),
         "--data", str(data), "--port", str(port)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    lines: list[str] = []

    def read() -> None:
        for line in serve.stdout:
            lines.append(line)
            if line.startswith("Open "):
                return

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        reader.join(180)
        assert lines and lines[-1].startswith(f"Open http://127.0.0.1:{port}/"), lines
        out, err = new(data, capsys)
        link = out.split()[1]
        assert link.startswith(f"http://127.0.0.1:{port}/?p="), (out, err)
        with urllib.request.urlopen(link, timeout=30) as page:  # the study's page answers there
            assert page.status == 200 and b"<html" in page.read(4096).lower()
    finally:
        serve.terminate()
        serve.wait(60)
