"""Read a ``participants/`` folder into tidy rows, with every exclusion named.

Only files on disk are read (participant.json, protocol.toml, events.jsonl, survey.json,
session.rrd); nothing here imports the server's live objects. A participant is *included* when
the session finished ("done"), every block has its episodes, the survey is complete, the
recording reads back with the steps the event log announces and the protocol's quality rules
keep them (``quality.py``: too many aborted or left-out episodes). Anything else becomes an
``Exclusion`` with the reason, which the report lists: nobody disappears silently. Episodes are
the ``episode_end`` events only: an aborted attempt (``episode_aborted``) is never one; an
episode a quality rule leaves out stays, with ``excluded`` saying why.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from study_server.evaluation.quality import (
    Connection,
    apply_rules,
    connection,
    participant_exclusion,
)
from study_server.evaluation.steps import StepsError, episode_sources
from study_server.event_log import Kind
from study_server.provenance import sha256_file
from study_server.server.protocol import Protocol, ProtocolError, load_protocol
from study_server.server.storage import (
    ParticipantRecord,
    participant_status,
    read_jsonl,
    read_withdrawal,
)
from study_server.serving.shards import as_folders, participant_folders

# What the page measured during an episode, as its episode_end event holds it (Episode fields).
MEASURED = ("fps", "rtt_median_ms", "rtt_p95_ms", "key_messages", "hidden_ms", "disconnects")
PRACTICE = "practice"  # the condition name of the solo practice block in the tidy rows


@dataclass(frozen=True)
class Episode:
    """One finished episode, from its ``episode_end`` event."""

    pid: str
    block: int  # 0 = practice, 1, 2 = copilot blocks in play order
    condition: str  # "practice" or the protocol's condition name (never the neutral label)
    label: str | None  # the neutral name the participant saw (None in practice)
    episode: int  # 1-based within its block
    attempt: int
    outcome: str
    steps: int
    ret: float | None
    seed: int | None
    key: str | None  # the recording's episode key, e.g. "b1e07a0"
    copilot_sha256: str | None = None  # the copilot weights the episode ran with (None: solo)
    # What the participant's page measured (None: not measured; server/page_quality.py).
    fps: float | None = None
    rtt_median_ms: float | None = None
    rtt_p95_ms: float | None = None
    key_messages: int | None = None
    hidden_ms: float | None = None
    disconnects: int | None = None
    excluded: str = ""  # why the protocol's quality rules leave it out ("" = it counts)

    @property
    def success(self) -> bool:
        return self.outcome == "success"

    @property
    def counted(self) -> bool:
        return not self.excluded


@dataclass
class Participant:
    """An included participant: record, protocol copy, episodes (play order), survey answers."""

    pid: str
    record: ParticipantRecord
    protocol: Protocol
    status: str
    events: list[dict]
    episodes: list[Episode]
    survey: dict[str, int]  # answer per survey item id as the participant saw it
    rrd: Path
    rrd_sha256: str
    warnings: list[str] = field(default_factory=list)
    step_files: dict[str, Path] = field(default_factory=dict)  # episode key -> its .rrd

    @property
    def dir(self) -> Path:
        return self.rrd.parent

    @property
    def session_code_versions(self) -> tuple[str, ...]:
        """The code versions of the servers that ran this participant's sessions, in order (from
        ``session_open`` events; older folders have none: then the version that created them)."""
        versions = [e["code_version"] for e in self.events if e.get("type") == Kind.SESSION_OPEN]
        return tuple(dict.fromkeys(versions)) or (self.record.code_version,)

    @property
    def session_locks(self) -> tuple[str | None, ...]:
        """The sha256 of the pre-registration lock each of this participant's sessions ran
        under, in order (from ``session_open`` events; None: a session under no lock)."""
        return tuple(
            e.get("lock_sha256") for e in self.events if e.get("type") == Kind.SESSION_OPEN
        )

    def rrd_for(self, key: str) -> Path:
        """The recording holding episode ``key``'s steps (session.rrd unless it lacked them)."""
        return self.step_files.get(key, self.rrd)


@dataclass(frozen=True)
class Exclusion:
    pid: str
    # "corrupt", "withdrawn", "abandoned", "screened_out", "returned", "timed_out", "incomplete",
    # "quality", "other protocol"
    kind: str
    reason: str


