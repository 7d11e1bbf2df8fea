"""The event log's vocabulary: every kind of event in ``events.jsonl`` and its fields, typed.

One line of the log is ``{"t": unix s, "seq": 0, 1, ..., "type": KIND, ...fields}``
(``storage.EventLog`` writes it). This module is the one list of the kinds (``Kind``) and of
each kind's fields with their JSON types (``EVENTS``); docs/data-format.md describes them for
the analyst and is checked against it (tests/test_event_log.py), the writers (the session, the
recorder, the web app, ``participant new``, ``analysis/synthetic.py``) name kinds through it,
and ``check_event`` says what in one event does not fit (``verify`` reports it).

A field may be absent (older recordings lack later fields, a failed recording has no path);
what the check refuses is a kind or a field this module does not name, or a value of another
JSON type.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum

ENVELOPE = ("t", "seq", "type")  # on every line, written by storage.EventLog


class Kind(StrEnum):
    CREATED = "created"
    PHASE = "phase"
    EPISODE_START = "episode_start"
    EPISODE_END = "episode_end"
    EPISODE_ABORTED = "episode_aborted"
    FINETUNE = "finetune"
    SURVEY_ANSWER = "survey_answer"
    SURVEY = "survey"
    SESSION_OPEN = "session_open"
    RESUMED = "resumed"
    ERROR = "error"
    RECORDING_FAILED = "recording_failed"
    WITHDRAWN = "withdrawn"
    ABANDONED = "abandoned"
    TIMED_OUT = "timed_out"
    RELEASED = "released"
    DEVICE_CHECK = "device_check"
    COMPLETION_REDIRECT = "completion_redirect"
    HEARTBEAT = "heartbeat"
    BROWSER_CONNECTED = "browser_connected"
    BROWSER_DETACHED = "browser_detached"
    BROWSER_RTT = "browser_rtt"


# Phases older servers recorded that this one reads as another. "debrief" was entered once the
# survey was written (survey.json and the ``survey`` event come first), and a participant who
# closed the page there never reached "done": they had finished all the same (issue 27).
PHASES_READ_AS = {"debrief": "done"}


def phase_read(name: str) -> str:
    """The phase a ``phase`` event's ``phase`` field means today (``PHASES_READ_AS``)."""
    return PHASES_READ_AS.get(name, name)


# JSON types, as ``json.loads`` gives them. A number may be written as an int or a float.
STR, INT, BOOL, LIST, DICT = (str,), (int,), (bool,), (list,), (dict,)
NUM = (int, float)
NONE = (type(None),)


def maybe(t: tuple[type, ...]) -> tuple[type, ...]:
    """``t`` or null."""
    return (*t, *NONE)


# The attempt's identity: every episode event has it.
_ATTEMPT = {
    "episode_key": STR,
    "block": INT,
    "condition": maybe(STR),  # null in practice
    "label": maybe(STR),
    "episode": INT,
    "attempt": INT,
    "seed": maybe(INT),
    "copilot_sha256": maybe(STR),
}
# The scene of an episode as it started (also in its .rrd).
_SCENE = {"terrain": LIST, "flag_x": LIST, "pad_y": NUM, "pad_chunk": INT, "start_pose": LIST}
# What the page measured during an episode (= ``page_quality.FIELDS``); null when it did not.
_PAGE = {
    "fps": maybe(NUM),
    "fps_ms": maybe(NUM),
    "rtt_median_ms": maybe(NUM),
    "rtt_p95_ms": maybe(NUM),
    "rtt_samples": maybe(INT),
    "key_messages": maybe(INT),
    "hidden_ms": maybe(NUM),
    "disconnects": maybe(INT),
}
_SEEN = {"last_seen": maybe(NUM)}

