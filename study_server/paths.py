"""Where the project's files are. Every default path of a command resolves against the project
root (the checkout holding ``protocols/``, ``checkpoints/`` and ``docs/``), never against the
current directory, so a command run from elsewhere finds the same files. A path given on the
command line is taken as the user typed it (relative to where they are).
"""

from __future__ import annotations

from pathlib import Path

PROJECT = Path(__file__).resolve().parents[1]

DATA = PROJECT / "participants"  # every participant's folder
STUDY_PROTOCOL = PROJECT / "protocols" / "ave_lunar_lander.toml"
SMOKE_PROTOCOL = PROJECT / "protocols" / "smoke.toml"
CHECKPOINTS = PROJECT / "checkpoints"
FULL_PILOT = CHECKPOINTS / "full_pilot.pt"
RESULTS = PROJECT / "docs" / "results"
REPORTS = PROJECT / "reports"
WEB_ASSETS = PROJECT / "web_assets"


def shown(path: Path) -> Path:
    """``path`` as a report names it: relative to the project when it lies inside it (a report
    stays valid wherever the project is checked out), else as given."""
    try:
        return Path(path).resolve().relative_to(PROJECT)
    except ValueError:
        return Path(path)
