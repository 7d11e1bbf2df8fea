"""What the participant's browser measured during one episode: frames drawn, round trips, key
messages, time hidden, disconnects.

The web layer reports as messages arrive (``keys.js`` sends a ``stats`` message about once a
second with the frames its ``requestAnimationFrame`` loop counted and the time the page was
hidden, in a span the server starts at each episode's first frame; the server pings the page
about twice a second during play and times the pong); the session opens a window at each
episode's start (``begin``) and closes it at its end (``finish``), whose fields go into the
``episode_end`` or ``episode_aborted`` event. The page's last report of an episode arrives after
its end and is not counted: ``fps`` covers the episode but for its last second at most, and
``fps_ms`` says how much page time it covers: 0 when the page reported (round trips, keys) but
the episode ended before its first frame report, so its frame rate is unknown (not "no page").
Every call is O(1) and thread-safe: reports come from viser's event loop, the window from the
session's worker. Nothing here touches the disk.
"""

from __future__ import annotations

import threading

import numpy as np

# The fields ``finish`` returns, in the order export writes them; None = not measured (no page
# reported during the episode: bots, or a page that sent nothing).
FIELDS = (
    "fps",
    "fps_ms",
    "rtt_median_ms",
    "rtt_p95_ms",
    "rtt_samples",
    "key_messages",
    "hidden_ms",
    "disconnects",
)


class PageQuality:
    """Per-episode accumulator of the page's measurements (see the module docstring)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._open = False
        self._key = ""
        # The page's latest report, in or out of an episode (the experimenter's monitor reads
        # them through ``latest``; episodes only ever count their own window).
        self._last_rtt_ms: float | None = None
        self._last_fps: float | None = None
        self._reset()

    def _reset(self) -> None:
        self._frames = 0
        self._frame_ms = 0.0
        self._hidden_ms = 0.0
        self._rtt: list[float] = []
        self._keys = 0
        self._disconnects = 0
        self._reports = 0

    def begin(self, episode_key: str) -> None:
        """Episode ``episode_key`` starts: measure from now."""
        with self._lock:
            self._reset()
            self._open = True
            self._key = episode_key

    def frames(self, frames: int, ms: float, hidden_ms: float, segment: str) -> None:
        """``frames`` animation frames drawn in ``ms`` of page time, ``hidden_ms`` of it hidden,
        in the page's span ``segment`` (counted only when it is the episode's key: a report of
        the time before the episode, or a late one, is not the episode's)."""
        with self._lock:
            if ms > 0:  # the episode's fps is the same ratio (finish)
                self._last_fps = 1e3 * frames / ms
            if self._open and segment == self._key:
                self._frames += frames
                self._frame_ms += ms
                self._hidden_ms += hidden_ms
                self._reports += 1

    def rtt(self, ms: float) -> None:
        with self._lock:
            self._last_rtt_ms = ms
            if self._open:
                self._rtt.append(ms)
                self._reports += 1

    def key_message(self) -> None:
        with self._lock:
            if self._open:
                self._keys += 1
                self._reports += 1

    def disconnect(self) -> None:
        with self._lock:
            if self._open:
                self._disconnects += 1
                self._reports += 1

    def latest(self) -> tuple[float | None, float | None]:
        """(round trip ms, frames per second) of the page's latest reports; None: none yet."""
        with self._lock:
            return self._last_rtt_ms, self._last_fps

    def finish(self) -> dict[str, float | int | None]:
        """Close the window; the episode's fields (all None when no page reported anything)."""
        with self._lock:
            self._open = False
            if not self._reports:
                return dict.fromkeys(FIELDS)
            rtt = np.asarray(self._rtt)
            fps = 1e3 * self._frames / self._frame_ms if self._frame_ms > 0 else None
            return {
                "fps": None if fps is None else round(fps, 2),
                "fps_ms": round(self._frame_ms, 1),  # 0: too short to measure (fps unknown)
                "rtt_median_ms": round(float(np.median(rtt)), 3) if len(rtt) else None,
                "rtt_p95_ms": round(float(np.percentile(rtt, 95)), 3) if len(rtt) else None,
                "rtt_samples": len(rtt),
                "key_messages": self._keys,
                "hidden_ms": round(self._hidden_ms, 1),
                "disconnects": self._disconnects,
            }
