"""Bench section ``abuse``: do two participants keep their 50 Hz while a third client misbehaves,
on the participant port or on the experimenter's monitor port?

The real server (``StudyApp``, in this process, real clock) serves two scripted participants
over real websockets (``page_client.PageClient`` in a child process: hello, consent,
instructions, every episode started as the page would, Left tapped while it plays) through the
bench's long copilot blocks (``server.bench_protocol``: full-length episodes, the empowerment
bonus and fine-tunes on). Once both fly with a copilot, windows of equal length follow: none
without abuse, then one per kind of abuse from another child process, then all at once:

- ``big``: 40 MiB messages, one per connection, as fast as the server closes them;
- ``pongs``: a participant's own page sending forged pongs as fast as the server reads them;
- ``tokens``: connections trying wrong participant codes until closed, then again;
- ``idle``: 300 websockets opened and held without a code (most refused at the handshake).

The same process serves the monitor (``MonitorApp`` on the same registry, as ``serve
--monitor-port`` runs it: its own viser server and event loop, the game loops' GIL), and after
each participant-port window comes the same abuse on the monitor's port (``MONITOR_KINDS``):
``big`` as above, ``flood`` (one connection's messages as fast as the server reads them, then
again once it is closed), ``keys`` (wrong monitor keys, one per connection, reconnecting) and
``idle`` (300 connections without a key), then all four at once.

The abuser comes from a remote address through the TLS proxy (an X-Forwarded-For header from
this machine), a new one per window; the players from this machine.

Per window: the two participants' game loop rate and step interval (as ``server`` measures
them), and what the abuser got done. The children share the host's cores with the server (at
the lowest priority), as a remote abuser would not: the figures are an upper bound on the harm.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from study_server.bench import Row, summarize
from study_server.bench.server import bench_protocol
from study_server.clients.page_client import MonitorPage, PageClient, camera_message, encode
from study_server.server.game_loop import RealClock
from study_server.server.protocol import load_protocol
from study_server.server.storage import ParticipantStore

KINDS = ("big", "pongs", "tokens", "idle")
MONITOR_KINDS = ("big", "flood", "keys", "idle")  # the same abuse, as the monitor's port takes it
BIG_BYTES = 40 << 20
IDLE_CONNECTIONS = 300
# The abuser is a remote address behind the TLS proxy, a new one per window (documentation
# addresses, RFC 5737); the players connect from this machine.
FAR = "203.0.113.{}"


def measure(cfg) -> list[Row]:
    torch.set_num_threads(1)  # as the server runs
    seconds = 4.0 if cfg.quick else 10.0
    with tempfile.TemporaryDirectory(prefix="bench-abuse-") as d:
        return run(Path(d), seconds)


def run(tmp: Path, seconds: float) -> list[Row]:
    from study_server.web.app import StudyApp
    from study_server.web.monitor import MonitorApp

    protocol = load_protocol(bench_protocol(tmp))
    store = ParticipantStore(tmp / "participants")
    tokens = [store.create(protocol)[1] for _ in range(3)]
    quiet = logging.getLogger("study_server.web")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # thousands of refusals: counted below, not printed
    app = StudyApp(protocol, store, host="127.0.0.1", port=0)
    monitor = MonitorApp(app.registry, port=0)  # as serve --monitor-port: same process
    players = _child("players", app.url(), tokens[0], tokens[1])
    windows: list[tuple[str, str, float, float, dict]] = []
    # Every episode's timing, kept after each window: a session keeps only its last 50, and
    # short episodes (a crash in 2 s) would drop the first windows' before the end.
    played: dict[int, object] = {}
    plan = [("participant", "none")]
    for kind, mkind in zip((*KINDS, "all"), (*MONITOR_KINDS, "all"), strict=True):
        plan += [("participant", kind), ("monitor", mkind)]
    try:
        sessions = [_wait(lambda t=t: app.registry.get(t), 120) for t in tokens[:2]]
        _wait(lambda: all((s.view().block_index or 0) >= 1 for s in sessions), 180)
        for i, (port, kind) in enumerate(plan):
            abuser = None
            gate = app.gate if port == "participant" else monitor.gate
            if kind != "none":
                far = FAR.format(i)
                # The monitor's address without its key (?k=): an outsider does not have it.
                url = app.url() if port == "participant" else monitor.url().split("?")[0]
                role = "abuser" if port == "participant" else "monitor_abuser"
                abuser = _child(role, url, tokens[2], kind, str(seconds + 1.0), far)
                time.sleep(0.5)  # under way
            refused = dict(gate.refused)
            t0 = RealClock().now()
            time.sleep(seconds)
            t1 = RealClock().now()
            got: dict = {}
            if abuser is not None:
                out, _ = abuser.communicate(timeout=120)
                got = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
            got["refused"] = {k: v - refused.get(k, 0) for k, v in gate.refused.items()}
            windows.append((port, kind, t0, t1, got))
            _keep(played, sessions)
    finally:
        players.kill()
        players.wait()
        monitor.stop()
        app.stop()  # closes the sessions: their last episodes join loop_stats
        quiet.setLevel(level)
    _keep(played, sessions)
    load = os.getloadavg()[0]
    rows = []
    for port, kind, t0, t1, got in windows:
        intervals = [np.zeros(0)]
        for r in played.values():
            st = r.step_times[(r.step_times >= t0) & (r.step_times < t1)]
            intervals.append(np.diff(st))
        iv = np.concatenate(intervals)
        on = "abuse" if port == "participant" else "abuse on the monitor"
        who = "no abuse" if kind == "none" else f"{on}: {kind}"
        hz = len(iv) / float(iv.sum()) if len(iv) else float("nan")
        note = f"{len(iv)} intervals, {int((iv > 0.04).sum())} > 40 ms; " + _what(got)
        if kind == "none":
            note += f"; load average {load:.1f} on {os.cpu_count()} cores"
        rows.append(Row("abuse", f"2 participants' loop rate, {who}", "Hz", hz, None, note))
        name = f"2 participants' step interval, {who}"
        rows.append(summarize("abuse", name, iv) if len(iv) else Row("abuse", name, "ms", np.nan))
    return rows


def _keep(played: dict[int, object], sessions: list) -> None:
    for s in sessions:
        for r in s.loop_stats:
            played[id(r)] = r


def _what(got: dict) -> str:
    parts = [f"{k} {v}" for k, v in got.items() if k != "refused" and v]
    parts += [f"refused {k} {v}" for k, v in got.get("refused", {}).items() if v]
    return ", ".join(parts) or "no abuser"


def _wait(pred, timeout: float):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.05)
    raise TimeoutError(f"abuse bench: timed out after {timeout:.0f} s")


def _child(*args: str) -> subprocess.Popen:
    """A client process at the lowest CPU priority: the clients stand for other machines, so
    their own work should take as little as it can from the server's cores."""
    cmd = [sys.executable, "-m", "study_server.bench.abuse", *args]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, preexec_fn=lambda: os.nice(19))


