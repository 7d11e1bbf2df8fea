"""`study-server verify`: check every participant folder against what its event log says.

Per folder (``docs/data-format.md`` has what each file is):

- ``participant.json`` is a valid record of this folder; ``protocol.toml`` has its sha256;
  ``survey.json``, ``withdrawn.json`` (and the data folder's ``assignments.json``) parse;
- ``events.jsonl`` exists (unless the participant withdrew with their data deleted), every line
  parses, it starts with ``created`` and ``seq`` counts 0, 1, 2, ... without a gap or repeat;
  every event is of a kind, with fields and types, that ``event_log`` names;
- every ``episode_end`` has its ``rrd/<key>.rrd`` with the sha256 the event records and its
  ``transitions/<key>.npz`` with one row per step, and every such file has its ``episode_end``;
  every copilot episode has its ``finetune`` event, whose checkpoint and learner state have the
  sha256s it records;
- ``session.rrd`` reads back (rerun's reader, as the analysis reads it) and holds exactly the
  episodes of the log with their step counts;
- a log missing or empty while recordings exist (the server refuses that participant).

One line per problem (``P003/events.jsonl: ...``); exit status 1 when there is any. Read-only.
A participant being recorded while this runs can show a passing problem (their session.rrd is
rebuilt at each block's end): run it with the server stopped, or run it again.
"""

from __future__ import annotations

import json
import logging
import warnings
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from study_server.copilot.episode import PER_EPISODE
from study_server.event_log import Kind, check_event
from study_server.paths import DATA
from study_server.provenance import sha256_file
from study_server.server import recruitment_ids
from study_server.server.storage import (
    EVENTS,
    PID_RE,
    RECORD,
    WITHDRAWN,
    FolderProblem,
    ParticipantRecord,
    ParticipantStore,
    RecordUnreadable,
    event_log_problem,
    read_jsonl,
)
from study_server.serving.shards import HELP as DATA_HELP
from study_server.serving.shards import as_folders, check_folders, shown

MAX_SEQ_PROBLEMS = 3  # sequence problems named per log (the rest are counted in one more line)


@dataclass
class VerifyConfig:
    """Check every participant folder (records, event log, recordings, checkpoints, sha256s);
    prints one line per problem and exits with status 1 when there is any."""

    data: Annotated[tuple[Path, ...], tyro.conf.arg(help=DATA_HELP)] = (DATA,)

    def __post_init__(self) -> None:
        self.data = as_folders(self.data)

    def run(self) -> None:
        # Every finding is one of our lines: the readers' own warnings would only repeat them.
        logging.basicConfig(level=logging.ERROR)
        warnings.simplefilter("ignore")
        check_folders(self.data)  # each there, no ID in two (the hosts' shards)
        problems: list[FolderProblem] = []
        n = 0
        for root in self.data:
            found, count = verify_store(root)
            n += count
            if len(self.data) > 1:  # the folder's own files: which folder
                found = [replace(p, folder=p.folder or str(root)) for p in found]
            problems += found
        for p in problems:
            print(p)
        print(
            f"verify: {n} participant folder{'' if n == 1 else 's'} in {shown(self.data)}, "
            f"{len(problems)} problem{'' if len(problems) == 1 else 's'}"
        )
        if problems:
            raise SystemExit(1)


def verify_store(root: Path) -> tuple[list[FolderProblem], int]:
    """(every problem under ``root``, how many participant folders were checked)."""
    problems: list[FolderProblem] = []
    assignments = root / "assignments.json"
    if assignments.exists():
        err = _json_error(assignments)
        if err:
            problems.append(FolderProblem("", assignments.name, err))
    try:
        recruitment_ids.read_ids(root)
    except recruitment_ids.RecruitmentFileUnreadable as e:
        why = str(e).removeprefix(f"{recruitment_ids.path_of(root)}: ")
        problems.append(FolderProblem("", recruitment_ids.RECRUITMENT_IDS, why))
    store = ParticipantStore(root)
    _, left_out = store.scan()
    not_dirs = [p for p in left_out if p.file == ""]
    problems.extend(not_dirs)
    dirs = sorted(
        (p for p in root.iterdir() if p.is_dir() and PID_RE.match(p.name)),
        key=lambda p: int(p.name[1:]),
    )
    for pdir in dirs:
        try:
            problems.extend(verify_participant(store, pdir))
        except Exception as e:  # a damage not foreseen here still leaves the others checked
            problems.append(FolderProblem(pdir.name, "", f"could not be checked: {e!r}"))
    return problems, len(dirs)


