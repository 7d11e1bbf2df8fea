"""What the tests share, defined once: the smoke protocol with copilots of their own, a session
and the participant's way through its phases, waiting for a condition, a running app and a real
page driven like a participant, the CLI as a subprocess, nginx in front, and small makers of
test data.

Test modules import from here (``from helpers import ...``; pytest puts tests/ on the path) and
never from one another; nothing here is a test. The fixtures are in conftest.py.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import http.client
import http.server
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from prometheus_client.parser import text_string_to_metric_families

from study_server.clients.browser_page import answer as answer
from study_server.clients.browser_page import click as click
from study_server.clients.browser_page import highlighted as highlighted
from study_server.clients.browser_page import modal_text as modal_text
from study_server.clients.browser_page import open_session as open_session
from study_server.clients.browser_page import running_app as running_app
from study_server.clients.browser_page import scroller_top as scroller_top
from study_server.clients.browser_page import start_practice as start_practice
from study_server.clients.browser_page import wait_for
from study_server.copilot.agent import Copilot
from study_server.copilot.checkpoint import save_qnet
from study_server.copilot.full_pilot import make_pilot
from study_server.copilot.network import DuelingQNet
from study_server.lander.env import N_ACTIONS, OBS_DIM
from study_server.paths import PROJECT

# Re-exported: the tests take every helper from this module (the benches share these).
from study_server.rigs.nginx_rig import NGINX as NGINX
from study_server.rigs.nginx_rig import listening as listening
from study_server.rigs.nginx_rig import nginx_missing as nginx_missing
from study_server.rigs.nginx_rig import running_nginx as running_nginx
from study_server.rigs.nginx_rig import self_signed_certificate as self_signed_certificate
from study_server.rigs.nginx_rig import site as site
from study_server.server.game_loop import AcceleratedClock, PilotKeys
from study_server.server.protocol import Protocol, load_protocol
from study_server.server.recorder import StepRecord, read_events
from study_server.server.registry import SessionRegistry
from study_server.server.session import Phase, Session
from study_server.server.storage import ParticipantStore

REPO = PROJECT
SMOKE = REPO / "protocols" / "smoke.toml"
DONE_URL = "https://complete.example/done"
RECRUITMENT = f"""
[recruitment]
platform = "prolific"
completion_url = "{DONE_URL}?cc={{code}}"
completion_code = "C1A2B3C4"
screened_out_code = "SCREEN01"
"""
"""An open link's ``[recruitment]`` table, to append to the smoke protocol."""
REAL = REPO / "protocols" / "ave_lunar_lander.toml"
COPILOTS = ("copilot_laggy_emp.pt", "copilot_laggy_noemp.pt")

# ---------------------------------------------------------------- protocols and pilots


def smoke_protocol(tmp: Path, **replace: str) -> Path:
    """protocols/smoke.toml with fresh copilot checkpoints in ``tmp`` (the tests check mechanics,
    not skill) and absolute paths, so that it can be passed to a subprocess too. ``replace`` maps
    'old line' -> 'new line' for tweaks. (The shipped smoke protocol as it is, trained copilots
    and all, is the ``smoke`` fixture.)"""
    text = SMOKE.read_text()
    for i, cond in enumerate(("emp", "noemp")):
        ckpt = tmp / f"copilot_{cond}.pt"
        if not ckpt.exists():
            Copilot(seed=100 + i).save(ckpt)
        text = text.replace(f'"checkpoints/copilot_laggy_{cond}.pt"', f'"{ckpt}"')
    text = text.replace('"web_assets/', f'"{REPO}/web_assets/')
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    path = tmp / "protocols" / "smoke.toml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(text)
    return path


def shipped_smoke() -> Protocol:
    """``protocols/smoke.toml`` as shipped: the study's shape in seconds (2 + 2 + 2 short
    episodes) with the trained copilots."""
    return load_protocol(SMOKE)


