"""The serving process's figures for Prometheus, counted where they happen (prometheus-client).

Two taps feed them: the game loop (``game_loop.run_episode``) counts each step and observes the
interval since the step before (the loop rate and its p99 are what decide whether play is
smooth: ``bench --sections load``'s figures, live), and the event log (``event_file.EventLog``)
counts what it writes: episodes ended by outcome, aborted by reason, fine-tunes by their
seconds, errors by where they happened. A third, ``LOG_ERRORS``, counts the process's log
records at ERROR and above (a traceback in any thread). Each is a lock and an addition, a few
microseconds (a step's two taps: 3.6 us measured, load 14 on 2 cores) against a step's 1.8 ms.

Nothing here names a participant: a label is a fixed word (``label``: anything else, a value
that came from a page, say, is ``other``), never a code, a recruiting ID or a participant ID,
so a scrape holds no personal data and a label cannot grow without bound. The metrics are
registered in no registry here: ``serving/metrics_endpoint.py`` puts them, with the figures it
reads at scrape time (participants by phase, open pages), in the registry of each endpoint.

Only a real-time clock's steps count: a bot or test on ``AcceleratedClock`` plays in virtual
time, whose intervals are no loop rate.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping
from typing import Any

from prometheus_client import Counter, Histogram

PREFIX = "study_server"
# Around the 20 ms period: p99 <= 25 ms is the bench's bar (README, "How many participants at
# once"), so the buckets are fine there; histogram_quantile interpolates within one.
# fmt: off
STEP_BUCKETS = (
    0.005, 0.010, 0.015, 0.019, 0.020, 0.021, 0.022, 0.023, 0.025, 0.030, 0.040, 0.050, 0.100,
    0.250, 0.500, 1.0,
)
# fmt: on
FINETUNE_BUCKETS = (0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 30.0, 60.0)
_WORD = re.compile(r"[a-z][a-z0-9_]{0,31}")

STEPS = Counter(
    f"{PREFIX}_steps",
    "Game loop steps played, all sessions (rate(): the loop rate in steps per second)",
    registry=None,
)
STEP_INTERVAL = Histogram(
    f"{PREFIX}_step_interval_seconds",
    "Time between the starts of two steps of one episode (50 Hz: 0.02 s)",
    buckets=STEP_BUCKETS,
    registry=None,
)
LATE_STEPS = Counter(
    f"{PREFIX}_late_steps",
    "Steps that started more than one period after their deadline",
    registry=None,
)
EPISODES = Counter(
    f"{PREFIX}_episodes", "Episodes played to their end, by outcome", ["outcome"], registry=None
)
ABORTS = Counter(
    f"{PREFIX}_episodes_aborted",
    "Episode attempts stopped before their end, by reason (docs/data-format.md, episode_aborted)",
    ["reason"],
    registry=None,
)
FINETUNE = Histogram(
    f"{PREFIX}_finetune_seconds",
    "Wall time of each copilot fine-tune between episodes",
    buckets=FINETUNE_BUCKETS,
    registry=None,
)
ERRORS = Counter(
    f"{PREFIX}_errors",
    "error and recording_failed events written to a participant's log, by where",
    ["where"],
    registry=None,
)
LOG_ERRORS = Counter(
    f"{PREFIX}_log_errors", "Log records at ERROR or above, by logger", ["logger"], registry=None
)

ALL = (STEPS, STEP_INTERVAL, LATE_STEPS, EPISODES, ABORTS, FINETUNE, ERRORS, LOG_ERRORS)


def label(value: Any) -> str:
    """``value`` if it is a plain lower-case word (the code's own vocabulary), else ``other``."""
    return value if isinstance(value, str) and _WORD.fullmatch(value) else "other"


def step(interval_s: float | None, late: bool) -> None:
    """One step of a real-time game loop; ``interval_s`` since the episode's step before it
    (None for its first)."""
    STEPS.inc()
    if interval_s is not None:
        STEP_INTERVAL.observe(interval_s)
    if late:
        LATE_STEPS.inc()


def event_written(kind: str, fields: Mapping[str, Any]) -> None:
    """One event appended to a participant's log (``event_log.Kind`` names)."""
    if kind == "episode_end":
        EPISODES.labels(label(fields.get("outcome"))).inc()
    elif kind == "episode_aborted":
        ABORTS.labels(label(fields.get("reason"))).inc()
    elif kind == "finetune":
        seconds = fields.get("seconds")
        if isinstance(seconds, int | float):
            FINETUNE.observe(float(seconds))
    elif kind == "error":
        ERRORS.labels(label(fields.get("where"))).inc()
    elif kind == "recording_failed":
        ERRORS.labels("recording").inc()


class ErrorLogCounter(logging.Handler):
    """Counts the records at ERROR and above of every logger (installed by the endpoint)."""

    def __init__(self) -> None:
        super().__init__(level=logging.ERROR)

    def emit(self, record: logging.LogRecord) -> None:
        top = record.name.split(".")[0]
        LOG_ERRORS.labels(top if top in ("study_server", "viser", "websockets") else "other").inc()
