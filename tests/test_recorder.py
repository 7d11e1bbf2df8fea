"""Recorder: episodes written with it read back exactly (steps, poses, scene, 2D geometry and
blueprint), a killed writer loses no episode."""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO, SMOKE, make_steps

from study_server.lander.env import AveLunarLander
from study_server.lander.geometry import body_outlines, flag_strips, leg_outlines
from study_server.server.game_loop import read_pose
from study_server.server.protocol import load_protocol
from study_server.server.recorder import (
    OBS_NAMES,
    POSE_NAMES,
    Recorder,
    StepRecord,
    read_events,
    read_events_checked,
    read_rrd_steps,
    read_rrd_world,
)
from study_server.server.rrd_format import INTERVAL_ENTITY, read_rrd_views
from study_server.server.storage import ParticipantStore, read_jsonl


def make_world(seed: int) -> dict:
    """An episode's scene as the session records it: the env's terrain and start pose."""
    env = AveLunarLander()
    env.reset(seed=seed)
    return {
        "terrain": [[float(x), float(y)] for x, y in env.terrain],
        "flag_x": [env.helipad_x1, env.helipad_x2],
        "pad_y": 10 / 3,
        "pad_chunk": env.pad_chunk,
        "start_pose": list(read_pose(env)),
    }


def record(store, rec, protocol, episodes):
    """Play ``episodes`` = [(key, seed, n, solo)] through a Recorder; returns the steps."""
    r = Recorder(store.dir(rec.id), rec, protocol)
    played = {}
    for key, seed, n, solo in episodes:
        steps = make_steps(seed, n, solo)
        r.event("episode_start", episode_key=key)
        for st in steps:
            r.log_step(key, st)
        obs = np.stack([st.obs for st in steps])
        summary = {"block": 0, "outcome": "crash", "steps": n}
        ev = r.end_episode(key, summary, {"obs": obs}, make_world(seed))
        assert ev["type"] == "episode_end" and ev["episode_key"] == key
        played[key] = steps
    r.close()
    return played


def expected_row(st: StepRecord) -> dict:
    none = float("nan")
    row = dict(zip(OBS_NAMES, st.obs.astype(np.float64), strict=True))
    pose = st.pose if st.pose is not None else (none,) * len(POSE_NAMES)
    row.update(zip(POSE_NAMES, pose, strict=True))
    row.update(
        episode_step=st.step,
        keys=st.keys,
        human_action=st.human_action,
        copilot_action=none if st.copilot_action is None else st.copilot_action,
        executed_action=st.executed_action,
        reward=st.reward,
        copilot_reward=none if st.copilot_reward is None else st.copilot_reward,
        emp_bonus=none if st.emp_bonus is None else st.emp_bonus,
        frame_seq=st.frame_seq,
        client_ms=st.client_ms,
        server_t=st.server_t,
    )
    return row


def assert_rows_equal(df, played: dict[str, list[StepRecord]]):
    assert list(df["episode_key"].unique()) == list(played)
    assert len(df) == sum(len(s) for s in played.values())
    assert df["step"].tolist() == list(range(len(df)))  # the global step timeline
    for ordinal, (key, steps) in enumerate(played.items()):
        part = df[df["episode_key"] == key]
        assert (part["episode"] == ordinal).all()
        for (_, got), st in zip(part.iterrows(), steps, strict=True):
            for name, want in expected_row(st).items():
                if isinstance(want, float) and math.isnan(want):
                    assert math.isnan(got[name]), (key, name)
                else:
                    assert got[name] == want, (key, st.step, name, got[name], want)


@pytest.fixture
def participant(tmp_path):
    protocol = load_protocol(SMOKE, check_files=False)
    store = ParticipantStore(tmp_path)
    rec, _ = store.create(protocol)
    return store, rec, protocol


