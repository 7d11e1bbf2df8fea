"""Full disks: a refused write stops the session cleanly, never hangs, never replaces a good file.

Each test mounts a small tmpfs of its own as the data folder (we run as root; skipped with the
reason where mounting is not permitted) and unmounts it in a ``finally``. The sessions are real
bot sessions of protocols/smoke.toml (``study-server bot``), in a subprocess with a timeout so
that a hang fails the test instead of freezing it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from helpers import cli, free_port, playing_page, running_app, until

from study_server.clients.page_client import PageClient
from study_server.paths import PROJECT, SMOKE_PROTOCOL
from study_server.server import recorder, rerun_internals
from study_server.server.game_loop import AcceleratedClock, PilotKeys
from study_server.server.protocol import MAX_MIN_FREE_MB, Protocol, ProtocolError, load_protocol
from study_server.server.recorder import check_rrd, read_events_checked, read_rrd_steps
from study_server.server.registry import SessionRegistry
from study_server.server.session import RECORDING_FAILED_TEXT
from study_server.server.storage import EVENTS, EventLog, ParticipantStore
from study_server.writes import WriteFailed, atomic_write_bytes, free_bytes

BOT_TIMEOUT_S = 300  # the unfixed recorder hung for good (over 10 minutes) on a 420 KB tmpfs


@contextlib.contextmanager
def tmpfs(where: Path, size: str):
    where.mkdir(parents=True, exist_ok=True)
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
        capture_output=True,
        text=True,
    )
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {res.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def fill(folder: Path, leave_bytes: int) -> None:
    """Fill ``folder``'s file system until about ``leave_bytes`` are free."""
    with open(folder / "filler", "wb") as f:
        while free_bytes(folder) > leave_bytes:
            f.write(b"\0" * min(1 << 20, max(4096, free_bytes(folder) - leave_bytes)))
            f.flush()
            os.fsync(f.fileno())


# The participant's session built again from their folder (as the server does after a restart)
# and driven to the end by the bot's scripted browser.
RESUME = """
import sys, numpy as np
from study_server.copilot.full_pilot import make_pilot
from study_server.paths import FULL_PILOT, SMOKE_PROTOCOL
from study_server.experimenter.bot import drive
from study_server.server.game_loop import AcceleratedClock, PilotKeys
from study_server.server.protocol import load_protocol
from study_server.server.session import Session
from study_server.server.storage import ParticipantStore
store = ParticipantStore(sys.argv[1])
pilot = PilotKeys(make_pilot("laggy", FULL_PILOT, 0))
s = Session(store.dir("P001"), store.load("P001"), load_protocol(SMOKE_PROTOCOL),
            clock=AcceleratedClock(), keys=pilot)
try:
    drive(s, np.random.default_rng(0), timeout_s=120)
    print(len(s.outcomes()), "episodes")
finally:
    s.close()
"""


def assert_good_files_intact(pdir: Path) -> list[dict]:
    """Every file the log says is complete reads back; nothing torn lies around. The events."""
    events, warnings = read_events_checked(pdir)
    assert not warnings, warnings  # every line of events.jsonl parses
    ends = [e for e in events if e["type"] == "episode_end"]
    for e in ends:
        steps = read_rrd_steps(pdir / e["rrd"])  # rerun's reader
        assert len(steps) == e["steps_logged"] == e["steps"], e["episode_key"]
        with np.load(pdir / e["transitions"], allow_pickle=False) as z:
            assert all(len(z[k]) > 0 for k in z.files)
    if (pdir / "session.rrd").exists():  # the previous good one, never a torn one
        check_rrd(pdir / "session.rrd")
        keys = set(read_rrd_steps(pdir / "session.rrd")["episode_key"])
        assert keys <= {e["episode_key"] for e in ends}
    if (pdir / "survey.json").exists():
        json.loads((pdir / "survey.json").read_text())
    temps = [p.name for p in pdir.rglob("*.tmp")]
    assert not temps, temps
    return events