@dataclass
class Dataset:
    roots: tuple[Path, ...]  # the data folders read (several: the hosts' shards)
    protocol: Protocol | None  # the protocol the included participants ran (None: nobody)
    included: list[Participant]
    excluded: list[Exclusion]
    warnings: list[str]
    connections: list[Connection] = field(default_factory=list)  # every readable event log

    @property
    def excluded_episodes(self) -> list[Episode]:
        """The included participants' episodes the quality rules leave out."""
        return [e for p in self.included for e in p.episodes if e.excluded]


class _Excluded(Exception):
    def __init__(self, kind: str, reason: str):
        super().__init__(reason)
        self.kind, self.reason = kind, reason


def load_dataset(
    root: str | Path | Sequence[str | Path],
    protocol_sha256: str | None = None,
    read_steps: bool = True,
) -> Dataset:
    """All participants under ``root`` (a folder, or several hosts' shards read as one study:
    ``serving.shards.ShardCollision`` when an ID is in two of them); ``protocol_sha256`` picks
    which protocol to analyse.

    By default the protocol most complete participants ran is analysed (ties: the smallest
    hash), and participants of any other protocol are excluded with a reason saying so.
    ``read_steps=False`` skips reading every recording back (faster; then a corrupt .rrd is not
    detected).
    """
    folders = as_folders(root)
    good: list[Participant] = []
    excluded: list[Exclusion] = []
    warnings: list[str] = []
    connections: list[Connection] = []
    for pdir in participant_folders(folders):
        try:
            good.append(load_participant(pdir, read_steps=read_steps))
        except _Excluded as e:
            excluded.append(Exclusion(pdir.name, e.kind, e.reason))
        if (pdir / "events.jsonl").is_file():
            connections.append(connection(pdir.name, read_jsonl(pdir / "events.jsonl")[0]))
    for p in good:
        warnings.extend(f"{p.pid}: {w}" for w in p.warnings)

    chosen = protocol_sha256
    if chosen is not None:  # a prefix is enough, as with git hashes
        chosen = next(
            (s for s in sorted({p.record.protocol_sha256 for p in good}) if s.startswith(chosen)),
            chosen,
        )
    elif good:
        counts = Counter(p.record.protocol_sha256 for p in good)
        chosen = min(counts, key=lambda s: (-counts[s], s))
    included = [p for p in good if p.record.protocol_sha256 == chosen]
    for p in good:
        if p.record.protocol_sha256 != chosen:
            excluded.append(
                Exclusion(
                    p.pid,
                    "other protocol",
                    f"ran protocol {p.record.protocol_name!r} {p.record.protocol_sha256[:12]}, "
                    f"the analysis uses {str(chosen)[:12]} (choose with --protocol-sha256)",
                )
            )
    excluded.sort(key=lambda e: int(e.pid[1:]))
    protocol = included[0].protocol if included else None
    return Dataset(folders, protocol, included, excluded, warnings, connections)


