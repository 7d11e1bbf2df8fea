"""Which texts each participant read: the sha256 of the consent, instructions and debrief kept in
their record (``ParticipantRecord.texts_sha256``), shown short in ``participant list`` and the
report, and the participants of one protocol who read different versions of a text (a text
edited mid-study, with or without a lock)."""

from __future__ import annotations

from collections.abc import Iterable

from study_server.server.storage import ParticipantRecord

SHORT = 8  # hex digits shown (the record keeps all 64)


def short(texts_sha256: dict[str, str]) -> str:
    """``consent:1a2b3c4d instructions:... debrief:...``; "-" for a record that predates them."""
    return " ".join(f"{k}:{v[:SHORT]}" for k, v in sorted(texts_sha256.items())) or "-"


def changes(records: Iterable[ParticipantRecord]) -> list[str]:
    """One line per text that differs between participants of the same protocol name: which
    version each group read."""
    by: dict[tuple[str, str], dict[str, list[str]]] = {}
    for r in records:
        for key, sha in r.texts_sha256.items():
            by.setdefault((r.protocol_name, key), {}).setdefault(sha, []).append(r.id)
    lines = []
    for (name, key), versions in sorted(by.items()):
        if len(versions) > 1:
            seen = "; ".join(f"{sha[:SHORT]} ({', '.join(pids)})" for sha, pids in versions.items())
            lines.append(f"protocol {name}: the {key} text differs between participants: {seen}")
    return lines
