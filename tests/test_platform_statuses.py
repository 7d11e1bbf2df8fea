"""What the recruiting platform's side adds to the protocol and the participants' statuses: the
``[recruitment]`` table's ``screen_out`` and ``[recruitment.bonus]`` keys (checked at load), the
bonus rule's result from an event log, and ``platform.json`` marking a participant ``returned`` or
``timed_out``: neither finished nor in progress, so counterbalancing is left to those who stay
and the analysis leaves them out."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import REPO, SMOKE

from study_server.evaluation.load import load_dataset
from study_server.platform.bonus import money
from study_server.platform.marks import PLATFORM_MARK, marked_status, write_mark
from study_server.server.protocol import ProtocolError, load_protocol
from study_server.server.storage import ParticipantStore, choose_order

RECRUITMENT = """
[recruitment]
platform = "prolific"
completion_url = "https://app.prolific.com/submissions/complete?cc={code}"
completion_code = "C1A2B3C4"
screened_out_code = "SCREEN01"
"""


def load(tmp_path: Path, extra: str):
    path = tmp_path / "protocols" / "x.toml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(SMOKE.read_text(encoding="utf-8") + extra, encoding="utf-8")
    return load_protocol(path, root=REPO, check_files=False)


def test_bonus_rule_and_screen_out_are_read_from_the_recruitment_table(tmp_path):
    spec = load(tmp_path, RECRUITMENT).recruitment
    assert (spec.screen_out, spec.bonus) == ("return_request", None)
    bonus = "[recruitment.bonus]\nper_landing = 0.05\nmax = 0.12\n"
    table = RECRUITMENT + 'screen_out = "in_study"\n' + bonus
    spec = load(tmp_path, table).recruitment
    assert spec.screen_out == "in_study"
    rule = spec.bonus
    assert (rule.per_landing_cents, rule.max_cents, rule.practice) == (5, 12, False)
    events = [
        {"type": "episode_end", "block": 0, "outcome": "success"},  # practice: not counted
        {"type": "episode_end", "block": 1, "outcome": "success"},
        {"type": "episode_end", "block": 1, "outcome": "crash"},
        {"type": "episode_aborted", "block": 2, "outcome": "success"},  # never an episode
        {"type": "episode_end", "block": 2, "outcome": "success"},
    ]
    due = rule.due(events)
    assert (due["landings"], due["episodes"], due["cents"]) == (2, 3, 10)
    assert rule.due(events * 2)["cents"] == 12  # capped at max
    assert money(12) == "0.12" and money(105) == "1.05"


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        ('screen_out = "screen"\n', "recruitment.screen_out: must be one of"),
        ("[recruitment.bonus]\nper_landing = 0.055\nmax = 1\n", "per_landing: must be whole cents"),
        ("[recruitment.bonus]\nper_landing = 0.5\nmax = 0.2\n", "max: must be at least"),
        ("[recruitment.bonus]\nper_landing = 0.5\nmax = 500\n", "bonus.max: must be in"),
        ("[recruitment.bonus]\nper_landing = 0.5\n", "recruitment.bonus.max: missing"),
        ("[recruitment.bonus]\nper_landing = 1\nmax = 2\nper_crash = 1\n", "per_crash: unknown"),
    ],
)
def test_a_bad_platform_key_fails_at_load_in_one_line(tmp_path, extra, needle):
    with pytest.raises(ProtocolError) as e:
        load(tmp_path, RECRUITMENT + extra)
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_in_study_screen_out_needs_the_screened_out_code(tmp_path):
    no_code = RECRUITMENT.replace('screened_out_code = "SCREEN01"\n', "")
    table = no_code + 'screen_out = "in_study"\n'
    with pytest.raises(ProtocolError, match='recruitment.screen_out: "in_study" needs'):
        load(tmp_path, table)


def test_returned_and_timed_out_count_as_neither_finished_nor_in_progress(tmp_path):
    protocol = load(tmp_path, RECRUITMENT)
    store = ParticipantStore(tmp_path / "data")
    first, _ = store.create(protocol)
    # In progress, P001 pushes P002 to the other order ...
    assert store.assignment_status("P001", protocol) == "new"
    pushed = choose_order(protocol, 2, [(first.order, "new")])
    assert pushed != first.order
    # ... returned, it counts for nothing: P002 gets what it would with nobody before it.
    write_mark(store.dir("P001"), "returned")
    assert store.status("P001") == "returned" == marked_status(store.dir("P001"))
    assert store.assignment_status("P001", protocol) == "returned"
    second, _ = store.create(protocol)
    assert second.order == choose_order(protocol, 2, [])
    # A second sync does not change the first mark; a timed-out one is marked the same way.
    assert write_mark(store.dir("P001"), "timed_out")["status"] == "returned"
    write_mark(store.dir("P002"), "timed_out")
    assert store.status("P002") == "timed_out"
    ds = load_dataset(store.root, read_steps=False)
    assert {(e.pid, e.kind) for e in ds.excluded} == {("P001", "returned"), ("P002", "timed_out")}
    # An unreadable mark is ignored (logged): the participant keeps their log's status.
    (store.dir("P002") / PLATFORM_MARK).write_text("{", encoding="utf-8")
    assert store.status("P002") == "new"
    with pytest.raises(ValueError):
        write_mark(store.dir("P002"), "approved")
