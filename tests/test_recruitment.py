"""The open study link for a recruiting platform and the device check before consent, without a
browser: the protocol's [recruitment] and [device] tables, recruitment.json (the only place a
recruiting ID is kept), arrivals (one participant per ID, also under concurrent arrivals; limits),
the screened_out phase, export --recruitment-ids, withdrawal, and the analysis leaving the
screened-out out. tests/test_open_link_pages.py drives the same through a real browser."""

from __future__ import annotations

import csv
import io
import json
import threading
import time
from pathlib import Path

import pytest
from helpers import REPO, SMOKE, full_pilot, smoke_protocol

from study_server.evaluation.load import load_dataset
from study_server.experimenter.commands import ExportConfig, ParticipantWithdraw, export_csv
from study_server.experimenter.verify import verify_store
from study_server.server import recruitment_ids
from study_server.server.device import DeviceReport, evaluate
from study_server.server.open_link import OpenLink
from study_server.server.participant_folder import ParticipantScreenedOut
from study_server.server.protocol import ProtocolError, load_protocol
from study_server.server.session import Phase, Session
from study_server.server.storage import ParticipantStore, choose_order
from study_server.web.keys import parse_payload

PID_A = "5f3c1a2b9d8e7f6a5b4c3d2e"  # the form of a Prolific ID (24 hex digits)
PID_B = "0123456789abcdef01234567"
RECRUITMENT = """
[recruitment]
platform = "prolific"
completion_url = "https://app.prolific.com/submissions/complete?cc={code}"
completion_code = "C1A2B3C4"
screened_out_code = "SCREEN01"
withdrawn_code = "WITHDR01"
abandoned_code = "ABAND001"
timed_out_code = "TIMEOUT1"
"""


def write_protocol(tmp_path: Path, extra: str, name: str = "x.toml") -> Path:
    """The smoke protocol with ``extra`` tables appended, in a folder of its own."""
    folder = tmp_path / "protocols"
    folder.mkdir(exist_ok=True)
    path = folder / name
    path.write_text(SMOKE.read_text(encoding="utf-8") + extra, encoding="utf-8")
    return path


def load(tmp_path: Path, extra: str, **kw):
    return load_protocol(write_protocol(tmp_path, extra), root=REPO, check_files=False, **kw)


def query(rid: str | None = PID_A, study: str = "smoke", **more: str) -> dict[str, str]:
    q = {"study": study, **more}
    if rid is not None:
        q["PROLIFIC_PID"] = rid
    return q


# ---------------------------------------------------------------- the protocol's tables


def test_recruitment_table_parsed_with_the_platform_presets(tmp_path):
    assert load(tmp_path, "").recruitment is None  # no table: no open link (as before)
    spec = load(tmp_path, RECRUITMENT).recruitment
    assert (spec.id_param, spec.params) == ("PROLIFIC_PID", ("STUDY_ID", "SESSION_ID"))
    assert spec.url("completion") == "https://app.prolific.com/submissions/complete?cc=C1A2B3C4"
    assert spec.url("screened_out").endswith("cc=SCREEN01")
    assert spec.valid_id(PID_A) and not spec.valid_id("5F3C") and not spec.valid_id(PID_A + "0")
    custom = load(
        tmp_path,
        '[recruitment]\nplatform = "custom"\nid_param = "uid"\ncompletion_code = "DONE-1"\n',
    ).recruitment
    assert (custom.id_param, custom.params) == ("uid", ())
    assert custom.url("completion") is None  # no completion URL: the code is shown only
    assert custom.code("screened_out") is None


def test_mturk_is_refused_at_load_rather_than_half_supported(tmp_path):
    # Its ExternalQuestion flow (a preview without a worker ID, the submit to turkSubmitTo) is
    # not built: only Prolific and custom links are supported (README says so).
    with pytest.raises(ProtocolError) as e:
        load(tmp_path, '[recruitment]\nplatform = "mturk"\ncompletion_code = "D1"\n')
    assert "recruitment.platform: MTurk is not supported" in str(e.value)


