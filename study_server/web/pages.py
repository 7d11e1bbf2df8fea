"""The participant's GUI, one page per phase, built on ``client.gui`` from a ``SessionView``.

Every page but the game is a viser modal (centred, and the page cannot close it: only the server
removes it); the HUD (block, copilot label, episode k of n, the participant ID) lives in the
control panel, docked beside the play area (``app.py``). Pages never decide anything: they show
what the session's view says and forward the participant's clicks to a ``Controller``. All
methods run on the client's worker thread (see ``client.py``); viser's callbacks only ``post`` work
there, so GUI changes never race.

The survey's scales are rows of buttons drawn as HTML (viser has no row of buttons that shows a
choice): a click sends the answer through a hidden text input, as the key bridge does, and the
row is redrawn with the answer highlighted once the session has recorded it, so what is
highlighted is what is saved.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any, Protocol

import viser

from study_server.server.protocol import SurveyItem
from study_server.web import break_warning
from study_server.web.device_pages import DevicePages, screened_out_text
from study_server.web.keys import run_js
from study_server.web.notice_pages import NoticePages
from study_server.web.survey_scale import likert_html, missing_items
from study_server.web.viser_internals import gui_uuid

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


GAME_PAGES = ("break", "playing")  # the pages where the arrow keys and Space fly (keys.js)


def outcome_text(outcome: str | None) -> str:
    return OUTCOME_TEXT.get(outcome or "", outcome or "")


def id_line(participant_id: str) -> str:
    return (
        f"Your participant ID is **{participant_id}**. Please quote it if you contact the "
        "experimenter; it is also shown in the panel on the right."
    )


def time_left_text(seconds: float, questions: int = 0) -> str:
    """ "about 25 minutes of play left, then 16 short questions": rough on purpose (rounded to 5
    minutes above 10); the questions are counted, not timed (study_server/server/progress.py)."""
    minutes = seconds / 60
    if minutes < 0.75:
        play = "under a minute of play left"
    elif minutes < 1.5:
        play = "about a minute of play left"
    elif minutes < 10:
        play = f"about {round(minutes)} minutes of play left"
    else:
        play = f"about {5 * round(minutes / 5)} minutes of play left"
    if questions:
        return f"{play}, then {questions} short question{'s' if questions != 1 else ''}"
    return play


class Controller(Protocol):
    """What the pages can ask for; every call comes from the client's worker thread."""

    def accept_consent(self) -> None: ...
    def finish_instructions(self) -> None: ...
    def answer_survey(self, item_id: str, value: int) -> str | None: ...  # error text or None
    def submit_survey(self, answers: dict[str, int]) -> str | None: ...  # error text or None
    def return_to_platform(self) -> None: ...  # the done page's button
    def submit_code(self, code: str) -> str | None: ...  # error text or None
    def start_device_check(self) -> None: ...
    def no_keyboard(self) -> None: ...


def hud_text(view: Any) -> str:
    """Block title, copilot label (never the condition), episode k of n (in the block and in
    all) and the participant ID."""
    who = f"Participant ID: {view.participant_id}"
    if view.block_title is None:
        return f"**Lunar Lander**  \n{who}"
    copilot = f"copilot **{view.copilot_label}**" if view.copilot_label else "flying alone"
    overall = f" &middot; {view.plan_episode} of {view.plan_episodes} in all"
    return (
        f"**{view.block_title}** &middot; {copilot}  \n"
        f"Episode {view.episode} of {view.episodes_in_block}"
        f"{overall if view.plan_episodes else ''}  \n{who}"
    )


def break_status(view: Any) -> str:
    """The break's status line: "Press Space" only while a start key starts the episode
    (``can_start``); otherwise what it waits for."""
    if view.training:
        return "_Training the copilot... the next episode can start in a moment._"
    if view.loading:
        who = f"Copilot **{view.copilot_label}**" if view.copilot_label else "The copilot"
        return (
            f"_{who} is getting ready; this can take a minute or two. The next episode can "
            "start once it is (keys are ignored until then)._"
        )
    if view.can_start:
        return "### Press Space to start\n\n(an arrow key starts it, too)"
    return "_Get ready..._"


