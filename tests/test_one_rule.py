"""Facts with one definition that everything uses: the JSON files' encoding, and which
condition's copilot is rewarded with the bonus."""

from __future__ import annotations

import re

import numpy as np
from helpers import REPO

from study_server.copilot.checkpoint import manifest_path, save_qnet
from study_server.copilot.network import DuelingQNet
from study_server.server.storage import atomic_write_json


def test_a_manifest_is_written_like_every_other_json_file(tmp_path):
    """Checkpoint manifests and participant files share one encoder: numpy values and paths
    are written, text stays UTF-8, keys sorted (they once differed: a manifest with a numpy
    scalar could not be written, and a non-ASCII note was escaped)."""
    manifest = {"note": "Noisy pilot, \u00e9t\u00e9 run", "lr": np.float32(0.5), "dir": tmp_path}
    save_qnet(tmp_path / "net.pt", DuelingQNet(9, 6), manifest)
    written = manifest_path(tmp_path / "net.pt").read_bytes()
    digest = __import__("json").loads(written)["checkpoint_sha256"]
    atomic_write_json(tmp_path / "same.json", {**manifest, "checkpoint_sha256": digest})
    assert written == (tmp_path / "same.json").read_bytes()
    assert "\u00e9t\u00e9".encode() in written


def test_only_the_control_spec_says_whether_a_condition_uses_the_bonus():
    """``ControlSpec.uses_bonus`` is the rule (the sweep, the episode and the analysis ask it);
    nothing else in the study's code (training, serving, analysis) compares ``c_emp`` with
    zero to decide it (the analysis' Emp / No-Emp roles once did)."""
    rule = re.compile(r"c_emp\s*(>|==|!=|<=)\s*0")
    found = [
        f"{path.relative_to(REPO)}:{i}"
        for part in ("copilot", "server", "analysis")
        for path in sorted((REPO / "study_server" / part).rglob("*.py"))
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
        if rule.search(line.split("#")[0]) and path.name != "episode.py"
    ]
    assert found == [], found
