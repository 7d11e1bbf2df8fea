"""Debian's Chromium, driven by playwright: the one definition of how a real browser is launched
(headless, loopback only, never a downloaded browser), which the browser tests, the ``browser``
and ``monitor`` bench sections and ``replay --web``'s test use."""

from __future__ import annotations

from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")


# Headless, no GPU, loopback only: nothing may download or phone home.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def chromium_missing() -> str | None:
    """Why the browser parts cannot run here, or None."""
    if not CHROMIUM.exists():
        return f"{CHROMIUM} not found (apt-get install chromium)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright package is not installed"
    return None


def launch(playwright, extra_args: tuple[str, ...] = ()) -> object:
    """Debian's Chromium (never a downloaded one), headless."""
    return playwright.chromium.launch(
        executable_path=str(CHROMIUM), headless=True, args=[*CHROMIUM_ARGS, *extra_args]
    )
