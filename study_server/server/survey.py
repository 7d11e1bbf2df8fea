"""The survey's answers: checked against the items a participant saw, each one recorded as it is
given (a ``survey_answer`` event, so a reload or a server restart puts it back), and the whole
submission written to survey.json."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

from study_server.event_log import Kind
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
    """Write ``survey.json`` atomically: the answers with every item's text, label, condition
    and direction (so the file is readable without the protocol; docs/data-format.md)."""
    by_label = {label: cond for cond, label in record.labels.items()}
    atomic_write_json(
        pdir / "survey.json",
        {
            "participant": record.id,
            "protocol_sha256": protocol.sha256,
            "submitted": datetime.now(UTC).isoformat(timespec="seconds"),
            "labels": record.labels,
            "comparison_reversed": record.comparison_reversed,
            "answers": answers,
            "items": [
                {
                    "id": it.id,
                    "text": it.text,
                    "scale": it.scale,
                    "about": it.about,
                    "condition": by_label.get(it.about) if it.about else None,
                    "reversed": it.reversed,
                }
                for it in items
            ],
        },
    )


def check_answer(items: tuple[SurveyItem, ...], item_id: object, value: object) -> tuple[str, int]:
    """One answer as the page sent it, checked: (item id, value); SurveyError naming it if the
    item is not in this survey or the value is not on its scale (the page is not trusted)."""
    item = next((it for it in items if it.id == item_id), None)
    if item is None:
        raise SurveyError([], [f"{str(item_id)[:40]!r} (no such item)"])
    ok = isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= item.scale
    if not ok:
        raise SurveyError([], [f"{item.id}={str(value)[:20]!r} (must be 1..{item.scale})"])
    return item.id, int(value)


def draft_answers(events: list[dict], items: tuple[SurveyItem, ...]) -> dict[str, int]:
    """The answers given so far on the survey page (``survey_answer`` events since it was last
    entered; the latest per item), as a reload or a resumed session shows them again."""
    draft: dict[str, int] = {}
    for e in events:
        if e.get("type") == Kind.PHASE and e.get("phase") == "survey":
            draft = {}
        elif e.get("type") == Kind.SURVEY_ANSWER:
            try:
                item, value = check_answer(items, e.get("item"), e.get("value"))
            except SurveyError:
                continue  # cannot come from our writer (it checks first); never shown
            draft[item] = value
    return draft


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
