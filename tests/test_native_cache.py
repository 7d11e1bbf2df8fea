"""The compiled update's cache (copilot/native.py) is keyed by what decides the build: the
environment, torch and the source. Keyed by the module name alone, two virtual environments on
one machine shared one build folder and rebuilt it in turn, each load from the other rewriting
its build file (10+ rebuilds of 28-110 s in 20 minutes with two checkouts)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

from study_server.copilot import native

PRINT_FOLDER = (
    "from study_server.copilot import native; assert native.load() is not None; "
    "print(native.build_directory())"
)
WHERE = (
    "import sys; from study_server.copilot import native; print(sys.prefix); "
    "print(native.build_directory())"
)


def test_the_build_key_changes_with_the_environment_torch_and_the_source(monkeypatch):
    key = native.build_key()
    assert native.build_key() == key  # the same inputs: the same folder, loaded not rebuilt
    assert native.build_directory().endswith(f"{native.NAME}_{key}")
    with monkeypatch.context() as m:
        m.setattr(sys, "prefix", sys.prefix + "-other-venv")
        assert native.build_key() != key
    with monkeypatch.context() as m:
        m.setattr(torch, "__version__", torch.__version__ + "+other")
        assert native.build_key() != key
    with monkeypatch.context() as m:
        m.setattr(native, "_SOURCE", native._SOURCE + "\n// changed\n")
        assert native.build_key() != key
    assert native.build_key() == key


def _files(folder: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in folder.iterdir() if p.is_file()}


def test_a_second_virtual_environment_has_a_build_folder_of_its_own_and_leaves_ours_alone(tmp_path):
    """A second venv whose torch lies at a path of its own (a symlink to this one's: other
    header and library paths in the build, as with a second install), asked in a process of its
    own where it builds, names a folder beside ours, not ours; ours is not touched, and this
    environment's next load does not rebuild. (Its own first build, 1-2 min of one core, is the
    same ``load`` every fresh machine makes before the suite runs: conftest.)"""
    assert native.load() is not None  # built here (conftest)
    ours = Path(native.build_directory())
    before = _files(ours)
    venv = tmp_path / "other-venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    site = venv / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}"
    site = site / "site-packages"
    torch_dir = Path(torch.__file__).parent
    (site / "torch").symlink_to(torch_dir, target_is_directory=True)
    (site / "this-venv.pth").write_text(f"{torch_dir.parent}\n")  # every other package
    env = {**os.environ, "PYTHONPATH": str(Path(native.__file__).parents[2])}
    out = subprocess.run(
        [str(venv / "bin" / "python"), "-c", WHERE],
        env=env, capture_output=True, text=True, timeout=120, check=True,
    ).stdout  # fmt: skip
    prefix, theirs = out.strip().splitlines()[-2:]
    assert prefix == str(venv) and Path(theirs).parent == ours.parent and Path(theirs) != ours
    again = subprocess.run(
        [sys.executable, "-c", PRINT_FOLDER],
        env=env, capture_output=True, text=True, timeout=120, check=True,
    ).stdout  # fmt: skip
    assert Path(again.strip().splitlines()[-1]) == ours
    assert _files(ours) == before  # loaded, not rebuilt
