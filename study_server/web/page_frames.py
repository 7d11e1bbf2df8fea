"""What a page may send over viser's websocket: each frame checked before viser reads it.

viser decodes a page's frame into the message class its ``"type"`` names and hands it to that
class's handlers without checking a field (``viser_internals.decode_page_message``): a camera
with ``image_height = 0`` raised ZeroDivisionError in the app's connect (and left a connection
without an app), a frame that is not msgpack printed a full traceback of viser's per frame, and
a ``GuiUpdateMessage`` may set any attribute of a GUI element's state. Our pages (viser's own
client, ``keys.js``, the survey's scales, ``monitor.js``) send two kinds, and only these pass:

- ``ViewerCameraMessage``, the page's camera and canvas size: every number finite, the
  canvas a whole number of pixels in [1, ``MAX_CANVAS_PX``];
- ``GuiUpdateMessage``, a click or a text input's value: a uuid, and ``updates`` holding just
  ``value``, a bool (a button) or a string (a text input, a dropdown).

Anything else (another kind, a field missing, extra or of the wrong type, a frame that is not
one at all) is dropped unread by viser; ``check`` says why in a few words, never with the value.
"""

from __future__ import annotations

import math
from typing import Any

from study_server.web.viser_internals import decode_page_message

MAX_CANVAS_PX = 100_000  # the largest display walls are ~20k pixels wide
MAX_UUID_CHARS = 64  # viser's uuids are 32 hex digits or so
CAMERA_VECTORS = {"wxyz": 4, "position": 3, "look_at": 3, "up_direction": 3}
CAMERA_NUMBERS = ("fov", "near", "far")
CAMERA_PIXELS = ("image_height", "image_width")
CAMERA_FIELDS = {"type", *CAMERA_VECTORS, *CAMERA_NUMBERS, *CAMERA_PIXELS}


def _number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _camera(data: dict[str, Any]) -> str | None:
    if set(data) != CAMERA_FIELDS:
        return "camera: not its fields"
    for name, n in CAMERA_VECTORS.items():
        v = data[name]
        if not isinstance(v, list | tuple) or len(v) != n or not all(map(_number, v)):
            return f"camera: {name} not {n} finite numbers"
    for name in CAMERA_NUMBERS:
        if not _number(data[name]):
            return f"camera: {name} not a finite number"
    for name in CAMERA_PIXELS:
        px = data[name]
        if not isinstance(px, int) or isinstance(px, bool) or not 1 <= px <= MAX_CANVAS_PX:
            return f"camera: {name} not a whole number of pixels in [1, {MAX_CANVAS_PX}]"
    return None


def _gui_update(data: dict[str, Any]) -> str | None:
    if set(data) != {"type", "uuid", "updates"}:
        return "gui update: not its fields"
    uuid, updates = data["uuid"], data["updates"]
    if not isinstance(uuid, str) or not 0 < len(uuid) <= MAX_UUID_CHARS:
        return "gui update: uuid not a short string"
    if not isinstance(updates, dict) or set(updates) != {"value"}:
        return "gui update: updates other than the value"
    if not isinstance(updates["value"], bool | str):
        return "gui update: value neither a bool nor a string"
    return None


CHECKS = {"ViewerCameraMessage": _camera, "GuiUpdateMessage": _gui_update}


def check(raw: object) -> str | None:
    """None for a frame our pages send, else why it is not (a few words, no value)."""
    data = decode_page_message(raw)
    if data is None:
        return "not a viser message"
    checker = CHECKS.get(data["type"])
    if checker is None:
        return f"a message no page of ours sends ({data['type'][:40]})"
    return checker(data)
