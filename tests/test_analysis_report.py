"""`study-server analyze` and `replay` on participant folders made by the project's own code.

- Written participants (``synthetic.write_participant``: ParticipantStore + the real Recorder +
  the session's survey.json format) carry *known* effects, so Table 3 / Table 4 numbers can be
  checked against scipy and the textbook formulas, and known-broken folders must be excluded
  with their reason.
- Bots (Laggy and Noisy, the `study-server bot` code path) run the smoke protocol end to end;
  the report's success counts must equal `study-server export`'s.
"""

from __future__ import annotations

import csv
import math
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image as mpimg
from scipy import stats
from stat_oracles import paired_ttest_textbook

from study_server.evaluation import stats as st
from study_server.evaluation.load import load_dataset
from study_server.evaluation.replay import ReplayConfig, load_session, open_viewer, pick_episode
from study_server.evaluation.report import AnalyzeConfig, analyze
from study_server.evaluation.report_figures import episode_path
from study_server.evaluation.steps import episode_steps, episode_terrain, terrain_for_seed
from study_server.evaluation.synthetic import (
    full_pilot_checkpoint,
    protocol_root,
    run_bots,
    write_participant,
)
from study_server.evaluation.tables import success_pct
from study_server.experimenter.commands import export_rows
from study_server.lander.env import AveLunarLander
from study_server.server.protocol import load_protocol
from study_server.server.storage import ParticipantStore

TOL = 1e-9
BLOCK = 4  # episodes per copilot block in the written participants
# Known effects: successes out of BLOCK per participant (emp clearly better, varying by person).
EMP_WINS = [3, 2, 4, 3, 2, 3]
NOEMP_WINS = [1, 1, 2, 0, 1, 2]
# Per-copilot survey answers per participant: emp = base + shift, no-emp = base.
SURVEY_BASE = [3, 4, 2, 5, 3, 4]
SURVEY_SHIFT = {"control": [1, 2, 1, 0, 2, 1], "easier": [2, 2, 3, 1, 2, 2]}
PREFER = [7, 6, 7, 4, 5, 7]
MORE_SUCCESSFUL = [7, 5, 6, 4, 5, 7]


def _outcomes(wins: int, fail: str = "crash") -> list[str]:
    return ["success"] * wins + [fail, "timeout"][: BLOCK - wins] + [fail] * (BLOCK - wins - 2)


