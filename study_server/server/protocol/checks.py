"""The checks that make a protocol that loads a protocol that runs (issue 31): names are
identifiers, survey templates hold only the slots the docs name and render with real labels,
texts are non-empty and under one size limit whether inline or in a file."""

from __future__ import annotations

import re
import string

from study_server.server.protocol.limits import MAX_TEXT_BYTES, limit_text
from study_server.server.protocol.table import Table

# The study's name, condition names and labels end up in file names (checkpoints/<condition>_...),
# URLs (/?study=<name>), shell commands (the lock's analysis command) and the page: identifiers.
NAME_RE = re.compile(r"[A-Za-z0-9_-]{1,32}")
NAME_RULE = "1 to 32 letters, digits, _ or -"
SHA256_RE = re.compile(r"[0-9a-f]{64}")


def check_name(t: Table, key: str, value: str, why: str) -> str:
    """``value`` if it is an identifier (``NAME_RE``), else a one-line error saying ``why``."""
    if not NAME_RE.fullmatch(value):
        raise t.fail(key, f"must be {NAME_RULE} ({why}), got {value!r}")
    return value


def check_size(t: Table, key: str, text: str) -> str:
    """Inline text under the limit files have (``MAX_TEXT_BYTES``): one limit for both."""
    size = len(text.encode("utf-8"))
    if size > MAX_TEXT_BYTES.value:
        raise t.fail(
            key,
            f"{size} bytes, more than {limit_text(MAX_TEXT_BYTES)} ({MAX_TEXT_BYTES.protects})",
        )
    return text


def check_not_empty(t: Table, key: str, text: str, source: str) -> str:
    """A text a participant must read (consent, instructions, debrief) with something in it."""
    if not text.strip():
        raise t.fail(key, f"{source}: empty (a participant would be shown a blank page)")
    return text


def template_slots(t: Table, key: str, text: str, allowed: tuple[str, ...]) -> list[str]:
    """The ``{slot}`` names of a survey template, in reading order; each must be one of
    ``allowed`` written bare (``{emp}``: no format spec, conversion, index or attribute, which
    would fail or bloat at render time), and lone braces are refused (``{{``/``}}`` are literal)."""
    try:
        parsed = list(string.Formatter().parse(text))
    except ValueError as e:
        raise t.fail(
            key, f"not a valid template ({e}; write a literal brace as {{{{ or }}}})"
        ) from None
    names = []
    for _, name, spec, conv in parsed:
        if name is None:
            continue
        written = "{" + name + (f"!{conv}" if conv else "") + (f":{spec}" if spec else "") + "}"
        if not allowed:
            raise t.fail(key, f"takes no {{slots}}, got {written}")
        if name not in allowed or spec or conv:
            choices = ", ".join("{" + a + "}" for a in allowed)
            raise t.fail(key, f"the only slots it may hold are {choices}, got {written}")
        names.append(name)
    return names