def test_episodes_read_back_exactly(participant):
    store, rec, protocol = participant
    episodes = [("b0e01a0", 1, 37, True), ("b1e01a0", 2, 60, False), ("b1e02a0", 3, 1, False)]
    played = record(store, rec, protocol, episodes)
    pdir = store.dir(rec.id)
    assert_rows_equal(read_rrd_steps(pdir / "session.rrd"), played)
    one = read_rrd_steps(pdir / "rrd" / "b1e01a0.rrd")
    assert len(one) == 60 and (one["episode_key"] == "b1e01a0").all()
    ends = [e for e in read_events(pdir) if e["type"] == "episode_end"]
    assert [e["episode_key"] for e in ends] == [k for k, *_ in episodes]
    assert [e["steps_logged"] for e in ends] == [37, 60, 1]
    for e in ends:
        assert (pdir / e["rrd"]).is_file() and len(e["rrd_sha256"]) == 64
        with np.load(pdir / e["transitions"]) as z:
            np.testing.assert_array_equal(z["obs"], [s.obs for s in played[e["episode_key"]]])
    leftovers = [p.name for p in pdir.rglob("*") if p.name.endswith((".tmp", ".partial.jsonl"))]
    assert leftovers == []


def test_static_metadata_and_blueprint_are_in_the_recording(participant):
    import rerun as rr

    store, rec, protocol = participant
    record(store, rec, protocol, [("b0e01a0", 1, 5, True)])
    for path in (store.dir(rec.id) / "session.rrd", store.dir(rec.id) / "rrd" / "b0e01a0.rrd"):
        reader = rr.chunk.RrdReader(path)
        (entry,) = reader.recordings()
        assert (entry.application_id, entry.recording_id) == ("study-server", rec.id)
        views = read_rrd_views(path)
        # The game in 2D (origin "/" so that /world's y-flip applies) beside the time series.
        assert views["game"] == ("2D", "/", "/world/**")
        for name, origin in (
            ("observation", "/obs"),
            ("actions", "/action"),
            ("reward", "/reward"),
            ("step interval (ms)", "/step_interval"),
        ):
            assert views[name][:2] == ("TimeSeries", origin)
        # Active, not only the default: a viewer that streams the file (the web viewer) has
        # made its automatic layout before a default blueprint arrives, and keeps it.
        printed = subprocess.run(
            [str(Path(sys.executable).with_name("rerun")), "rrd", "print", str(path)],
            capture_output=True,
            text=True,
            timeout=60,
        ).stdout
        activations = re.findall(r"BlueprintActivationCommand\(.*\)", printed)
        assert len(activations) == 1, printed[-2000:]
        assert activations[0].endswith("make_active: true, make_default: true)")
    meta = reader.stream().collect().reader(None, contents="/meta").to_pandas()
    assert meta["/meta:participant_id"][0].tolist() == [rec.id]
    assert meta["/meta:order"][0].tolist() == list(rec.order)
    assert meta["/meta:protocol_sha256"][0].tolist() == [protocol.sha256]


def _strips(cell) -> list[np.ndarray]:
    return [np.stack(list(strip)).astype(np.float64) for strip in cell]


