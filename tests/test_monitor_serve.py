"""`serve --monitor-port` as a process: the monitor's link printed with a fresh secret at every
start, and a SIGTERM at any moment of the start stops both servers cleanly (the board and the
page: test_monitor.py)."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
import urllib.request

import pytest

from study_server.paths import SMOKE_PROTOCOL


@pytest.mark.slow
def test_serve_prints_the_monitor_link_with_a_fresh_secret(tmp_path):
    """The hook in `serve`: the monitor listens on loopback with its own secret, drawn anew at
    every start, and stops with the server (SIGTERM, as a service manager stops it)."""
    links = []
    for _ in range(2):
        data = str(tmp_path / "participants")
        cmd = [sys.executable, "-m", "study_server.cli", "serve", "--protocol", str(SMOKE_PROTOCOL),
               "--data", data, "--port", "0", "--monitor-port", "0"]  # fmt: skip
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            deadline = time.monotonic() + 120
            for line in proc.stdout:
                m = re.search(r"Monitor, for the experimenter only: (http://\S+)", line)
                if m:
                    links.append(m.group(1))
                    break
                assert time.monotonic() < deadline, "no monitor link printed"
            html = urllib.request.urlopen(links[-1].split("?")[0], timeout=10).read().decode()
            assert "<html" in html.lower()  # viser's static page; the data needs the key
        finally:
            proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0, out
    hosts_keys = [re.match(r"http://([\d.]+):\d+/\?k=([\w-]+)$", u) for u in links]
    assert all(m and m.group(1) == "127.0.0.1" and len(m.group(2)) >= 32 for m in hosts_keys)
    assert hosts_keys[0].group(2) != hosts_keys[1].group(2)


@pytest.mark.slow
def test_a_sigterm_right_after_the_start_still_stops_the_server_cleanly(tmp_path):
    """A service manager's stop as soon as `serve` says it is up, while the monitor is still
    starting: the sessions and the monitor are closed as after any SIGTERM, exit 0 (it was a
    KeyboardInterrupt traceback and exit 1, the app never stopped)."""
    data = str(tmp_path / "participants")
    cmd = [sys.executable, "-m", "study_server.cli", "serve", "--protocol", str(SMOKE_PROTOCOL),
           "--data", data, "--port", "0", "--monitor-port", "0"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        for line in proc.stdout:
            if line.startswith("Ctrl-C stops."):
                proc.send_signal(signal.SIGTERM)
                break
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0 and "Traceback" not in out, out