@pytest.mark.parametrize(
    ("table", "needle"),
    [
        ('platform = "ebay"\ncompletion_code = "C1"', "recruitment.platform: must be one of"),
        ('completion_url = "https://x.org/?cc={code}"', "recruitment.completion_code: missing"),
        ('completion_code = "C1 2"', "recruitment.completion_code: must be 1 to 64"),
        (
            'completion_code = "C1"\ncompletion_url = "http://x.org/?cc={code}"',
            "recruitment.completion_url: must be an https://",
        ),
        (
            'completion_code = "C1"\ncompletion_url = "https://x.org/?cc={pid}"',
            "recruitment.completion_url: the only slot",
        ),
        ('completion_code = "C1"\nparams = ["study"]', "recruitment.params: must be distinct"),
        ('completion_code = "C1"\nid_param = "a b"', "recruitment.id_param: must be a URL"),
        ('completion_code = "C1"\nscreenout_code = "S"', "recruitment.screenout_code: unknown key"),
    ],
)
def test_a_bad_recruitment_table_fails_at_load_in_one_line(tmp_path, table, needle):
    with pytest.raises(ProtocolError) as e:
        load(tmp_path, f"\n[recruitment]\n{table}\n")
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_device_table_defaults_and_checks(tmp_path):
    assert load(tmp_path, "").device is None
    rules = load(tmp_path, "\n[device]\n").device
    assert (rules.min_fps, rules.max_rtt_p95_ms, rules.min_viewport) == (30.0, 150.0, (1024, 640))
    rules = load(tmp_path, "\n[device]\nmin_viewport = [1600, 1000]\nmin_fps = 5\n").device
    assert rules.min_viewport == (1600, 1000) and rules.min_fps == 5.0
    for table, needle in [
        ("min_viewport = [1024]", "device.min_viewport: must be [width, height]"),
        ("min_viewport = [1024.5, 640]", "device.min_viewport"),
        ("min_fps = nan", "device.min_fps: must be a finite number"),
        ("max_rtt_p95_ms = 0", "device.max_rtt_p95_ms: must be in"),
        ("min_fsp = 30", "device.min_fsp: unknown key"),
    ]:
        with pytest.raises(ProtocolError, match=needle.replace("[", r"\[").replace("]", r"\]")):
            load(tmp_path, f"\n[device]\n{table}\n")


def test_device_verdict_names_each_threshold_missed(tmp_path):
    rules = load(tmp_path, "\n[device]\n").device
    good = DeviceReport(True, "Space", 180, 3000.0, 1280, 720, "Chrome", 0, False)
    assert evaluate(rules, good, [5.0] * 20)["passed"]
    bad = DeviceReport(False, "", 30, 3000.0, 800, 600, "Phone", 5, True)
    result = evaluate(rules, bad, [400.0] * 20)
    assert not result["passed"]
    assert len(result["reasons"]) == 4, result["reasons"]  # keyboard, fps, viewport, round trip
    assert result["viewport"] == [800, 600] and result["rtt_p95_ms"] == 400.0
    assert "round trip not measured" in evaluate(rules, good, [5.0])["reasons"][0]


# ---------------------------------------------------------------- arrivals and recruitment.json


def test_first_arrival_creates_a_participant_and_the_same_id_resumes_it(tmp_path):
    protocol = load(tmp_path, RECRUITMENT)
    store = ParticipantStore(tmp_path / "participants")
    link = OpenLink(store, protocol)
    first = link.arrive(query(STUDY_ID="study1", SESSION_ID="sess1", other="x"))
    assert first.kind == "created" and first.record.id == "P001" and first.token
    assert store.by_token(first.token) == first.record  # their own ?p= link works too
    # Their submission's session again (Prolific's link re-opened, any browser), or their
    # browser's cookie with another: them; another session without the cookie: refused.
    again = link.arrive(query(SESSION_ID="sess1"))
    assert (again.kind, again.record.id, again.token) == ("resumed", "P001", "")
    assert link.arrive(query(SESSION_ID="sess2"), cookie=first.cookie).record.id == "P001"
    assert link.arrive(query(SESSION_ID="sess2")).kind == "elsewhere"
    other = link.arrive(query(PID_B))
    assert (other.kind, other.record.id) == ("created", "P002")
    # A second server on the same folder (a fresh OpenLink and store) finds them too.
    found = OpenLink(ParticipantStore(store.root), protocol).arrive(query(SESSION_ID="sess1"))
    assert found.record.id == "P001"
    ids = recruitment_ids.read_ids(store.root)["smoke"]
    assert ids[PID_A]["participant"] == "P001"
    assert ids[PID_A]["params"] == {"STUDY_ID": "study1", "SESSION_ID": "sess1"}
    # The same balanced assignment as `participant new`: the two get the two orders.
    assert {r.order for r in store.list()} == set(protocol.orders())


