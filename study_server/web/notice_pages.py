"""The participant's pages that only say something, with no session attached to the browser (or
none yet): connecting, the access-code page, the ended sessions, the open link's refusals, the
wrong-code limit, another window. A part of ``pages.Pages`` (mixed into it: the same GUI
plumbing, ``_open``, ``_md``, ``_button``), kept apart so that each file holds one kind of page.
"""

from __future__ import annotations

from study_server.server.session import (
    ABANDONED_TEXT,
    RECORDING_FAILED_TEXT,
    TIMED_OUT_TEXT,
    WITHDRAWN_TEXT,
)
from study_server.web.device_pages import screened_out_text
from study_server.web.recruit import arrival_page

# Under the access-code box when the link's code is longer than any (keys.MAX_TOKEN_CHARS).
LONG_CODE_TEXT = (
    "The code in this link is longer than any access code: part of the link may have been "
    "pasted twice or changed."
)
TOO_MANY_CODES_TEXT = (
    "**This page no longer accepts codes:** too many codes in a row were not recognised. "
    "Please open the link you were given again, exactly as you received it (the whole link, "
    "copied in one piece). If it still does not work, contact the experimenter."
)


class NoticePages:
    """The pages without a session; mixed into ``pages.Pages``, whose plumbing they use."""

    def show_connecting(self) -> None:
        self._open("connecting", "Lunar Lander study")
        self._md("Connecting...")

    def show_code_entry(self, token: str, error: str | None = None) -> None:
        """No participant for this browser: say why, and offer a box to type the access code
        (the secret at the end of their link, not the participant ID they quote)."""
        self._open("code", "Access code needed")
        where = (
            "The access code is the long code at the end of your link, after `?p=`, for "
            "example `ZJ3k...`."
        )
        if token:
            self._md(
                "**This link is not recognised.** Please check that you opened the whole link "
                f"you were given, or type the access code from your link below. {where} If it "
                "still does not work, contact the experimenter."
            )
        else:
            self._md(
                "**Welcome.** This page needs the personal link you were given. You can also "
                f"type the access code from your link below. {where}"
            )
        with self._modal:
            box = self.gui.add_text("Access code", "")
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

    def show_timed_out(self) -> None:
        self._notice("timed_out", "Session ended", TIMED_OUT_TEXT)

    def show_screened_out(self) -> None:
        self._notice("screened_out", "Thank you", screened_out_text(self.device.verdict))

    def show_arrival(self, kind: str, id_param: str = "") -> None:
        """The open link could not take this browser in (``open_link.Arrival.kind``)."""
        self._notice(kind, *arrival_page(kind, id_param))

    def show_unavailable(self) -> None:
        self._notice(
            "unavailable",
            "Session unavailable",
            "**Your session cannot be opened right now.** Please contact the experimenter; "
            "nothing you have done so far is lost.",
        )

    def show_cannot_record(self) -> None:
        """The session could not even be opened: the disk refuses its log (full?)."""
        self._notice("cannot_record", "Sorry", RECORDING_FAILED_TEXT)

    def show_refused(self) -> None:
        self._notice(
            "refused",
            "Session unavailable",
            "**Your session cannot be continued right now.** Part of its record is missing, and "
            "to keep everything you have done so far safe, nothing more is recorded until the "
            "experimenter has looked into it. Please contact the experimenter.",
        )

    def show_too_many_codes(self) -> None:
        """The wrong-code limit (``Gate.wrong_code``): shown before the connection is closed,
        and again by every reconnect of this page."""
        self._notice("too_many_codes", "Link not recognised", TOO_MANY_CODES_TEXT)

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
        if code := self.code_text(page):
            self._md(code)
        self.hud.content = "**Lunar Lander**"
        self.client.flush()
