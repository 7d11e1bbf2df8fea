"""What the page records, the consent names (issue 28): every field the participant's page
scripts send is in ``server/disclosure.PAGE_FIELDS``, and every shipped protocol's consent text
names what is kept of each (and the game and the survey answers). A field added to a page message
fails here until the consent text names it or the table says why nothing of it is kept."""

from __future__ import annotations

import re

import pytest
from helpers import REPO

from study_server.server.disclosure import ALWAYS_NAMED, PAGE_FIELDS, PAGE_SCRIPTS
from study_server.server.protocol import load_protocol

# A page message: an object literal whose first field is its kind (``k: "..."``), sent as it is
# or returned by a helper; to the statement's end (a regex inside one holds "})").
MESSAGE = re.compile(r"\{\s*k\s*:\s*\"\w+\"(.*?)\}\s*\)?;", re.S)
FIELD = re.compile(r"(?:^|[{,]|\n)\s*([A-Za-z_]\w*)\s*:")


def page_fields(text: str) -> set[str]:
    """The field names of every page message (object literal) in a page script."""
    out = set()
    for body in MESSAGE.findall(re.sub(r"//[^\n]*", "", text)):
        out.update({"k"} | set(FIELD.findall(body)))
    return out


def test_the_field_reader_finds_what_a_message_sends():
    js = 'send({ k: "x", a: 1,\n  // b: 2\n  c: d ? "e" : f, g: h(i) });  send({k: "y"});'
    assert page_fields(js) == {"k", "a", "c", "g"}
    helper = 'function p(s) {\n  return {\n    k: "device", stage: s, w: innerWidth,\n  };\n}'
    assert page_fields(helper) == {"k", "stage", "w"}


def test_every_field_the_page_sends_is_in_the_table():
    sent = set()
    for name in PAGE_SCRIPTS:
        sent |= page_fields((REPO / "web_assets" / name).read_text(encoding="utf-8"))
    assert {"mask", "ua", "width", "touch", "frames", "sent"} <= sent  # the reader works here
    missing = sent - set(PAGE_FIELDS)
    assert not missing, f"the page sends {sorted(missing)}: add them to disclosure.PAGE_FIELDS"
    stale = set(PAGE_FIELDS) - sent
    assert not stale, f"disclosure.PAGE_FIELDS names {sorted(stale)}, which no page sends"


@pytest.mark.parametrize(
    "protocol", sorted((REPO / "protocols").glob("*.toml")), ids=lambda p: p.stem
)
def test_each_protocols_consent_names_everything_kept(protocol):
    consent = load_protocol(protocol, check_files=False).texts["consent"]
    text = " ".join(consent.lower().split())
    words = {w for w, _ in PAGE_FIELDS.values() if w} | set(ALWAYS_NAMED)
    unnamed = sorted(w for w in words if w.lower() not in text)
    assert not unnamed, f"{protocol.name}: the consent text does not name {unnamed}"
