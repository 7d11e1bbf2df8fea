"""The survey's answers: checked against the items a participant saw, and written to survey.json."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

from study_server.server.protocol import Protocol, SurveyItem
from study_server.server.storage import ParticipantRecord, atomic_write_json


class SurveyError(ValueError):
    """Survey answers are incomplete or invalid; ``missing`` / ``invalid`` name the items."""

    def __init__(self, missing: list[str], invalid: list[str]):
        self.missing, self.invalid = missing, invalid
        parts = []
        if missing:
            parts.append(f"missing answers: {', '.join(missing)}")
        if invalid:
            parts.append(f"invalid answers: {', '.join(invalid)}")
        super().__init__("; ".join(parts))


def write_survey(
    pdir: Path,
    protocol: Protocol,
    record: ParticipantRecord,
    answers: dict[str, int],
    items: tuple[SurveyItem, ...],
) -> None:
    """Write ``survey.json`` atomically: the answers with every item's text, label and condition
    (so the file is readable without the protocol; docs/data-format.md)."""
    by_label = {label: cond for cond, label in record.labels.items()}
    atomic_write_json(
        pdir / "survey.json",
        {
            "participant": record.id,
            "protocol_sha256": protocol.sha256,
            "submitted": datetime.now(UTC).isoformat(timespec="seconds"),
            "labels": record.labels,
            "answers": answers,
            "items": [
                {
                    "id": it.id,
                    "text": it.text,
                    "scale": it.scale,
                    "about": it.about,
                    "condition": by_label.get(it.about) if it.about else None,
                }
                for it in items
            ],
        },
    )


def check_answers(items: tuple[SurveyItem, ...], answers: dict[str, int]) -> dict[str, int]:
    """Every item answered on its scale, nothing else; raises SurveyError naming what is wrong."""
    ids = {it.id for it in items}
    missing = [it.id for it in items if it.id not in answers]
    invalid = [k for k in answers if k not in ids]
    for it in items:
        v = answers.get(it.id)
        ok = isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= it.scale
        if it.id in answers and not ok:
            invalid.append(f"{it.id}={v!r} (must be 1..{it.scale})")
    if missing or invalid:
        raise SurveyError(missing, invalid)
    return {it.id: int(answers[it.id]) for it in items}
