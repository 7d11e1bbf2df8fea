"""Issue 27, texts that come from the protocol: the instructions state the break and session
limits the protocol enforces (rendered from its values, ``{max_break}`` ...), an unknown slot is
refused at load, and each per-copilot survey item names the copilot it asks about."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from helpers import REAL, REPO

from study_server.server.protocol import ProtocolError, load_protocol
from study_server.server.protocol.text_slots import TEXT_SLOTS, duration_text


def repo_with(tmp_path: Path, old: str = "", new: str = "", instructions: str | None = None):
    (tmp_path / "protocols").mkdir(parents=True)
    shutil.copytree(REPO / "web_assets", tmp_path / "web_assets")
    if instructions is not None:
        (tmp_path / "web_assets" / "instructions.md").write_text(instructions)
    text = REAL.read_text()
    if old:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    path = tmp_path / "protocols" / "p.toml"
    path.write_text(text)
    return path


def test_the_instructions_state_the_protocols_own_limits(tmp_path):
    shipped = load_protocol(REAL, check_files=False).texts["instructions"]
    assert "as long as you like" not in shipped  # what max_break_s contradicted
    assert "up to 20 minutes at a time" in shipped and "within 4 hours" in shipped
    assert "{" not in shipped
    # Another protocol's limits, the same text file: the page says those.
    path = repo_with(tmp_path, "pause_s = 1.5\n", "pause_s = 1.5\nmax_break_s = 300\n"
                     "max_session_s = 5400\n")  # fmt: skip
    text = load_protocol(path, check_files=False).texts["instructions"]
    assert "up to 5 minutes at a time" in text and "within 90 minutes" in text


def test_every_slot_renders_and_an_unknown_one_is_refused_in_one_line(tmp_path):
    every = " ".join("{" + name + "}" for name in TEXT_SLOTS) + " {not a slot} { x }"
    p = load_protocol(repo_with(tmp_path, instructions=f"# Hi\n{every}\n"), check_files=False)
    assert p.texts["instructions"] == "# Hi\n20 minutes 4 hours 25 50 {not a slot} { x }\n"
    path = repo_with(tmp_path / "b", instructions="Rest up to {max_brake}.")
    with pytest.raises(ProtocolError) as e:
        load_protocol(path, check_files=False)
    msg = str(e.value)
    assert msg.startswith(f"{path}: texts.instructions: unknown slot {{max_brake}}"), msg
    assert "{max_break}" in msg and "\n" not in msg


@pytest.mark.parametrize(
    ("seconds", "text"),
    [(1200, "20 minutes"), (14400, "4 hours"), (3600, "1 hour"), (5400, "90 minutes"),
     (1259.9, "20 minutes"), (61, "1 minute"), (45, "45 seconds"), (1, "1 second")],
)  # fmt: skip
def test_durations_are_rounded_down(seconds, text):
    assert duration_text(seconds) == text


def test_each_per_copilot_item_names_its_copilot():
    p = load_protocol(REAL, check_files=False)
    items = {it.id: it for it in p.survey_items({"emp": "A", "noemp": "B"})}
    for template in p.survey_per_copilot:
        a, b = items[f"A.{template.id}"], items[f"B.{template.id}"]
        assert a.text != b.text  # the two copilots' items used to read the same
        assert a.text == f"{template.text} (copilot A)" and b.text.endswith("(copilot B)")
        assert a.text.startswith(template.text)  # the paper's wording still opens it