def full_pilot(tmp: Path) -> Path:
    """The trained full pilot when there is one, else a fresh network (same code path)."""
    trained = REPO / "checkpoints" / "full_pilot.pt"
    if trained.exists():
        return trained
    path = tmp / "full_pilot.pt"
    if not path.exists():
        torch.manual_seed(0)
        save_qnet(path, DuelingQNet(OBS_DIM, N_ACTIONS))
    return path


def make_repo(tmp_path: Path, text: str | None = None, checkpoints: bool = True) -> Path:
    """A throwaway repository layout (protocols/, web_assets/, checkpoints/ with the shipped
    copilots, whose sha256 the real protocol pins); the protocol path."""
    (tmp_path / "protocols").mkdir(parents=True)
    shutil.copytree(REPO / "web_assets", tmp_path / "web_assets")
    if checkpoints:
        (tmp_path / "checkpoints").mkdir()
        for name in COPILOTS:
            shutil.copyfile(REPO / "checkpoints" / name, tmp_path / "checkpoints" / name)
    path = tmp_path / "protocols" / "p.toml"
    path.write_text(REAL.read_text() if text is None else text)
    return path


def edited(old: str, new: str) -> str:
    """The study's protocol text with its one line ``old`` replaced by ``new``."""
    text = REAL.read_text()
    assert text.count(old) == 1, old
    return text.replace(old, new)


# ---------------------------------------------------------------- waiting


def wait_view(session: Session, pred, timeout: float = 60.0, page: bool = True):
    """Poll the session's view until ``pred(view)``; the view. ``page``: act as the page,
    reporting each break on screen. A failure on the session's worker is raised here."""

    def check():
        v = session.view()
        if page and v.phase == Phase.BREAK and not v.break_shown:
            session.break_shown(v.break_id)
            v = session.view()
        if session.error is not None:
            raise session.error
        return v if pred(v) else None

    try:
        return wait_for(check, timeout, interval=0.005)
    except TimeoutError:
        raise TimeoutError(f"still {session.view()}") from None


def wait_event(pdir: Path, pred, proc: subprocess.Popen, timeout: float = 90.0) -> dict:
    """The first event in ``pdir``'s log that ``pred`` accepts, written by the running
    ``proc`` (its output is the failure's message if it ends first)."""

    def seen():
        if (pdir / "events.jsonl").exists():
            for e in read_events(pdir):
                if pred(e):
                    return e
        assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
        return None

    return wait_for(seen, timeout, "the event", interval=0.05)


# ---------------------------------------------------------------- a session through its phases


def new_session(tmp: Path, pilot: str = "noop", clock=None, **replace: str) -> Session:
    """A new participant's live session on the smoke protocol (``replace`` as in
    ``smoke_protocol``), keys from ``pilot``, the accelerated clock unless ``clock``."""
    protocol = load_protocol(smoke_protocol(tmp, **replace))
    store = ParticipantStore(tmp / "participants")
    _, token = store.create(protocol)
    registry = SessionRegistry(store, protocol, clock_factory=clock or AcceleratedClock)
    keys = PilotKeys(make_pilot(pilot, full_pilot(tmp), seed=0))
    session = registry.get(token, keys=keys)
    assert session is not None
    return session


def ready_to_play(session: Session) -> None:
    """Through consent and instructions to the first episode's break, once it can start."""
    session.accept_consent()
    session.finish_instructions()
    wait_view(session, lambda v: v.can_start)


def play_one(session: Session) -> None:
    """Start the next episode once allowed and wait until it is over."""
    n = len(session.outcomes())
    wait_view(session, lambda v: v.can_start)
    assert session.press_start()
    wait_view(session, lambda v: len(session.outcomes()) > n and v.phase != Phase.PLAYING)