def test_concurrent_arrivals_of_one_id_make_one_participant(tmp_path):
    protocol = load(tmp_path, RECRUITMENT)
    root = tmp_path / "participants"
    n = 8
    barrier = threading.Barrier(n)
    results = []

    def arrive() -> None:
        # Each thread as its own server: its own store and open link on the same folder.
        link = OpenLink(ParticipantStore(root), protocol)
        barrier.wait()
        results.append(link.arrive(query(SESSION_ID="s1")))  # one person's tabs

    threads = [threading.Thread(target=arrive) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [r.kind for r in results].count("created") == 1, [r.kind for r in results]
    assert {r.record.id for r in results} == {"P001"}
    assert [r.id for r in ParticipantStore(root).list()] == ["P001"]


@pytest.mark.parametrize(
    ("q", "kind"),
    [
        (query(None), "bad_id"),  # no PROLIFIC_PID
        (query("not-an-id"), "bad_id"),
        (query(PID_A.upper()), "bad_id"),
        (query(study="another"), "closed"),
        ({"PROLIFIC_PID": PID_A}, "closed"),
    ],
)
def test_a_missing_or_malformed_id_or_another_study_creates_nobody(tmp_path, q, kind):
    protocol = load(tmp_path, RECRUITMENT)
    store = ParticipantStore(tmp_path / "participants")
    arrival = OpenLink(store, protocol).arrive(q)
    assert (arrival.kind, arrival.record) == (kind, None)
    assert store.list() == []


def test_no_recruitment_table_means_no_open_link(tmp_path):
    store = ParticipantStore(tmp_path / "participants")
    assert OpenLink(store, load(tmp_path, "")).arrive(query()).kind == "closed"
    assert store.list() == []


def test_creation_is_rate_limited_per_minute_and_capped_in_all(tmp_path, caplog):
    protocol = load(tmp_path, RECRUITMENT)
    store = ParticipantStore(tmp_path / "participants")
    now = [1000.0]
    link = OpenLink(store, protocol, per_minute=3, max_participants=5, clock=lambda: now[0])
    ids = [f"{i:024x}" for i in range(10)]
    arrivals = [link.arrive(query(r, SESSION_ID=f"s{i}")).kind for i, r in enumerate(ids[:4])]
    assert arrivals == ["created"] * 3 + ["busy"]
    # A known ID is never refused by the limits (their session, or their browser's cookie).
    assert link.arrive(query(ids[0], SESSION_ID="s0")).kind == "resumed"
    now[0] += 61.0
    assert [link.arrive(query(r)).kind for r in ids[3:7]] == ["created", "created", "full", "full"]
    assert len(store.list()) == 5
    refusals = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
    # One line per kind and source a minute (the second "full" is counted for the summary).
    assert len(refusals) == 2 and all(r.count("\n") == 0 for r in refusals)
    assert not any(rid in r for rid in ids for r in refusals)  # never the ID itself


def test_an_unreadable_recruitment_file_refuses_new_participants(tmp_path):
    protocol = load(tmp_path, RECRUITMENT)
    store = ParticipantStore(tmp_path / "participants")
    link = OpenLink(store, protocol)
    assert link.arrive(query()).kind == "created"
    (store.root / "recruitment.json").write_text('{"format": 1, "studies": {"smo', "utf-8")
    # A second participant for someone already mapped must never be made: refuse until restored.
    assert link.arrive(query()).kind == "unavailable"
    assert link.arrive(query(PID_B)).kind == "unavailable"
    assert [r.id for r in store.list()] == ["P001"]
    problems = [str(p) for p in verify_store(store.root)[0]]
    assert len(problems) == 1 and problems[0].startswith("recruitment.json: unreadable ("), problems


def test_recruiting_ids_stay_out_of_the_participant_folders_and_exports(tmp_path):
    protocol = load(tmp_path, RECRUITMENT)
    store = ParticipantStore(tmp_path / "participants")
    link = OpenLink(store, protocol)
    link.arrive(query(STUDY_ID="study1", SESSION_ID="sess1"))
    link.arrive(query(PID_B))
    export = export_csv(store.root)
    for path in store.root.rglob("*"):
        if path.is_file() and path.name != "recruitment.json":
            text = path.read_bytes()
            assert PID_A.encode() not in text and b"sess1" not in text, path
    assert PID_A not in export
    out = tmp_path / "ids.csv"
    ExportConfig(data=store.root, recruitment_ids=out).run()
    rows = list(csv.DictReader(io.StringIO(out.read_text(encoding="utf-8"))))
    assert [(r["recruiting_id"], r["participant"], r["status"]) for r in rows] == [
        (PID_A, "P001", "new"),
        (PID_B, "P002", "new"),
    ]
    assert rows[0]["params"] == "SESSION_ID=sess1;STUDY_ID=study1"


def test_withdraw_with_delete_data_removes_the_recruiting_id(tmp_path, capsys):
    protocol = load(tmp_path, RECRUITMENT)
    store = ParticipantStore(tmp_path / "participants")
    link = OpenLink(store, protocol)
    link.arrive(query())
    link.arrive(query(PID_B))
    ParticipantWithdraw(id="P001", data=store.root).run()  # no deletion: kept for payment
    assert PID_A in recruitment_ids.read_ids(store.root)["smoke"]
    ParticipantWithdraw(id="P001", data=store.root, delete_data=True, wait_s=1.0).run()
    assert "recruitment.json" in capsys.readouterr().out
    ids = recruitment_ids.read_ids(store.root)["smoke"]
    assert PID_A not in ids and ids[PID_B]["participant"] == "P002"
    assert PID_A not in (store.root / "recruitment.json").read_text(encoding="utf-8")
    marker = json.loads((store.dir("P001") / "withdrawn.json").read_text(encoding="utf-8"))
    assert "recruitment.json" in marker["data_deleted"]


# ---------------------------------------------------------------- the screened_out phase


def report(width: int) -> DeviceReport:
    return DeviceReport(True, "Space", 180, 3000.0, width, 720, "Chrome", 0, False)


def test_device_check_comes_before_consent_and_screening_out_is_terminal(tmp_path):
    protocol = load_protocol(
        write_protocol(tmp_path, "\n[device]\nmin_viewport = [1024, 640]\n"), root=REPO
    )
    store = ParticipantStore(tmp_path / "participants")
    passed, _ = store.create(protocol)
    out, _ = store.create(protocol)
    s = Session(store.dir(passed.id), passed, protocol)
    try:
        assert s.view().phase == Phase.DEVICE_CHECK
        assert not s.accept_consent()  # consent only after the check
        assert s.device_checked(evaluate(protocol.device, report(1280), [3.0] * 20))
        assert s.view().phase == Phase.CONSENT
        assert not s.device_checked(evaluate(protocol.device, report(800), [3.0] * 20))
    finally:
        s.close()
    s = Session(store.dir(out.id), out, protocol)
    try:
        assert s.device_checked(evaluate(protocol.device, report(800), [3.0] * 20))
        assert s.view().phase == Phase.SCREENED_OUT
        assert not s.accept_consent()
        deadline = time.monotonic() + 10
        while store.status(out.id) != "screened_out":
            assert time.monotonic() < deadline
            time.sleep(0.01)
    finally:
        s.close()
    events = store.events(out.id)
    check = next(e for e in events if e["type"] == "device_check")
    assert not check["passed"] and check["viewport"] == [800, 720], check
    with pytest.raises(ParticipantScreenedOut):
        Session(store.dir(out.id), out, protocol)  # never a session again
    ds = load_dataset(store.root, read_steps=False)
    kinds = {e.pid: e.kind for e in ds.excluded}
    assert kinds[out.id] == "screened_out" and "viewport 800x720" in next(
        e.reason for e in ds.excluded if e.pid == out.id
    )
    assert out.id not in [p.pid for p in ds.included]


def test_counterbalancing_counts_a_screened_out_participant_as_never_completing(tmp_path):
    protocol = load(tmp_path, "")
    ab, ba = protocol.orders()
    # With nobody else, number 2 gets AB on the tie; a screened-out AB changes nothing, while an
    # AB in progress tips it to BA.
    assert (protocol.seed + 2) % 2 == 0 and choose_order(protocol, 2, []) == ab
    assert choose_order(protocol, 2, [(ab, "screened_out")]) == ab
    assert choose_order(protocol, 2, [(ab, "consent")]) == ba


def test_the_page_reports_are_checked_and_capped():
    hello = {"k": "hello", "seq": 1, "t": 1.0, "token": ""}
    q = {"study": "smoke", "PROLIFIC_PID": PID_A, "long": "x" * 129, "n": 5, "bad name": "v"}
    q |= {f"p{i}": "v" for i in range(30)}
    msg = parse_payload(json.dumps({**hello, "q": q}), 0.0)
    assert msg.query["study"] == "smoke" and msg.query["PROLIFIC_PID"] == PID_A
    # Unusable values are kept as None (the open link refuses its own such parameters).
    assert msg.query["long"] is None and msg.query["n"] is None and "bad name" not in msg.query
    assert len(msg.query) <= 16
    assert "q" not in msg.extra and PID_A not in json.dumps(msg.extra)  # browser_connected
    assert parse_payload(json.dumps({**hello, "q": "study=smoke"}), 0.0).query == {}
    device = {"k": "device", "seq": 2, "t": 1.0, "keyboard": True, "key": "Space",
              "frames": 180, "ms": 3000.5, "width": 1280, "height": 720, "ua": "U" * 999,
              "touch": 0, "coarse": False}  # fmt: skip
    report = parse_payload(json.dumps(device), 0.0).device
    assert report.fps == pytest.approx(59.99, abs=0.01) and len(report.ua) == 300
    for bad in ({"frames": -1}, {"ms": float("inf")}, {"keyboard": 1}, {"width": 1e9},
                {"key": "<script>"}, {"height": True}):  # fmt: skip
        assert parse_payload(json.dumps({**device, **bad}), 0.0) is None, bad


def test_a_bot_passes_the_device_check_and_the_report_counts_the_screened_out(tmp_path):
    """A scripted participant (no page to measure) records a bot's pass and completes; a second
    participant is screened out; analyze includes the first, excludes the second and counts it."""

    from study_server.evaluation.report import AnalyzeConfig, analyze
    from study_server.experimenter.bot import BotConfig

    path = smoke_protocol(tmp_path)
    path.write_text(path.read_text(encoding="utf-8") + "\n[device]\n", encoding="utf-8")
    protocol = load_protocol(path)
    data = tmp_path / "participants"
    bot = BotConfig(
        pilot="noop", protocol=str(path), data=str(data), full_pilot=str(full_pilot(tmp_path))
    ).run()
    store = ParticipantStore(data)
    assert store.status(bot.participant_id) == "done"
    check = next(e for e in store.events(bot.participant_id) if e["type"] == "device_check")
    assert check["passed"] and check["by"] == "bot"
    record, _ = store.create(protocol)
    session = Session(store.dir(record.id), record, protocol)
    try:
        session.device_checked(evaluate(protocol.device, report(800), [3.0] * 20))
    finally:
        session.close()
    out = tmp_path / "report"
    analyze(AnalyzeConfig(out=out, data=data, simulation=tmp_path / "none.csv"))
    text = (out / "report.md").read_text(encoding="utf-8")
    assert "Screened out by the device check before consent: 1 " in text
    assert f"| {record.id} | screened_out | screened out by the device check (viewport" in text
    assert f"- Included: {bot.participant_id}." in text


def test_each_terminal_page_shows_its_code_and_only_the_completion_is_a_redirect(tmp_path):
    from study_server.web.recruit import code_text

    spec = load(tmp_path, RECRUITMENT).recruitment
    for page, code in [("done", "C1A2B3C4"), ("screened_out", "SCREEN01"),
                       ("withdrawn", "WITHDR01"), ("abandoned", "ABAND001"),
                       ("timed_out", "TIMEOUT1")]:  # fmt: skip
        text = code_text(spec, page)
        assert f"**{code}**" in text and f"complete?cc={code})" in text, text
        assert "[Return to Prolific](" in text and "taken back" not in text  # no auto redirect
    assert code_text(spec, "consent") == "" and code_text(None, "done") == ""
    custom = load(
        tmp_path, '[recruitment]\nplatform = "custom"\nid_param = "uid"\ncompletion_code = "D1"\n'
    )
    assert code_text(custom.recruitment, "done") == (
        "Your completion code for the recruiting site is **D1**. Please enter it on the "
        "recruiting site."
    )
    assert code_text(custom.recruitment, "withdrawn") == ""  # no code given for it
