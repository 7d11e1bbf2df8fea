"""``<data>/serving.json``: the address ``serve`` last served this data folder at, so that the
links ``participant new`` prints have the same base (issue 27: they named port 8080 whatever
port ``serve`` used).

``serve`` writes it once it listens: its ``--base-url`` if given, else the address it actually
took (``--port``, or the next free one). ``participant new`` builds its links on it when no
``--base-url`` is given (serve's default address when none has run on the folder yet), and warns
(one line on stderr) when its ``--base-url`` differs from it.
Layout: ``{"base_url": "http://127.0.0.1:8081/", "recorded": "2026-...Z"}``.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path

from study_server.provenance import atomic_write_bytes

SERVING = "serving.json"
DEFAULT_BASE_URL = "http://127.0.0.1:8080"  # serve's default --host and --port


def _norm(url: str) -> str:
    return url.rstrip("/") + "/"


def record(data: str | Path, base_url: str) -> None:
    """Write the address ``serve`` serves ``data`` at (the caller listens there now)."""
    text = json.dumps(
        {"base_url": _norm(base_url), "recorded": datetime.now(UTC).isoformat(timespec="seconds")}
    )
    Path(data).mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(Path(data) / SERVING, (text + "\n").encode("utf-8"))


def served_at(data: str | Path) -> str | None:
    """The address ``serve`` last recorded for ``data``; None: none (or an unreadable file)."""
    try:
        got = json.loads((Path(data) / SERVING).read_bytes())
    except (OSError, ValueError):
        return None
    url = got.get("base_url") if isinstance(got, dict) else None
    return url if isinstance(url, str) and url.startswith(("http://", "https://")) else None


def link_base(data: str | Path, given: str | None) -> tuple[str, str | None]:
    """(the base of a participant's link, a warning line or None) for ``participant new``."""
    served = served_at(data)
    if given is None:  # nothing recorded: serve's defaults (it has not run on this folder)
        return served or DEFAULT_BASE_URL, None
    if served is not None and _norm(given) != served:
        return given, (
            f"warning: the link is for {_norm(given)}, but serve last served {data} at {served} "
            f"({SERVING}): a participant would find no study there unless serve moves"
        )
    return given, None
