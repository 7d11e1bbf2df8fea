"""The report's figures (PNG, ``figures.py`` draws them) from a loaded ``Dataset``: which
participant's trajectories are shown, and each episode's path from its recording."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from study_server.evaluation import figures, survey_tables, tables
from study_server.evaluation.load import PRACTICE, Dataset, Participant
from study_server.evaluation.steps import episode_steps, episode_terrain

if TYPE_CHECKING:  # report.py imports this module
    from study_server.evaluation.report import AnalyzeConfig


def condition_names(roles: tables.Roles, ds: Dataset) -> dict[str, str]:
    return {
        PRACTICE: "practice (solo)",
        roles.treatment: roles.treatment,
        roles.baseline: roles.baseline,
    }


def draw_figures(ds: Dataset, roles: tables.Roles, cfg: AnalyzeConfig, fdir: Path) -> list[Path]:
    names = condition_names(roles, ds)
    conds = [PRACTICE, *roles.conditions]
    out = []
    rates = {
        p.pid: {c: v for c in conds if (v := tables.success_pct(p, c)) is not None}
        for p in ds.included
    }
    out.append(figures.success_by_condition(rates, conds, names, fdir / "success_by_condition.png"))
    succ = {
        c: {p.pid: [e.success for e in tables.block_episodes(p, c)] for p in ds.included}
        for c in conds
    }
    out.append(
        figures.learning_curves(succ, conds, names, fdir / "learning_curves.png", cfg.window)
    )
    proto = ds.protocol
    items = [(it.id, it.text) for it in proto.survey_per_copilot]
    comp = [(it.id, it.text) for it in proto.survey_comparison]
    out.append(
        figures.survey_answers(
            items,
            survey_tables.survey_by_condition(ds),
            list(roles.conditions),
            names,
            comp,
            survey_tables.comparison_answers(ds, roles),
            fdir / "survey.png",
            scale=proto.survey_per_copilot[0].scale if items else 7,
        )
    )
    who = trajectory_participant(ds, cfg.trajectory_participant)
    if who is not None and not cfg.skip_rrd_check:
        rows = []
        for c in conds:
            eps = tables.block_episodes(who, c)
            picks = spread(len(eps), cfg.trajectory_episodes)
            label = names[c] + (f" ({eps[0].label})" if eps and eps[0].label else "")
            rows.append((label, [episode_path(who, eps[i]) for i in picks]))
        out.append(
            figures.trajectories(
                rows,
                f"{who.pid}: episodes per condition (frames along the path; colour = time)",
                fdir / f"trajectories_{who.pid}.png",
            )
        )
    return out


def trajectory_participant(ds: Dataset, pid: str | None) -> Participant | None:
    if not ds.included:
        return None
    if pid is None:
        return ds.included[0]
    for p in ds.included:
        if p.pid == pid:
            return p
    raise SystemExit(f"error: --trajectory-participant {pid} is not an included participant")


def spread(n: int, k: int) -> list[int]:
    """``k`` indices spread evenly over ``range(n)``, first and last included."""
    if n <= k:
        return list(range(n))
    return sorted({int(round(v)) for v in np.linspace(0, n - 1, k)})


def episode_path(p: Participant, ep) -> figures.Path2D:
    """One recorded episode as a drawable path (legs, final pose) on its recorded terrain.

    Recordings made before terrain and poses were recorded get the terrain rebuilt from the env
    seed (``steps.episode_terrain``; none when its pad disagrees) and a body-only path.
    """
    st = episode_steps(p.rrd_for(ep.key), ep.key)
    terrain, _ = episode_terrain(st, ep.seed)
    title = f"ep {ep.episode}: {ep.outcome} ({ep.steps} steps)"
    return figures.path_from_steps(title, ep.outcome, st, terrain)