# Sizes where the unfixed server failed: 3 MB (the rerun sink failed silently and a torn
# session.rrd replaced the good one) and 420 KB (the recorder hung in RecordingStream.flush).
@pytest.mark.slow
@pytest.mark.parametrize("size", ["3m", "420k"])
def test_bot_on_a_full_disk_stops_cleanly_and_keeps_what_it_recorded(tmp_path, size):
    with tmpfs(tmp_path / "disk", size) as data:
        res = cli(
            "bot",
            "--pilot",
            "laggy",
            "--data",
            str(data),
            "--timeout-s",
            "120",
            timeout=BOT_TIMEOUT_S,
        )
        pdir = data / "P001"
        events = assert_good_files_intact(pdir)
        assert res.returncode == 1, (res.returncode, res.stdout, res.stderr)
        last = res.stderr.strip().splitlines()[-1]
        assert last.startswith("error: P001: ") and "the study cannot record" in last, last
        assert "No space left on device" in last and "Traceback" not in res.stderr, res.stderr
        failed = [e for e in events if e["type"] == "recording_failed"]
        assert len(failed) == 1 and "No space left on device" in failed[0]["message"], failed
        assert failed[0]["free_mb"] < 1.0
        # verify agrees: nothing but what the next start rebuilds or runs again
        check = cli("verify", "--data", str(data), timeout=120)
        assert check.stdout.strip().splitlines()[-1].startswith("verify: 1 participant folder")
        for line in check.stdout.strip().splitlines()[:-1]:
            assert "next start" in line, check.stdout  # rebuilt or run again then
        # Space again: the participant's next session replays the cut-off episode, rebuilds
        # session.rrd and finishes; then nothing is amiss.
        subprocess.run(["mount", "-o", "remount,size=50m", str(data)], check=True)
        res = subprocess.run(
            [sys.executable, "-c", RESUME, str(data)], capture_output=True, text=True,
            cwd=PROJECT, timeout=BOT_TIMEOUT_S,
        )  # fmt: skip
        assert res.returncode == 0 and "6 episodes" in res.stdout, (res.stdout, res.stderr)
        assert_good_files_intact(pdir)
        check = cli("verify", "--data", str(data), timeout=120)
        assert check.returncode == 0 and "0 problems" in check.stdout, check.stdout


def test_a_failed_write_leaves_the_old_file_and_the_log_as_it_ended(tmp_path):
    with tmpfs(tmp_path / "disk", "1m") as disk:
        good = disk / "session.rrd"
        atomic_write_bytes(good, b"old and good")
        log = EventLog(disk / EVENTS)
        log.append("created", participant="P001")
        fill(disk, 8192)
        with pytest.raises(WriteFailed) as err:
            atomic_write_bytes(good, os.urandom(64 * 1024))
        assert str(err.value).count("\n") == 0 and "No space left on device" in str(err.value)
        assert str(good) in str(err.value)
        assert good.read_bytes() == b"old and good"
        assert [p.name for p in disk.iterdir() if p.name.endswith(".tmp")] == []
        with pytest.raises(WriteFailed):
            log.append("big", blob="x" * 64 * 1024)
        (disk / "filler").unlink()
        log.append("after", n=1)  # the log goes on where it ended, numbering included
        log.close()
        events, warnings = read_events_checked(disk)
        assert not warnings and [(e["seq"], e["type"]) for e in events] == [
            (0, "created"),
            (1, "after"),
        ]