class Pages(NoticePages):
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
        self._rows: dict[str, Any] = {}  # survey item id -> its scale's HTML handle
        self._key: tuple = ()
        self._told_page: str | None = None  # what keys.js was last told is on screen
        # The recruiting platform's code for a terminal page ("done", "withdrawn", ...), as
        # Markdown ("" = none): set by the app from the protocol's [recruitment] table.
        self.code_text: Callable[[str], str] = lambda page: ""
        # The done page's button back to the platform, (label, address), or None: none.
        self.return_button: Callable[[], tuple[str, str] | None] = lambda: None
        self.device = DevicePages(self)  # the device check's pages

    # ---- plumbing ----
    def _clear(self) -> None:
        for h in reversed(self._handles):
            h.remove()
        self._handles.clear()
        self._rows.clear()
        if self._modal is not None:
            self._modal.close()
            self._modal = None
        self._status = self._error = None

    def _open(self, page: str, title: str) -> None:
        self._clear()
        self._set_page(page)
        self._modal = self.gui.add_modal(title)

    def _set_page(self, page: str) -> None:
        """What is on screen; keys.js learns whether the keys fly or scroll the page."""
        self.page = page
        mode = "game" if page in GAME_PAGES else "text"
        if mode != self._told_page:
            self._told_page = mode
            run_js(self.client, f"window.__aveKeys && window.__aveKeys.mode({json.dumps(mode)});")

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
                self._set_page("playing")
        elif phase != self.page or (phase == "break" and key != self._key):
            build = getattr(self, f"_build_{phase}", None)
            if build is None:
                self._open(phase, "Lunar Lander study")
                self._md(view.message)
                if code := self.code_text(phase):  # withdrawn, abandoned, timed out, screened out
                    self._md(code)
            else:
                build(view)
        if phase == "break" and self._status is not None:
            self._status.content = break_status(view)
            if view.break_left_s is not None and view.max_break_s is not None:
                # Every break view: the first one may come before the break's clock started.
                left, limit = view.break_left_s, view.max_break_s
                self.client.flush()
                run_js(self.client, break_warning.countdown_js(left, limit))
        self._key = key
        self.client.flush()

    def _build_device_check(self, view: Any) -> None:
        self.device.check()

    def _build_screened_out(self, view: Any) -> None:
        self._open("screened_out", "Thank you")
        self._md(screened_out_text(self.device.verdict))  # why, when this page's check decided
        if code := self.code_text("screened_out"):
            self._md(code)

    def _build_consent(self, view: Any) -> None:
        self._open("consent", "Consent")
        self._md(view.message)
        self._md(id_line(view.participant_id))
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
            result = outcome_text(view.last_outcome)
            if view.last_outcome_block and view.last_outcome_block != view.block_title:
                # The first break of a block: the result is the previous block's last episode.
                self._md(f"**{view.last_outcome_block} finished.** Last episode: **{result}**.")
            else:
                self._md(f"## {result}")
        who = f"with copilot **{view.copilot_label}**" if view.copilot_label else "on your own"
        self._md(f"Next: episode {view.episode} of {view.episodes_in_block}, {who}.")
        if view.episode == 1 and view.copilot_label:
            self._md(f"A new block starts: you now fly with copilot **{view.copilot_label}**.")
        if view.plan_episodes:
            left = (
                f" &middot; {time_left_text(view.time_left_s, view.questions_left)}"
                if view.time_left_s
                else ""
            )
            self._md(f"_Episode {view.plan_episode} of {view.plan_episodes} in all{left}._")
        if view.message:  # a notice from the session (e.g. a fine-tune that failed)
            self._md(f"_{view.message}_")
        # Built from the view's fields, not its message: the key to press is this page's business.
        self._status = self._md(break_status(view))
        with self._modal:  # hidden until the limit nears (show() keeps its countdown)
            self._handles.append(self.gui.add_html(break_warning.HTML))

    def _build_survey(self, view: Any) -> None:
        self._open("survey", "Questionnaire")
        self._survey = tuple(view.survey)
        # The answers given before a reload come back from the session, which recorded them.
        self._answers = dict(view.survey_answers)
        # Hidden: never drawn, but its uuid is a valid target for the scales' clicks.
        box = self.gui.add_text("survey", "", visible=False)
        box.on_update(self._on_answer)
        self._handles.append(box)
        send = (
            "window.__aveSurvey = function (item, value) { window.__viserMutable.sendMessage("
            f'{{type: "GuiUpdateMessage", uuid: {json.dumps(gui_uuid(box))}, updates: {{value: '
            "JSON.stringify({item: item, value: value, n: performance.now()})}}); };"
        )  # the nonce: viser drops a value equal to the last one (the same answer twice)
        run_js(self.client, send)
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
                row = self.gui.add_html(likert_html(item, self._answers.get(item.id)))
            self._handles.append(row)
            self._rows[item.id] = row
        self._error = self._md("")
        self._button("Submit answers", self._submit_survey)

    async def _on_answer(self, event: Any) -> None:
        # async: viser runs it on its event loop in click order; the rest goes to the worker.
        try:
            data = json.loads(event.target.value)
            item_id, value = str(data["item"]), data["value"]
        except (ValueError, TypeError, KeyError):
            return  # not from our page's scales
        self.post(lambda: self._set_answer(item_id, value))

    def _set_answer(self, item_id: str, value: Any) -> None:
        if self.page != "survey" or item_id not in self._rows:
            return
        err = self.controller.answer_survey(item_id, value)
        if err is not None:
            self._error.content = f"**{err}**"
        else:
            self._answers[item_id] = value
            item = next(it for it in self._survey if it.id == item_id)
            self._rows[item_id].content = likert_html(item, value)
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

    def _build_done(self, view: Any) -> None:
        # Reached as the survey is submitted: the debrief, the ID and the platform's code at
        # once, so a participant who closes the page here has all of it (nothing waits for a
        # click: the button only takes them back sooner).
        self._open("done", "Thank you")
        self._md(view.message)
        self._md(id_line(view.participant_id))
        if code := self.code_text("done"):
            self._md(code)
        if (back := self.return_button()) is not None:
            self._button(back[0], self.controller.return_to_platform)

    def remove(self) -> None:
        self._clear()
        self.hud.remove()