def test_scene_pose_and_2d_geometry_read_back(participant):
    import rerun as rr

    store, rec, protocol = participant
    episodes = [("b0e01a0", 4, 9, True), ("b1e01a0", 5, 6, False)]
    played = record(store, rec, protocol, episodes)
    path = store.dir(rec.id) / "session.rrd"
    # The scene, exactly (JSON floats), per episode.
    worlds = read_rrd_world(path)
    assert worlds == {key: make_world(seed) for key, seed, *_ in episodes}
    assert read_rrd_world(store.dir(rec.id) / "rrd" / "b1e01a0.rrd") == {"b1e01a0": make_world(5)}
    # The pose after each step, exactly.
    df = read_rrd_steps(path)
    for key, steps in played.items():
        got = df[df["episode_key"] == key][list(POSE_NAMES)].to_numpy()
        np.testing.assert_array_equal(got, [st.pose for st in steps])

    store_ = rr.chunk.RrdReader(path).stream().collect()
    # The timing panel's series: ms since the episode's previous step, not epoch values.
    col = store_.reader("step", contents=INTERVAL_ENTITY).to_pandas()[
        f"{INTERVAL_ENTITY}:Scalars:scalars"
    ]
    got = np.array([v[0] for v in col])
    want = np.concatenate(
        [np.diff([st.server_t for st in s], prepend=np.nan) * 1000 for s in played.values()]
    )
    np.testing.assert_allclose(got, want, rtol=1e-9)
    assert np.isnan(got[[0, 9]]).all() and np.allclose(got[~np.isnan(got)], 20.0, atol=1e-3)
    static = store_.reader(None, contents="/world").to_pandas()
    assert static["/world:Transform3D:scale"][0].tolist()[0].tolist() == [1.0, -1.0, 1.0]
    scene = store_.reader("step", contents="/world/**").to_pandas()
    step0 = 0
    for (_, seed, n, _), steps in zip(episodes, played.values(), strict=True):
        w = make_world(seed)
        rows = scene[(scene["step"] >= step0) & (scene["step"] < step0 + n)]
        first = rows[rows["step"] == step0].iloc[0]
        # Terrain, pad and flags at the episode's first step (rerun stores points as float32).
        (terrain,) = _strips(first["/world/terrain:LineStrips2D:strips"])
        np.testing.assert_allclose(terrain, w["terrain"], rtol=1e-6)
        (pad,) = _strips(first["/world/pad:LineStrips2D:strips"])
        np.testing.assert_allclose(
            pad, [[w["flag_x"][0], w["pad_y"]], [w["flag_x"][1], w["pad_y"]]]
        )
        flags = _strips(first["/world/flags:LineStrips2D:strips"])
        want = flag_strips(tuple(w["flag_x"]), w["pad_y"])
        assert len(flags) == 4 and all(
            np.allclose(a, b, rtol=1e-6) for a, b in zip(flags, want, strict=True)
        )
        # The lander body and both legs at every step, from that step's pose.
        poses = np.array([st.pose for st in steps])
        assert len(rows) == n
        for k, (_, row) in enumerate(rows.iterrows()):
            (body,) = _strips(row["/world/lander:LineStrips2D:strips"])
            np.testing.assert_allclose(body, body_outlines(poses[k : k + 1])[0], atol=2e-5)
            legs = _strips(row["/world/legs:LineStrips2D:strips"])
            np.testing.assert_allclose(legs, leg_outlines(poses[k : k + 1])[0], atol=2e-5)
        step0 += n


def test_steps_without_pose_or_scene_still_read(participant):
    # What an older recording (or a caller without poses) gives: NaN poses, no scene, no bodies.
    import rerun as rr

    store, rec, protocol = participant
    pdir = store.dir(rec.id)
    r = Recorder(pdir, rec, protocol)
    for st in make_steps(3, 4, True):
        st.pose = None
        r.log_step("b0e01a0", st)
    r.end_episode("b0e01a0", {"steps": 4}, {})
    r.close()
    df = read_rrd_steps(pdir / "session.rrd")
    assert len(df) == 4 and df[list(POSE_NAMES)].isna().all().all()
    assert read_rrd_world(pdir / "session.rrd") == {}
    contents = rr.chunk.RrdReader(pdir / "session.rrd").stream().collect()
    scene = contents.reader("step", contents="/world/**").to_pandas()
    assert len(scene) == 0


def test_resume_continues_steps_and_sequence(participant):
    store, rec, protocol = participant
    first = record(store, rec, protocol, [("b0e01a0", 1, 10, True)])
    second = record(store, rec, protocol, [("b0e02a0", 2, 12, True)])
    pdir = store.dir(rec.id)
    assert_rows_equal(read_rrd_steps(pdir / "session.rrd"), {**first, **second})
    seqs = [e["seq"] for e in read_events(pdir)]
    assert seqs == list(range(len(seqs)))


def test_an_unfinished_episode_is_set_aside_when_the_next_one_starts(participant):
    store, rec, protocol = participant
    pdir = store.dir(rec.id)
    r = Recorder(pdir, rec, protocol)
    for st in make_steps(1, 5, True):
        r.log_step("b0e01a0", st)  # aborted by the session: no end_episode
    for st in make_steps(2, 7, True):
        r.log_step("b0e01a1", st)
    r.end_episode("b0e01a1", {"steps": 7}, {})
    r.close()
    assert r.aborted == ["b0e01a0"]
    kept, _ = read_jsonl(pdir / "rrd" / "b0e01a0.aborted.jsonl")
    assert len(kept) == 5
    df = read_rrd_steps(pdir / "session.rrd")
    assert df["episode_key"].unique().tolist() == ["b0e01a1"] and len(df) == 7


