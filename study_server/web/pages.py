"""The participant's GUI, one page per phase, built on ``client.gui`` from a ``SessionView``.

Every page but the game is a viser modal (centred, and the page cannot close it: only the server
removes it); the HUD (block, copilot label, episode k of n) lives in the control panel. Pages
never decide anything: they show what the session's view says and forward the participant's
clicks to a ``Controller``. All methods run on the client's worker thread (see ``app.py``);
viser's button callbacks only ``post`` work there, so GUI changes never race.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol

import viser

from study_server.server.protocol import SurveyItem
from study_server.server.session import ABANDONED_TEXT, WITHDRAWN_TEXT

OUTCOME_TEXT = {
    "success": "Landed",
    "crash": "Crashed",
    "off_screen": "Flew off screen",
    "timeout": "Out of time",
    "asleep_off_pad": "Came to rest off the pad",
}
KEY_HELP = (
    "| key | engine |\n|---|---|\n| **Up arrow** | main engine |\n"
    "| **Left arrow** | side engine: push left |\n| **Right arrow** | side engine: push right |"
)


def outcome_text(outcome: str | None) -> str:
    return OUTCOME_TEXT.get(outcome or "", outcome or "")


class Controller(Protocol):
    """What the pages can ask for; every call comes from the client's worker thread."""

    def accept_consent(self) -> None: ...
    def finish_instructions(self) -> None: ...
    def submit_survey(self, answers: dict[str, int]) -> str | None: ...  # error text or None
    def finish_debrief(self) -> None: ...
    def submit_code(self, code: str) -> str | None: ...  # error text or None


def hud_text(view: Any) -> str:
    """Block title, copilot label (never the condition) and episode k of n."""
    if view.block_title is None:
        return "**Lunar Lander**"
    copilot = f"copilot **{view.copilot_label}**" if view.copilot_label else "flying alone"
    return (
        f"**{view.block_title}** &middot; {copilot}  \n"
        f"Episode {view.episode} of {view.episodes_in_block}"
    )


def break_status(view: Any) -> str:
    if view.training:
        return "_Training the copilot... the next episode can start in a moment._"
    if view.can_start:
        return "### Press Space to start\n\n(an arrow key starts it, too)"
    return "_Get ready..._"


def missing_items(items: Sequence[SurveyItem], answers: dict[str, int]) -> str:
    """The unanswered items by their number on the page, e.g. "4, 9 and 16"; with only a few
    missing, each with the start of its text (per-copilot items repeat, so with its copilot)."""
    missing = [(n, it) for n, it in enumerate(items, 1) if it.id not in answers]
    if len(missing) > 3:
        nums = [str(n) for n, _ in missing]
        return ", ".join(nums[:-1]) + " and " + nums[-1]
    out = []
    for n, it in missing:
        short = it.text if len(it.text) <= 48 else it.text[:45].rstrip() + "..."
        out.append(f"{n} ({f'copilot {it.about}: ' if it.about else ''}{short})")
    return ", ".join(out)