def drive_to(session: Session, phase: str, timeout: float = 120.0, page: bool = True) -> None:
    """Through the session's own calls, as a participant would, until it is in ``phase``:
    consent, instructions, every episode (started once it can be), a survey answered 4 to every
    item (which is done). ``page``: also report each break as drawn (leave it False when a real
    page is attached and reports it itself)."""
    deadline = time.monotonic() + timeout
    while (v := session.view()).phase != phase:
        assert time.monotonic() < deadline, f"stuck in {v}"
        assert session.error is None, session.error
        if v.phase == Phase.CONSENT:
            session.accept_consent()
        elif v.phase == Phase.INSTRUCTIONS:
            session.finish_instructions()
        elif v.phase == Phase.BREAK and page and not v.break_shown:
            session.break_shown(v.break_id)
        elif v.phase == Phase.BREAK and v.can_start:
            session.press_start()
        elif v.phase == Phase.SURVEY:
            session.submit_survey({it.id: 4 for it in v.survey})
        time.sleep(0.005)


def in_session(store: ParticipantStore, protocol: Protocol) -> tuple[object, str]:
    """A new participant whose session has begun, as their first page begins it (a real
    Session opened and closed: its first events); (record, token). One only made, as by
    `participant new`, has not begun."""
    record, token = store.create(protocol)
    Session(store.dir(record.id), record, protocol).close()
    return record, token


def copy_of(study, tmp_path: Path) -> ParticipantStore:
    """A copy of the ``study`` fixture's participant folders in ``tmp_path``, to damage."""
    root, _ = study
    shutil.copytree(root, tmp_path / "participants")
    return ParticipantStore(tmp_path / "participants")


# ---------------------------------------------------------------- the app and a real page


def answer_group(page, index, value):
    """Click ``value`` in the ``index``-th survey item's 1..7 button group."""
    page.get_by_role("button", name=str(value), exact=True).nth(index).click()


# ---------------------------------------------------------------- hosts of several, in-process


@contextlib.contextmanager
def host_entry(root: Path, name: str, capacity: int, id_param: str = "PROLIFIC_PID") -> Iterator:
    """Host ``name``'s entry (web/workers.py's handler with its HostLoad) on a loopback port,
    answering the front from its data folder, as on a machine of its own; yields (HostRef,
    its ParticipantStore)."""
    from study_server.serving.entry import HostAnswers
    from study_server.serving.front import HostRef
    from study_server.serving.host import HostLoad
    from study_server.serving.shard import mark_host
    from study_server.web.workers import Router, _handler

    mark_host(root, name)
    store = ParticipantStore(root)
    answers = HostAnswers(HostLoad(store, name, capacity), id_param)
    httpd = http.server.ThreadingHTTPServer(
        ("127.0.0.1", 0), _handler(Router(store, []), "127.0.0.1", None, answers)
    )
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    try:
        yield HostRef(name, f"127.0.0.1:{httpd.server_address[1]}"), store
    finally:
        httpd.shutdown()
        httpd.server_close()


# ---------------------------------------------------------------- processes


