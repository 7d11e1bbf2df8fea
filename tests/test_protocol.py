"""Protocol files: the real ones parse to the paper's study; malformed ones fail naming file+key,
at load, before any participant: numbers, limits, names, texts, checkpoints, where files lie."""

from __future__ import annotations

import hashlib
import math
import shutil
from pathlib import Path

import pytest
import torch
from helpers import COPILOTS, REAL, REPO, SMOKE, edited, make_repo

from study_server.copilot.checkpoint import save_qnet
from study_server.copilot.network import DuelingQNet
from study_server.copilot.observation import COPILOT_OBS_DIM
from study_server.lander.env import N_ACTIONS
from study_server.server import protocol as P
from study_server.server.protocol import ProtocolError, load_protocol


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
        ("c_emp = 0.001", "c_emp = -1", "conditions.emp.c_emp: must be in [0, 10], got -1"),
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
            "survey.comparison[0].text: the only slots it may hold are {emp}, {noemp}, got {other}",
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


def fails(tmp_path: Path, text: str, **kw) -> str:
    """The one-line error of loading ``text`` from a throwaway repository."""
    path = make_repo(tmp_path, text)
    with pytest.raises(ProtocolError) as e:
        load_protocol(path, **kw)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg, msg
    return msg


# TOML has nan and inf literals; every comparison with nan is False, so they slipped through.
@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ("alpha = 0.8           #", "alpha = nan #", "conditions.emp.alpha"),
        ("alpha_idle = 0.0      #", "alpha_idle = nan #", "conditions.emp.alpha_idle"),
        ("pause_s = 1.5", "pause_s = inf", "pause_s"),
        ("finetune_budget_s = 2.0\n\n[conditions.noemp]",
         "finetune_budget_s = nan\n\n[conditions.noemp]", "conditions.emp.finetune_budget_s"),
        ("c_emp = 0.001", "c_emp = inf", "conditions.emp.c_emp"),
    ],
)  # fmt: skip
def test_non_finite_numbers_are_refused(tmp_path, old, new, key):
    assert f"{key}: must be a finite number" in fails(tmp_path, edited(old, new))


@pytest.mark.parametrize(
    ("old", "new", "key", "limit"),
    [
        ("episodes = 25", "episodes = 1000000000000", "practice.episodes", P.MAX_EPISODES),
        ("episodes = 50", "episodes = 10001", "condition_block.episodes", P.MAX_EPISODES),
        ("max_steps = 500\n\n[condition_block]", "max_steps = 10001\n\n[condition_block]",
         "practice.max_steps", P.MAX_STEPS),
        ("pause_s = 1.5", "pause_s = 1e6", "pause_s", P.MAX_PAUSE_S),
        ("finetune_budget_s = 2.0\n\n[conditions.noemp]",
         "finetune_budget_s = 3600.0\n\n[conditions.noemp]",
         "conditions.emp.finetune_budget_s", P.MAX_FINETUNE_BUDGET_S),
        ("c_emp = 0.001", "c_emp = 1e6", "conditions.emp.c_emp", P.MAX_C_EMP),
        ("n_rollouts = 10", "n_rollouts = 100000000", "empowerment.n_rollouts", P.MAX_N_ROLLOUTS),
        ("horizon = 5", "horizon = 100000", "empowerment.horizon", P.MAX_HORIZON),
        ("n_rollouts = 10\nhorizon = 5", "n_rollouts = 100\nhorizon = 50", "empowerment",
         P.MAX_ROLLOUT_STEPS),
        ("settled_velocity_iterations = 10", "settled_velocity_iterations = 1000000000",
         "empowerment.settled_velocity_iterations", P.MAX_VELOCITY_ITERATIONS),
        ("scale = 7", "scale = 1000000000", "survey.scale", P.MAX_SCALE),
    ],
)  # fmt: skip
def test_numbers_past_their_limit_are_refused_saying_why(tmp_path, old, new, key, limit):
    msg = fails(tmp_path, edited(old, new))
    assert f"{key}: " in msg and f"<= {P._limit(limit)} ({limit.protects})" in msg, msg
    assert limit in P.LIMITS and limit.protects in P.checks_help()


def test_the_limits_themselves_are_allowed(tmp_path):
    text = edited("episodes = 25", f"episodes = {P.MAX_EPISODES.value}")
    text = text.replace("pause_s = 1.5", f"pause_s = {P.MAX_PAUSE_S.value}")
    text = text.replace("n_rollouts = 10\nhorizon = 5", "n_rollouts = 100\nhorizon = 5")
    p = load_protocol(make_repo(tmp_path, text))
    assert p.practice.episodes == P.MAX_EPISODES.value and p.pause_s == P.MAX_PAUSE_S.value
    assert P.MAX_ROLLOUT_STEPS.value == 500 and p.empowerment.n_rollouts == 100