# ---------------------------------------------------------------- the child processes


async def _players(url: str, *tokens: str) -> None:
    async def one(token: str) -> None:
        c = await PageClient(url, token).connect()
        await asyncio.wait_for(c.attached.wait(), 60)
        await c.click("I agree", timeout=120)
        await c.click("Start practice", timeout=120)
        await c.play(asyncio.Event())

    await asyncio.gather(*(one(t) for t in tokens))


async def _big(page: type, url: str, end: float, far: str, got: dict[str, int]) -> None:
    """Over-size messages, one per connection, until ``end`` (the participants' port or the
    monitor's: ``page`` is the client class)."""
    blob = b"\0" * BIG_BYTES
    while time.monotonic() < end:
        try:
            c = await page(url, None, forwarded_for=far).connect()
            await asyncio.wait_for(c.ws.send(blob), 10)
            await asyncio.wait_for(c.closed.wait(), 10)
        except Exception:
            await asyncio.sleep(0.05)  # refused at the handshake, or closed mid-send
        got["big"] += 1


async def _idle(page: type, url: str, end: float, far: str, got: dict[str, int]) -> None:
    """Up to ``IDLE_CONNECTIONS`` connections that say nothing, held until ``end``."""
    held = []
    for _ in range(IDLE_CONNECTIONS):
        if time.monotonic() > end:
            break
        try:
            held.append(await page(url, None, forwarded_for=far).connect())
            got["idle"] += 1
        except Exception:
            got["idle_refused"] += 1
    await asyncio.sleep(max(0.0, end - time.monotonic()))


