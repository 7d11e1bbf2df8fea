"""A bad protocol or a bad participant id gets one line on stderr from every command, through
the real CLI (`participant new`, `bot`, `serve`, `replay`), never a traceback; and the help
names the command, not the path it was started from."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest
from helpers import REPO, SMOKE, cli

from study_server.cli import COMMANDS, command_class
from study_server.evaluation.replay import ReplayConfig
from study_server.server.protocol import load_protocol
from study_server.server.storage import ParticipantStore


def one_line_error(res: subprocess.CompletedProcess) -> str:
    assert res.returncode == 1, (res.returncode, res.stdout, res.stderr)
    assert "Traceback" not in res.stderr and res.stderr.count("\n") == 1, res.stderr
    assert res.stderr.startswith("error: "), res.stderr
    return res.stderr


@pytest.mark.slow
@pytest.mark.parametrize(
    ("old", "new", "problem"),
    [
        ("alpha = 0.8 ", "alpha = 1.5 ", "conditions.emp.alpha: must be in [0, 1], got 1.5"),
        ('"web_assets/consent.md"', '"/etc/passwd"', "texts.consent: /etc/passwd is outside"),
    ],
)
def test_bot_serve_and_new_print_the_same_line_for_a_bad_protocol(tmp_path, old, new, problem):
    repo = tmp_path / "repo"
    (repo / "protocols").mkdir(parents=True)
    shutil.copytree(REPO / "web_assets", repo / "web_assets")
    shutil.copytree(REPO / "checkpoints", repo / "checkpoints")
    bad = repo / "protocols" / "bad.toml"
    bad.write_text(SMOKE.read_text().replace(old, new, 1))
    data = tmp_path / "data"
    args = ("--protocol", str(bad), "--data", str(data))
    new_ = one_line_error(cli("participant", "new", *args, cwd=tmp_path))
    assert new_.startswith(f"error: {bad}: {problem}"), new_
    bot = one_line_error(cli("bot", "--pilot", "noop", *args, cwd=tmp_path))
    serve = one_line_error(cli("serve", "--port", "0", *args, cwd=tmp_path))
    assert bot == serve == new_
    assert not data.exists() or ParticipantStore(data).list() == []


@pytest.mark.slow
def test_replay_takes_participant_ids_not_paths(tmp_path):
    # A complete participant folder outside the data folder: replay must not read it.
    elsewhere = ParticipantStore(tmp_path / "outside")
    record, _ = elsewhere.create(load_protocol(SMOKE, check_files=False))
    (tmp_path / "data").mkdir()
    for pid in (f"../outside/{record.id}", str(elsewhere.dir(record.id))):
        err = one_line_error(cli("replay", pid, "--data", "data", "--list", cwd=tmp_path))
        assert err == f"error: not a participant id: {pid!r} (e.g. P003)\n"
    for pid in ("P1", "P001\n", "p001", "P001/.."):
        with pytest.raises(SystemExit, match="not a participant id"):
            ReplayConfig(pid, data=tmp_path / "outside", list=True).run()
    assert ReplayConfig(record.id, data=tmp_path / "outside", list=True).run() == 0


@pytest.mark.slow
def test_help_names_the_command_not_the_path_it_was_started_from(tmp_path):
    res = cli("sweep", "--help", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("usage: study-server sweep "), res.stdout[:200]
    assert str(REPO) not in res.stdout


def test_a_command_loads_only_its_own_module(tmp_path):
    """`participant list` starts without torch, scipy or matplotlib: before, every command
    imported every other command's module first (about 5 s of CPU at each start). The listing
    of every command still names them all."""
    probe = (
        "import sys; from study_server.cli import main\n"
        f"main(['participant', 'list', '--data', {str(tmp_path)!r}])\n"
        "heavy = sorted(m for m in ('torch', 'scipy', 'matplotlib') if m in sys.modules)\n"
        "print('loaded:', heavy)\n"
    )
    res = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines()[-1] == "loaded: []", res.stdout
    listing = cli("--help", cwd=tmp_path)
    assert listing.returncode == 0, listing.stderr
    for name in COMMANDS:
        assert name in listing.stdout, name
    assert {c.__name__ for c in map(command_class, COMMANDS)} == {c for _, c in COMMANDS.values()}