# ---------------------------------------------------------------- names


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        # This condition's fine-tuned checkpoints were written outside the participant's folder.
        ("[conditions.emp]", '[conditions."../../../../tmp/x"]',
         "conditions: condition names must be 1 to 32 letters, digits, _ or -"),
        ("[conditions.emp]", '[conditions."em p"]', "conditions: condition names must be"),
        ("[conditions.emp]", '[conditions."émp"]', "conditions: condition names must be"),
        ("[conditions.emp]", f'[conditions.{"e" * 33}]', "conditions: condition names must be"),
        ('labels = ["A", "B"]', 'labels = ["../x", "B"]', "labels: item 0 must be 1 to 32"),
        ('labels = ["A", "B"]', 'labels = ["A", "B/C"]', "labels: item 1 must be"),
        ('labels = ["A", "B"]', 'labels = ["A", ""]', "labels: item 1 must be"),
    ],
)  # fmt: skip
def test_condition_names_and_labels_are_identifiers(tmp_path, old, new, message):
    text = edited(old, new).replace("{emp}", "{noemp}")  # the survey must not name it
    assert message in fails(tmp_path, text)


# ---------------------------------------------------------------- checkpoints


def copilot_net(seed: int = 0) -> DuelingQNet:
    return DuelingQNet(COPILOT_OBS_DIM, N_ACTIONS, seed=seed)


def with_checkpoint(text: str, rel: str, sha256: str | None = None) -> str:
    """``text`` with the emp condition's checkpoint (and optionally its sha256) replaced."""
    out = text.replace('"checkpoints/copilot_laggy_emp.pt"', f'"{rel}"', 1)
    old = 'checkpoint_sha256 = "5134906ab4cb091165c896305727f2df31a2a83fc7fed7b541fceff1ed628a81"'
    assert old in out
    return out.replace(old, "" if sha256 is None else f'checkpoint_sha256 = "{sha256}"')


def test_real_protocol_pins_the_shipped_copilots(tmp_path):
    # A retrained (or swapped) emp copilot is refused at load, not found out mid-study.
    path = make_repo(tmp_path)
    save_qnet(tmp_path / "checkpoints" / COPILOTS[0], copilot_net())
    with pytest.raises(
        ProtocolError, match=r"conditions\.emp\.checkpoint: .*sha256 is [0-9a-f]{64}"
    ):
        load_protocol(path)
    p = load_protocol(REAL)
    for name, cond in zip(COPILOTS, ("emp", "noemp"), strict=True):
        digest = hashlib.sha256((REPO / "checkpoints" / name).read_bytes()).hexdigest()
        assert p.conditions[cond].checkpoint_sha256 == digest


