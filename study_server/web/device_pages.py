"""The device check's pages (``web/device_check.py`` measures, ``server/device.py`` decides):
the check asking for a key press, "I have no keyboard" asking for confirmation, the page that
says what fell short and asks to check again (a window too small, a first slow check), and the
screened-out page naming why. Built in a ``Pages`` modal, on the client's worker thread."""

from __future__ import annotations

from typing import Any

from study_server.server.device import SLOW_TRIES
from study_server.server.session import SCREENED_OUT_TEXT

CHECK_TEXT = (
    "**Before we start: a quick check of your computer.**\n\n"
    "This study is played with the arrow keys of a keyboard, in a large enough browser window, "
    "over a steady connection. **Please press any key on your keyboard** (for example the space "
    "bar); the check then takes about six seconds, while a lander flies behind this window. "
    "Please keep this window in front meanwhile."
)
MEASURING_TEXT = "_Checking... (about six seconds)_"
AGAIN = "Then **press any key** to check again."
NO_KEYBOARD_TEXT = (
    "**This study is played with the arrow keys of a physical keyboard**, so it cannot be done "
    "without one (a touch screen or an on-screen keyboard does not work).\n\n"
    "If you do have a keyboard, just press any key on it. Are you sure you have none?"
)


def retry_text(result: dict, slow_checks: int) -> str:
    """What fell short, in the participant's words, and what to do before checking again."""
    rules, out = result["rules"], []
    if "viewport" in result["failed"]:
        (w, h), (min_w, min_h) = result["viewport"], rules["min_viewport"]
        out.append(
            f"**Your browser window is too small** ({w} x {h}; the study needs at least "
            f"{min_w} x {min_h}). Please make it larger: maximise the window, or zoom the page "
            "out (Ctrl and minus; on a Mac, Cmd and minus)."
        )
    slow = [k for k in ("fps", "rtt") if k in result["failed"]]
    if "fps" in slow:
        out.append(
            f"**Your computer drew the game too slowly** ({result['fps']:.0f} frames a second; "
            f"the study needs {rules['min_fps']:g}). Please close other programs and browser "
            "tabs."
        )
    if "rtt" in slow:
        out.append(
            "**Your connection answered too slowly.** Please pause downloads, videos or other "
            "programs that use the connection."
        )
    if slow:
        left = SLOW_TRIES - slow_checks
        out.append(f"_{left} more check{'s' if left != 1 else ''} of the speed._")
    return "\n\n".join([*out, AGAIN])


def screened_out_text(result: dict | None) -> str:
    """The screened-out page: why, when this page's check decided it (a reload shows the
    general text; the reason is in the ``device_check`` event)."""
    if not result:
        return SCREENED_OUT_TEXT
    failed, why = result.get("failed", []), []
    if "keyboard" in failed:
        why.append("it needs a physical keyboard")
    if "fps" in failed:
        why.append(
            f"this computer draws the game too slowly ({result['fps']:.0f} frames a second, "
            f"under {result['rules']['min_fps']:g})"
        )
    if "rtt" in failed:
        why.append("the connection answers too slowly")
    if "viewport" in failed and why:
        why.append("the browser window is too small")
    reason = "; ".join(why) or "this device does not meet its needs"
    return (
        f"**Thank you for your interest.** The study cannot go on on this device: {reason}. "
        "Nothing more is recorded; you may close this page."
    )


class DevicePages:
    """The device check's pages of one ``Pages`` (its modal, markdown and buttons)."""

    def __init__(self, pages: Any):
        self.pages = pages
        self.verdict: dict | None = None  # the final check's result (the screened-out page)
        self._status: Any = None

    def check(self, notice: str = "") -> None:
        """The check page: press a key (``notice``: why it is asked again)."""
        p = self.pages
        p._open("device_check", "Checking your computer")
        p._md(notice or CHECK_TEXT)
        self._status = p._md("")
        p._button("I have no keyboard", self.confirm_no_keyboard, color="gray")
        p.client.flush()
        p.controller.start_device_check()

    def confirm_no_keyboard(self) -> None:
        """A second step, so that one click (or an Enter on a focused button) ends nothing."""
        p = self.pages
        if p.page != "device_check":
            return
        p._open("device_check", "No keyboard?")
        p._md(NO_KEYBOARD_TEXT)
        self._status = p._md("")
        # The safe answer first: the modal focuses the first button.
        p._button("Back: I have a keyboard", self.check)
        p._button("Yes, I have no keyboard", p.controller.no_keyboard, color="red")
        p.client.flush()

    def measuring(self) -> None:
        """The key was pressed: the check runs. Said in place (a new page's messages would
        cost the page time in what is measured)."""
        if self.pages.page == "device_check" and self._status is not None:
            self._status.content = MEASURING_TEXT
            self.pages.client.flush()