def _read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """Six complete participants with known effects, plus broken ones; analysed once."""
    tmp = tmp_path_factory.mktemp("written")
    protocol = load_protocol(protocol_root(tmp / "repo", block_episodes=BLOCK, trained=False))
    store = ParticipantStore(tmp / "participants")
    items = [it.id for it in protocol.survey_per_copilot]
    for i in range(6):
        emp = {it: SURVEY_BASE[i] + SURVEY_SHIFT.get(it, [0] * 6)[i] for it in items}
        noemp = {it: SURVEY_BASE[i] for it in items}
        write_participant(
            store,
            protocol,
            {
                "practice": ["crash", "success"],
                "emp": _outcomes(EMP_WINS[i]),
                "noemp": _outcomes(NOEMP_WINS[i], "off_screen"),
            },
            {"emp": emp, "noemp": noemp},
            {"prefer": PREFER[i], "more_successful": MORE_SUCCESSFUL[i]},
            steps_of={"success": 40 + i},
        )
    full = {"practice": ["crash"] * 2, "emp": ["crash"] * BLOCK, "noemp": ["crash"] * BLOCK}
    write_participant(store, protocol, full, None, stop_after=5)  # P007: stopped mid-block
    write_participant(store, protocol, full, None, stop_after=2, withdraw=True)  # P008
    answers = {c: dict.fromkeys(items, 4) for c in ("emp", "noemp")}
    write_participant(store, protocol, full, answers, {"prefer": 4, "more_successful": 4})  # P009
    rrd = store.dir("P009") / "session.rrd"
    rrd.write_bytes(rrd.read_bytes()[: rrd.stat().st_size // 2])  # a disk cut it short
    (store.root / "P010").mkdir()  # what a creation killed before its first write leaves
    with open(store.dir("P006") / "events.jsonl", "ab") as f:
        f.write(b'{"t": 1.0, "seq": 99, "ty')  # power lost mid-append: P006 stays, with a warning
    out = tmp / "report"
    analyze(AnalyzeConfig(out=out, data=store.root, simulation=tmp / "no-simulation.csv"))
    return store.root, out, protocol


def test_success_rates_and_ttest_agree_with_scipy(written):
    data, out, _ = written
    ds = load_dataset(data)
    assert [p.pid for p in ds.included] == [f"P00{i}" for i in range(1, 7)]
    emp = [100 * w / BLOCK for w in EMP_WINS]
    noemp = [100 * w / BLOCK for w in NOEMP_WINS]
    assert [success_pct(p, "emp") for p in ds.included] == emp
    assert [success_pct(p, "noemp") for p in ds.included] == noemp
    ref = stats.ttest_rel(emp, noemp)
    ours, book = st.paired_ttest(emp, noemp), paired_ttest_textbook(emp, noemp)
    assert abs(ours.p - ref.pvalue) < TOL and abs(book.p - ref.pvalue) < TOL
    assert abs(book.t - ref.statistic) < TOL

    t3 = {r["condition"]: r for r in _read_csv(out / "table3_success.csv")}
    assert t3["emp"]["mean_success_pct"] == f"{np.mean(emp):.2f}"
    assert t3["noemp"]["sd_success_pct"] == f"{np.std(noemp, ddof=1):.2f}"
    assert t3["practice"]["mean_success_pct"] == "50.00"
    (tt,) = _read_csv(out / "table3_ttest.csv")
    assert tt["p"] == st.fmt_p(ref.pvalue) and tt["t"] == f"{ref.statistic:.4f}"
    assert tt["n"] == "6" and tt["note"] == ""

    per = {(r["participant"], r["condition"]): r for r in _read_csv(out / "per_participant.csv")}
    assert per[("P001", "emp")]["success"] == str(EMP_WINS[0])
    assert per[("P004", "noemp")]["off_screen"] == str(BLOCK - NOEMP_WINS[3] - 1)
    assert per[("P002", "emp")]["mean_steps_to_land"] == "41.0"
    outc = {r["condition"]: r for r in _read_csv(out / "outcomes.csv")}
    assert outc["emp"]["landings"] == str(sum(EMP_WINS))
    steps = [40 + i for i in range(6) for _ in range(EMP_WINS[i])]
    assert outc["emp"]["mean_steps_to_land"] == f"{np.mean(steps):.1f}"


def test_survey_table_maps_labels_back_and_agrees_with_scipy(written):
    data, out, protocol = written
    ds = load_dataset(data)
    # Both label assignments occur, so a label/condition mix-up would change the numbers.
    assert {p.record.labels["emp"] for p in ds.included} == {"A", "B"}
    rows = {r["item"]: r for r in _read_csv(out / "table4_survey.csv")}
    assert list(rows) == [it.id for it in protocol.survey_per_copilot]
    m = len(rows)
    for item, row in rows.items():
        shift = SURVEY_SHIFT.get(item, [0] * 6)
        emp = [b + s for b, s in zip(SURVEY_BASE, shift, strict=True)]
        assert row["mean_emp"] == f"{np.mean(emp):.2f}"
        assert row["mean_noemp"] == f"{np.mean(SURVEY_BASE):.2f}"
        if any(shift):
            p = stats.ttest_rel(emp, SURVEY_BASE).pvalue
            assert row["p"] == st.fmt_p(p) and row["p_bonferroni"] == st.fmt_p(min(1, m * p))
            assert row["note"] == ""
        else:  # identical answers for both copilots: the test is undefined, and says so
            assert row["p"] == "n/a" and "equal" in row["note"]
    easier = rows["easier"]
    assert easier["paper_mean_emp"] == "6.40" and easier["paper_p_bonferroni"] == "0.007"


def test_comparison_items_alpha_mean_mode(written):
    _, out, _ = written
    rows = {r["item"]: r for r in _read_csv(out / "table4_comparison.csv")}
    both = rows["all"]
    x = np.array([PREFER, MORE_SUCCESSFUL], dtype=float)
    k = 2
    alpha = k / (k - 1) * (1 - x.var(axis=1, ddof=1).sum() / x.sum(axis=0).var(ddof=1))
    assert abs(st.cronbach_alpha(x).alpha - alpha) < TOL
    assert both["cronbach_alpha"] == f"{alpha:.4f}"
    pooled = x.ravel()
    assert both["mean"] == f"{pooled.mean():.2f}" and both["sd"] == f"{pooled.std(ddof=1):.2f}"
    assert both["mode"] == str(int(stats.mode(pooled).mode)) == "7"
    assert rows["prefer"]["favours"] == "emp" and rows["prefer"]["mean"] == f"{np.mean(PREFER):.2f}"
    assert both["paper_alpha"] == "0.96"


def test_broken_participants_are_excluded_with_their_reason(written):
    _, out, _ = written
    rows = {r["participant"]: r for r in _read_csv(out / "participants.csv")}
    assert [p for p, r in rows.items() if r["included"] == "yes"] == [
        f"P00{i}" for i in range(1, 7)
    ]
    assert rows["P007"]["exclusion"] == "incomplete"
    assert "phase 'playing'" in rows["P007"]["reason"] and "5 episodes" in rows["P007"]["reason"]
    assert rows["P008"]["exclusion"] == "withdrawn" and "asked to stop" in rows["P008"]["reason"]
    assert rows["P009"]["exclusion"] == "corrupt" and "session.rrd" in rows["P009"]["reason"]
    assert rows["P010"]["exclusion"] == "corrupt" and "participant.json" in rows["P010"]["reason"]
    report = (out / "report.md").read_text()
    for pid in ("P007", "P008", "P009", "P010"):
        assert f"| {pid} | {rows[pid]['exclusion']} |" in report
    assert "4 excluded" in report
    assert rows["P006"]["included"] == "yes"
    assert "P006: events.jsonl: torn last line ignored" in report


def test_figures_are_written_and_not_blank(written):
    _, out, _ = written
    names = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert names == [
        "learning_curves.png",
        "success_by_condition.png",
        "survey.png",
        "trajectories_P001.png",
    ]
    report = (out / "report.md").read_text()
    for name in names:
        path = out / "figures" / name
        assert 5_000 < path.stat().st_size < 300_000
        img = mpimg.imread(path)
        assert img.std() > 0.02, f"{name} looks blank"
        assert f"](figures/{name})" in report


def test_rerun_gives_identical_tables(written, tmp_path):
    data, out, _ = written
    again = tmp_path / "again"
    analyze(AnalyzeConfig(out=again, data=data, simulation=tmp_path / "none.csv"))
    csvs = sorted(p.name for p in out.glob("*.csv"))
    assert "table3_success.csv" in csvs and "table4_survey.csv" in csvs
    for name in csvs:
        assert (again / name).read_bytes() == (out / name).read_bytes(), name
    for png in (out / "figures").glob("*.png"):
        assert (again / "figures" / png.name).read_bytes() == png.read_bytes(), png.name


def test_written_participants_use_the_fallback_terrain(written):
    # write_participant's episodes carry no pose and no scene, like recordings made before those
    # were recorded: the path is the observations (body only) and the terrain is rebuilt.
    data, _, _ = written
    p = load_dataset(data).included[0]
    for ep in p.episodes:
        st = episode_steps(p.rrd_for(ep.key), ep.key)
        assert st.terrain is None and st.legs is None and not st.final_pose
        assert len(st.x) == st.steps == ep.steps
        terrain, source = episode_terrain(st, ep.seed)
        assert source == "rebuilt from seed" and terrain == terrain_for_seed(ep.seed)
        path = episode_path(p, ep)
        assert path.legs is None and path.terrain == terrain.polyline


def test_one_participant_gives_na_not_a_crash(tmp_path):
    protocol = load_protocol(protocol_root(tmp_path / "repo", block_episodes=2, trained=False))
    store = ParticipantStore(tmp_path / "participants")
    items = [it.id for it in protocol.survey_per_copilot]
    write_participant(
        store,
        protocol,
        {"practice": ["crash", "crash"], "emp": ["success", "crash"], "noemp": ["crash"] * 2},
        {c: dict.fromkeys(items, 5) for c in ("emp", "noemp")},
        {"prefer": 6, "more_successful": 6},
    )
    out = tmp_path / "report"
    analyze(AnalyzeConfig(out=out, data=store.root, simulation=tmp_path / "none.csv"))
    (tt,) = _read_csv(out / "table3_ttest.csv")
    assert tt["p"] == "n/a" and "n = 1" in tt["note"]
    comp = {r["item"]: r for r in _read_csv(out / "table4_comparison.csv")}
    assert comp["all"]["cronbach_alpha"] == "n/a" and "n = 1" in comp["all"]["note"]
    assert "n/a: n = 1" in (out / "report.md").read_text()


def test_simulation_table_beside_the_papers(written, tmp_path):
    data, _, _ = written
    sim = tmp_path / "simulation.csv"
    # The columns `study-server simulate` writes (study_server/copilot/simulate.py, _row).
    with open(sim, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["pilot", "condition", "seed", "episodes", "success_pct"])
        w.writeheader()
        for seed, vals in ((0, (50.0, 10.0, 30.0, 36.0)), (1, (60.0, 14.0, 34.0, 40.0))):
            for (pilot, cond), v in zip(
                [("full", "none"), ("laggy", "none"), ("laggy", "noemp"), ("laggy", "emp")],
                vals,
                strict=True,
            ):
                w.writerow(
                    {
                        "pilot": pilot,
                        "condition": cond,
                        "seed": seed,
                        "episodes": 100,
                        "success_pct": v,
                    }
                )
    out = tmp_path / "report"
    analyze(AnalyzeConfig(out=out, data=data, simulation=sim))
    rows = {(r["pilot"], r["condition"]): r for r in _read_csv(out / "simulation.csv")}
    assert rows[("laggy", "emp")]["success_pct_mean"] == "38.0"
    assert rows[("laggy", "emp")]["success_pct_sd"] == f"{math.sqrt(8):.1f}"
    assert rows[("laggy", "emp")]["paper_pct"] == "37.3" and rows[("full", "none")]["seeds"] == "2"
    assert "| laggy | 12.0 ± 2.8 (paper 11.9) |" in (out / "report.md").read_text()


# ------------------------------------------------------------------ bots, end to end


@pytest.fixture(scope="module")
def bots(tmp_path_factory):
    """Four scripted participants (Laggy, Noisy, Laggy, Noisy) on a byte copy of smoke.toml."""
    tmp = tmp_path_factory.mktemp("bots")
    protocol = protocol_root(tmp / "repo", trained=False)
    data = tmp / "participants"
    pilots = [("laggy", 0), ("noisy", 1), ("laggy", 2), ("noisy", 3)]
    results = run_bots(protocol, data, pilots, full_pilot_checkpoint(tmp))
    return data, results


def test_bots_end_to_end_report_counts_equal_export(bots, tmp_path):
    data, results = bots
    out = tmp_path / "report"
    # Through the real console script, as an analyst runs it.
    cmd = [
        sys.executable,
        "-m",
        "study_server.cli",
        "analyze",
        "--data",
        str(data),
        "--out",
        str(out),
        "--simulation",
        str(tmp_path / "none.csv"),
    ]
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    exported = export_rows(data)
    want = Counter((r["participant"], r["condition"] or "practice", r["outcome"]) for r in exported)
    per = _read_csv(out / "per_participant.csv")
    got = Counter()
    for r in per:
        for outcome in ("success", "crash", "off_screen", "timeout", "asleep_off_pad"):
            if int(r[outcome]):
                got[(r["participant"], r["condition"], outcome)] = int(r[outcome])
    assert got == want
    assert sum(int(r["episodes"]) for r in per) == len(exported)
    eps = _read_csv(out / "episodes.csv")
    assert [(r["participant"], r["episode_key"], r["outcome"], r["steps"]) for r in eps] == [
        (r["participant"], r["episode_key"], r["outcome"], str(r["steps"])) for r in exported
    ]
    parts = _read_csv(out / "participants.csv")
    assert [r["participant"] for r in parts if r["included"] == "yes"] == [
        res.participant_id for res in results
    ]
    assert {r["order"] for r in parts} == {"emp>noemp", "noemp>emp"}  # balanced, both present
    for png in (out / "figures").glob("*.png"):
        assert png.stat().st_size > 5_000


def _replay(seed: int, actions) -> np.ndarray:
    """The poses (lander, legs[0], legs[1]) after each action, from a fresh env on ``seed``."""
    env = AveLunarLander(solo=False)
    env.reset(seed=seed)
    out = []
    for a in actions:
        env.step(int(a))
        st = env.render_state()
        out.append([*st["lander"], *st["legs"][0], *st["legs"][1]])
    return np.array(out, dtype=np.float64)


def test_bot_recordings_give_terrain_legs_and_final_pose(bots):
    # Read back from the real .rrd files: the recorded scene and the pose after every step, which
    # must be exactly what the env does with the recorded actions on the episode's seed.
    data, results = bots
    p = next(q for q in load_dataset(data).included if q.pid == results[0].participant_id)
    starts = {e["episode_key"]: e for e in p.events if e.get("type") == "episode_start"}
    for ep in p.episodes:
        st = episode_steps(p.rrd_for(ep.key), ep.key)
        assert st.final_pose and st.steps == ep.steps and len(st.x) == ep.steps + 1
        assert st.legs.shape == (ep.steps + 1, 2, 3) and not np.isnan(st.legs).any()
        terrain, source = episode_terrain(st, ep.seed)
        assert source == "recorded" and terrain == terrain_for_seed(ep.seed)
        start = starts[ep.key]
        assert [list(pt) for pt in terrain.polyline] == start["terrain"]
        assert list(terrain.flags) == start["flag_x"] and terrain.pad_y == start["pad_y"]
        # Pose 0 is the start (before the first step), pose i the one after step i.
        poses = np.column_stack([st.x, st.y, st.angle, st.legs.reshape(-1, 6)])
        np.testing.assert_array_equal(poses[0], start["start_pose"])
        np.testing.assert_array_equal(poses[1:], _replay(ep.seed, st.executed_action))
        with np.load(p.dir / "transitions" / f"{ep.key}.npz") as z:
            np.testing.assert_array_equal(z["pose"], poses[1:].astype(np.float32))
        path = episode_path(p, ep)
        np.testing.assert_array_equal(path.legs, st.legs)
        assert path.terrain == terrain.polyline
        assert path.steps == ep.steps and (path.x[-1], path.y[-1]) == (st.x[-1], st.y[-1])


def test_replay_png_and_viewer_command(bots, tmp_path, monkeypatch, capsys):
    data, results = bots
    pid = results[1].participant_id
    png = tmp_path / "strip.png"
    ReplayConfig(participant=pid, data=data, episode="3", png=True, out=png).run()
    assert png.stat().st_size > 5_000 and mpimg.imread(png).std() > 0.02
    session = load_session(data / pid)
    ep = pick_episode(session, "3")
    assert ep.block == 1 and ep.episode == 1 and ep.key == "b1e01a1"
    assert pick_episode(session, ep.key) is ep
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if sys.platform.startswith("linux"):
        capsys.readouterr()
        assert open_viewer(session, None, spawn=True) == 0
        printed = capsys.readouterr().out
        assert "no display" in printed
        assert f"rerun {data / pid / 'session.rrd'}" in printed
    open_viewer(session, ep, spawn=False)
    assert f"rerun {data / pid / 'rrd' / 'b1e01a1.rrd'}" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no episode"):
        pick_episode(session, "999")
    assert os.path.exists(data / pid / "session.rrd")


def test_episode_missing_from_session_rrd_is_read_from_its_own_file(tmp_path):
    # A server killed after an episode's own .rrd and its episode_end were written, but before
    # session.rrd was rebuilt: session.rrd holds every episode but the last.
    import rerun as rr

    from study_server.server.recorder import APPLICATION_ID, read_events

    protocol = load_protocol(protocol_root(tmp_path / "repo", block_episodes=2, trained=False))
    store = ParticipantStore(tmp_path / "participants")
    items = [it.id for it in protocol.survey_per_copilot]
    rec = write_participant(
        store,
        protocol,
        {"practice": ["crash", "crash"], "emp": ["success", "crash"], "noemp": ["crash"] * 2},
        {c: dict.fromkeys(items, 5) for c in ("emp", "noemp")},
        {"prefer": 6, "more_successful": 5},
    )
    pdir = store.dir(rec.id)
    ends = [e for e in read_events(pdir) if e["type"] == "episode_end"]
    s = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=rec.id)
    s.save(pdir / "session.rrd")
    for e in ends[:-1]:  # the recorder's merge, one episode short
        s.send_chunks(rr.chunk.RrdReader(pdir / e["rrd"]).stream())
    s.flush()
    s.disconnect()
    ds = load_dataset(store.root)
    (p,) = ds.included
    last = ends[-1]["episode_key"]
    assert p.rrd_for(last) == pdir / ends[-1]["rrd"]
    assert p.rrd_for(ends[0]["episode_key"]) == pdir / "session.rrd"
    assert any(f"session.rrd lacks episode {last}" in w for w in ds.warnings)
