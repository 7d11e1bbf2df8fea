"""The protocol's own values in its texts: ``{max_break}`` in instructions.md becomes "20
minutes" for ``max_break_s = 1200``, so what a participant reads about the limits is what the
protocol enforces (issue 27: the instructions said breaks could last as long as one liked while
``max_break_s`` ended the session). One definition: the values ``load_protocol`` checked.

The slots (``TEXT_SLOTS``) are the only ``{name}`` a text may hold; any other ``{name}`` is
refused at load (a typo would otherwise reach the page as it is). Other braces are left alone.
"""

from __future__ import annotations

import re
from collections.abc import Callable

from study_server.server.protocol.table import Table

SLOT_RE = re.compile(r"\{([A-Za-z_][A-Za-z0-9_]*)\}")


def duration_text(seconds: float) -> str:
    """ "20 minutes", "4 hours", "45 seconds": rounded down (a limit is never overstated)."""
    s = int(seconds)
    if s >= 3600 and s % 3600 == 0:
        n, unit = s // 3600, "hour"
    elif s >= 60:
        n, unit = s // 60, "minute"
    else:
        n, unit = s, "second"
    return f"{n} {unit}{'' if n == 1 else 's'}"


# What each slot says, from the loaded values (load.py passes them by these names).
TEXT_SLOTS: dict[str, Callable[[dict[str, float]], str]] = {
    "max_break": lambda v: duration_text(v["max_break_s"]),
    "max_session": lambda v: duration_text(v["max_session_s"]),
    "practice_episodes": lambda v: str(int(v["practice_episodes"])),
    "block_episodes": lambda v: str(int(v["block_episodes"])),
}


def render_text(t: Table, key: str, text: str, values: dict[str, float]) -> str:
    """``text`` with every slot filled; a ``{name}`` that is not a slot fails naming it."""

    def fill(m: re.Match) -> str:
        name = m.group(1)
        if name not in TEXT_SLOTS:
            allowed = ", ".join("{" + n + "}" for n in TEXT_SLOTS)
            raise t.fail(key, f"unknown slot {{{name}}} (a text may hold {allowed})")
        return TEXT_SLOTS[name](values)

    return SLOT_RE.sub(fill, text)
