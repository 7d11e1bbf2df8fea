"""Synthetic participant folders for tests and the example report, made by the project's code.

Two kinds, never hand-edited files:

- ``run_bots``: real scripted participants (``study-server bot``'s code path: Session, game loop,
  copilot fine-tuning, recorder) on a copy of a protocol.
- ``write_participant``: a participant created by ``ParticipantStore`` whose episodes are written
  through the real ``Recorder`` with outcomes chosen by the caller (every event checked against
  the log's vocabulary, ``event_log``, before it is written), and whose survey is written in
  the session's ``survey.json`` format. Effects are then known exactly, which is what the
  statistics tests need (bots' outcomes are whatever the pilots achieve). Their made-up falling
  paths have no physical poses, so these episodes carry neither pose nor scene: they read like
  recordings made before those were recorded, which keeps the analysis' fallback (terrain
  rebuilt from the env seed) tested; bots' recordings have both. ``scene=True`` records each
  episode's scene (the env's terrain, pad and flags at its seed) for what needs one to look at,
  still without poses.
"""

from __future__ import annotations

import re
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

from study_server.event_log import Kind, check_event
from study_server.paths import PROJECT
from study_server.server.protocol import Protocol, load_protocol
from study_server.server.storage import ParticipantRecord, ParticipantStore
from study_server.server.survey import write_survey

REPO = PROJECT


def protocol_root(
    dst: Path,
    protocol: Path = REPO / "protocols" / "smoke.toml",
    practice_episodes: int | None = None,
    block_episodes: int | None = None,
    max_steps: int | None = None,
    trained: bool | None = None,
) -> Path:
    """A self-contained repository root under ``dst`` for running ``protocol``; returns the
    protocol path inside it.

    Without overrides the protocol file is a byte copy (same sha256 as the repository's). Texts
    are copied. Copilot checkpoints: the repository's trained ones (``trained=True``; None: when
    every condition has one, so both copilots are alike), else untrained networks with fixed
    seeds (tests check the mechanics, not the skill).
    """
    from study_server.copilot.agent import Copilot

    text = Path(protocol).read_text(encoding="utf-8")
    text = _override(text, "practice", practice_episodes, max_steps)
    text = _override(text, "condition_block", block_episodes, max_steps)
    out = dst / "protocols" / Path(protocol).name
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(text.encode("utf-8"))
    shutil.copytree(REPO / "web_assets", dst / "web_assets", dirs_exist_ok=True)
    proto = load_protocol(out, check_files=False)
    rels = [c.checkpoint.relative_to(dst) for c in proto.conditions.values()]
    if trained is None:
        trained = all((REPO / rel).is_file() for rel in rels)
    for i, rel in enumerate(rels):
        ckpt = dst / rel
        if ckpt.exists():
            continue
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        if trained:
            shutil.copyfile(REPO / rel, ckpt)
        else:
            Copilot(seed=100 + i).save(ckpt)
    return out


def _override(text: str, table: str, episodes: int | None, max_steps: int | None) -> str:
    """Replace ``episodes`` / ``max_steps`` inside ``[table]`` of a protocol's TOML text."""
    m = re.search(rf"^\[{table}\][^\n]*\n(.*?)(?=^\[)", text, flags=re.S | re.M)
    if m is None:
        raise ValueError(f"no [{table}] table")
    body = m.group(1)
    for key, value in (("episodes", episodes), ("max_steps", max_steps)):
        if value is not None:
            body, n = re.subn(rf"^{key}\s*=\s*\d+", f"{key} = {int(value)}", body, flags=re.M)
            if n != 1:
                raise ValueError(f"[{table}] has no single {key}")
    return text[: m.start(1)] + body + text[m.end(1) :]


def full_pilot_checkpoint(dst: Path) -> Path:
    """The trained full pilot when there is one, else an untrained network saved in ``dst``."""
    trained = REPO / "checkpoints" / "full_pilot.pt"
    if trained.is_file():
        return trained
    import torch

    from study_server.copilot.checkpoint import save_qnet
    from study_server.copilot.network import DuelingQNet
    from study_server.lander.env import N_ACTIONS, OBS_DIM

    path = dst / "full_pilot.pt"
    if not path.exists():
        torch.manual_seed(0)
        save_qnet(path, DuelingQNet(OBS_DIM, N_ACTIONS))
    return path


def run_bots(protocol: Path, data: Path, pilots: Sequence[tuple[str, int]], full_pilot: Path):
    """Run one bot per (pilot, seed) into ``data``, in order; returns their ``BotResult``s."""
    from study_server.experimenter.bot import BotConfig, run_bot

    return [
        run_bot(
            BotConfig(
                pilot=pilot,
                protocol=str(protocol),
                data=str(data),
                seed=seed,
                full_pilot=str(full_pilot),
            )
        )
        for pilot, seed in pilots
    ]


# ------------------------------------------------------------------ written participants