def verify_participant(store: ParticipantStore, pdir: Path) -> list[FolderProblem]:
    """Every problem of one participant folder (see the module docstring)."""
    pid = pdir.name
    out: list[FolderProblem] = []

    def problem(file: str, text: str) -> None:
        out.append(FolderProblem(pid, file, text))

    if not any(not p.name.startswith(".") for p in pdir.iterdir()):
        return out  # a creation killed right after its mkdir: nothing recorded, nothing wrong
    record: ParticipantRecord | None = None
    try:
        record = store.load(pid)
        if record is None:
            problem(RECORD, "missing")
    except RecordUnreadable as e:
        problem(RECORD, str(e))

    marker: dict | None = None
    if (pdir / WITHDRAWN).exists():
        err = _json_error(pdir / WITHDRAWN)
        if err:
            problem(WITHDRAWN, err)
        else:
            marker = json.loads((pdir / WITHDRAWN).read_bytes())
    names = marker.get("data_deleted") if isinstance(marker, dict) else None
    deleted = {n for n in names if isinstance(n, str)} if isinstance(names, list) else set()

    protocol = pdir / "protocol.toml"
    if not protocol.is_file():
        problem(protocol.name, "missing")
    elif record is not None and sha256_file(protocol) != record.protocol_sha256:
        problem(protocol.name, "sha256 differs from participant.json's protocol_sha256")

    events = _check_log(pdir, pid, deleted, problem)
    at_risk = event_log_problem(pdir, events)
    if at_risk is not None:  # one line says it all: nothing is left to check the files against
        return [p for p in out if p.file != EVENTS] + [at_risk]
    _check_episodes(pdir, events, problem)
    _check_finetunes(pdir, events, problem)
    _check_session_rrd(pdir, events, problem)
    _check_survey(pdir, events, problem)
    return out


def _check_log(pdir: Path, pid: str, deleted: set[str], problem) -> list[dict]:
    path = pdir / EVENTS
    if not path.is_file():
        if EVENTS not in deleted:
            problem(EVENTS, "missing")
        return []
    events, warnings = read_jsonl(path)
    for w in warnings:
        if "no newline" not in w:  # a complete last record without its newline is kept
            problem(EVENTS, w.split(": ", 1)[1])
    if not events:
        if not warnings:
            problem(EVENTS, "empty")
        return events
    first = events[0]
    if first.get("type") != Kind.CREATED or first.get("participant") != pid:
        problem(EVENTS, f"does not start with the created event of {pid}")
    bad = []
    prev = -1
    for i, e in enumerate(events):
        seq = e.get("seq")
        if not isinstance(seq, int) or isinstance(seq, bool):
            bad.append(f"record {i + 1} has no integer seq ({_short(seq)})")
            continue
        if seq > prev + 1:
            n = seq - prev - 1
            bad.append(f"seq jumps from {prev} to {seq} ({n} event{'s' * (n > 1)} missing)")
        elif seq <= prev:
            bad.append(f"seq {seq} after {prev} (repeated or out of order)")
        prev = seq
    for text in bad[:MAX_SEQ_PROBLEMS]:
        problem(EVENTS, text)
    if len(bad) > MAX_SEQ_PROBLEMS:
        problem(EVENTS, f"{len(bad) - MAX_SEQ_PROBLEMS} more seq problems")
    # Not written by this project's code (event_log names all it writes): reported, kept.
    misfits = [str(m) for e in events for m in check_event(e)]
    for text in misfits[:MAX_SEQ_PROBLEMS]:
        problem(EVENTS, text)
    if len(misfits) > MAX_SEQ_PROBLEMS:
        problem(EVENTS, f"{len(misfits) - MAX_SEQ_PROBLEMS} more events the format does not name")
    return events


def _inside(pdir: Path, rel: Any) -> Path | None:
    """``pdir / rel`` when ``rel`` is a relative path that stays inside ``pdir``, else None."""
    if not isinstance(rel, str) or not rel:
        return None
    path = (pdir / rel).resolve()
    return path if path.is_relative_to(pdir.resolve()) else None


def _check_file(pdir: Path, rel: Any, sha256: Any, what: str, problem) -> Path | None:
    """Report ``what`` (a path in an event) missing, outside the folder or with another sha256;
    returns the file when it is there."""
    path = _inside(pdir, rel)
    if path is None:
        problem(EVENTS, f"{what}: {_short(rel)} is not a path inside the folder")
        return None
    if not path.is_file():
        problem(rel, f"missing ({what})")
        return None
    if sha256 is not None and sha256_file(path) != sha256:
        problem(rel, f"sha256 differs from the one recorded in {what}")
    return path


