"""The simulation table's data (simulate's CSV and run record) read back, and careless input."""

from __future__ import annotations

import pytest
from helpers import REPO

from study_server.evaluation import simulation, simulation_page
from study_server.evaluation.simulation import SimulationRun, read_rows
from study_server.evaluation.tables import Table

RESULTS = REPO / "docs" / "results"


@pytest.mark.parametrize("name", ["simulation", "simulation-cemp0.01", "simulation-cemp0.1"])
def test_committed_csv_and_run_record_read_back_to_the_same_bytes(name):
    # simulate writes these files with the same functions, so a committed run is what the writer
    # gives for the rows it holds: no column lost, no number reformatted.
    path = RESULTS / f"{name}.csv"
    rows = read_rows(path)
    assert len(rows) == 4 * (1 + 3 * len({r.pilot for r in rows} - {"full"}))
    assert simulation.csv_bytes(rows) == path.read_bytes()
    record = simulation.run_path(path)
    assert SimulationRun.read(record).json_bytes() == record.read_bytes()
    emp = [r for r in rows if r.condition == "emp"]
    assert all(isinstance(r.selected_episodes_trained, int) for r in emp)
    assert {r.c_emp for r in emp} == {SimulationRun.read(record).c_emp}


def test_summary_is_in_the_papers_pilot_order_with_its_numbers():
    rows = [
        simulation.SimulationRow(pilot=p, condition=c, seed=s, episodes=10, success_pct=v)
        for p, c, s, v in [
            ("noisy", "none", 0, 10.0),
            ("mine", "none", 0, 50.0),
            ("laggy", "emp", 0, 40.0),
            ("laggy", "emp", 1, 20.0),
            ("full", "none", 0, 60.0),
        ]
    ]
    table = simulation_page.summary_table(rows)
    keys = [(r["pilot"], r["condition"]) for r in table.rows]
    # Full, Laggy, Noisy as in the paper's Table 2, then ours; a cell without our data is kept
    # where the paper has a number, and dropped where neither has one (Full with a copilot).
    assert keys[:4] == [("full", "none"), ("laggy", "none"), ("laggy", "noemp"), ("laggy", "emp")]
    assert keys[-1] == ("mine", "none") and ("full", "emp") not in keys
    md = simulation_page.success_markdown(table)
    assert "| laggy | — (paper 11.9) | — (paper 38.4) | 30.0 ± 14.1 (paper 37.3) |" in md
    assert "| mine | 50.0 |  |  |" in md


def test_a_csv_that_is_not_simulates_gets_a_one_line_error(tmp_path):
    bad = tmp_path / "results.csv"
    bad.write_text("pilot,condition,seed,episodes\nlaggy,none,0,100\n")
    with pytest.raises(SystemExit, match=r"results.csv: not a `study-server simulate` CSV"):
        read_rows(bad)
    bad.write_text("pilot,condition,seed,episodes,success_pct\nlaggy,none,zero,100,5.0\n")
    with pytest.raises(SystemExit, match=r"results.csv, line 2: seed 'zero' is not a number"):
        read_rows(bad)
    bad.write_text("pilot,condition,seed,episodes,success_pct\nlaggy,none,0,100,\n")
    with pytest.raises(SystemExit, match=r"results.csv, line 2: no success_pct"):
        read_rows(bad)
    bad.write_text("pilot,condition,seed,episodes,success_pct\nlaggy,none,0,100,5.0\n")
    with pytest.raises(SystemExit, match=r"results.run.json: not a `study-server simulate` run"):
        simulation_page.page_of(tmp_path / "results.csv")


def test_table_rows_must_have_exactly_its_columns():
    Table("t", ("a", "b"), [{"b": "2", "a": "1"}])
    with pytest.raises(ValueError, match=r"table t: a row's columns differ in \['c'\]"):
        Table("t", ("a", "b"), [{"a": "1", "b": "2", "c": "3"}])
    t = Table("t", ("a", "b"), [{"b": "2", "a": "1"}, {"a": "3", "b": "4"}])
    assert t.csv_bytes() == b"a,b\n1,2\n3,4\n"
    assert t.by("a")["3"]["b"] == "4"
