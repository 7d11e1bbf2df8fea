"""The paper's numbers: defined once (study_server/paper.py), importable without torch."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys

import pytest
from helpers import REPO

from study_server import paper


@pytest.mark.slow
def test_analysis_and_the_papers_numbers_load_without_torch():
    # `study-server analyze` runs where torch is slow to import or absent; so must the renderer
    # of simulate's table, which the analysis shares.
    code = (
        "import sys\n"
        "import study_server.paper, study_server.evaluation.report\n"
        "import study_server.evaluation.simulation\n"
        "assert 'torch' not in sys.modules, sorted(m for m in sys.modules if 'torch' in m)\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True)


def test_values_are_typed_and_frozen():
    cell = paper.SIMULATION["noisy"]
    assert (cell.alone, cell.noemp, cell.emp) == (11.6, 8.5, 30.7)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cell.emp = 0.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        cell[0]  # type: ignore[index]  # no positional reads
    assert paper.SIMULATION["full"].alone == 58.2
    assert paper.GRIDWORLD["centre"][("Oracle", "NG")].mean_steps == 1.91


def _numbers() -> set[str]:
    """The paper's result numbers as the code would spell them: those of 3+ significant digits,
    which no setting (c_emp = 0.001) or count shares by chance."""
    values: list[float] = []
    for cell in paper.SIMULATION.values():
        values += [cell.alone, cell.noemp or 0, cell.emp or 0]
    for table in paper.GRIDWORLD.values():
        values += [c.mean_steps for c in table.values()]
    for item in paper.SURVEY.values():
        values += [item.emp, item.noemp, item.p, item.p_bonferroni]
    return {repr(v) for v in values if len(repr(v).replace(".", "").lstrip("0")) >= 3}


def test_no_second_copy_of_the_papers_numbers():
    numbers = _numbers()
    assert {"58.2", "38.4", "30.7", "4.35", "8.79", "0.175", "5.35"} <= numbers
    pattern = re.compile(r"(?<![\w.])(" + "|".join(map(re.escape, numbers)) + r")(?![\w.])")
    sources = [*(REPO / "study_server").rglob("*.py"), *(REPO / "analysis").glob("*.py")]
    found = [
        f"{path.relative_to(REPO)}:{i}: {line.strip()}"
        for path in sources
        if path != REPO / "study_server" / "paper.py"
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1)
        if pattern.search(line)
    ]
    assert found == []