def load_participant(pdir: Path, read_steps: bool = True) -> Participant:
    """One participant's files, checked; raises ``_Excluded`` naming the first problem."""
    pid = pdir.name
    record = _record(pdir)
    if record.id != pid:
        raise _Excluded("corrupt", f"participant.json says id {record.id!r} in folder {pid}")
    marker = read_withdrawal(pdir)
    if marker is not None and marker.get("data_deleted"):  # nothing left to look at
        why = marker.get("reason")
        raise _Excluded("withdrawn", "withdrew" + (f": {why}" if why else "") + ", data deleted")
    events, warnings = _events(pdir)
    status = participant_status(pdir, events)
    protocol = _protocol(pdir, record)
    episodes = episodes_from_events(pid, events, record)

    if status == "withdrawn":
        why = (marker or {}).get("reason") or next(
            (e.get("reason") for e in events if e.get("type") == Kind.WITHDRAWN), None
        )
        raise _Excluded("withdrawn", "withdrew" + (f": {why}" if why else "") + _progress(episodes))
    if status == "abandoned":
        ev = next((e for e in reversed(events) if e.get("type") == Kind.ABANDONED), {})
        why = f" ({ev.get('reason')}: {ev.get('elapsed_s')} > {ev.get('limit_s')} s)" if ev else ""
        raise _Excluded("abandoned", f"session abandoned{why}" + _progress(episodes))
    if status == "screened_out":  # never a participant of the study: the device fell short
        ev = next((e for e in reversed(events) if e.get("type") == Kind.DEVICE_CHECK), {})
        why = "; ".join(str(r) for r in ev.get("reasons") or [])
        why = f" ({why})" if why else ""
        raise _Excluded("screened_out", f"screened out by the device check{why}")
    ended = next((e for e in reversed(events) if e.get("type") == Kind.TIMED_OUT), None)
    if status == "timed_out" and ended is not None:  # here, past max_session_s
        why = f" ({ended.get('elapsed_s')} > {ended.get('limit_s')} s)"
        raise _Excluded("timed_out", f"past the study's maximum time{why}" + _progress(episodes))
    if status in ("returned", "timed_out"):  # the recruiting platform ended them (platform.json)
        what = "returned their submission" if status == "returned" else "timed out"
        raise _Excluded(status, f"{what} on the recruiting platform" + _progress(episodes))
    if status != "done":
        raise _Excluded("incomplete", f"session stopped in phase {status!r}" + _progress(episodes))
    _check_blocks(episodes, protocol, record)
    survey = _survey(pdir, protocol, record)

    rrd = pdir / "session.rrd"
    if not rrd.is_file():
        raise _Excluded("corrupt", "session.rrd missing")
    sources: dict[str, Path] = {}
    if read_steps:
        try:
            sources, more = episode_sources(pdir, rrd, episodes, events)
        except StepsError as e:
            raise _Excluded("corrupt", str(e)) from None
        warnings = warnings + more
    episodes = apply_rules(episodes, protocol.quality)
    problem = participant_exclusion(episodes, connection(pid, events), protocol.quality)
    if problem is not None:
        raise _Excluded("quality", problem)
    return Participant(
        pid,
        record,
        protocol,
        status,
        events,
        episodes,
        survey,
        rrd,
        sha256_file(rrd),
        warnings,
        sources,
    )


def _record(pdir: Path) -> ParticipantRecord:
    path = pdir / "participant.json"
    if not path.is_file():
        raise _Excluded("corrupt", "participant.json missing (creation interrupted?)")
    try:
        return ParticipantRecord.from_json(json.loads(path.read_text(encoding="utf-8")))
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise _Excluded("corrupt", f"participant.json unreadable: {e!r}") from None


def _events(pdir: Path) -> tuple[list[dict], list[str]]:
    path = pdir / "events.jsonl"
    if not path.is_file():
        raise _Excluded("corrupt", "events.jsonl missing")
    events, warnings = read_jsonl(path)
    # A torn *last* line is what a crash leaves and the session resumes past it; a malformed
    # line in the middle means the file was edited, so its numbers cannot be trusted.
    bad = [w for w in warnings if "malformed line" in w]
    if bad:
        raise _Excluded("corrupt", f"events.jsonl: {bad[0].split(': ', 1)[1]}")
    return events, [w.replace(str(path), "events.jsonl") for w in warnings]


def _protocol(pdir: Path, record: ParticipantRecord) -> Protocol:
    path = pdir / "protocol.toml"
    if not path.is_file():
        raise _Excluded("corrupt", "protocol.toml missing")
    try:
        # check_files=False: the copy is read for its structure (blocks, conditions, survey);
        # checkpoints and texts are not needed to analyse.
        protocol = load_protocol(path, check_files=False, root=pdir, allow_outside=True)
    except ProtocolError as e:
        raise _Excluded("corrupt", f"protocol.toml invalid: {e}") from None
    if protocol.sha256 != record.protocol_sha256:
        raise _Excluded(
            "corrupt",
            f"protocol.toml sha256 {protocol.sha256[:12]} differs from participant.json's "
            f"{record.protocol_sha256[:12]}",
        )
    return protocol


