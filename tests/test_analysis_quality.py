"""The protocol's quality rules in `analyze` and `export`: episodes the page measured badly are
listed and left out of the rates, participants with too many aborted or left-out episodes are
excluded with the reason, abandoned sessions are excluded, every participant's reloads,
takeovers and disconnects are reported; default paths resolve against the project.

Participants are written with the project's own code (``synthetic.write_participant``: the
real ParticipantStore and Recorder) with known measurements.
"""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from study_server.evaluation.load import load_dataset
from study_server.evaluation.report import AnalyzeConfig, analyze
from study_server.evaluation.synthetic import protocol_root, write_participant
from study_server.evaluation.tables import success_pct
from study_server.experimenter.commands import export_rows
from study_server.paths import RESULTS
from study_server.server.protocol import load_protocol
from study_server.server.storage import ParticipantStore

BLOCK = 4
GOOD = {"fps": 55.0, "rtt_median_ms": 12.0, "rtt_p95_ms": 30.0, "key_messages": 20}
OUTCOMES = {
    "practice": ["crash", "success"],
    "emp": ["success", "crash", "success", "success"],
    "noemp": ["crash", "success", "crash", "crash"],
}


def _read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _measured(bad: dict[tuple[str, int], dict] | None = None):
    return lambda cond, episode: {**GOOD, **(bad or {}).get((cond, episode), {})}


def _aborts(n: int, reason: str) -> list[tuple[str, dict]]:
    return [("episode_aborted", {"reason": reason, "steps": 10, "episode_key": "b1e01a1"})] * n


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("quality")
    protocol = load_protocol(protocol_root(tmp / "repo", block_episodes=BLOCK, trained=False))
    store = ParticipantStore(tmp / "participants")
    items = [it.id for it in protocol.survey_per_copilot]
    survey = ({c: dict.fromkeys(items, 4) for c in ("emp", "noemp")},)
    comparison = {"prefer": 5, "more_successful": 5}

    def write(bad=None, events=(), answers=survey, **kw):
        return write_participant(
            store, protocol, OUTCOMES, *answers, comparison, measured=_measured(bad),
            events=events, **kw,
        )  # fmt: skip

    # P001: an episode drawn slowly (the crash of emp's episode 2), one on a slow network (the
    # success of noemp's episode 2), and a record of connection trouble.
    write(
        {("emp", 2): {"fps": 5.0}, ("noemp", 2): {"rtt_p95_ms": 400.0}},
        [
            *_aborts(1, "hidden"),
            *_aborts(5, "server_restart"),  # the server's doing: not counted against them
            ("browser_connected", {"navigation": "navigate"}),
            ("browser_connected", {"navigation": "reload"}),
            ("browser_detached", {"reason": "disconnected"}),
            ("browser_detached", {"reason": "disconnected"}),
            ("browser_detached", {"reason": "other_window"}),
        ],
    )
    write(events=_aborts(11, "blurred"))  # P002: more page aborts than the protocol's 10
    write({("practice", 1): {"fps": 2.0}, ("emp", 1): {"fps": 2.0}, ("noemp", 4): {"fps": 2.0}})
    write(  # P004: abandoned in a break
        answers=(None,),
        stop_after=3,
        events=[
            ("abandoned", {"reason": "break_limit", "limit_s": 1200.0, "elapsed_s": 1201.5}),
            ("phase", {"phase": "abandoned", "prev": "break", "by": "abandon"}),
        ],
    )
    out = tmp / "report"
    analyze(AnalyzeConfig(out=out, data=store.root, simulation=tmp / "none.csv"))
    return store.root, out


