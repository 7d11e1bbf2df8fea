"""What the participant's page sends, what is kept of it, and the words of the consent text that
name it: one table (``PAGE_FIELDS``), checked against the page's own scripts and every shipped
protocol's consent text by ``tests/test_disclosure.py``, so that a field the page starts sending
fails the test until the consent names it (or it is shown that nothing of it is kept).

Beyond the page's fields the study keeps the game itself (every step of every episode: the
lander's state, the copilot's actions) and the survey answers (``ALWAYS_NAMED``).
"""

from __future__ import annotations

# The participant's page scripts (web_assets/); monitor.js is the experimenter's page.
PAGE_SCRIPTS = ("keys.js", "device.js")

# Field of a page message (send({...}) in PAGE_SCRIPTS) -> (the consent's words naming what is
# kept of it, or None when nothing of it is kept, and why).
PAGE_FIELDS: dict[str, tuple[str | None, str]] = {
    "k": (None, "the message's kind"),
    "mask": ("key presses", "the keys held: every change, with its time (events, recordings)"),
    "t": ("times", "when the page sent it (page clock): key times, round trips"),
    "te": ("times", "the key event's own time"),
    "state": ("visible", "the page hidden, shown, focused or left (events)"),
    "ep": (None, "echoes the episode key the server named"),
    "frames": ("frame rate", "frames drawn per span: the frame rate (events, export)"),
    "ms": ("frame rate", "the span those frames were drawn in"),
    "hidden_ms": ("visible", "how long the page was hidden during an episode (export)"),
    "token": (None, "the participant's own link code: only checked, never stored (a hash is)"),
    "q": (None, "the link's parameters: the recruiting IDs go only to recruitment.json"),
    "ck": (None, "the open link's cookie: only checked, never stored (a hash is)"),
    "long": (None, "the link's code was too long to be one and was cut: only the page shown"),
    "stopped": (None, "this page reached the wrong-code limit: only the page shown again"),
    "nav": ("reload", "how the page was loaded: opened, reloaded (browser_connected)"),
    "width": ("window size", "the page's viewport (browser_connected, device_check)"),
    "height": ("window size", "the page's viewport"),
    "ua": ("user agent", "the browser's user agent string (browser_connected, device_check)"),
    "sent": ("round-trip", "echoes a ping: the round-trip time (browser_rtt, export)"),
    "id": (None, "echoes the break page the server drew (the time it showed is kept: times)"),
    "stage": (None, "which report of the device check it is (its start or its end)"),
    "keyboard": ("keyboard", "whether the device check got a key press"),
    "key": ("keyboard", "which key it was"),
    "touch": ("touch points", "navigator.maxTouchPoints (device_check)"),
    "coarse": ("touch screen", "whether the pointer is a finger rather than a mouse"),
}
# What the study keeps besides the page's fields, and the words naming it.
ALWAYS_NAMED = ("key presses", "lander's movements", "copilot's actions", "answers")
