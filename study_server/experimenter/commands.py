"""`study-server participant new|list|withdraw` and `study-server export`: the experimenter's
commands.

``participant new`` creates a pseudonymous participant (P001, P002, ...) with a condition order
and prints its id and secret link; nothing identifying is asked for or stored.
``export`` writes one CSV row per ``episode_end`` event of every participant (aborted attempts
are never rows), with what the participant's page measured during it and the protocol it ran.
Each of them names, one line each on stderr, any participant folder it had to leave out
(``ParticipantStore.problems``) and goes on with everyone else. ``participant list`` and
``export`` read several data folders as one study (``--data a/ b/``: the hosts' shards,
serving/shards.py), refusing an ID found in two of them.
"""

from __future__ import annotations

import csv
import io
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from study_server.event_log import Kind
from study_server.paths import DATA, STUDY_PROTOCOL
from study_server.server import recruitment_ids, texts_seen
from study_server.server.page_quality import FIELDS as PAGE_FIELDS
from study_server.server.participant_folder import ParticipantBusy
from study_server.server.participant_record import ParticipantRecord
from study_server.server.protocol import ProtocolError, load_protocol
from study_server.server.recruitment_ids import RecruitmentFileUnreadable
from study_server.server.serve_address import link_base
from study_server.server.storage import (
    FolderProblem,
    ParticipantStore,
    atomic_write_bytes,
    event_log_problem,
    read_jsonl,
)
from study_server.serving.shards import HELP as DATA_HELP
from study_server.serving.shards import as_folders, check_folders, participant_folders
from study_server.writes import WriteFailed, free_space_problem

# --data: one folder, or several hosts' shards read as one study (serving/shards.py)
Folders = Annotated[tuple[Path, ...], tyro.conf.arg(help=DATA_HELP)]

EXPORT_COLUMNS = (
    "participant",
    "block",
    "condition",
    "copilot_label",
    "episode",
    "attempt",
    "outcome",
    "steps",
    "return",
    "copilot_sha256",
    "episode_key",
    "seed",
    *PAGE_FIELDS,  # what the page measured (server/page_quality.py); empty: not measured
    "protocol_name",
    "protocol_sha256",
)


def warn_problems(problems: list[FolderProblem]) -> None:
    """One ``warning:`` line per problem on stderr (stdout stays the command's output)."""
    for p in problems:
        print(f"warning: {p}", file=sys.stderr)


def participant_link(base_url: str, token: str) -> str:
    """The link a participant opens: ``BASE/?p=TOKEN`` (token_urlsafe needs no escaping)."""
    return f"{base_url.rstrip('/')}/?p={token}"


@dataclass
class ParticipantNew:
    """Create a participant: assigns the condition order and prints its id and link."""

    data: Path = DATA
    """Folder holding all participants' data."""
    protocol: Path = STUDY_PROTOCOL
    """The protocol this participant will run (validated, hashed and copied beside the data)."""
    base_url: str | None = None
    """Address of the running server as the participant's browser reaches it (default: the one
    serve last recorded for --data, else serve's default http://127.0.0.1:8080; a warning says
    when this one differs from serve's: server/serve_address.py)."""
    allow_missing_checkpoints: bool = False
    """Create the participant even if a copilot checkpoint does not exist yet (texts must)."""
    allow_outside_paths: bool = False
    """Let the protocol's texts and checkpoints lie anywhere (default: in its project or folder)."""

    def run(self) -> None:
        try:
            protocol = load_protocol(
                self.protocol,
                check_files=not self.allow_missing_checkpoints,
                allow_outside=self.allow_outside_paths,
                require_texts=True,  # participants read them, checkpoints or not
            )
        except ProtocolError as e:
            raise SystemExit(f"error: {e}") from None
        store = ParticipantStore(self.data)
        # The order is balanced over the participants whose records can be read.
        warn_problems(store.problems())
        low = free_space_problem(self.data, protocol.min_free_mb)
        if low is not None:  # `serve` would refuse to start
            print(f"warning: {low}", file=sys.stderr)
        try:
            record, token = store.create(protocol)
        except WriteFailed as e:
            raise SystemExit(f"error: {e}") from None
        base, mismatch = link_base(self.data, self.base_url)
        if mismatch is not None:
            print(mismatch, file=sys.stderr)
        print(f"{record.id} {participant_link(base, token)}")
        print(
            "The link is shown only once (only a hash of its token is stored); "
            "give it to the participant and keep no other copy.",
            file=sys.stderr,
        )