async def _abuser(url: str, token: str, kind: str, seconds: float, far: str) -> dict[str, int]:
    end = time.monotonic() + seconds
    got = dict.fromkeys(("big", "pongs", "tokens", "idle", "idle_refused"), 0)

    async def pongs() -> None:
        c = await PageClient(url, token, answer_pings=False, forwarded_for=far).connect()
        await asyncio.wait_for(c.attached.wait(), 30)
        while time.monotonic() < end and not c.closed.is_set():
            await c.send("pong", sent=time.time() * 1e3 - 1.0)
            got["pongs"] += 1

    async def tokens() -> None:
        while time.monotonic() < end:
            try:
                c = await PageClient(url, f"wrong-{random.random()}", forwarded_for=far).connect()
                await asyncio.wait_for(c.attached.wait(), 10)
                while not c.closed.is_set() and time.monotonic() < end:
                    await c.send("hello", token=f"wrong-{random.random()}")
                    got["tokens"] += 1
                    await asyncio.sleep(0.0025)  # 400 tries a second
            except Exception:
                await asyncio.sleep(0.05)

    jobs = {
        "big": lambda: _big(PageClient, url, end, far, got),
        "pongs": pongs,
        "tokens": tokens,
        "idle": lambda: _idle(PageClient, url, end, far, got),
    }
    chosen = KINDS if kind == "all" else (kind,)
    await asyncio.gather(*(jobs[k]() for k in chosen), return_exceptions=True)
    return got


async def _monitor_abuser(url: str, kind: str, seconds: float, far: str) -> dict[str, int]:
    """The same abuse on the monitor's port, by someone without its key."""
    end = time.monotonic() + seconds
    got = dict.fromkeys(("big", "flood", "keys", "idle", "idle_refused"), 0)

    async def flood() -> None:
        frame = encode(camera_message(1600, 900))  # a frame any page sends
        while time.monotonic() < end:
            try:
                c = await MonitorPage(url, None, forwarded_for=far).connect()
                while time.monotonic() < end and not c.closed.is_set():
                    await c.ws.send(frame)
                    got["flood"] += 1
            except Exception:
                await asyncio.sleep(0.05)

    async def keys() -> None:
        while time.monotonic() < end:
            try:
                c = await MonitorPage(url, None, forwarded_for=far).connect()
                await asyncio.wait_for(c.attached.wait(), 10)
                await c.send_key(f"wrong-{random.random()}")
                got["keys"] += 1
                await c.ws.close()  # and the next one at once (one try per connection)
            except Exception:
                await asyncio.sleep(0.05)

    jobs = {
        "big": lambda: _big(MonitorPage, url, end, far, got),
        "flood": flood,
        "keys": keys,
        "idle": lambda: _idle(MonitorPage, url, end, far, got),
    }
    chosen = MONITOR_KINDS if kind == "all" else (kind,)
    await asyncio.gather(*(jobs[k]() for k in chosen), return_exceptions=True)
    return got


def main(argv: list[str]) -> None:
    role, url, *rest = argv
    if role == "players":
        asyncio.run(_players(url, *rest))
    elif role == "monitor_abuser":
        _, kind, seconds, far = rest
        print(json.dumps(asyncio.run(_monitor_abuser(url, kind, float(seconds), far))), flush=True)
    else:
        token, kind, seconds, far = rest
        print(json.dumps(asyncio.run(_abuser(url, token, kind, float(seconds), far))), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
