"""Protocol files: the real ones parse to the paper's study; malformed ones fail naming file+key."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest

from study_server.server.protocol import ProtocolError, load_protocol

REPO = Path(__file__).resolve().parents[1]
REAL = REPO / "protocols" / "ave_lunar_lander.toml"
SMOKE = REPO / "protocols" / "smoke.toml"


def make_repo(tmp_path: Path, text: str | None = None, checkpoints: bool = True) -> Path:
    """A throwaway repository layout (protocols/, web_assets/, checkpoints/); the protocol path."""
    (tmp_path / "protocols").mkdir()
    shutil.copytree(REPO / "web_assets", tmp_path / "web_assets")
    if checkpoints:
        (tmp_path / "checkpoints").mkdir()
        for name in ("copilot_laggy_emp.pt", "copilot_laggy_noemp.pt"):
            (tmp_path / "checkpoints" / name).write_bytes(b"not a real checkpoint")
    path = tmp_path / "protocols" / "p.toml"
    path.write_text(REAL.read_text() if text is None else text)
    return path


def edited(old: str, new: str) -> str:
    text = REAL.read_text()
    assert text.count(old) == 1, old
    return text.replace(old, new)


def test_real_protocol_is_the_papers_study():
    p = load_protocol(REAL, check_files=False)
    assert p.name == "ave_lunar_lander"
    assert (p.practice.kind, p.practice.episodes, p.practice.max_steps) == ("practice", 25, 500)
    block = p.condition_block
    assert (block.kind, block.episodes, block.max_steps) == ("condition", 50, 500)
    assert p.condition_names == ("emp", "noemp")
    emp, noemp = p.conditions["emp"], p.conditions["noemp"]
    assert (emp.c_emp, emp.estimator, emp.alpha, emp.alpha_idle) == (0.001, "pooled", 0.8, 0.0)
    assert noemp.c_emp == 0.0 and noemp.alpha == 0.8
    assert emp.checkpoint == REPO / "checkpoints" / "copilot_laggy_emp.pt"
    assert noemp.checkpoint == REPO / "checkpoints" / "copilot_laggy_noemp.pt"
    assert p.labels == ("A", "B") and p.counterbalance == "abba"
    assert (p.empowerment.n_rollouts, p.empowerment.horizon) == (10, 5)
    assert p.empowerment.settled_velocity_iterations == 10
    assert len(p.survey_per_copilot) == 7 and len(p.survey_comparison) == 2
    assert all(it.scale == 7 for it in p.survey_per_copilot + p.survey_comparison)
    assert p.survey_per_copilot[0].anchors == ("strongly disagree", "strongly agree")
    assert p.survey_per_copilot[1].text == "The copilot often overrode useful controls from me."
    assert set(p.texts) == {"consent", "instructions", "debrief"}
    assert "Up arrow" in p.texts["instructions"] and "empowerment" in p.texts["debrief"]
    raw = REAL.read_bytes()
    assert p.sha256 == hashlib.sha256(raw).hexdigest() and p.text.encode() == raw
    assert p.orders() == (("emp", "noemp"), ("noemp", "emp"))


def test_smoke_protocol_has_the_same_shape_but_tiny():
    p, real = load_protocol(SMOKE, check_files=False), load_protocol(REAL, check_files=False)
    assert p.practice.episodes == 2 and p.condition_block.episodes == 2
    assert p.condition_block.max_steps == 60 and p.pause_s == 0.1
    assert p.conditions.keys() == real.conditions.keys()
    assert p.survey_per_copilot == real.survey_per_copilot


def test_survey_items_use_the_participants_labels():
    p = load_protocol(REAL, check_files=False)
    items = p.survey_items({"noemp": "A", "emp": "B"})
    assert len(items) == 2 * 7 + 2
    assert [it.about for it in items[:7]] == ["A"] * 7 and items[7].id == "B.control"
    prefer = next(it for it in items if it.id == "prefer")
    # {emp} is copilot B for this participant: a high answer still means "prefers emp".
    assert prefer.text == "I preferred the assistance from copilot B to copilot A."
    assert prefer.about is None
    other = {it.id: it.text for it in p.survey_items({"emp": "A", "noemp": "B"})}
    assert other["more_successful"] == (
        "I was more successful at completing the task with copilot A than copilot B."
    )
    assert len({it.id for it in items}) == len(items)


def test_checkpoints_and_texts_resolve_against_the_repo_root(tmp_path):
    path = make_repo(tmp_path)
    p = load_protocol(path)
    assert p.conditions["emp"].checkpoint == tmp_path / "checkpoints" / "copilot_laggy_emp.pt"
    assert p.root == tmp_path.resolve()
    # A copy elsewhere (beside participant data) loads with an explicit root.
    copy = tmp_path / "elsewhere" / "deep" / "protocol.toml"
    copy.parent.mkdir(parents=True)
    copy.write_bytes(path.read_bytes())
    assert load_protocol(copy, root=tmp_path).sha256 == p.sha256


def test_missing_checkpoint_is_reported_unless_skipped(tmp_path):
    path = make_repo(tmp_path, checkpoints=False)
    with pytest.raises(ProtocolError) as e:
        load_protocol(path)
    assert str(e.value).startswith(f"{path}: conditions.emp.checkpoint: file not found")
    load_protocol(path, check_files=False)


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        (
            "alpha = 0.8           #",
            "alpha = 1.5 #",
            "conditions.emp.alpha: must be in [0, 1], got 1.5",
        ),
        ("alpha = 0.8           #", 'alpha = "high" #', "conditions.emp.alpha: must be a number"),
        ("c_emp = 0.001", "c_emp = -1", "conditions.emp.c_emp: must be in [0, inf], got -1"),
        (
            'estimator = "pooled"  #',
            'estimator = "max" #',
            "conditions.emp.estimator: must be one of",
        ),
        (
            "finetune = true\nfinetune_budget_s = 2.0\n\n[conditions.noemp]",
            "finetune = 1\nfinetune_budget_s = 2.0\n\n[conditions.noemp]",
            "conditions.emp.finetune: must be a boolean, got an integer 1",
        ),
        ("episodes = 25", "episodes = 0", "practice.episodes: must be >= 1, got 0"),
        ("episodes = 25", "episodes = 2.5", "practice.episodes: must be an integer"),
        ("episodes = 25", "episodes = 25\nepisodez = 3", "practice.episodez: unknown key"),
        ("pause_s = 1.5", "pause_s = 1.5\ncolour = 'red'", "colour: unknown key"),
        ("seed = 2020\n", "", "seed: missing"),
        ("horizon = 5", "", "empowerment.horizon: missing"),
        # One rollout has no spread: the bonus would be 0 on every step.
        ("n_rollouts = 10", "n_rollouts = 1", "empowerment.n_rollouts: must be >= 2, got 1"),
        (
            "settled_velocity_iterations = 10",
            "settled_velocity_iterations = 0",
            "empowerment.settled_velocity_iterations: must be >= 1, got 0",
        ),
        ('counterbalance = "abba"', 'counterbalance = "latin"', "counterbalance: must be one of"),
        ('labels = ["A", "B"]', 'labels = ["A", "A"]', "labels: must be unique"),
        ('labels = ["A", "B"]', 'labels = ["A"]', "labels: needs one label per condition"),
        ('id = "easier"', 'id = "control"', "survey: item ids must be unique, duplicated: control"),
        (
            "copilot {emp} to copilot {noemp}",
            "copilot {emp} to copilot {other}",
            "survey.comparison[0].text: unknown condition slot(s) ['other']",
        ),
        (
            'consent = "web_assets/consent.md"',
            'consent = "web_assets/nope.md"',
            "texts.consent: file not found",
        ),
        (
            'anchors = ["strongly disagree", "strongly agree"]',
            "anchors = ['low']",
            "survey.anchors: must be two strings",
        ),
        ('name = "ave_lunar_lander"', "name = [", "TOML syntax error"),
    ],
)
def test_malformed_protocols_name_the_file_and_key(tmp_path, old, new, message):
    path = make_repo(tmp_path, edited(old, new))
    with pytest.raises(ProtocolError) as e:
        load_protocol(path)
    assert str(e.value).startswith(f"{path}: "), str(e.value)
    assert message in str(e.value), str(e.value)


def test_unreadable_file(tmp_path):
    with pytest.raises(ProtocolError, match="nope.toml: cannot read"):
        load_protocol(tmp_path / "nope.toml")


def test_settled_velocity_iterations_is_optional(tmp_path):
    p = load_protocol(make_repo(tmp_path, edited("settled_velocity_iterations = 10\n", "")))
    assert p.empowerment.settled_velocity_iterations == 10
    (tmp_path / "b").mkdir()
    stock = edited("settled_velocity_iterations = 10", "settled_velocity_iterations = 180")
    assert (
        load_protocol(make_repo(tmp_path / "b", stock)).empowerment.settled_velocity_iterations
        == 180
    )