@dataclass
class ParticipantList:
    """List participants: id, condition order, status, episodes done, created."""

    data: Folders = (DATA,)

    def __post_init__(self) -> None:
        self.data = as_folders(self.data)

    def run(self) -> None:
        folders = check_folders(self.data) if len(self.data) != 1 else self.data
        print(format_participants(folders))
        for root in folders:
            warn_problems(ParticipantStore(root).problems())


def format_participants(data: Path | tuple[Path, ...]) -> str:
    """The ``participant list`` table (Markdown-style, one row per participant whose record can
    be read; ``ParticipantStore.problems`` names the others). A participant refused a session
    because their event log is gone (``event_log_problem``) has the status ``refused``."""
    rows = [
        "| id | order | status | episodes | created | protocol | texts (sha256) |",
        "|---|---|---|---|---|---|---|",
    ]
    records = []
    for store, rec in _records(data):
        records.append(rec)
        events, _ = read_jsonl(store.dir(rec.id) / "events.jsonl")
        done = sum(1 for e in events if e.get("type") == Kind.EPISODE_END)
        total = _total_episodes(store.dir(rec.id) / "protocol.toml")
        order = " -> ".join(f"{c} ({rec.labels[c]})" for c in rec.order)
        status = store.status(rec.id)
        if status != "withdrawn" and event_log_problem(store.dir(rec.id), events) is not None:
            status = "refused"
        rows.append(
            f"| {rec.id} | {order} | {status} | {done}/{total} "
            f"| {rec.created} | {rec.protocol_name} | {texts_seen.short(rec.texts_sha256)} |"
        )
    return "\n".join(rows + [f"\nnote: {line}" for line in texts_seen.changes(records)])


def _records(data: Path | tuple[Path, ...]) -> list[tuple[ParticipantStore, ParticipantRecord]]:
    """Every readable participant of the folders ``data``, by number, with their folder's store
    (``ShardCollision`` when an ID is in two of them)."""
    folders = as_folders(data)
    if len(folders) > 1:
        participant_folders(folders)
    out = [(store, rec) for store in map(ParticipantStore, folders) for rec in store.list()]
    return sorted(out, key=lambda pair: int(pair[1].id[1:]))


def _total_episodes(protocol_copy: Path) -> str:
    try:
        # Only the block sizes are read: files the copy names may lie anywhere (a study served
        # with --allow-outside-paths) without making its participants' totals unknown.
        p = load_protocol(protocol_copy, check_files=False, allow_outside=True)
    except ProtocolError:
        return "?"
    return str(p.practice.episodes + len(p.conditions) * p.condition_block.episodes)


@dataclass
class ParticipantWithdraw:
    """Withdraw a participant: their link stops working, the analysis leaves them out, and with
    --delete-data their recordings, events, transitions, checkpoints and survey are deleted, and
    their recruiting ID (recruitment.json) with them.

    Safe while the server runs: a live session ends within a second (after the episode being
    played, if any) and records why. participant.json stays (pseudonymous: the condition order,
    which counterbalancing needs) with withdrawn.json beside it.
    """

    id: str
    """Participant id, e.g. P003."""
    data: Path = DATA
    """Folder holding all participants' data."""
    reason: str = ""
    """Why, in a few words (recorded; leave out anything that identifies the person)."""
    delete_data: bool = False
    """Also delete everything recorded about them (asked for by the participant)."""
    wait_s: float = 30.0
    """How long a deletion waits for a live session to end first."""

    def run(self) -> None:
        store = ParticipantStore(self.data)
        try:
            marker = store.withdraw(self.id, self.reason, self.delete_data, self.wait_s)
        except (ValueError, WriteFailed) as e:
            raise SystemExit(f"error: {e}") from None
        except ParticipantBusy as e:
            raise SystemExit(
                f"error: {e} after {self.wait_s:.0f} s. {self.id} is withdrawn (the link no longer "
                "works) but nothing was deleted; run this again to delete."
            ) from None
        deleted = marker.get("data_deleted") or []
        kept = "; data kept (--delete-data deletes it)"
        print(f"{self.id} withdrawn" + (f"; deleted: {', '.join(deleted)}" if deleted else kept))


@dataclass
class ParticipantCommand:
    """Create participants (prints each one's link), list or withdraw them."""

    cmd: Annotated[
        Annotated[ParticipantNew, tyro.conf.subcommand("new")]
        | Annotated[ParticipantList, tyro.conf.subcommand("list")]
        | Annotated[ParticipantWithdraw, tyro.conf.subcommand("withdraw")],
        tyro.conf.arg(name=""),
        tyro.conf.OmitSubcommandPrefixes,
    ]

    def run(self) -> None:
        self.cmd.run()