def test_rules_exclude_episodes_and_participants_with_reasons(data):
    root, out = data
    ds = load_dataset(root)
    assert [p.pid for p in ds.included] == ["P001"]
    kinds = {e.pid: (e.kind, e.reason) for e in ds.excluded}
    assert kinds["P002"] == (
        "quality",
        "11 episodes aborted by the page (blurred 11), more than the protocol's 10 "
        "([quality] max_aborted_episodes = 10)",
    )
    assert kinds["P003"] == (
        "quality",
        "3 of 10 episodes left out by the quality rules, more than the protocol's 20% "
        "([quality] max_excluded_pct = 20)",
    )
    assert kinds["P004"][0] == "abandoned" and "break_limit: 1201.5 > 1200.0 s" in kinds["P004"][1]
    p1 = ds.included[0]
    # The left-out episodes count in no rate: emp 3 of the 3 counted, noemp 0 of 3.
    assert success_pct(p1, "emp") == 100.0 and success_pct(p1, "noemp") == 0.0
    left = {(e.condition, e.episode): e.excluded for e in ds.excluded_episodes}
    assert left == {
        ("emp", 2): "page drew 5.0 frames/s, fewer than 20 ([quality] min_fps = 20)",
        ("noemp", 2): "round trip p95 400 ms, more than 250 ms ([quality] max_rtt_p95_ms = 250)",
    }
    rows = _read_csv(out / "excluded_episodes.csv")
    assert sorted((r["participant"], r["condition"], r["episode"]) for r in rows) == [
        ("P001", "emp", "2"),
        ("P001", "noemp", "2"),
    ]
    eps = {(r["condition"], r["episode"]): r for r in _read_csv(out / "episodes.csv")}
    assert eps[("emp", "2")]["excluded"].startswith("page drew 5.0")
    assert eps[("emp", "1")]["excluded"] == "" and eps[("emp", "1")]["fps"] == "55.00"
    t3 = {r["condition"]: r for r in _read_csv(out / "table3_success.csv")}
    assert t3["emp"]["mean_success_pct"] == "100.00"
    report = (out / "report.md").read_text()
    assert "## Excluded episodes" in report
    assert (
        "| emp | 2 |" in report
        and "| page drew 5.0 frames/s, fewer than 20 ([quality] min_fps = 20) |" in report
    )
    assert "| P002 | quality |" in report and "| P004 | abandoned |" in report


def test_connections_per_participant(data):
    root, out = data
    rows = {r["participant"]: r for r in _read_csv(out / "connections.csv")}
    assert list(rows) == ["P001", "P002", "P003", "P004"]
    p1 = rows["P001"]
    assert (p1["included"], p1["aborted"], p1["aborted_by_page"]) == ("yes", "6", "1")
    assert p1["aborted_reasons"] == "hidden=1 server_restart=5"
    assert (p1["reloads"], p1["takeovers"], p1["disconnects"]) == ("1", "1", "2")
    assert rows["P002"]["included"] == "no" and rows["P002"]["aborted_by_page"] == "11"
    report = (out / "report.md").read_text()
    assert "## Connection per participant" in report
    assert "| P001 | yes | 6 | 1 | hidden=1 server_restart=5 | 1 | 1 | 2 |" in report


def test_export_has_the_measurements_and_the_protocol_per_row(data):
    root, _ = data
    rows = [r for r in export_rows(root) if r["participant"] == "P001"]
    record = ParticipantStore(root).load("P001")
    assert len(rows) == 10
    for r in rows:
        assert r["protocol_name"] == record.protocol_name
        assert r["protocol_sha256"] == record.protocol_sha256
        assert r["rtt_median_ms"] == 12.0 and r["key_messages"] == 20
    assert sorted(r["fps"] for r in rows)[0] == 5.0


def test_default_paths_resolve_against_the_project(data, tmp_path, monkeypatch):
    """Run from elsewhere, `analyze` still finds docs/results/simulation.csv by default."""
    root, _ = data
    monkeypatch.chdir(tmp_path)
    cfg = AnalyzeConfig(out=tmp_path / "out", data=root)
    assert cfg.simulation == RESULTS / "simulation.csv" and cfg.simulation.is_absolute()
    report = analyze(cfg).read_text()
    assert "Success % of simulated pilots from" in report and "not found" not in report