EVENTS: dict[Kind, Mapping[str, tuple[type, ...]]] = {
    Kind.CREATED: {
        "participant": STR,
        "order": LIST,
        "labels": DICT,
        "comparison_reversed": BOOL,
        "protocol_sha256": STR,
        "protocol_name": STR,
        "code_version": STR,
        "created_by": DICT,
    },
    Kind.PHASE: {"phase": STR, "prev": maybe(STR), "by": STR, **_SEEN},
    Kind.EPISODE_START: {
        **_ATTEMPT,
        "max_steps": INT,
        **_SCENE,
        "break_s": NUM,
        "break_shown_s": NUM,
        **_SEEN,
    },
    Kind.EPISODE_END: {
        **_ATTEMPT,
        "outcome": STR,
        "steps": INT,
        "return": NUM,
        "copilot_return": NUM,
        "c_emp": NUM,
        "estimator": maybe(STR),
        "late_steps": INT,
        "reanchors": INT,
        **_PAGE,
        **_SEEN,
        "rrd": STR,
        "rrd_sha256": STR,
        "global_step0": INT,
        "steps_logged": INT,
        "episode_ordinal": INT,
        "transitions": STR,
        "rrd_error": STR,
    },
    Kind.EPISODE_ABORTED: {**_ATTEMPT, "reason": STR, "steps": INT, **_PAGE, **_SEEN},
    Kind.FINETUNE: {
        "condition": STR,
        "episode_key": STR,
        "updates": INT,
        "requested_updates": INT,
        "seconds": NUM,
        "loss": maybe(NUM),
        "buffer": INT,
        "checkpoint": STR,
        "checkpoint_sha256": STR,
        "previous_sha256": maybe(STR),
        "learner_state": STR,
        "learner_state_sha256": STR,
    },
    Kind.SURVEY_ANSWER: {"item": STR, "value": INT},
    Kind.SURVEY: {"answers": DICT},
    Kind.SESSION_OPEN: {"code_version": STR, "lock_sha256": maybe(STR)},
    Kind.RESUMED: {"phase": STR, "recorded_phase": STR, "next_index": INT, "attempt": INT},
    Kind.ERROR: {
        "where": STR,
        "message": STR,
        "condition": STR,
        "episode_key": STR,
        "recovery": STR,
    },
    Kind.RECORDING_FAILED: {"where": STR, "message": STR, "free_mb": maybe(NUM)},
    Kind.WITHDRAWN: {"reason": STR, "by": STR},
    **dict.fromkeys(
        (Kind.ABANDONED, Kind.TIMED_OUT),
        {"reason": STR, "limit_s": NUM, "elapsed_s": NUM, "phase": STR, **_SEEN},
    ),
    Kind.RELEASED: {"reason": STR, "phase": STR, "break_s": NUM, **_SEEN},
    Kind.DEVICE_CHECK: {
        "passed": BOOL,
        "reasons": LIST,
        "failed": LIST,
        "check": INT,
        "final": BOOL,
        "keyboard": BOOL,
        "key": maybe(STR),
        "fps": maybe(NUM),
        "frames": maybe(INT),
        "span_ms": maybe(NUM),
        "viewport": maybe(LIST),
        "rtt_median_ms": maybe(NUM),
        "rtt_p95_ms": maybe(NUM),
        "pings": INT,
        "ua": STR,
        "touch_points": maybe(INT),
        "coarse_pointer": maybe(BOOL),
        "rules": DICT,
        "by": maybe(STR),  # "bot": a scripted participant passed it with no page to measure
    },
    Kind.COMPLETION_REDIRECT: {},  # only in older logs: the page no longer waits for a click
    Kind.HEARTBEAT: {**_SEEN},
    Kind.BROWSER_CONNECTED: {
        "client": INT,
        "width": maybe(INT),
        "height": maybe(INT),
        "ua": maybe(STR),
        "navigation": maybe(STR),
    },
    Kind.BROWSER_DETACHED: {"client": INT, "reason": STR, "left": BOOL},
    Kind.BROWSER_RTT: {"rtt_ms": NUM},
}


@dataclass(frozen=True)
class Misfit:
    """What in one event does not fit the vocabulary."""

    seq: object
    what: str

    def __str__(self) -> str:
        return f"event {self.seq}: {self.what}"


def _fits(value: object, types: tuple[type, ...]) -> bool:
    if isinstance(value, bool) and bool not in types:
        return False  # JSON true is no number
    return isinstance(value, types)


def check_event(e: Mapping) -> list[Misfit]:
    """What in ``e`` (one line of the log, as read) this module does not name or type."""
    seq = e.get("seq")
    try:
        kind = Kind(e.get("type"))
    except ValueError:
        return [Misfit(seq, f"unknown type {e.get('type')!r}")]
    fields = EVENTS[kind]
    out = []
    for name, value in e.items():
        if name in ENVELOPE:
            continue
        if name not in fields:
            out.append(Misfit(seq, f"{kind}: unknown field {name!r}"))
        elif not _fits(value, fields[name]):
            want = " or ".join("null" if t is type(None) else t.__name__ for t in fields[name])
            out.append(Misfit(seq, f"{kind}: {name} is {type(value).__name__}, not {want}"))
    return out


def fields_table() -> str:
    """The kinds and their fields as docs/data-format.md lists them (``python -m`` prints it)."""
    lines = ["| type | fields |", "|---|---|"]
    for kind, fields in EVENTS.items():
        names = ", ".join(f"`{n}`" for n in fields) or "(none)"
        lines.append(f"| `{kind}` | {names} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(fields_table())
