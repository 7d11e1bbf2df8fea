"""`study-server prolific` against a local stand-in of the Prolific API (the real platform cannot
be reached from a test): the study's submissions synced with a finished smoke study of four
participants (tests/platform_study.py), approvals, a bonus, a return, a screen-out, a rate limit
(429) waited out, an API error mid-run, a run killed mid-call and run again, and the token's
rules.

The stand-in (study_server/platform/local_api.py) speaks the shapes of Prolific's API reference,
https://docs.prolific.com/api-reference ("Prolific API for Data Collectors", OpenAPI version
1.0.0, as read on 2026-12-25): GET /api/v1/studies/{id}/submissions/ (``results``, statuses
``AWAITING REVIEW``, ``RETURNED``, ...), GET /api/v1/submissions/{id}/ (``bonus_payments``),
POST /api/v1/submissions/{id}/transition/ (``APPROVE``; ``COMPLETE`` with a screen-out code),
POST /api/v1/submissions/{id}/request-return/ (``request_return_reasons``), POST
/api/v1/submissions/bonus-payments/ (``study_id``, ``csv_bonuses``; answers the bulk ``id``) and
POST /api/v1/bulk-bonus-payments/{id}/pay/ (not idempotent: each call pays again).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import REPO
from platform_study import (
    STUDY,
    TOKEN,
    audit_lines,
    copy_study,
    make_study,
    submission_id,
    submissions,
)

from study_server.platform.audit import AUDIT_FILE
from study_server.platform.command import ProlificConfig
from study_server.platform.local_api import LocalProlific
from study_server.platform.marks import PLATFORM_MARK
from study_server.platform.prolific import ProlificClient, check_api_url
from study_server.platform.token import TokenProblem, read_token
from study_server.server.storage import ParticipantStore

S1, S2, S3, S4 = (submission_id(i) for i in range(1, 5))


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """(protocol, data) of the finished smoke study, made once; each test copies the data."""
    return make_study(tmp_path_factory.mktemp("platform"))


@pytest.fixture
def env(study, tmp_path, monkeypatch):
    """(protocol, a fresh copy of the data, its store); the token in the environment."""
    monkeypatch.setenv("PROLIFIC_API_TOKEN", TOKEN)
    protocol, data = study
    data = copy_study(data, tmp_path / "participants")
    return protocol, data, ParticipantStore(data)


def api(**status: str) -> LocalProlific:
    return LocalProlific(TOKEN, STUDY, submissions(**status), screen_out_code="SCREEN01")


def run(protocol: Path, data: Path, url: str, capsys, apply: bool = False) -> tuple[int, str, str]:
    code = 0
    try:
        ProlificConfig(protocol=protocol, data=data, api_url=url, apply=apply).run()
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    out = capsys.readouterr()
    return code, out.out, out.err


def posts(server: LocalProlific) -> list[tuple[str, object]]:
    return [(p, b) for m, p, b in server.requests if m == "POST"]


def landings(store: ParticipantStore, pid: str) -> int:
    return sum(
        1 for e in store.events(pid) if e.get("type") == "episode_end" and e["outcome"] == "success"
    )


@pytest.mark.slow
def test_the_study_is_what_the_tests_assume(env):
    _, _, store = env
    assert [store.status(p) for p in ("P001", "P002", "P003", "P004")] == [
        "done", "done", "consent", "screened_out"
    ]  # fmt: skip
    assert landings(store, "P001") > 0 and landings(store, "P002") == 0


@pytest.mark.slow
def test_a_dry_run_prints_every_call_and_sends_or_writes_nothing(env, capsys):
    protocol, data, store = env
    with api() as server:
        code, out, _ = run(protocol, data, server.url, capsys)
        assert code == 0
        assert {m for m, _, _ in server.requests} == {"GET"}  # read-only calls only
    cents = 5 * landings(store, "P001")
    assert "DRY RUN" in out
    assert "mark P003 returned (platform.json): returned on the platform" in out
    approve = '/transition/ {"action": "APPROVE"}  # '
    assert f"POST /api/v1/submissions/{S1}{approve}P001: finished" in out
    assert f"POST /api/v1/submissions/{S2}{approve}P002: finished" in out
    ask = '/request-return/ {"request_return_reasons": ["Your device'
    assert f"POST /api/v1/submissions/{S4}{ask}" in out
    assert f'"csv_bonuses": "{S1},0.{cents:02d}\\n"' in out and "P001 0." in out
    assert f"P002 {S2}: " not in out.split("Nothing sent for:")[0]
    assert "nobody arrived here with this submission" in out  # the ACTIVE stranger
    assert not (data / AUDIT_FILE).exists() and not (store.dir("P003") / PLATFORM_MARK).exists()
    assert store.status("P003") == "consent"


@pytest.mark.slow
def test_apply_approves_pays_marks_and_requests_the_return_and_a_second_run_does_nothing(
    env, capsys
):
    protocol, data, store = env
    with api() as server:
        code, out, err = run(protocol, data, server.url, capsys, apply=True)
        assert code == 0, err
        assert [server.subs[s]["status"] for s in (S1, S2, S3, S4)] == [
            "APPROVED", "APPROVED", "RETURNED", "AWAITING REVIEW"
        ]  # fmt: skip
        assert server.subs[S4]["return_requested"] is not None
        assert server.paid(S1) == [5 * landings(store, "P001")] and server.paid(S2) == []
        assert store.status("P003") == "returned"
        lines = audit_lines(data / AUDIT_FILE)
        calls = [ln for ln in lines if ln["kind"] == "call"]
        answered = {ln["call"] for ln in lines if ln["kind"] == "answer"}
        assert all(c["call"] in answered for c in calls)  # every call has its answer on disk
        # Made in the printed order: the mark, the approvals, the return request, the bonus.
        order = [ln.get("what", ln["kind"]) for ln in lines if ln["kind"] in ("call", "mark")]
        whats = [w for w in order if w not in ("list_submissions", "get_submission")]
        assert whats == ["mark", "approve", "approve", "request_return", "bonus_setup", "bonus_pay"]
        pay = next(c for c in calls if c["what"] == "bonus_pay")
        row = pay["rows"][0]
        assert (row["participant"], row["landings"], row["per_landing_cents"]) == (
            "P001", landings(store, "P001"), 5
        )  # fmt: skip
        assert TOKEN not in (data / AUDIT_FILE).read_text() and TOKEN not in out + err
        assert oct((data / AUDIT_FILE).stat().st_mode & 0o777) == "0o600"
        # A second run: nobody approved, paid or asked twice.
        before = len(posts(server))
        code, out, _ = run(protocol, data, server.url, capsys, apply=True)
        assert code == 0 and len(posts(server)) == before
        assert "nothing to do" in out and "its bonus was paid by an earlier run" in out
        assert server.paid(S1) == [5 * landings(store, "P001")]


@pytest.mark.slow
def test_in_study_screening_completes_the_submission_with_the_screened_out_code(
    env, capsys, tmp_path
):
    protocol, data, _ = env
    in_study = tmp_path / "in_study.toml"
    text = protocol.read_text(encoding="utf-8")
    in_study.write_text(text.replace('"return_request"', '"in_study"'), encoding="utf-8")
    with api() as server:
        code, out, _ = run(in_study, data, server.url, capsys, apply=True)
        assert code == 0
        body = {"action": "COMPLETE", "completion_code": "SCREEN01"}
        assert (f"/api/v1/submissions/{S4}/transition/", body) in posts(server)
        assert server.subs[S4]["status"] == "SCREENED OUT"
        assert server.subs[S4]["return_requested"] is None


@pytest.mark.slow
def test_a_rate_limit_is_waited_out_and_the_call_sent_again(env, capsys):
    protocol, data, _ = env
    with api() as server:
        server.faults.append((f"/submissions/{S1}/transition/", "429"))
        server.faults.append(("/bonus-payments/", "429"))
        code, out, err = run(protocol, data, server.url, capsys, apply=True)
        assert code == 0, err
        assert server.count("POST", f"/submissions/{S1}/transition/") == 2
        assert server.subs[S1]["status"] == "APPROVED" and len(server.paid(S1)) == 1
    statuses = [ln["status"] for ln in audit_lines(data / AUDIT_FILE) if ln["kind"] == "answer"]
    assert statuses.count(429) == 2


@pytest.mark.slow
def test_an_api_error_mid_run_stops_it_and_the_same_command_goes_on(env, capsys):
    protocol, data, store = env
    with api() as server:
        server.faults.append((f"/submissions/{S2}/transition/", "500"))
        code, out, err = run(protocol, data, server.url, capsys, apply=True)
        assert code == 1
        assert f"error: POST /api/v1/submissions/{S2}/transition/: 500" in err
        assert "Run the same command again" in err and len(err.strip().splitlines()) == 2
        assert server.subs[S1]["status"] == "APPROVED" and server.subs[S2]["status"] != "APPROVED"
        assert server.paid(S1) == []  # the bonuses come after every approval
        code, out, err = run(protocol, data, server.url, capsys, apply=True)
        assert code == 0, err
        assert server.count("POST", f"/submissions/{S1}/transition/") == 1  # not re-sent
        assert server.subs[S2]["status"] == "APPROVED"
        assert server.paid(S1) == [5 * landings(store, "P001")]
    ends = [ln["result"] for ln in audit_lines(data / AUDIT_FILE) if ln["kind"] == "end"]
    assert ends[0].startswith("stopped: POST") and ends[1] == "complete"


def _killed_mid_call(protocol: Path, data: Path, server: LocalProlific, path: str) -> None:
    """Start an --apply run in a process of its own; kill it while the platform, having done
    the call on ``path``, has not answered it."""
    server.faults.append((path, "hang"))
    env = {**os.environ, "PYTHONPATH": str(REPO), "PROLIFIC_API_TOKEN": TOKEN}
    cmd = [sys.executable, "-m", "study_server.cli", "prolific", "--protocol", str(protocol),
           "--data", str(data), "--api-url", server.url, "--apply"]  # fmt: skip
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert server.hung.wait(240), proc.communicate(timeout=5)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    server.hung.clear()


@pytest.mark.slow
@pytest.mark.parametrize("where", ["approval", "payment"])
def test_a_run_killed_mid_call_then_run_again_approves_and_pays_nobody_twice(env, capsys, where):
    protocol, data, store = env
    path = f"/submissions/{S2}/transition/" if where == "approval" else "/pay/"
    with api() as server:
        _killed_mid_call(protocol, data, server, path)
        code, out, err = run(protocol, data, server.url, capsys, apply=True)
        assert code == 0, err
        for sid in (S1, S2):
            assert server.count("POST", f"/submissions/{sid}/transition/") == 1
            assert server.subs[sid]["status"] == "APPROVED"
        assert server.count("POST", "/pay/") == 1
        assert server.paid(S1) == [5 * landings(store, "P001")]  # once
        if where == "payment":  # its answer never came: named, and left alone
            assert "bonus may have been paid (pay call of run" in out
        code, out, _ = run(protocol, data, server.url, capsys, apply=True)
        assert server.count("POST", "/pay/") == 1 and len(server.paid(S1)) == 1
    killed = audit_lines(data / AUDIT_FILE)
    assert killed[-1]["kind"] == "end"  # every run's lines, the killed one's included


# ---------------------------------------------------------------- without a study


def test_the_token_comes_from_the_environment_or_a_file_only_its_owner_reads(tmp_path):
    assert read_token(None, {"PROLIFIC_API_TOKEN": " abc \n"}) == "abc"
    with pytest.raises(TokenProblem, match="no API token: set PROLIFIC_API_TOKEN"):
        read_token(None, {})
    f = tmp_path / "token"
    f.write_text("s3cret-token\n")
    f.chmod(0o644)
    with pytest.raises(TokenProblem) as e:
        read_token(f, {})
    assert "readable or writable by others (mode 644); chmod 600" in str(e.value)
    assert "s3cret" not in str(e.value)
    f.chmod(0o600)
    assert read_token(f, {"PROLIFIC_API_TOKEN": "other"}) == "s3cret-token"
    link = tmp_path / "link"
    link.symlink_to(f)
    with pytest.raises(TokenProblem, match="cannot be read"):
        read_token(link, {})
    f.write_text("two words")
    with pytest.raises(TokenProblem, match="not a token"):
        read_token(f, {})


def test_the_token_goes_only_to_https_or_loopback_and_is_never_shown(tmp_path):
    assert check_api_url("https://api.prolific.com/") == "https://api.prolific.com"
    assert check_api_url("http://127.0.0.1:8000") == "http://127.0.0.1:8000"
    for bad in ("http://api.prolific.com", "ftp://x", "https://x.org/?a=1"):
        with pytest.raises(ValueError):
            check_api_url(bad)
    client = ProlificClient("http://127.0.0.1:9", "s3cret")
    assert "s3cret" not in repr(client) and "s3cret" not in str(vars(client).get("base"))


@pytest.mark.slow
def test_the_cli_has_no_token_option():
    out = subprocess.run(
        [sys.executable, "-m", "study_server.cli", "prolific", "--help"],
        env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0 and "--token-file" in out.stdout and "--apply" in out.stdout
    assert "--token " not in out.stdout and "--token\n" not in out.stdout


def test_a_wrong_token_is_one_line_naming_the_status(tmp_path):
    with LocalProlific(TOKEN, STUDY, submissions()) as server:
        client = ProlificClient(server.url, "wrong")
        with pytest.raises(Exception) as e:
            client.submissions(STUDY)
    assert "401" in str(e.value) and "wrong" not in str(e.value) and "\n" not in str(e.value)
    assert json.dumps(server.requests)  # the stand-in kept the request