def export_rows(data: Path | tuple[Path, ...]) -> list[dict]:
    """One dict per episode_end event: participants by number, then in event order."""
    rows = []
    for store, rec in _records(data):
        events, _ = read_jsonl(store.dir(rec.id) / "events.jsonl")
        for e in sorted(events, key=_seq):
            if e.get("type") != Kind.EPISODE_END:
                continue
            row = {k: e.get(k) for k in EXPORT_COLUMNS}
            row["participant"] = rec.id
            row["copilot_label"] = e.get("label")
            row["protocol_name"] = rec.protocol_name
            row["protocol_sha256"] = rec.protocol_sha256
            rows.append(row)
    return rows


def _seq(event: dict) -> int:
    seq = event.get("seq")  # an edited log may hold anything: such lines keep their place
    return seq if isinstance(seq, int) else -1


RECRUITMENT_COLUMNS = ("study", "recruiting_id", "participant", "status", "created", "params")


def recruitment_ids_csv(data: Path | tuple[Path, ...]) -> str:
    """``recruitment.json`` as CSV (of every folder in ``data``), each participant's status
    beside it ("done" = to be paid the completion; "screened_out", "withdrawn", "abandoned",
    "timed_out" or a phase otherwise)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(RECRUITMENT_COLUMNS), lineterminator="\n")
    w.writeheader()
    for root in as_folders(data):
        store = ParticipantStore(root)
        for row in recruitment_ids.rows(root):
            try:
                status = store.status(row["participant"])
            except (OSError, ValueError):
                status = "?"
            w.writerow({**row, "status": status})
    return buf.getvalue()


def export_csv(data: Path | tuple[Path, ...]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(EXPORT_COLUMNS), lineterminator="\n")
    w.writeheader()
    for row in export_rows(data):
        w.writerow({k: "" if v is None else v for k, v in row.items()})
    return buf.getvalue()


@dataclass
class ExportConfig:
    """Write one tidy CSV row per finished episode of every participant (--out), and on request
    the recruiting IDs for payment (--recruitment-ids)."""

    out: Path | None = None
    """CSV file to write (replaced atomically); with --format psych-ds, the dataset's folder."""
    format: Literal["csv", "psych-ds"] = "csv"
    """csv: one file; psych-ds: a Psych-DS dataset (dataset_description.json describing every
    column, data/study-<protocol>_data.csv), checked against the specification's rules."""
    data: Folders = (DATA,)
    recruitment_ids: Path | None = None
    """Also write recruiting ID -> participant (with status) as CSV, for paying people through
    the recruiting platform. Personal data: keep the file only as long as payment needs it."""

    def __post_init__(self) -> None:
        self.data = as_folders(self.data)

    def run(self) -> None:
        if self.out is None and self.recruitment_ids is None:
            raise SystemExit("error: nothing to write: give --out and/or --recruitment-ids")
        if len(self.data) != 1:  # none, or an ID in two shards: nothing is written
            check_folders(self.data)
        for root in self.data:
            warn_problems(ParticipantStore(root).problems())
        if self.recruitment_ids is not None:
            try:
                text = recruitment_ids_csv(self.data)
            except RecruitmentFileUnreadable as e:
                raise SystemExit(f"error: {e}") from None
            self.recruitment_ids.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(self.recruitment_ids, text.encode("utf-8"))
            print(f"{self.recruitment_ids}: {text.count(chr(10)) - 1} recruiting IDs")
        if self.out is None:
            return
        if self.format == "psych-ds":
            self._psychds(self.out)
            return
        text = export_csv(self.data)
        try:
            atomic_write_bytes(self.out, text.encode("utf-8"))
        except WriteFailed as e:
            raise SystemExit(f"error: {e}") from None
        print(f"{self.out}: {text.count(chr(10)) - 1} episodes")

    def _psychds(self, out: Path) -> None:
        from study_server.server import psychds

        if out.exists() and not out.is_dir():
            raise SystemExit(f"error: {out}: --format psych-ds writes a folder; this is a file")
        rows = export_rows(self.data)
        try:
            psychds.write_dataset(out, EXPORT_COLUMNS, rows, f"study-server episodes: {out.name}")
        except WriteFailed as e:
            raise SystemExit(f"error: {e}") from None
        problems = psychds.check_dataset(out)
        for p in problems:
            print(f"warning: Psych-DS: {p}", file=sys.stderr)
        print(f"{out}: Psych-DS dataset, {len(rows)} episodes")
