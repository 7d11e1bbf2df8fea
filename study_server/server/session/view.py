"""What the page shows of a session: the view model, built by a pure function of the state."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from study_server.server.plan import Slot
from study_server.server.progress import time_left_s
from study_server.server.protocol import SurveyItem
from study_server.server.session import texts
from study_server.server.session.phases import Phase


@dataclass(frozen=True)
class SessionView:
    """Everything the page shows; condition names never appear here (only neutral labels)."""

    participant_id: str
    phase: Phase
    block_index: int | None  # 0 = practice, 1, 2 = copilot blocks
    block_title: str | None
    copilot_label: str | None  # None = solo
    episode: int  # 1-based within the block: the next one (BREAK) or the current one (PLAYING)
    episodes_in_block: int
    last_outcome: str | None
    training: bool  # BREAK: the copilot's fine-tune runs (a start is ignored)
    can_start: bool  # BREAK: a start key starts the next episode now (else it is ignored)
    message: str  # the page's text; in BREAK and PLAYING only a notice (the page draws the rest)
    survey: tuple[SurveyItem, ...] = ()
    failed: bool = False  # the server failed this session: the page shows ``message`` alone
    break_id: int = 0  # BREAK: which break this is; the page reports it on screen with it
    break_shown: bool = False  # BREAK: the page reported this break on screen
    survey_answers: dict[str, int] = field(default_factory=dict)  # SURVEY: given so far
    last_outcome_block: str | None = None  # the block title of the episode ``last_outcome`` ended
    plan_episode: int = 0  # 1-based over the whole session: the next (BREAK) or current episode
    plan_episodes: int = 0  # episodes in the whole session
    time_left_s: float | None = None  # BREAK: roughly how long the episodes left take (s)
    questions_left: int = 0  # BREAK: the survey's items, still to come after those episodes
    break_left_s: float | None = None  # BREAK: seconds until max_break_s ends it as abandoned
    max_break_s: float | None = None  # BREAK: the protocol's limit (the page warns before it)
    loading: bool = False  # BREAK: the next episode's copilot is loading (a start is ignored)


@dataclass(frozen=True)
class Terrain:
    """Ground polyline (m), the two flags' x (m) and the pad height (m) of one episode."""

    episode_key: str
    polyline: tuple[tuple[float, float], ...]
    flag_x: tuple[float, float]
    pad_y: float


def session_view(
    *,
    participant_id: str,
    phase: Phase,
    plan: Sequence[Slot],
    pos: int,
    n_blocks: int,
    protocol_texts: Mapping[str, str],
    pause_s: float,
    survey_items: tuple[SurveyItem, ...],
    draft: Mapping[str, int],
    outcomes: Sequence[tuple[int, str | None, str]],
    end_times: Sequence[float],
    last_outcome: str | None,
    training: bool,
    ready: bool,
    loading: bool = False,
    fault_text: str | None,
    break_id: int,
    shown: bool,
    restart_reason: str | None,
    finetune_failed: bool,
    break_left_s: float | None = None,
    max_break_s: float | None = None,
) -> SessionView:
    """The view of a session in ``phase`` at plan index ``pos`` (the next episode in BREAK, the
    current one in PLAYING). ``fault_text``: the server failed it (None: it did not)."""
    game = phase in (Phase.BREAK, Phase.PLAYING)
    slot = plan[pos] if game and pos < len(plan) else None
    survey = phase == Phase.SURVEY
    last_block = outcomes[-1][0] if outcomes else None
    left = None
    if phase == Phase.BREAK:
        left = time_left_s(end_times, plan[pos:], pause_s)
    return SessionView(
        participant_id=participant_id,
        phase=phase,
        block_index=slot.block if slot else None,
        block_title=texts.block_title(slot.block, n_blocks) if slot else None,
        copilot_label=slot.label if slot else None,
        episode=slot.episode if slot else 0,
        episodes_in_block=slot.episodes if slot else 0,
        last_outcome=last_outcome,
        training=training and phase == Phase.BREAK,
        can_start=phase == Phase.BREAK
        and ready
        and not training
        and not loading
        and fault_text is None,
        message=texts.message(
            phase,
            protocol_texts,
            survey_items,
            fault_text=fault_text,
            restart_reason=restart_reason,
            finetune_failed=finetune_failed,
        ),  # fmt: skip
        survey=survey_items if survey else (),
        failed=fault_text is not None,
        break_id=break_id if phase == Phase.BREAK else 0,
        break_shown=phase == Phase.BREAK and shown,
        survey_answers=dict(draft) if survey else {},
        last_outcome_block=(
            texts.block_title(last_block, n_blocks) if last_block is not None else None
        ),
        plan_episode=slot.index + 1 if slot else 0,
        plan_episodes=len(plan),
        time_left_s=left,
        questions_left=len(survey_items) if left is not None else 0,
        break_left_s=break_left_s if phase == Phase.BREAK else None,
        max_break_s=max_break_s if phase == Phase.BREAK else None,
        loading=loading and phase == Phase.BREAK,
    )
