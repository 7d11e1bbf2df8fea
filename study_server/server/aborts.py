"""Why an episode is aborted: the reasons an ``episode_aborted`` event records
(docs/data-format.md defines them for the analyst; ``session.texts.ABORT_WHY`` says each to the
participant).

An aborted attempt is replayed with the same seed as attempt + 1; it feeds no copilot and
counts in no outcome. The page's reasons are the participant's doing (or their browser's);
the server's are not, and the analysis counts only the former against a participant.
"""

from __future__ import annotations

PAGE_REASONS = (
    "detached", "reloaded", "taken_over", "hidden", "blurred",
    # The gate closed the page's connection: over serve --max-messages-per-s, --max-message-kb.
    "too_many_messages", "message_too_big",
)  # fmt: skip
SERVER_REASONS = ("closed", "server_restart", "recording_failed")
REASONS = (*PAGE_REASONS, *SERVER_REASONS)

# How telling a page's reason is: a later, higher one replaces an earlier one (a page being
# closed is hidden and blurred a moment before it goes; see ``Session.abort_episode``).
ABORT_RANK = {"blurred": 0, "hidden": 1, "detached": 2, "reloaded": 2, "taken_over": 2}


def abort_rank(reason: str) -> int:
    return ABORT_RANK.get(reason, 2)