def _check_episodes(pdir: Path, events: list[dict], problem) -> None:
    for e in events:
        if e.get("type") != Kind.EPISODE_END:
            continue
        key = e.get("episode_key")
        what = f"episode_end {key}"
        if "rrd_error" in e:
            problem(EVENTS, f"{what}: its recording failed ({_short(e['rrd_error'], 80)})")
        elif "rrd" in e:
            if e.get("rrd_sha256") is None:
                problem(EVENTS, f"{what}: no rrd_sha256")
            _check_file(pdir, e["rrd"], e.get("rrd_sha256"), what, problem)
        else:
            problem(EVENTS, f"{what}: names no rrd")
        if "transitions" in e:
            path = _check_file(pdir, e["transitions"], None, what, problem)
            if path is not None:
                err = _npz_error(path, e.get("steps"))
                if err:
                    problem(e["transitions"], err)
    # Recordings the log does not end (it was cut, or restored from an older backup): kept, and
    # reported for as long as they are there (a replay never writes over them).
    ended = {e.get("episode_key") for e in events if e.get("type") == Kind.EPISODE_END}
    for folder, suffix in (("rrd", ".rrd"), ("transitions", ".npz")):
        for path in sorted((pdir / folder).glob(f"*{suffix}")):
            if path.name.removesuffix(suffix) not in ended:
                why = "no episode_end in events.jsonl ends its episode (a log cut or restored?)"
                problem(f"{folder}/{path.name}", why)


def _check_finetunes(pdir: Path, events: list[dict], problem) -> None:
    tuned = set()
    for e in events:
        if e.get("type") != Kind.FINETUNE:
            continue
        key = e.get("episode_key")
        tuned.add(key)
        for field in ("checkpoint", "learner_state"):
            if field in e:
                _check_file(pdir, e[field], e.get(f"{field}_sha256"), f"finetune {key}", problem)
            else:
                problem(EVENTS, f"finetune {key}: no {field}")
    for e in events:
        if e.get("type") == Kind.EPISODE_END and e.get("condition") and e.get("episode_key"):
            if e["episode_key"] not in tuned:
                problem(
                    EVENTS,
                    f"episode_end {e['episode_key']} ({e['condition']}): no finetune event, so no "
                    "checkpoint after it (a crash before the fine-tune: the session's next start "
                    "runs it)",
                )


def _check_session_rrd(pdir: Path, events: list[dict], problem) -> None:
    from study_server.server.recorder import read_rrd_steps

    ends = [e for e in events if e.get("type") == Kind.EPISODE_END and "rrd" in e]
    path = pdir / "session.rrd"
    if not path.is_file():
        if ends:
            problem(
                path.name, f"missing ({len(ends)} episodes recorded; rebuilt at the next start)"
            )
        return
    try:
        steps = read_rrd_steps(path)
    except Exception as e:  # rerun raises its own types for a torn or foreign file
        problem(path.name, f"unreadable ({_short(str(e) or type(e).__name__, 100)})")
        return
    got = {str(k): int(n) for k, n in steps.groupby("episode_key").size().items()}
    want = {str(e.get("episode_key")): e.get("steps_logged") for e in ends}
    lacking = [k for k in want if k not in got]
    if lacking:
        problem(
            path.name,
            f"lacks episode{'s' if len(lacking) > 1 else ''} {', '.join(lacking)} "
            "(rebuilt from rrd/ at the session's next start)",
        )
    for k, n in want.items():
        if k in got and n is not None and got[k] != n:
            problem(path.name, f"has {got[k]} steps of episode {k}, its episode_end says {n}")
    extra = sorted(set(got) - set(want))
    if extra:
        problem(path.name, f"holds episodes that events.jsonl does not end: {', '.join(extra)}")


def _check_survey(pdir: Path, events: list[dict], problem) -> None:
    path = pdir / "survey.json"
    submitted = [e for e in events if e.get("type") == Kind.SURVEY]
    if not path.exists():
        if submitted:
            problem(path.name, "missing (events.jsonl records a survey)")
        return
    err = _json_error(path)
    if err:
        problem(path.name, err)
        return
    data = json.loads(path.read_bytes())
    answers = data.get("answers") if isinstance(data, dict) else None
    if submitted and answers != submitted[-1].get("answers"):
        problem(path.name, "answers differ from the survey event in events.jsonl")


def _json_error(path: Path) -> str | None:
    try:
        json.loads(path.read_bytes())
    except ValueError as e:
        return f"unreadable ({e})"
    except OSError as e:
        return f"cannot be read ({e.strerror})"
    return None


def _npz_error(path: Path, steps: Any) -> str | None:
    try:
        with np.load(path, allow_pickle=False) as npz:
            lengths = {name: len(npz[name]) for name in npz.files if name not in PER_EPISODE}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        return f"unreadable ({_short(str(e), 80)})"
    if isinstance(steps, int):
        wrong = sorted(name for name, n in lengths.items() if n != steps)
        if wrong:
            return f"{', '.join(wrong)}: not one row per step ({steps} steps)"
    return None


def _short(v: Any, n: int = 40) -> str:
    text = v if isinstance(v, str) else repr(v)
    return text if len(text) <= n else text[: n - 3] + "..."