def cli(*args: str, cwd: Path = REPO, timeout: float = 120.0) -> subprocess.CompletedProcess:
    """``study-server ARGS`` run from ``cwd`` (a hang fails at ``timeout``)."""
    return subprocess.run(
        [sys.executable, "-m", "study_server.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=timeout,
    )


def free_port() -> int:
    """A loopback port free at the moment of asking."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def os_threads() -> collections.Counter:
    """The process's OS threads by name (Linux: /proc/self/task/*/comm)."""
    names: collections.Counter = collections.Counter()
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                names[f.read().strip()] += 1
        except OSError:  # the thread ended while we looked
            pass
    return names


# ---------------------------------------------------------------- recorded steps


def make_steps(seed: int, n: int, solo: bool) -> list[StepRecord]:
    """``n`` seeded random steps of one episode (``solo``: no copilot, as in practice)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        out.append(
            StepRecord(
                step=k,
                frame_seq=1000 * seed + k,
                client_ms=float(rng.uniform(0, 1e6)),
                obs=rng.normal(size=9).astype(np.float32),
                keys=int(rng.integers(0, 8)),
                human_action=int(rng.integers(0, 6)),
                copilot_action=None if solo else int(rng.integers(0, 6)),
                executed_action=int(rng.integers(0, 6)),
                reward=float(rng.normal()),
                emp_bonus=None if solo or k == n - 1 else float(rng.uniform()),
                copilot_reward=None if solo else float(rng.normal()),
                server_t=1.7e9 + seed + k * 0.02,
                pose=tuple(float(v) for v in rng.uniform(-1, 15, size=9)),
            )
        )
    return out


# ---------------------------------------------------------------- nginx in front
# (study_server/rigs/nginx_rig.py: the bench's front is the tests' own)


async def until(pred, timeout: float = 20.0, what: str = "condition"):
    """``wait_for`` for asyncio tests: polls ``pred`` every 20 ms without blocking the loop."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        await asyncio.sleep(0.02)
    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")


@contextlib.asynccontextmanager
async def playing_page(url: str, token: str, keys_every_s: float = 0.05):
    """A page (``PageClient``: viser's protocol over a websocket) through consent and the
    instructions, playing every episode it is given until the block exits; yields the client."""
    from study_server.clients.page_client import PageClient

    c = await PageClient(url, token).connect()
    await until(lambda: c.attached.is_set(), 30, "the page to attach")
    await c.click("I agree")
    await c.click("Start practice")
    stop = asyncio.Event()
    player = asyncio.create_task(c.play(stop, keys_every_s=keys_every_s))
    try:
        yield c
    finally:
        stop.set()
        await player
        await c.close()


# ---------------------------------------------------------------- a Prometheus endpoint


def scrape(port: int, path: str = "/metrics") -> tuple[int, str]:
    """(status, text) of a Prometheus endpoint on loopback (serve --metrics-port)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request("GET", path)
        resp = conn.getresponse()
        return resp.status, resp.read().decode()
    finally:
        conn.close()


def samples(text: str) -> dict[tuple[str, tuple], float]:
    """(sample name, sorted labels) -> value of one scrape."""
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def value(s: dict, name: str, **labels: str) -> float:
    """One sample of ``samples``'s result (0 when absent, as a counter not yet counted)."""
    return s.get((name, tuple(sorted(labels.items()))), 0.0)


def machine_busy(seconds: float = 1.0) -> float:
    """The share of all cores busy over the next ``seconds`` (``/proc/stat``), now: unlike the
    load average, it does not still count the minute before (make test's parallel phase)."""

    def sample() -> tuple[int, int]:
        with open("/proc/stat", encoding="ascii") as f:
            values = [int(v) for v in f.readline().split()[1:]]
        idle = values[3] + values[4]  # idle + iowait
        return sum(values) - idle, sum(values)

    busy0, total0 = sample()
    time.sleep(seconds)
    busy1, total1 = sample()
    return (busy1 - busy0) / max(total1 - total0, 1)


# ---------------------------------------------------------------- the monitor's page

# A row of the monitor's "In session" table as {heading: cell}, or null.
MONITOR_CELLS = """(pid) => { const r = document.querySelector(`#active tr[data-pid="${pid}"]`);
  if (!r) return null; const head = [...document.querySelectorAll("#active th")];
  return Object.fromEntries(head.map((h, i) => [h.textContent, r.cells[i].textContent])); }"""
# The watched lander as the monitor's scene holds it: [visible, x, y, z], or null.
MONITOR_LANDER = """() => { const m = window.__viserMutable;
  const n = m && m.nodeRefFromName['/lander'];
  return n ? [n.visible, ...n.position.toArray()] : null; }"""
MONITOR_LANDER_SHOWN = f"() => ({MONITOR_LANDER})() && ({MONITOR_LANDER})()[0]"
# From now on, every lander position the monitor's scene shows (window.__landerSeen, a Set).
MONITOR_COLLECT = f"""() => {{ window.__landerSeen = new Set(); setInterval(() => {{
  const n = ({MONITOR_LANDER})(); if (n && n[0]) window.__landerSeen.add(n.join(","));
}}, 10); }}"""