class Pages:
    """The GUI of one client. ``post(fn)`` runs ``fn`` on the client's worker thread."""

    def __init__(
        self,
        client: viser.ClientHandle,
        controller: Controller,
        post: Callable[[Callable[[], None]], None],
    ):
        self.client = client
        self.controller = controller
        self.post = post
        self.gui = client.gui
        self.gui.set_panel_label("Lunar Lander")
        self.hud = self.gui.add_markdown("**Lunar Lander**")
        self.page: str | None = None  # what is on screen: a phase name, "code", "elsewhere", ...
        self._modal: Any = None
        self._handles: list[Any] = []
        self._status: Any = None  # the break screen's status line, updated in place
        self._error: Any = None
        self._answers: dict[str, int] = {}
        self._survey: tuple[SurveyItem, ...] = ()
        self._key: tuple = ()

    # ---- plumbing ----
    def _clear(self) -> None:
        for h in reversed(self._handles):
            h.remove()
        self._handles.clear()
        if self._modal is not None:
            self._modal.close()
            self._modal = None
        self._status = self._error = None

    def _open(self, page: str, title: str) -> None:
        self._clear()
        self.page = page
        self._modal = self.gui.add_modal(title)

    def _md(self, text: str) -> Any:
        with self._modal:
            h = self.gui.add_markdown(text)
        self._handles.append(h)
        return h

    def _button(self, label: str, fn: Callable[[], None], color: str | None = "blue") -> Any:
        with self._modal:
            h = self.gui.add_button(label, color=color)
        # Plain callbacks run on viser's thread pool in any order: only hand over to the worker.
        h.on_click(lambda _: self.post(fn))
        self._handles.append(h)
        return h

    # ---- pages without a session ----
    def show_connecting(self) -> None:
        self._open("connecting", "Lunar Lander study")
        self._md("Connecting...")

    def show_code_entry(self, token: str, error: str | None = None) -> None:
        """No participant for this browser: say why, and offer a box to type the code."""
        self._open("code", "Participant code needed")
        if token:
            self._md(
                "**This link is not recognised.** Please check that you opened the whole link "
                "you were given, or type your participant code below. If it still does not "
                "work, contact the experimenter."
            )
        else:
            self._md(
                "**Welcome.** This page needs the personal link you were given. You can also "
                "type your participant code below."
            )
        with self._modal:
            box = self.gui.add_text("Code", "")
        self._handles.append(box)
        self._error = self._md(f"**{error}**" if error else "")

        def submit() -> None:
            err = self.controller.submit_code(box.value.strip())
            if err is not None and self.page == "code":
                self._error.content = f"**{err}**"

        self._button("Continue", submit)
        self.client.flush()

    def show_withdrawn(self) -> None:
        self._notice("withdrawn", "Session ended", WITHDRAWN_TEXT)

    def show_abandoned(self) -> None:
        self._notice("abandoned", "Session ended", ABANDONED_TEXT)

    def show_unavailable(self) -> None:
        self._notice(
            "unavailable",
            "Session unavailable",
            "**Your session cannot be opened right now.** Please contact the experimenter; "
            "nothing you have done so far is lost.",
        )

    def show_refused(self) -> None:
        self._notice(
            "refused",
            "Session unavailable",
            "**Your session cannot be continued right now.** Part of its record is missing, and "
            "to keep everything you have done so far safe, nothing more is recorded until the "
            "experimenter has looked into it. Please contact the experimenter.",
        )

    def show_elsewhere(self) -> None:
        self._notice(
            "elsewhere",
            "Opened in another window",
            "Your session continues in another browser window or tab. Please use that one and "
            "close this one.",
        )

    def _notice(self, page: str, title: str, text: str) -> None:
        """A page that only says something: no session is attached to this browser."""
        self._open(page, title)
        self._md(text)
        self.hud.content = "**Lunar Lander**"
        self.client.flush()

    # ---- session pages ----
    def show(self, view: Any) -> None:
        """Bring the GUI to ``view``: rebuild on a new page, otherwise update in place."""
        self.hud.content = hud_text(view)
        phase = str(view.phase)
        key = (phase, view.block_index, view.episode, view.last_outcome, view.message)
        if view.failed:
            if self.page != "failed":
                self._notice("failed", "Sorry", view.message)
            return
        if phase == "playing":
            if self.page != "playing":
                self._clear()
                self.page = "playing"
        elif phase != self.page or (phase == "break" and key != self._key):
            build = getattr(self, f"_build_{phase}", None)
            if build is None:
                self._open(phase, "Lunar Lander study")
                self._md(view.message)
            else:
                build(view)
        if phase == "break" and self._status is not None:
            self._status.content = break_status(view)
        self._key = key
        self.client.flush()

    def _build_consent(self, view: Any) -> None:
        self._open("consent", "Consent")
        self._md(view.message)
        self._button("I agree", self.controller.accept_consent)

    def _build_instructions(self, view: Any) -> None:
        self._open("instructions", "How to play")
        self._md(view.message)
        if "arrow" not in view.message.lower():
            self._md(KEY_HELP)
        self._button("Start practice", self.controller.finish_instructions)

    def _build_break(self, view: Any) -> None:
        self._open("break", view.block_title or "Break")
        if view.last_outcome:
            self._md(f"## {outcome_text(view.last_outcome)}")
        who = f"with copilot **{view.copilot_label}**" if view.copilot_label else "on your own"
        self._md(f"Next: episode {view.episode} of {view.episodes_in_block}, {who}.")
        if view.episode == 1 and view.copilot_label:
            self._md(f"A new block starts: you now fly with copilot **{view.copilot_label}**.")
        if view.message:  # a notice from the session (e.g. a fine-tune that failed)
            self._md(f"_{view.message}_")
        # Built from the view's fields, not its message: the key to press is this page's business.
        self._status = self._md(break_status(view))

    def _build_survey(self, view: Any) -> None:
        self._open("survey", "Questionnaire")
        self._survey = tuple(view.survey)
        self._answers = {}
        self._md(view.message)  # the session words it from the protocol's scale and anchors
        about = None
        for n, item in enumerate(self._survey, 1):
            if item.about and item.about != about:
                self._md(f"### Copilot {item.about}")
            elif not item.about and about:
                self._md("### Comparing the copilots")
            about = item.about
            self._md(f"**{n}.** {item.text}")
            with self._modal:
                group = self.gui.add_button_group(
                    "answer: -", [str(v) for v in range(1, item.scale + 1)]
                )
            self._handles.append(group)
            group.on_click(self._answer_callback(item.id, group))
        self._error = self._md("")
        self._button("Submit answers", self._submit_survey)

    def _answer_callback(self, item_id: str, group: Any) -> Callable[[Any], Any]:
        # async: viser runs it on its event loop in click order, so the value read is this
        # click's; the GUI change itself goes to the worker.
        async def on_click(event: Any) -> None:
            value = int(event.target.value)
            self.post(lambda: self._set_answer(item_id, group, value))

        return on_click

    def _set_answer(self, item_id: str, group: Any, value: int) -> None:
        if self.page != "survey":
            return
        self._answers[item_id] = value
        group.label = f"answer: {value}"
        self.client.flush()

    def _submit_survey(self) -> None:
        missing = missing_items(self._survey, self._answers)
        if missing:
            self._error.content = f"**Please answer every question.** Still unanswered: {missing}."
            self.client.flush()
            return
        err = self.controller.submit_survey(dict(self._answers))
        if err is not None and self.page == "survey":
            self._error.content = f"**{err}**"
            self.client.flush()

    def _build_debrief(self, view: Any) -> None:
        self._open("debrief", "Thank you")
        self._md(view.message)
        self._button("Finish", self.controller.finish_debrief)

    def _build_done(self, view: Any) -> None:
        self._open("done", "Thank you")
        self._md(view.message or "You have finished the study. You can close this tab now.")

    def remove(self) -> None:
        self._clear()
        self.hud.remove()