def test_log_step_is_cheap(participant):
    store, rec, protocol = participant
    r = Recorder(store.dir(rec.id), rec, protocol)
    steps = make_steps(0, 500, False)
    costs = []
    for st in steps:
        t0 = time.perf_counter()
        r.log_step("b1e01a0", st)
        costs.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    r.end_episode("b1e01a0", {"steps": 500}, {})
    end_s = time.perf_counter() - t0
    r.close()
    median_us = float(np.median(costs)) * 1e6
    print(f"log_step median {median_us:.2f} us, p99 {np.percentile(costs, 99) * 1e6:.1f} us")
    print(f"end_episode (500 steps) {end_s * 1e3:.1f} ms")
    assert median_us < 50  # a queue put; the 50 Hz loop has 20 000 us per step
    assert end_s < 5  # includes rerun's one-off start-up on a loaded machine


def test_read_events_reports_a_torn_last_line(participant):
    store, rec, _ = participant
    pdir = store.dir(rec.id)
    with open(pdir / "events.jsonl", "ab") as f:
        f.write(b'{"t": 1.0, "seq": 1, "ty')
    events, warnings = read_events_checked(pdir)
    assert [e["type"] for e in events] == ["created"] and "torn last line" in warnings[0]
    assert read_events(pdir) == events


@pytest.mark.slow
def test_sigkill_mid_episode_keeps_every_completed_episode(participant):
    store, rec, protocol = participant
    code = textwrap.dedent(
        f"""
        import sys, time
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from helpers import make_steps
        from study_server.server.protocol import load_protocol
        from study_server.server.recorder import Recorder
        from study_server.server.storage import ParticipantStore
        store = ParticipantStore({str(store.root)!r})
        rec = store.load({rec.id!r})
        r = Recorder(store.dir(rec.id), rec, load_protocol({str(SMOKE)!r}, check_files=False))
        for i, key in enumerate(["b0e01a0", "b0e02a0", "b0e03a0"]):
            for st in make_steps(i, 40, True):
                r.log_step(key, st)
                time.sleep(0.002)
            if i < 2:
                r.end_episode(key, {{"steps": 40}}, {{}})
                print("ended", key, flush=True)
        r.flush()  # the third episode's partial steps are on their way to disk
        print("mid-episode", flush=True)
        time.sleep(60)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    lines = []
    for line in proc.stdout:
        lines.append(line.strip())
        if line.startswith("mid-episode"):
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert lines == ["ended b0e01a0", "ended b0e02a0", "mid-episode"]
    pdir = store.dir(rec.id)
    ends = [e for e in read_events(pdir) if e["type"] == "episode_end"]
    assert [e["episode_key"] for e in ends] == ["b0e01a0", "b0e02a0"]
    for e in ends:
        assert len(read_rrd_steps(pdir / e["rrd"])) == 40
    partial, _ = read_jsonl(pdir / "rrd" / "b0e03a0.partial.jsonl")
    assert [p["step"] for p in partial] == list(range(40))
    assert partial[-1]["pose"] == list(make_steps(2, 40, True)[-1].pose)
    # The next server start keeps the cut-off episode aside and rebuilds session.rrd.
    r = Recorder(pdir, rec, protocol)
    assert r.aborted == ["b0e03a0"]
    r.close()
    assert (pdir / "rrd" / "b0e03a0.aborted.jsonl").is_file()
    df = read_rrd_steps(pdir / "session.rrd")
    assert df["episode_key"].unique().tolist() == ["b0e01a0", "b0e02a0"] and len(df) == 80


def test_the_rerun_workarounds_name_the_version_they_are_pinned_to():
    """rerun_internals.py relies on the pinned rerun's internals: the version it names is the
    one pyproject and constraints.txt pin, and the one installed."""
    import rerun

    from study_server.server import rerun_internals

    pinned = rerun_internals.RERUN_VERSION
    pyproject = (REPO / "pyproject.toml").read_text()
    constraints = (REPO / "constraints.txt").read_text()
    assert re.findall(r'"rerun-sdk\S*==([\d.]+)"', pyproject) == [pinned]
    assert re.findall(r"^rerun-sdk==([\d.]+)$", constraints, re.M) == [pinned]
    assert rerun.__version__ == pinned
