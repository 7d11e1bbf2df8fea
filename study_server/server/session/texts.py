"""Every sentence the session shows a participant, and which one the page shows when.

Condition names never appear here (only neutral labels); nor does anything the server failed
at beyond "something went wrong". The protocol's own texts (consent, instructions, debrief)
come from its files; ``message`` picks between those and the ones below.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from study_server.server.protocol import SurveyItem
from study_server.server.session.phases import Phase

SCREENED_OUT_TEXT = (
    "**Thank you for your interest.** This study needs a computer with a physical keyboard, a "
    "large enough browser window and a smooth connection, and this device does not meet all of "
    "them, so the study cannot go on here. Nothing more is recorded; you may close this page."
)
WITHDRAWN_TEXT = "**This session has ended.** Thank you for your time; you may close this page."
# What a participant reads when the server failed them: never a condition name, never a trace.
FAULT_TEXT = (
    "**Something went wrong on our side.** What you did so far is saved. Please tell the "
    "experimenter; you can close this page."
)
# The disk refused a write (full?): nothing more can be recorded, so nothing more is played
# until it takes writes again (registry.py: the session is then built again from its log).
RECORDING_FAILED_TEXT = (
    "**The study cannot record right now.** What you did so far is saved. Please tell the "
    "experimenter; this page goes on by itself as soon as the study can record again."
)
# Over the page while its connection is lost (web_assets/page.js): its serving process
# restarting (serving/restarts.py) or the network; the page resumes where it was once back.
CONNECTION_LOST_TEXT = (
    "The connection to the study was lost; reconnecting. Your place is kept: please keep this "
    "page open, it goes on by itself where you were."
)
FINETUNE_FAILED_TEXT = "The copilot could not learn from your last episode; it flies on as before."
ABANDONED_TEXT = (
    "**This session has ended** because it was left idle for too long. What you did so far is "
    "saved. Please contact the experimenter; you can close this page."
)
TIMED_OUT_TEXT = (
    "**This session has ended** because the study's maximum time has passed. What you did so "
    "far is saved. Please contact the experimenter; you can close this page."
)
# The done page, reached as the survey is submitted, shows the protocol's debrief (this only
# when it has none): nothing more is asked of the participant (issue 27: a "Finish" button after
# the debrief lost those who closed the page there).
DONE_TEXT = "**Thank you!** Your answers are saved: the study is complete; you may close this page."

# Abort reason (``aborts.REASONS``) -> how the break page says it.
ABORT_WHY = {
    "detached": "the page was closed or lost its connection",
    "reloaded": "the page was reloaded",
    "taken_over": "the study was opened in another window",
    "hidden": "the page was hidden",
    "blurred": "another window came to the front",
    "too_many_messages": (
        "your browser sent more messages than the server accepts, so it closed the connection; "
        "a browser extension or a key held down by something else can do this"
    ),
    "message_too_big": "your browser sent a message larger than the server accepts",
    "closed": "the server stopped",
    "server_restart": "the server restarted",
    "recording_failed": "the study could not record it",
}


def restart_text(reason: str) -> str:
    """The break page's notice after an aborted attempt."""
    why = ABORT_WHY.get(reason, "it was interrupted")
    return (
        f"Your last episode was interrupted ({why}), so it does not count: it will be played "
        "again from the start."
    )


def survey_prompt(items: Sequence[SurveyItem]) -> str:
    first = items[0]
    lo, hi = first.anchors
    return f"Please answer every question (1 = {lo}, {first.scale} = {hi})."


def block_title(block: int, n_blocks: int) -> str:
    """What the page calls a block: the practice, then the copilot blocks by position."""
    if block == 0:
        return "Practice"
    return f"Block {block} of {n_blocks}"


def message(
    phase: Phase,
    protocol_texts: Mapping[str, str],
    survey_items: Sequence[SurveyItem],
    *,
    fault_text: str | None = None,
    restart_reason: str | None = None,
    finetune_failed: bool = False,
) -> str:
    """The page's text in ``phase``; in BREAK and PLAYING only a notice (the page draws the
    rest). ``fault_text``: the server failed this session, and this is all the page says."""
    if fault_text is not None:
        return fault_text
    if phase == Phase.CONSENT:
        return protocol_texts.get("consent", "")
    if phase == Phase.INSTRUCTIONS:
        return protocol_texts.get("instructions", "")
    if phase == Phase.SURVEY:
        return survey_prompt(survey_items)
    if phase == Phase.DONE:
        return protocol_texts.get("debrief") or DONE_TEXT
    if phase == Phase.WITHDRAWN:
        return WITHDRAWN_TEXT
    if phase == Phase.ABANDONED:
        return ABANDONED_TEXT
    if phase == Phase.TIMED_OUT:
        return TIMED_OUT_TEXT
    if phase == Phase.SCREENED_OUT:
        return SCREENED_OUT_TEXT
    if phase == Phase.BREAK and restart_reason is not None:
        return restart_text(restart_reason)
    if phase == Phase.BREAK and finetune_failed:
        return FINETUNE_FAILED_TEXT
    return ""
