"""The game's keys: the held-key bitmask the browser sends, and the discrete action it stands for.

This module is the one definition of the key vocabulary. The browser's ``web_assets/keys.js``
holds no bits of its own: the server hands it ``KEY_CODES`` when it attaches the key bridge
(``study_server.web.keys``), so page and server cannot disagree.

Mask bits: Up = 1 (main engine), Left = 2, Right = 4. The action is the env's ``Discrete(6)``
(``study_server.lander.env``): main engine iff Up is held; side: Left alone -> ``a % 3 = 0``,
Right alone -> ``a % 3 = 2``, both or neither -> ``a % 3 = 1``.
"""

from __future__ import annotations

KEY_UP, KEY_LEFT, KEY_RIGHT = 1, 2, 4
ALL_KEYS = KEY_UP | KEY_LEFT | KEY_RIGHT
# KeyboardEvent.code of each game key -> its bit (what keys.js folds into the mask).
KEY_CODES = {"ArrowUp": KEY_UP, "ArrowLeft": KEY_LEFT, "ArrowRight": KEY_RIGHT}


def keys_to_action(mask: int) -> int:
    """The discrete action of a held-key bitmask (bits outside ``ALL_KEYS`` are ignored)."""
    left, right = bool(mask & KEY_LEFT), bool(mask & KEY_RIGHT)
    side = 0 if (left and not right) else 2 if (right and not left) else 1
    return 3 * int(bool(mask & KEY_UP)) + side


def action_to_mask(action: int) -> int:
    """The held-key mask that ``keys_to_action`` turns back into ``action`` (every 0..5 has one)."""
    side = (KEY_LEFT, 0, KEY_RIGHT)[action % 3]
    return (KEY_UP if action >= 3 else 0) | side
