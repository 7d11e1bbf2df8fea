"""``study-server replay P003 [--episode 7] [--png | --web]``: look at one recorded session.

Without ``--png`` it opens the recording in the rerun viewer (the recording embeds the
recorder's default blueprint): the whole ``session.rrd``, or with ``--episode`` that episode's
own ``rrd/<key>.rrd``. When no viewer can be started (no ``rerun`` executable, no display, the
spawn fails) it prints the exact command to run on a machine that has one.

``--web`` serves the same recording over rerun's web viewer with the stored layout active
(``web_replay.py``), for an analyst's browser on another machine, and prints its URL.

``--png`` draws a filmstrip of the episode headless (matplotlib Agg) from the per-step data in
the recording: lander and legs at each snapshot up to the pose after the last step, on the
recorded terrain (for older recordings without it: rebuilt from the episode's env seed, and
only the body, up to the last step's start).
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from study_server.evaluation import figures, web_replay
from study_server.evaluation.load import Episode, episodes_from_events, read_record_and_events
from study_server.evaluation.steps import StepsError, episode_steps, episode_terrain
from study_server.event_log import Kind
from study_server.paths import DATA, REPORTS
from study_server.server.storage import PID_RE, ParticipantRecord, participant_status

SPAWN_GRACE_S = 3.0  # a viewer that dies within this long (no GPU, no display) did not open


@dataclass
class SessionFiles:
    """A participant's record and finished episodes, complete or not (for ``replay``)."""

    pid: str
    dir: Path
    record: ParticipantRecord
    status: str
    events: list[dict]
    episodes: list[Episode]  # play order


def load_session(pdir: Path) -> SessionFiles:
    """Read one participant folder without the completeness checks of the analysis.

    Raises ``ValueError`` with the reason when the record or the event log cannot be read.
    """
    record, events = read_record_and_events(pdir)
    episodes = episodes_from_events(pdir.name, events, record)
    # Play order = order of the episode_end events (the rrd's `episode` timeline).
    order = {
        e.get("episode_key"): i for i, e in enumerate(events) if e.get("type") == Kind.EPISODE_END
    }
    episodes.sort(key=lambda ep: order.get(ep.key, len(order)))
    status = participant_status(pdir, events)
    return SessionFiles(pdir.name, pdir, record, status, events, episodes)


@dataclass
class ReplayConfig:
    """Open a participant's recording in the rerun viewer, or draw an episode as a PNG."""

    participant: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="PARTICIPANT")]
    """Participant id, e.g. P003."""
    episode: str | None = None
    """Episode: its number in play order (1 = first practice episode; see --list) or its key
    (e.g. b1e07a1). Default: the whole session."""
    data: Path = DATA
    """Folder holding all participants' data."""
    png: bool = False
    """Write a filmstrip image of the episode instead of opening a viewer (works headless)."""
    out: Path | None = None
    """Where --png writes (default: reports/replay/<participant>_<key>.png)."""
    frames: int = 7
    """Snapshots in the filmstrip (plus one panel with the whole path)."""
    list: bool = False
    """Only list the participant's episodes with their numbers."""
    spawn: bool = True
    """Try to start the viewer (--no-spawn: only print the command)."""
    web: bool = False
    """Serve the recording over rerun's web viewer (until Ctrl-C) and print its URL, instead of
    starting a viewer here."""
    host: str = "127.0.0.1"
    """With --web: the address of this machine that the analyst's browser uses (a name or an IP;
    the recording's server listens on it; 0.0.0.0: on every interface)."""
    port: int = web_replay.WEB_PORT
    """With --web: the web viewer's port (rerun serves its page there on every interface)."""
    grpc_port: int = web_replay.GRPC_PORT
    """With --web: the port of the server that holds the recording (the browser connects to it
    too)."""

    def run(self) -> int:
        if not PID_RE.fullmatch(self.participant):  # an id, never a path (../elsewhere/P777)
            raise SystemExit(f"error: not a participant id: {self.participant!r} (e.g. P003)")
        pdir = self.data / self.participant
        if not pdir.is_dir():
            raise SystemExit(f"error: no participant folder {pdir}")
        try:
            session = load_session(pdir)
        except ValueError as e:
            raise SystemExit(f"error: {e}") from None
        if self.list:
            print(episode_list(session))
            return 0
        ep = pick_episode(session, self.episode) if self.episode is not None else None
        if self.png:
            if ep is None:
                raise SystemExit("error: --png needs --episode\n" + episode_list(session))
            out = self.out or (REPORTS / "replay") / f"{session.pid}_{ep.key}.png"
            write_filmstrip(session, ep, out, self.frames)
            print(out)
            return 0
        if self.web:
            rrd = recording_path(session, ep)
            if not rrd.is_file():
                raise SystemExit(f"error: {rrd} does not exist (no finished episode recorded yet?)")
            return web_replay.run(rrd, self.host, self.port, self.grpc_port)
        return open_viewer(session, ep, self.spawn)


