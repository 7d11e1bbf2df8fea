"""Issue 31, "protocols that load are protocols that run": what used to load and then fail (or
bloat) at a participant's page is refused by ``load_protocol`` itself, in one line naming the
file, the key and the problem, and so by every command that loads a protocol."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import REAL, REPO, SMOKE

from study_server.server import protocol as P
from study_server.server.protocol import ProtocolError, load_protocol
from study_server.server.storage import ParticipantStore

PREFER = "I preferred the assistance from copilot {emp} to copilot {noemp}."


def repo_with(tmp_path: Path, old: str = "", new: str = "", source: Path = REAL) -> Path:
    """A throwaway repository (texts, protocols/) whose protocol is ``source`` edited once."""
    (tmp_path / "protocols").mkdir(parents=True)
    shutil.copytree(REPO / "web_assets", tmp_path / "web_assets")
    text = source.read_text()
    if old:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    path = tmp_path / "protocols" / "p.toml"
    path.write_text(text)
    return path


def one_line(path: Path, **kw) -> str:
    with pytest.raises(ProtocolError) as e:
        load_protocol(path, check_files=False, **kw)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg, msg
    return msg


# ---------------------------------------------------------------- survey templates


# Each loaded before, then failed on every page (KeyError, ValueError, AttributeError) or, with
# a width, wrote a 50 MB survey.json per participant.
@pytest.mark.parametrize(
    ("template", "got"),
    [
        ("copilot {emp:d} to copilot {noemp}", "{emp:d}"),
        ("copilot {emp:>50000000} to copilot {noemp}", "{emp:>50000000}"),
        ("copilot {emp!r} to copilot {noemp}", "{emp!r}"),
        ("copilot {emp.upper} to copilot {noemp}", "{emp.upper}"),
        ("copilot {emp[0]} to copilot {noemp}", "{emp[0]}"),
        ("copilot {} to copilot {noemp}", "{}"),
        ("copilot {0} to copilot {noemp}", "{0}"),
        ("copilot {emp:{noemp}} to copilot {noemp}", "{emp:{noemp}}"),
    ],
)
def test_comparison_slots_are_bare_condition_names(tmp_path, template, got):
    msg = one_line(repo_with(tmp_path, PREFER, template))
    assert "survey.comparison[0].text: the only slots it may hold are {emp}, {noemp}" in msg, msg
    assert msg.endswith(f"got {got}"), msg


@pytest.mark.parametrize("template", ["copilot {emp} } copilot {noemp}", "a { b {emp} {noemp}"])
def test_a_lone_brace_is_refused_not_a_traceback(tmp_path, template):
    msg = one_line(repo_with(tmp_path, PREFER, template))
    assert "survey.comparison[0].text: not a valid template" in msg and "{{ or }}" in msg, msg


def test_per_copilot_items_take_no_slots_and_braces_are_checked(tmp_path):
    old = "The copilot provided too much assistance."
    msg = one_line(repo_with(tmp_path, old, "Copilot {emp} helped."))
    assert msg.endswith("survey.per_copilot[3].text: takes no {slots}, got {emp}"), msg
    msg = one_line(repo_with(tmp_path / "b", old, "The copilot } helped."))
    assert "survey.per_copilot[3].text: not a valid template" in msg, msg


def test_doubled_braces_are_literal_and_every_survey_renders_with_the_real_labels(tmp_path):
    template = "{{Really}} copilot {emp} to copilot {noemp}."
    p = load_protocol(repo_with(tmp_path, PREFER, template), check_files=False)
    for order in p.orders():
        labels = {c: p.labels[i] for i, c in enumerate(order)}
        for reversed_ in (False, True):
            texts = [it.text for it in p.survey_items(labels, reversed_) if it.id == "prefer"]
            a, b = labels["emp"], labels["noemp"]
            if reversed_:
                a, b = b, a
            assert texts == [f"{{Really}} copilot {a} to copilot {b}."]


# ---------------------------------------------------------------- texts


@pytest.mark.parametrize("key", ["consent", "instructions", "debrief"])
@pytest.mark.parametrize("content", ["", "  \n\n\t\n"])
def test_an_empty_text_is_refused_at_load(tmp_path, key, content):
    path = repo_with(tmp_path)
    (tmp_path / "web_assets" / f"{key}.md").write_text(content)
    msg = one_line(path)  # check_files=False too: the file is there, and empty
    assert f"texts.{key}: {tmp_path / 'web_assets' / f'{key}.md'}: empty" in msg, msg
    with pytest.raises(ProtocolError, match=f"texts.{key}: .*: empty"):
        load_protocol(path, check_files=False, require_texts=True)


def test_missing_texts_are_refused_when_texts_are_required(tmp_path):
    path = repo_with(tmp_path, 'debrief = "web_assets/debrief.md"', 'debrief = "web_assets/x.md"')
    assert load_protocol(path, check_files=False).texts["debrief"] == ""  # a copy's structure
    msg = one_line(path, require_texts=True)
    assert "texts.debrief: file not found" in msg, msg


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        (PREFER, "I preferred copilot {emp} to copilot {noemp}. " + "x" * 1_000_000, "comparison"),
        (
            "I had sufficient control over the lander's movement.",
            "y" * 5_000_000,
            "per_copilot",
        ),
        ('title = "Lunar Lander study"', f'title = "{"t" * 1_000_001}"', "title"),
        ('"strongly agree"]', f'"{"a" * 1_000_001}"]', "anchors"),
    ],
)
def test_inline_texts_have_the_limit_text_files_have(tmp_path, old, new, key):
    msg = one_line(repo_with(tmp_path, old, new))
    where = {"comparison": "survey.comparison[0].text", "per_copilot": "survey.per_copilot[0].text"}
    assert f"{where.get(key, key if key == 'title' else 'survey.' + key)}: " in msg, msg
    assert f"bytes, more than {P.limit_text(P.MAX_TEXT_BYTES)}" in msg, msg
    # The limit itself is allowed, as for files.
    if key == "per_copilot":
        ok = repo_with(tmp_path / "ok", old, "y" * int(P.MAX_TEXT_BYTES.value))
        assert load_protocol(ok, check_files=False).survey_per_copilot[0].text == "y" * 1_000_000


# ---------------------------------------------------------------- the study's name


@pytest.mark.parametrize(
    "name",
    ["ave lunar", "ave&x=1", "../../tmp/x", "ave_lünar", "", "a" * 33, "ave/lander", "$(id)"],
)
def test_the_study_name_is_an_identifier(tmp_path, name):
    msg = one_line(repo_with(tmp_path, 'name = "ave_lunar_lander"', f"name = {name!r}"))
    assert "name: must be 1 to 32 letters, digits, _ or - (it is the open link's ?study=" in msg
    assert msg.endswith(f"got {name!r}"), msg


def test_the_shipped_protocols_still_load():
    for path in (REAL, SMOKE):
        p = load_protocol(path, check_files=False, require_texts=True)
        assert P.NAME_RE.fullmatch(p.name) and all(t.strip() for t in p.texts.values())


# ---------------------------------------------------------------- every command


def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "study_server.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=120,
    )


@pytest.mark.slow  # three CLI processes, each importing torch: 35 s on the shared machine
def test_serve_lock_and_participant_new_refuse_an_empty_debrief_alike(tmp_path):
    """``participant new`` refused it before, ``serve`` and ``lock`` accepted it: now the same
    line from each, since the check is in ``load_protocol``."""
    repo = tmp_path / "repo"
    bad = repo_with(repo, source=SMOKE)
    shutil.copytree(REPO / "checkpoints", repo / "checkpoints")
    (repo / "web_assets" / "debrief.md").write_text("\n")
    data = tmp_path / "data"
    args = ("--protocol", str(bad))
    lines = []
    for cmd in (
        ("participant", "new", *args, "--data", str(data)),
        ("serve", "--port", "0", *args, "--data", str(data)),
        ("lock", *args, "--out", str(tmp_path / "study.lock")),
    ):
        res = cli(*cmd, cwd=tmp_path)
        assert res.returncode == 1 and res.stderr.count("\n") == 1, (cmd, res.stderr)
        assert "Traceback" not in res.stderr, res.stderr
        lines.append(res.stderr)
    assert lines[0].startswith(f"error: {bad}: texts.debrief: ") and ": empty" in lines[0]
    assert lines[0] == lines[1] == lines[2], lines
    assert not (tmp_path / "study.lock").exists()
    assert not data.exists() or ParticipantStore(data).list() == []
