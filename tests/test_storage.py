"""Participant storage: atomic files, ids under a lock, tokens, balanced orders, the event log."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from helpers import REPO, SMOKE

from study_server.server.idle import idle_past_limits
from study_server.server.protocol import load_protocol
from study_server.server.storage import (
    EventLog,
    ParticipantStore,
    atomic_write_bytes,
    atomic_write_json,
    choose_order,
    code_version,
    hash_token,
    participant_seeds,
    read_jsonl,
)

AB, BA = ("emp", "noemp"), ("noemp", "emp")


@pytest.fixture(scope="module")
def protocol():
    return load_protocol(SMOKE, check_files=False)


def mark(store: ParticipantStore, pid: str, phase: str) -> None:
    log = EventLog(store.dir(pid) / "events.jsonl")
    log.append("withdrawn" if phase == "withdrawn" else "phase", phase=phase)
    log.close()


def test_atomic_write_replaces_whole_file_and_leaves_no_temp(tmp_path):
    path = tmp_path / "x.json"
    atomic_write_json(path, {"a": 1})
    atomic_write_bytes(path, b"new")
    assert path.read_bytes() == b"new"
    with pytest.raises(TypeError):
        atomic_write_bytes(path, "not bytes")  # fails mid-write: the old file stays
    assert path.read_bytes() == b"new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]


def test_create_writes_record_copy_and_event_but_never_the_token(tmp_path, protocol):
    store = ParticipantStore(tmp_path)
    rec, token = store.create(protocol)
    pdir = store.dir(rec.id)
    assert rec.id == "P001" and rec.number == 1
    assert sorted(p.name for p in pdir.iterdir()) == [
        "events.jsonl",
        "participant.json",
        "protocol.toml",
    ]
    saved = json.loads((pdir / "participant.json").read_text())
    assert saved["order"] in (list(AB), list(BA)) and saved["token_sha256"] == hash_token(token)
    assert saved["labels"] == {saved["order"][0]: "A", saved["order"][1]: "B"}
    assert set(saved["seeds"]) == {"env", "pilot", "copilot", "empowerment"}
    assert saved["protocol_sha256"] == protocol.sha256 and saved["code_version"]
    assert (pdir / "protocol.toml").read_bytes() == SMOKE.read_bytes()
    events, warnings = read_jsonl(pdir / "events.jsonl")
    assert [e["type"] for e in events] == ["created"] and not warnings
    assert store.status(rec.id) == "new"
    for f in tmp_path.rglob("*"):
        if f.is_file():
            assert token not in f.read_text(errors="replace"), f
    assert store.by_token(token) == rec == store.load("P001")
    assert store.by_token("not-a-token") is None and store.by_token("") is None
    assert (
        json.loads((tmp_path / "assignments.json").read_text())["P001"]["order"] == saved["order"]
    )


def test_seeds_are_derived_and_distinct():
    assert participant_seeds(2020, 1) == participant_seeds(2020, 1)
    a, b = participant_seeds(2020, 1), participant_seeds(2020, 2)
    assert a != b and len(set(a.values())) == 4
    assert participant_seeds(7, 1) != a


def test_choose_order_balances_finished_and_in_progress_together(protocol):
    n = 10
    # Finished and in progress count alike (issue 27: counting completions only sent every
    # arrival of a launch to the other order): one done AB against two BA in progress.
    assert choose_order(protocol, n, [(AB, "done"), (BA, "consent"), (BA, "survey")]) == AB
    assert choose_order(protocol, n, [(AB, "done"), (BA, "done"), (AB, "playing")]) == BA
    # Withdrawn participants count for nothing.
    assert choose_order(protocol, n, [(AB, "withdrawn"), (BA, "new")]) == AB
    # A tie over both: fewer completions wins.
    assert choose_order(protocol, n, [(AB, "done"), (BA, "playing")]) == BA
    # Full tie: alternates deterministically with the participant number.
    picks = {choose_order(protocol, k, []) for k in (1, 2)}
    assert picks == {AB, BA}
    assert choose_order(protocol, 1, []) == choose_order(protocol, 1, [])


def test_assignment_through_the_store_follows_completions(tmp_path, protocol):
    store = ParticipantStore(tmp_path)
    p1, _ = store.create(protocol)
    p2, _ = store.create(protocol)
    assert {p1.order, p2.order} == {AB, BA}  # the second gets the other order
    mark(store, p1.id, "done")
    p3, _ = store.create(protocol)
    assert p3.order == p2.order  # p1's order has a completion, p2's not yet
    mark(store, p2.id, "withdrawn")
    assert store.status(p2.id) == "withdrawn"
    # Completions p1's order 1, other 0; p3 (other order) in progress, p2 withdrawn.
    p4, _ = store.create(protocol)
    assert p4.order == p2.order
    assert [r.id for r in store.list()] == ["P001", "P002", "P003", "P004"]
    # Participants of another protocol do not count.
    other = load_protocol(REPO / "protocols" / "ave_lunar_lander.toml", check_files=False)
    q, _ = store.create(other)
    assert q.id == "P005" and q.protocol_name == "ave_lunar_lander"


def append_old(store: ParticipantStore, pid: str, *events: tuple[float, str]) -> None:
    """Phase events as a session long gone wrote them: (seconds ago, phase)."""
    now = time.time()
    with open(store.dir(pid) / "events.jsonl", "a") as f:
        for i, (ago, phase) in enumerate(events):
            f.write(json.dumps({"t": now - ago, "seq": 100 + i, "type": "phase", "phase": phase}))
            f.write("\n")


def test_assignment_ignores_a_participant_idle_past_the_limits(tmp_path, protocol):
    """A participant left in a break longer than max_break_s (their bot or server was killed)
    will never complete: they no longer count as in progress for the next assignment."""
    store = ParticipantStore(tmp_path)
    p1, _ = store.create(protocol)  # link not opened yet: in progress (the limit runs from consent)
    p2, _ = store.create(protocol)
    assert p2.order != p1.order
    away = protocol.max_break_s + 60
    append_old(store, p2.id, (away + 30, "consent"), (away + 20, "instructions"), (away, "break"))
    assert store.status(p2.id) == "break" and store.assignment_status(p2.id, protocol) == "idle"
    # Counted in progress, p2 would tie the orders and the alternation would give p1's order.
    assert choose_order(protocol, 3, [(p1.order, "new"), (p2.order, "break")]) == p1.order
    p3, _ = store.create(protocol)
    assert p3.order == p2.order


def test_idle_past_limits_follows_the_session_limits(protocol):
    now = 1e9

    def phases(*rows):
        return [{"t": now - ago, "type": "phase", "phase": ph} for ago, ph in rows]

    brk, ses = protocol.max_break_s, protocol.max_session_s
    assert not idle_past_limits([{"t": now - 2 * ses, "type": "created"}], protocol, now)
    assert not idle_past_limits(phases((60, "consent"), (30, "break")), protocol, now)
    assert idle_past_limits(phases((brk + 40, "consent"), (brk + 10, "break")), protocol, now)
    assert idle_past_limits(phases((brk + 40, "consent"), (brk + 10, "playing")), protocol, now)
    # A recent heartbeat is the page still there, in the break's own length too.
    heartbeat = [{"t": now - 30, "type": "heartbeat"}]
    assert not idle_past_limits(phases((brk + 40, "consent"), (brk + 10, "break")) + heartbeat,
                                protocol, now)  # fmt: skip
    # Outside breaks only the whole session's length counts, from consent.
    assert not idle_past_limits(phases((brk + 40, "consent"), (brk + 10, "survey")), protocol, now)
    assert idle_past_limits(phases((ses + 10, "consent"), (5, "survey")), protocol, now)
    assert not idle_past_limits(phases((ses + 10, "consent"), (5, "done")), protocol, now)


def test_concurrent_creation_never_collides(tmp_path):
    code = textwrap.dedent(
        f"""
        import sys
        from study_server.server.protocol import load_protocol
        from study_server.server.storage import ParticipantStore
        p = load_protocol({str(SMOKE)!r}, check_files=False)
        store = ParticipantStore(sys.argv[1])
        for _ in range(3):
            print(store.create(p)[0].id, flush=True)
        """
    )
    procs = [
        subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE)
        for _ in range(3)
    ]
    ids = []
    for proc in procs:
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0
        ids += out.decode().split()
    assert sorted(ids) == [f"P{i:03d}" for i in range(1, 10)]
    orders = [r.order for r in ParticipantStore(tmp_path).list()]
    assert abs(orders.count(AB) - orders.count(BA)) <= 1


def test_a_folder_without_record_is_skipped_and_its_number_not_reused(tmp_path, protocol):
    store = ParticipantStore(tmp_path)
    (tmp_path / "P001").mkdir()  # a creation killed between mkdir and the first write
    rec, _ = store.create(protocol)
    assert rec.id == "P002" and [r.id for r in store.list()] == ["P002"]
    with pytest.raises(ValueError):
        store.dir("../etc")


def test_event_log_continues_numbering_and_survives_a_torn_line(tmp_path):
    path = tmp_path / "events.jsonl"
    log = EventLog(path)
    log.append("a", x=1)
    log.append("b")
    log.close()
    with open(path, "ab") as f:
        f.write(b'{"t": 1, "seq": 2, "type": "to')  # the process died mid-line
    events, warnings = read_jsonl(path)
    assert [e["type"] for e in events] == ["a", "b"]
    assert len(warnings) == 1 and "torn last line" in warnings[0]
    log = EventLog(path)
    rec = log.append("c")
    log.close()
    assert rec["seq"] == 2
    events, warnings = read_jsonl(path)
    assert [e["type"] for e in events] == ["a", "b", "c"]
    assert "malformed line 3" in warnings[0]  # the torn fragment stays, reported, not data


def test_sigkilled_writer_leaves_every_completed_event(tmp_path):
    """Each line printed by the child was appended (and fsynced) before it was printed."""
    path = tmp_path / "events.jsonl"
    code = textwrap.dedent(
        f"""
        from study_server.server.storage import EventLog
        log = EventLog({str(path)!r})
        i = 0
        while True:
            log.append("tick", i=i, pad="x" * 200)
            print(i, flush=True)
            i += 1
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
    acked = -1
    for line in proc.stdout:
        acked = int(line)
        if acked >= 50:
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    events, _ = read_jsonl(path)
    got = [e["i"] for e in events]
    assert got == list(range(len(got))) and len(got) >= acked + 1
    assert [e["seq"] for e in events] == got


def test_code_version_names_the_checkout():
    v = code_version()
    assert v and (len(v.removesuffix("-dirty")) == 40 or v[0].isdigit())


def test_wrong_codes_do_not_reread_every_record(tmp_path, protocol):
    """A code (wrong ones included: anyone can send them) costs a listing and a stat per
    participant, not a parse of every participant.json (before: each one re-read them all); a
    new participant, a damaged record and a restored one are each seen at the next code."""
    store = ParticipantStore(tmp_path / "participants")
    made = [store.create(protocol) for _ in range(20)]
    assert store.by_token(made[5][1]).id == made[5][0].id
    reads = store.record_reads
    for i in range(100):
        assert store.by_token(f"wrong-{i}") is None
    assert store.record_reads == reads
    record, token = store.create(protocol)
    assert store.by_token(token).id == record.id  # a new folder: scanned again
    path = store.dir(made[3][0].id) / "participant.json"
    good = path.read_bytes()
    path.write_bytes(good[:10])  # damaged in place
    assert store.by_token(made[3][1]) is None
    path.write_bytes(good)
    assert store.by_token(made[3][1]).id == made[3][0].id