@pytest.mark.parametrize(
    ("make", "message"),
    [
        # The participant stuck on "Get ready..." a few episodes in.
        (lambda d: (d / "x.pt").write_text("# Consent\n\nA Markdown file."),
         "not a saved Q-network (UnpicklingError reading it)"),
        (lambda d: (d / "x.pt").write_bytes(b"\0" * 1000), "not a saved Q-network"),
        (lambda d: (d / "x.pt").write_bytes(b""), "not a saved Q-network"),
        # The full pilot: a real Q-network, but 9 -> 6.
        (lambda d: shutil.copyfile(REPO / "checkpoints" / "full_pilot.pt", d / "x.pt"),
         f"a 9 -> 6 network, not {COPILOT_OBS_DIM} -> {N_ACTIONS}"),
        # A forged shape is refused before a 1e9-input network is built.
        (lambda d: _forged(d / "x.pt"), "a 1000000000 -> 6 network"),
        (lambda d: torch.save({"format": "something/1"}, d / "x.pt"),
         "not a study_server.qnet/1 file"),
        (lambda d: save_qnet(d / "x.pt", _nan_net()), "the network has non-finite weights"),
        # Its manifest describes other weights.
        (lambda d: (save_qnet(d / "x.pt", copilot_net()),
                    (d / "x.json").write_text('{"checkpoint_sha256": "%s"}' % ("0" * 64))),
         "does not match its manifest"),
        (lambda d: (d / "x.pt").write_bytes(b"\0" * (P.MAX_CHECKPOINT_BYTES.value + 1)),
         f"more than {P._limit(P.MAX_CHECKPOINT_BYTES)}"),
    ],
)  # fmt: skip
def test_bad_checkpoints_are_refused_at_load(tmp_path, make, message):
    path = make_repo(tmp_path, with_checkpoint(REAL.read_text(), "checkpoints/x.pt"))
    make(tmp_path / "checkpoints")
    with pytest.raises(ProtocolError) as e:
        load_protocol(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: conditions.emp.checkpoint: ") and message in msg, msg
    assert "\n" not in msg


def _forged(path: Path) -> None:
    """A copilot file whose header claims a 1e9-input network (its weights are small)."""
    payload = {"format": "study_server.qnet/1", "obs_dim": 10**9, "n_actions": N_ACTIONS,
               "state_dict": copilot_net().state_dict(), "meta": {}}  # fmt: skip
    torch.save(payload, path)


def _nan_net() -> DuelingQNet:
    net = copilot_net()
    with torch.no_grad():
        net.value[2].bias.fill_(math.nan)
    return net


def test_checkpoint_sha256_is_checked_when_given(tmp_path):
    path = make_repo(tmp_path)
    good = tmp_path / "checkpoints" / "mine.pt"
    digest = save_qnet(good, copilot_net(3))
    text = with_checkpoint(REAL.read_text(), "checkpoints/mine.pt", digest)
    path.write_text(text.replace(digest, "f" * 64))
    with pytest.raises(ProtocolError, match=f"sha256 is {digest}, the protocol requires f{{64}}"):
        load_protocol(path)
    path.write_text(text)
    assert load_protocol(path).conditions["emp"].checkpoint_sha256 == digest
    path.write_text(text.replace(digest, digest.upper()))
    with pytest.raises(ProtocolError, match="checkpoint_sha256: must be 64 lowercase hex digits"):
        load_protocol(path)
    # check_files=False looks at no checkpoint at all (as before).
    path.write_text(text)
    good.write_text("not a checkpoint")
    assert load_protocol(path, check_files=False).conditions["emp"].checkpoint == good


# ---------------------------------------------------------------- where files lie


def test_texts_and_checkpoints_outside_the_project_are_refused_unless_allowed(tmp_path):
    repo = tmp_path / "repo"
    text = edited('consent = "web_assets/consent.md"', 'consent = "/etc/passwd"')
    msg = fails(repo, text)
    assert "texts.consent: /etc/passwd is outside " in msg and "--allow-outside-paths" in msg
    p = load_protocol(repo / "protocols" / "p.toml", allow_outside=True)
    assert p.texts["consent"] == Path("/etc/passwd").read_text() and p.allow_outside
    # ../ out of the project, and a symlink inside it that points out, are both outside.
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    shutil.copyfile(REPO / "checkpoints" / COPILOTS[0], outside / COPILOTS[0])
    up = with_checkpoint(REAL.read_text(), f"../../elsewhere/{COPILOTS[0]}")  # b/repo/../..
    assert "conditions.emp.checkpoint: " in fails(tmp_path / "b" / "repo", up)
    (tmp_path / "c").mkdir()
    linked = with_checkpoint(REAL.read_text(), "checkpoints/link.pt")
    path = make_repo(tmp_path / "c", linked)
    (tmp_path / "c" / "checkpoints" / "link.pt").symlink_to(outside / COPILOTS[0])
    with pytest.raises(ProtocolError, match=r"conditions\.emp\.checkpoint: .* is outside"):
        load_protocol(path)
    assert load_protocol(path, allow_outside=True).conditions["emp"].checkpoint.is_symlink()


def test_files_beside_the_protocol_and_in_the_study_server_project_are_allowed(tmp_path):
    # A protocol in a folder of its own (no protocols/ layout): texts beside it; the shipped
    # checkpoints by absolute path (the study-server project).
    folder = tmp_path / "study"
    folder.mkdir()
    text = REAL.read_text().replace('"web_assets/', '"./')
    for name in COPILOTS:
        text = text.replace(f'"checkpoints/{name}"', f'"{REPO / "checkpoints" / name}"')
    for name in ("consent.md", "instructions.md", "debrief.md"):
        shutil.copyfile(REPO / "web_assets" / name, folder / name)
    path = folder / "p.toml"
    path.write_text(text.replace('"./', f'"{folder.name}/'))
    p = load_protocol(path)
    assert p.texts["consent"] == (REPO / "web_assets" / "consent.md").read_text()
    assert P.PROJECT_ROOT == REPO and p.conditions["emp"].checkpoint.parent == REPO / "checkpoints"
    # A copy of it beside participant data, loaded with root=, still works.
    copy = tmp_path / "participants" / "P001" / "protocol.toml"
    copy.parent.mkdir(parents=True)
    copy.write_bytes(path.read_bytes())
    assert load_protocol(copy, root=p.root).texts == p.texts


def test_texts_must_be_utf8_and_not_huge(tmp_path):
    repo = tmp_path / "repo"
    text = edited('consent = "web_assets/consent.md"', 'consent = "web_assets/latin1.md"')
    path = make_repo(repo, text)
    (repo / "web_assets" / "latin1.md").write_bytes("Caf\xe9".encode("latin-1"))
    with pytest.raises(ProtocolError, match=r"texts\.consent: .*latin1\.md: not UTF-8 text"):
        load_protocol(path)
    (repo / "web_assets" / "latin1.md").write_text("x" * (P.MAX_TEXT_BYTES.value + 1))
    with pytest.raises(ProtocolError, match=r"texts\.consent: .* bytes, more than 1000000 bytes"):
        load_protocol(path)