def episodes_from_events(pid: str, events: list[dict], record: ParticipantRecord) -> list[Episode]:
    """Finished episodes in play order. A repeated (block, episode) keeps its last attempt."""
    by_slot: dict[tuple[int, int], Episode] = {}
    label_to_cond = {v: k for k, v in record.labels.items()}
    for e in events:
        if e.get("type") != Kind.EPISODE_END:
            continue
        block = int(e["block"])
        cond = e.get("condition") or (PRACTICE if block == 0 else None)
        label = e.get("label")
        if cond is None and label in label_to_cond:
            cond = label_to_cond[label]
        if cond is None:
            cond = record.order[block - 1] if 0 < block <= len(record.order) else "?"
        ret = e.get("return")
        seed = e.get("seed")
        measured = {k: _number(e.get(k)) for k in MEASURED}
        ep = Episode(
            pid=pid,
            block=block,
            condition=str(cond) if block else PRACTICE,
            label=label if block else None,
            episode=int(e["episode"]),
            attempt=int(e.get("attempt", 0)),
            outcome=str(e["outcome"]),
            steps=int(e["steps"]),
            ret=None if ret is None else float(ret),
            seed=None if seed is None else int(seed),
            key=e.get("episode_key") or e.get("key"),
            copilot_sha256=e.get("copilot_sha256"),
            **measured,
        )
        by_slot[(ep.block, ep.episode)] = ep
    return [by_slot[k] for k in sorted(by_slot)]


# Episode fields from the page's measurements (episode_end fields of the same names).


def _number(v: object) -> float | int | None:
    """A measured number as logged; anything else (null, an edited log's garbage) is None."""
    return v if isinstance(v, int | float) and not isinstance(v, bool) else None


def _progress(episodes: list[Episode]) -> str:
    if not episodes:
        return " (no episode finished)"
    last = episodes[-1]
    n = len(episodes)
    return (
        f" ({n} episode{'' if n == 1 else 's'} finished; last: block {last.block} "
        f"episode {last.episode})"
    )


def _check_blocks(episodes: list[Episode], protocol: Protocol, record: ParticipantRecord) -> None:
    expected = [(0, PRACTICE, protocol.practice.episodes)] + [
        (i + 1, c, protocol.condition_block.episodes) for i, c in enumerate(record.order)
    ]
    for block, cond, n in expected:
        got = [e for e in episodes if e.block == block]
        if len(got) != n or {e.episode for e in got} != set(range(1, n + 1)):
            raise _Excluded(
                "incomplete", f"block {block} ({cond}): {len(got)} of {n} episodes recorded"
            )
        wrong = [e for e in got if e.condition != cond]
        if wrong:
            raise _Excluded(
                "corrupt",
                f"block {block}: episode {wrong[0].episode} logged condition "
                f"{wrong[0].condition!r}, participant.json's order says {cond!r}",
            )


def survey_ids(protocol: Protocol, record: ParticipantRecord) -> list[str]:
    return [it.id for it in protocol.survey_items(record.labels, record.comparison_reversed)]


def _survey(pdir: Path, protocol: Protocol, record: ParticipantRecord) -> dict[str, int]:
    path = pdir / "survey.json"
    if not path.is_file():
        raise _Excluded("incomplete", "survey.json missing")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except ValueError as e:
        raise _Excluded("corrupt", f"survey.json unreadable: {e}") from None
    answers = data.get("answers", data) if isinstance(data, dict) else None
    if not isinstance(answers, dict):
        raise _Excluded("corrupt", "survey.json has no answers object")
    shown = data.get("comparison_reversed", record.comparison_reversed)
    if shown != record.comparison_reversed:  # the answers would be mapped the wrong way round
        raise _Excluded(
            "corrupt",
            f"survey.json says comparison_reversed={shown!r}, participant.json "
            f"{record.comparison_reversed!r}",
        )
    out: dict[str, int] = {}
    items = protocol.survey_items(record.labels, record.comparison_reversed)
    for it in items:
        v = answers.get(it.id)
        if v is None:
            raise _Excluded("incomplete", f"survey item {it.id!r} unanswered")
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= it.scale:
            raise _Excluded("corrupt", f"survey item {it.id!r}: {v!r} is not in 1..{it.scale}")
        out[it.id] = v
    return out


def read_record_and_events(pdir: Path) -> tuple[ParticipantRecord, list[dict]]:
    """A folder's record and event log, with none of the analysis's completeness checks (for
    ``replay``); ``ValueError`` with the reason when either cannot be read."""
    try:
        return _record(pdir), _events(pdir)[0]
    except _Excluded as e:
        raise ValueError(f"{pdir.name}: {e.reason}") from None