def write_participant(
    store: ParticipantStore,
    protocol: Protocol,
    outcomes: Mapping[str, Sequence[str]],
    survey: Mapping[str, Mapping[str, int]] | None,
    comparison: Mapping[str, int] | None = None,
    steps_of: Mapping[str, int] | None = None,
    stop_after: int | None = None,
    withdraw: bool = False,
    measured: Callable[[str, int], Mapping[str, float]] | None = None,
    events: Sequence[tuple[str, dict]] = (),
    scene: bool = False,
) -> ParticipantRecord:
    """A participant with the given episode ``outcomes`` per condition (``"practice"`` too).

    ``survey[condition][item id]`` are the per-copilot answers (mapped to the participant's
    labels here, as the page does), ``comparison[item id]`` the comparison answers to the items
    as written (a participant who reads them reversed answers k + 1 - v, as they would). The session
    stops after ``stop_after`` episodes (then no survey), or with a ``withdrawn`` event.
    Episode lengths: ``steps_of[outcome]`` (default 40 for a success, 30 otherwise).
    ``measured(condition, episode)``: what the page measured, added to that ``episode_end``;
    ``events``: (type, fields) written after the episodes (aborts, browser events, ...);
    ``scene``: each episode's scene in its ``episode_start`` and recording, as the session's.
    """
    from study_server.server.plan import derive_seed, episode_plan
    from study_server.server.recorder import Recorder

    record, _ = store.create(protocol)
    pdir = store.dir(record.id)
    rec = Recorder(pdir, record, protocol)
    lengths = {"success": 40, **(steps_of or {})}
    phase = _Phases(rec)
    phase.go("consent", "connect")
    phase.go("instructions", "accept_consent")
    played = 0
    for slot in episode_plan(protocol, record):
        if stop_after is not None and played >= stop_after:
            break
        phase.go("break", "episode_end" if played else "finish_instructions")
        phase.go("playing", "press_start")
        cond = slot.condition or "practice"
        outcome = outcomes[cond][slot.episode - 1]
        n = lengths.get(outcome, 30)
        key = slot.key(1)
        seed = derive_seed(record.seeds["env"], slot.block, slot.episode)
        info = {
            "block": slot.block,
            "condition": slot.condition,
            "label": slot.label,
            "episode": slot.episode,
            "attempt": 1,
            "seed": seed,
            "copilot_sha256": None,
        }
        world = _scene(seed) if scene else None
        _event(
            rec,
            Kind.EPISODE_START,
            episode_key=key,
            max_steps=slot.max_steps,
            **info,
            **(world or {}),
        )
        for st in _falling_steps(n, seed, _pad_obs(seed)):
            rec.log_step(key, st)
        summary = {
            **info,
            "outcome": outcome,
            "steps": n,
            "return": 100.0 if outcome == "success" else -100.0,
            "copilot_return": 0.0,
            **(measured(cond, slot.episode) if measured else {}),
        }
        misfits = check_event({"type": Kind.EPISODE_END, "episode_key": key, **summary})
        if misfits:
            raise ValueError(f"synthetic episode_end: {'; '.join(str(m) for m in misfits)}")
        rec.end_episode(key, summary, {}, world)
        played += 1
    for kind, fields in events:
        _event(rec, Kind(kind), **fields)
    if stop_after is None:
        phase.go("survey", "last_episode_end")
        if survey is not None:
            answers = {}
            for cond, label in record.labels.items():
                for item, v in survey[cond].items():
                    answers[f"{label}.{item}"] = int(v)
            scale = {it.id: it.scale for it in protocol.survey_comparison}
            for k, v in (comparison or {}).items():
                answers[k] = scale[k] + 1 - int(v) if record.comparison_reversed else int(v)
            _write_survey(pdir, protocol, record, answers)
            _event(rec, Kind.SURVEY, answers=answers)
            phase.go("done", "submit_survey")
    if withdraw:
        _event(rec, Kind.WITHDRAWN, reason="asked to stop")
    rec.close()
    return record


def _event(rec, kind: Kind, **fields) -> None:
    """One event, in the log's vocabulary (``event_log``) or not at all: this writer makes up
    its participants, so it must not make up their format too."""
    misfits = check_event({"type": kind, **fields})
    if misfits:
        raise ValueError(f"synthetic {kind} event: {'; '.join(str(m) for m in misfits)}")
    rec.event(kind.value, **fields)


class _Phases:
    def __init__(self, rec):
        self.rec, self.prev = rec, None

    def go(self, phase: str, by: str) -> None:
        _event(self.rec, Kind.PHASE, phase=phase, prev=self.prev, by=by)
        self.prev = phase


def _scene(env_seed: int) -> dict:
    """The episode's scene as the session records it (``session/episode.py``)."""
    from study_server.lander.env import PAD_Y, AveLunarLander
    from study_server.server.game_loop import read_pose

    env = AveLunarLander(solo=False)
    env.reset(seed=int(env_seed))
    world = {
        "terrain": [[float(x), float(y)] for x, y in env.terrain],
        "flag_x": [float(env.helipad_x1), float(env.helipad_x2)],
        "pad_y": float(PAD_Y),
        "pad_chunk": int(env.pad_chunk),
        "start_pose": list(read_pose(env)),
    }
    env.close()
    return world


def _pad_obs(env_seed: int) -> float:
    """Observation index 8 of the episode with this env seed (as the real game records it)."""
    from study_server.evaluation.steps import terrain_for_seed
    from study_server.lander.env import W

    x1, x2 = terrain_for_seed(env_seed).flags
    return ((x1 + x2) / 2 - W / 2) / (W / 2)


def _falling_steps(n: int, seed: int, pad_obs: float = 0.0):
    from study_server.server.recorder import StepRecord

    rng = np.random.default_rng(seed)
    drift = rng.uniform(-0.01, 0.01)
    for i in range(n):
        obs = np.zeros(9)
        obs[0], obs[1], obs[4] = drift * i, 1.4 - 1.4 * i / max(n, 1), 0.01 * i
        obs[8] = pad_obs
        yield StepRecord(
            step=i,
            frame_seq=i,
            client_ms=float("nan"),
            obs=obs,
            keys=0,
            human_action=1,
            copilot_action=None,
            executed_action=1,
            reward=0.0,
            emp_bonus=None,
            copilot_reward=None,
            server_t=1.0e9 + i / 50,
        )


def _write_survey(pdir: Path, protocol: Protocol, record: ParticipantRecord, answers) -> None:
    # The same document a live Session writes.
    items = protocol.survey_items(record.labels, record.comparison_reversed)
    write_survey(pdir, protocol, record, answers, items)
