"""Why an episode is aborted: the reasons an ``episode_aborted`` event records, and what the
break page says about each (docs/data-format.md defines them for the analyst).

An aborted attempt is replayed with the same seed as attempt + 1; it feeds no copilot and
counts in no outcome. The page's reasons are the participant's doing (or their browser's);
the server's are not, and the analysis counts only the former against a participant.
"""

from __future__ import annotations

# reason -> how the break page says it ("Your last episode was interrupted (...)").
PAGE_REASONS = {
    "detached": "the page was closed or lost its connection",
    "reloaded": "the page was reloaded",
    "taken_over": "the study was opened in another window",
    "hidden": "the page was hidden",
    "blurred": "another window came to the front",
}
SERVER_REASONS = {
    "closed": "the server stopped",
    "server_restart": "the server restarted",
}
REASONS = {**PAGE_REASONS, **SERVER_REASONS}


def restart_text(reason: str) -> str:
    """The break page's notice after an aborted attempt."""
    why = REASONS.get(reason, "it was interrupted")
    return (
        f"Your last episode was interrupted ({why}), so it does not count: it will be played "
        "again from the start."
    )
