"""A finished smoke study of four participants for the platform tests (and the rehearsal in
docs): two bots play it to the end (the "full" pilot lands in the long practice episodes, the
"noop" pilot does not), one passes the device check and stops at consent, one is screened out by
it. All four arrived through the open link (recruitment.json maps their IDs), as on Prolific."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from study_server.experimenter.bot import BotConfig
from study_server.server import recruitment_ids
from study_server.server.device import DeviceReport, evaluate
from study_server.server.protocol import load_protocol
from study_server.server.session import Session
from study_server.server.storage import ParticipantStore

STUDY = "6740aa1b2c3d4e5f60718293"  # a Prolific study ID (24 hex digits)
TOKEN = "test-token-3f9a1c"
RECRUITMENT = """
[device]

[recruitment]
platform = "prolific"
completion_url = "https://app.prolific.com/submissions/complete?cc={code}"
completion_code = "C1A2B3C4"
screened_out_code = "SCREEN01"
screen_out = "return_request"

[recruitment.bonus]
per_landing = 0.05
max = 1.00
practice = true
"""
# Long practice episodes: the full pilot lands in some (a bonus is due), the rest stays tiny.
PRACTICE = ("[practice]  # alone, no copilot\nepisodes = 2\nmax_steps = 60",
            "[practice]  # alone, no copilot\nepisodes = 4\nmax_steps = 1000")  # fmt: skip


def prolific_id(i: int) -> str:
    return f"60bf{i:020x}"


def submission_id(i: int) -> str:
    return f"5e8f{i:020x}"


def make_study(tmp: Path) -> tuple[Path, Path]:
    """(protocol path, data folder) of the finished smoke study under ``tmp``."""
    from helpers import full_pilot, smoke_protocol

    path = smoke_protocol(tmp, **{PRACTICE[0]: PRACTICE[1]})
    path.write_text(path.read_text(encoding="utf-8") + RECRUITMENT, encoding="utf-8")
    protocol = load_protocol(path)
    data = tmp / "participants"
    fp = str(full_pilot(tmp))
    for seed, pilot in enumerate(("full", "noop")):
        BotConfig(pilot=pilot, protocol=str(path), data=str(data), seed=seed, full_pilot=fp).run()
    store = ParticipantStore(data)
    for width in (1280, 800):  # P003 passes and stops at consent, P004 is screened out
        record, _ = store.create(protocol)
        session = Session(store.dir(record.id), record, protocol)
        try:
            report = DeviceReport(True, "Space", 180, 3000.0, width, 720, "Chrome", 0, False)
            session.device_checked(evaluate(protocol.device, report, [3.0] * 20))
        finally:
            session.close()
    for i in range(1, 5):
        params = {"STUDY_ID": STUDY, "SESSION_ID": submission_id(i)}
        with store.locked():
            recruitment_ids.add(data, protocol.name, prolific_id(i), f"P00{i}", params)
    return path, data


def submissions(**status: str) -> list[dict]:
    """The platform's side: P001, P002 and P004 submitted (P004 with the screened-out code),
    P003 returned theirs, and one more person started without ever reaching the study."""
    waiting = "AWAITING REVIEW"
    base = {1: waiting, 2: waiting, 3: "RETURNED", 4: waiting, 9: "ACTIVE"}
    base.update({int(k[1:]): v for k, v in status.items()})
    return [
        {"id": submission_id(i), "participant_id": prolific_id(i), "participant": prolific_id(i),
         "study_id": STUDY, "status": s, "started_at": "2026-12-24T10:00:00Z"}
        for i, s in base.items()
    ]  # fmt: skip


def copy_study(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def audit_lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]