def episode_list(s: SessionFiles) -> str:
    lines = [f"{s.pid} ({s.status}): {len(s.episodes)} finished episodes"]
    for i, e in enumerate(s.episodes, 1):
        cond = e.condition + (f" [{e.label}]" if e.label else "")
        lines.append(
            f"  {i:3d}  {e.key}  block {e.block} episode {e.episode:2d}  {cond:<14} "
            f"{e.outcome:<15} {e.steps} steps"
        )
    return "\n".join(lines)


def pick_episode(s: SessionFiles, which: str) -> Episode:
    if which.isdigit():
        n = int(which)
        if 1 <= n <= len(s.episodes):
            return s.episodes[n - 1]
    else:
        for e in s.episodes:
            if e.key == which:
                return e
    raise SystemExit(f"error: no episode {which!r}\n" + episode_list(s))


def _episode_rrd(s: SessionFiles, ep: Episode) -> Path:
    """The episode's own recording if present (written before its episode_end), else session."""
    end = next(
        (
            e
            for e in s.events
            if e.get("type") == Kind.EPISODE_END and e.get("episode_key") == ep.key
        ),
        {},
    )
    own = s.dir / end["rrd"] if end.get("rrd") else None
    return own if own is not None and own.is_file() else s.dir / "session.rrd"


def write_filmstrip(s: SessionFiles, ep: Episode, out: Path, frames: int) -> Path:
    src = _episode_rrd(s, ep)
    try:
        st = episode_steps(src, ep.key)
    except StepsError as e:
        raise SystemExit(f"error: {e}") from None
    terrain, source = episode_terrain(st, ep.seed)
    actions = {"human_action": st.human_action, "executed_action": st.executed_action}
    path = figures.path_from_steps(ep.key, ep.outcome, st, terrain, actions)
    cond = ep.condition + (f" (copilot {ep.label})" if ep.label else "")
    title = (
        f"{s.pid} episode {s.episodes.index(ep) + 1} ({ep.key}): block {ep.block} {cond}, "
        f"{ep.outcome} after {ep.steps} steps"
    )
    if source != "recorded":  # an older recording: say what the picture is made of
        title += f" [terrain: {source}]"
    return figures.filmstrip(path, frames, title, out)


def recording_path(s: SessionFiles, ep: Episode | None) -> Path:
    """The episode's recording, or without one the whole session's."""
    return _episode_rrd(s, ep) if ep is not None else s.dir / "session.rrd"


def viewer_command(s: SessionFiles, ep: Episode | None) -> list[str]:
    rrd = recording_path(s, ep)
    # Every recording embeds the recorder's default blueprint; a saved .rbl beside the data (a
    # layout someone tuned in the viewer) is passed as well when there is one.
    rbl = sorted(s.dir.glob("*.rbl"))
    return ["rerun", str(rrd), *(str(b) for b in rbl[:1])]


def _rerun_executable() -> str | None:
    # The venv's own `rerun` (rerun-sdk's CLI) first: it matches the SDK that wrote the file.
    beside = Path(sys.executable).with_name("rerun")
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    return shutil.which("rerun")


def has_display() -> bool:
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True  # macOS / Windows always have a window system


def open_viewer(s: SessionFiles, ep: Episode | None, spawn: bool) -> int:
    cmd = viewer_command(s, ep)
    if not Path(cmd[1]).is_file():
        raise SystemExit(f"error: {cmd[1]} does not exist (no finished episode recorded yet?)")
    exe = _rerun_executable()
    why = None
    if not spawn:
        why = "--no-spawn"
    elif exe is None:
        why = "no `rerun` executable found (pip install rerun-sdk)"
    elif not has_display():
        why = "no display (DISPLAY / WAYLAND_DISPLAY unset)"
    else:
        try:
            proc = subprocess.Popen(
                [exe, *cmd[1:]], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
            )
        except OSError as e:
            why = f"starting the viewer failed: {e}"
        else:
            deadline = time.monotonic() + SPAWN_GRACE_S
            while time.monotonic() < deadline and proc.poll() is None:
                time.sleep(0.1)
            if proc.poll() is None:
                print(f"opened {cmd[1]} in the rerun viewer (pid {proc.pid})")
                return 0
            err = (proc.stderr.read() or b"").decode(errors="replace").strip().splitlines()
            why = f"the viewer exited with code {proc.returncode}" + (f": {err[-1]}" if err else "")
    print(f"Not opening a viewer: {why}. Run this where a display is available:")
    print("  " + shlex.join(cmd))
    return 0