def test_a_recording_that_does_not_read_back_never_replaces_the_good_one(tmp_path):
    import rerun as rr

    good = tmp_path / "session.rrd"
    s = rr.RecordingStream(application_id=recorder.APPLICATION_ID, recording_id="P001")
    data = rerun_internals.encoded(s, rerun_internals.sink_with_blueprint(s))  # as recorded
    atomic_write_bytes(good, data, check=check_rrd)
    for torn in (data[: len(data) // 2], data[:-10]):
        with pytest.raises(WriteFailed, match="did not read back") as err:
            atomic_write_bytes(good, torn, check=check_rrd)
        assert "\n" not in str(err.value)
        assert good.read_bytes() == data and not list(tmp_path.glob(".*.tmp"))


def test_the_page_says_the_study_cannot_record_and_nothing_more_starts(tmp_path):
    """In process: the participant's view after a refused write, as the page shows it."""
    with tmpfs(tmp_path / "disk", "2m") as data:
        protocol = load_protocol(SMOKE_PROTOCOL)
        store = ParticipantStore(data)
        _, token = store.create(protocol)
        from study_server.copilot.full_pilot import make_pilot
        from study_server.experimenter.bot import drive
        from study_server.paths import FULL_PILOT

        registry = SessionRegistry(store, protocol, clock_factory=AcceleratedClock)
        session = registry.get(token, keys=PilotKeys(make_pilot("laggy", FULL_PILOT, 0)))
        outcome: list[BaseException] = []

        def play() -> None:
            try:
                drive(session, np.random.default_rng(0), timeout_s=120)
            except BaseException as e:
                outcome.append(e)

        t = threading.Thread(target=play, daemon=True)
        t.start()
        t.join(BOT_TIMEOUT_S)
        try:
            assert not t.is_alive(), "the session hung on a full disk"
            assert outcome and isinstance(outcome[0].__cause__, WriteFailed), outcome
            view = session.view()
            assert view.failed and view.message == RECORDING_FAILED_TEXT
            assert not view.can_start and not session.press_start()
        finally:
            closer = threading.Thread(target=registry.close_all, daemon=True)
            closer.start()
            closer.join(120)
        assert not closer.is_alive(), "closing the session hung"
        assert_good_files_intact(data / "P001")


@pytest.mark.slow
def test_the_page_goes_on_by_itself_once_the_disk_takes_writes_again(tmp_path):
    """A real page (viser's protocol over a websocket) plays through a running app whose data
    folder fills up mid-episode: it shows that the study cannot record; once the disk is grown it
    goes back to the participant's break, without a reload or a restart, replays the episode cut
    off and plays on to the survey. The unfixed server kept the stopped session (a restart was
    needed)."""
    protocol = load_protocol(SMOKE_PROTOCOL)
    with tmpfs(tmp_path / "disk", "8m") as data, running_app(protocol, data) as app:
        store = app.store
        record, token = store.create(protocol)

        async def main() -> None:
            async with playing_page(app.url(), token) as c:
                # The disk fills during the first copilot episode: it cannot be recorded.
                await until(lambda: (c.segment or "").startswith("b1e01"), 60, "a copilot block")
                fill(data, 4096)
                stopped = await until(
                    lambda: (s := app.registry.get(token)).view().failed and s, 120, "a full disk"
                )
                assert stopped.view().message == RECORDING_FAILED_TEXT
                await asyncio.sleep(2.0)  # still full: the session stays stopped
                assert app.registry.get(token) is stopped
                subprocess.run(["mount", "-o", "remount,size=300m", str(data)], check=True)
                # The page follows the session built again, which plays on to the survey.
                await until(lambda: app.registry.get(token) is not stopped, 30, "recovery")
                await until(
                    lambda: app.registry.get(token).view().phase == "survey", 120, "the survey"
                )
                page = lambda: getattr(app.client_for(record.id), "pages", None)  # noqa: E731
                await until(lambda: page() and page().page == "survey", 30, "the survey page")

        asyncio.run(main())
        events = assert_good_files_intact(data / record.id)
    failed = [e for e in events if e["type"] == "recording_failed"]
    assert len(failed) == 1, failed
    released = [e for e in events if e["type"] == "released"]
    assert [e["reason"] for e in released] == ["recovered"], released
    ends = [e["episode_key"] for e in events if e["type"] == "episode_end"]
    assert len(ends) == 6 and len(set(ends)) == 6, ends
    cut = [(e["episode_key"], e["reason"]) for e in events if e["type"] == "episode_aborted"]
    assert cut == [("b1e01a1", "recording_failed")], cut  # and replayed as attempt 2
    assert "b1e01a2" in ends


@pytest.mark.slow
def test_a_folder_that_still_refuses_is_tried_again_less_and_less_often(tmp_path):
    """The data folder takes the check's write but the participant's transitions/ refuses every
    write (immutable): each session built again stops again at its episode's end. Each next try
    waits twice as long (1, 2, 4 s, ...); the unfixed registry rebuilt it every second."""
    protocol = load_protocol(SMOKE_PROTOCOL)
    with tmpfs(tmp_path / "disk", "300m") as data, running_app(protocol, data) as app:
        record, token = app.store.create(protocol)
        refusing = data / record.id / "transitions"

        def stops() -> list[dict]:
            return [e for e in read_events_checked(data / record.id)[0]
                    if e["type"] in ("recording_failed", "released")]  # fmt: skip

        async def main() -> None:
            async with playing_page(app.url(), token) as c:
                await until(lambda: (c.segment or "").startswith("b0e01"), 60, "an episode")
                subprocess.run(["chattr", "+i", str(refusing)], check=True)
                try:
                    await until(lambda: len(stops()) >= 7, 120, "four stops, three tries between")
                finally:
                    subprocess.run(["chattr", "-i", str(refusing)], check=False)

        asyncio.run(main())
        events = stops()
    kinds = [e["type"] for e in events]
    assert kinds[:7] == ["recording_failed", "released"] * 3 + ["recording_failed"], kinds
    assert all(e["reason"] == "recovered" for e in events if e["type"] == "released")
    waits = [events[i + 1]["t"] - events[i]["t"] for i in (0, 2, 4)]
    assert all(w >= 2**n * 0.9 for n, w in enumerate(waits)) and waits[2] > waits[0], waits


@pytest.mark.slow
def test_a_page_the_disk_kept_out_opens_by_itself_once_it_takes_writes(tmp_path):
    """The disk refuses every write (read-only) when the participant's page comes: their log
    refuses the session's first line, so the page says the study cannot record; once it takes
    writes again the page opens the session by itself (consent). The unfixed page stayed until
    it was reloaded."""
    protocol = load_protocol(SMOKE_PROTOCOL)
    with tmpfs(tmp_path / "disk", "2m") as data, running_app(protocol, data) as app:
        record, token = app.store.create(protocol)
        subprocess.run(["mount", "-o", "remount,ro", str(data)], check=True)

        def pages() -> list[str]:
            return [c.pages.page for c in list(app.clients.values())]

        async def main() -> None:
            c = await PageClient(app.url(), token).connect()
            try:
                await until(lambda: "cannot_record" in pages(), 60, "the cannot-record page")
                await asyncio.sleep(3.0)  # tried again meanwhile: still refused
                assert pages() == ["cannot_record"]
                subprocess.run(["mount", "-o", "remount,rw", str(data)], check=True)
                await until(lambda: "consent" in pages(), 30, "the consent page")
                await c.click("I agree")
                await until(lambda: "instructions" in pages(), 30, "the instructions")
            finally:
                await c.close()

        asyncio.run(main())
        events, warnings = read_events_checked(data / record.id)
    phases = [e["phase"] for e in events if e["type"] == "phase"]
    assert not warnings and phases == ["consent", "instructions"], events


@pytest.mark.slow
def test_serve_refuses_and_participant_new_warns_below_min_free_mb(tmp_path):
    floor_mb = Protocol.min_free_mb
    with tmpfs(tmp_path / "disk", f"{int(floor_mb) + 20}m") as disk:
        data = disk / "data"
        fill(disk, int((floor_mb - 10) * 1e6))  # about 10 MB under the floor
        res = cli("serve", "--protocol", str(SMOKE_PROTOCOL), "--data", str(data), timeout=120)
        assert res.returncode == 1, (res.returncode, res.stdout, res.stderr)
        assert res.stderr.startswith("error: ") and res.stderr.count("\n") == 1, res.stderr
        assert f"min_free_mb is {floor_mb:g}" in res.stderr and "MB free" in res.stderr
        new = cli(
            "participant",
            "new",
            "--protocol",
            str(SMOKE_PROTOCOL),
            "--data",
            str(data),
            timeout=BOT_TIMEOUT_S,
        )
        assert new.returncode == 0 and new.stdout.startswith("P001 "), (new.stdout, new.stderr)
        warning = [ln for ln in new.stderr.splitlines() if ln.startswith("warning: ")]
        assert len(warning) == 1 and f"min_free_mb is {floor_mb:g}" in warning[0], new.stderr
        # Above the floor, serve starts (and stops on SIGTERM).
        (disk / "filler").unlink()
        again = cli(
            "participant",
            "new",
            "--protocol",
            str(SMOKE_PROTOCOL),
            "--data",
            str(data),
            timeout=BOT_TIMEOUT_S,
        )
        assert again.returncode == 0 and "min_free_mb" not in again.stderr, again.stderr
        serve = subprocess.Popen(
            [sys.executable, "-m", "study_server.cli", "serve", "--protocol",
             str(SMOKE_PROTOCOL), "--data", str(data), "--port", str(free_port())],
            cwd=PROJECT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        lines: list[str] = []

        def read() -> None:
            for line in serve.stdout:  # "study-server: protocol ..." once it listens
                lines.append(line)
                if line.startswith("study-server: protocol"):
                    return

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        try:
            reader.join(120)
            assert lines and lines[-1].startswith("study-server: protocol"), lines
        finally:
            serve.terminate()
            serve.wait(60)


def test_min_free_mb_is_a_checked_protocol_number(tmp_path):
    text = SMOKE_PROTOCOL.read_text()
    path = tmp_path / "p.toml"
    path.write_text(text.replace("pause_s = 0.1", "pause_s = 0.1\nmin_free_mb = 12.5"))
    assert load_protocol(path, check_files=False, root=PROJECT).min_free_mb == 12.5
    assert load_protocol(SMOKE_PROTOCOL, check_files=False).min_free_mb == Protocol.min_free_mb
    refused = [("-1", "must be in [0, "), ("nan", "finite"), ("1e9", "must be <= 1000000 MB")]
    for bad, why in refused:
        path.write_text(text.replace("pause_s = 0.1", f"pause_s = 0.1\nmin_free_mb = {bad}"))
        with pytest.raises(ProtocolError, match="min_free_mb") as err:
            load_protocol(path, check_files=False, root=PROJECT)
        assert why in str(err.value), err.value
    assert MAX_MIN_FREE_MB.protects in str(err.value)
