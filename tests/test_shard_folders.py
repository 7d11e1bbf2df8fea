"""Several hosts' data folders read as one study (serving/shards.py): `participant list`,
`export`, `verify` and `analyze` take `--data a/ b/`, and refuse, naming both folders and
writing nothing, when a participant ID is in two of them (a shard copied twice, the same folder
given twice, hosts that served without --host-id)."""

from __future__ import annotations

import csv
import shutil

import pytest
from helpers import copy_of, shipped_smoke

from study_server.evaluation.report import AnalyzeConfig
from study_server.experimenter.bot import BotConfig
from study_server.experimenter.commands import ExportConfig, ParticipantList
from study_server.experimenter.verify import VerifyConfig
from study_server.server.storage import ParticipantStore
from study_server.serving.shard import mark_host
from study_server.serving.shards import ShardCollision, participant_folders


def shard(root, host: str | None, n: int) -> list[str]:
    """A data folder of ``n`` participants created (not played), marked as ``host``'s."""
    if host is not None:
        mark_host(root, host)
    store = ParticipantStore(root)
    return [store.create(shipped_smoke())[0].id for _ in range(n)]


def test_participant_list_reads_two_shards_as_one(tmp_path, capsys):
    b = shard(tmp_path / "b", "b", 2)
    a = shard(tmp_path / "a", "a", 1)
    ParticipantList(data=(tmp_path / "b", tmp_path / "a")).run()
    rows = [line.split("|")[1].strip() for line in capsys.readouterr().out.splitlines()[2:]]
    assert rows == a + b == ["P001", "P10002", "P10003"]  # by number, whichever folder first


@pytest.mark.parametrize("how", ["copied", "twice", "unmarked"])
def test_an_id_in_two_folders_is_refused_by_every_command(tmp_path, capsys, how):
    """Nothing is read or written: each command stops with one line naming the ID and both
    folders."""
    first, second = tmp_path / "a", tmp_path / "b"
    shard(first, "a" if how != "unmarked" else None, 2)
    if how == "copied":
        shutil.copytree(first, second)
    elif how == "twice":
        second = tmp_path / "." / "a"
    else:  # two hosts that served without --host-id: both number from P001
        shard(second, None, 1)
    data = (first, second)
    why = "the same folder given twice" if how == "twice" else "the same participant ID"
    out = tmp_path / "out"
    for command in (
        ParticipantList(data=data),
        ExportConfig(data=data, out=out / "episodes.csv", recruitment_ids=out / "ids.csv"),
        VerifyConfig(data=data),
        AnalyzeConfig(data=data, out=out / "report"),
    ):
        with pytest.raises(SystemExit) as stopped:
            command.run()
        message = str(stopped.value)
        assert message.startswith(f"error: P001 is in both {first} and {second}: "), message
        assert why in message and "\n" not in message
    assert not out.exists()
    assert capsys.readouterr().out == ""
    with pytest.raises(ShardCollision):
        participant_folders(data)
    with pytest.raises(SystemExit, match="--data: name at least one folder"):
        VerifyConfig(data=()).run()


@pytest.mark.slow  # a bot's whole session (about 30 s unloaded) on top of the study fixture
def test_export_verify_and_analyze_read_two_played_shards(study, tmp_path, capsys):
    """Host a's shard (the study fixture's P001 and P002 played, P003 never opened) and host
    b's, where a bot played P10002 (the bot numbers in b's block from the folder's mark):
    every command reads both as one study."""
    a = copy_of(study, tmp_path / "host-a").root
    mark_host(a, "a")
    b = tmp_path / "host-b"
    mark_host(b, "b")
    bot = BotConfig(pilot="noop", data=str(b), protocol=str(shipped_smoke().path)).run()
    assert bot.participant_id == "P10002"
    data = (a, b)
    VerifyConfig(data=data).run()
    assert capsys.readouterr().out.endswith(
        f"verify: 4 participant folders in {a}, {b}, 0 problems\n"
    )
    out = tmp_path / "episodes.csv"
    ExportConfig(data=data, out=out).run()
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    per = {p: sum(r["participant"] == p for r in rows) for p in ("P001", "P002", "P10002")}
    assert per == {"P001": 6, "P002": 6, "P10002": 6}, per  # 2 + 2 + 2 episodes each
    AnalyzeConfig(data=data, out=tmp_path / "report", skip_rrd_check=True).run()
    printed = capsys.readouterr().out
    assert "3 included: P001, P002, P10002" in printed, printed
    report = (tmp_path / "report" / "report.md").read_text()
    assert f"- Data folders: `{a}`, `{b}` (4 participant folders; 3 included" in report
