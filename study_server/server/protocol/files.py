"""The files a protocol names: where they may lie (``allowed_folders``), texts read as UTF-8
under the size limit, checkpoints loaded as a session would load them."""

from __future__ import annotations

from pathlib import Path

from study_server.copilot.observation import COPILOT_OBS_DIM
from study_server.lander.env import N_ACTIONS
from study_server.paths import PROJECT
from study_server.server.protocol.limits import (
    MAX_CHECKPOINT_BYTES,
    MAX_TEXT_BYTES,
    Limit,
    limit_text,
)
from study_server.server.protocol.table import Table

# The study-server project: its shipped texts (web_assets/) and copilots (checkpoints/).
PROJECT_ROOT = PROJECT


def default_root(path: Path) -> Path:
    """The directory relative paths resolve against: the protocol file's parent's parent."""
    return path.resolve().parent.parent


def within(path: Path, folder: Path) -> bool:
    """Whether ``path`` is ``folder`` or lies under it, symlinks and ``..`` resolved."""
    return path.resolve().is_relative_to(folder.resolve())


def allowed_folders(path: Path, base: Path) -> tuple[Path, ...]:
    """Where a protocol's texts and checkpoints may lie: the directory relative paths resolve
    against, the protocol's own folder and the study-server project. A filesystem root never
    counts (the default root of ``/x.toml`` would be ``/``)."""
    folders = [
        f for f in (base.resolve(), path.resolve().parent, PROJECT_ROOT) if f != Path(f.anchor)
    ]
    # A folder inside another adds nothing (protocols/ inside the repository root).
    return tuple(
        dict.fromkeys(f for f in folders if not any(f != g and within(f, g) for g in folders))
    )


def place(t: Table, key: str, base: Path, places: tuple[Path, ...] | None) -> Path:
    """The path of file key ``key``, refused when it lies outside ``places`` (None: anywhere)."""
    p = base / t.get(key, str)
    if places is not None and not any(within(p, f) for f in places):
        raise t.fail(
            key,
            f"{p} is outside {', '.join(map(str, places))}: move the file there or allow it "
            "explicitly (--allow-outside-paths)",
        )
    return p


def check_size(t: Table, key: str, p: Path, limit: Limit) -> None:
    size = p.stat().st_size
    if size > limit.value:
        raise t.fail(key, f"{p}: {size} bytes, more than {limit_text(limit)} ({limit.protects})")


def read_text(t: Table, key: str, p: Path) -> str:
    check_size(t, key, p, MAX_TEXT_BYTES)
    try:
        return p.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise t.fail(key, f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise t.fail(key, f"{p}: cannot read: {e.strerror or e}") from None


def check_checkpoint(t: Table, path: Path, sha256: str | None) -> None:
    """Load ``path`` as a session would: a copilot network of the right shape, finite weights,
    the manifest's and the protocol's sha256 (a bad file otherwise fails mid-study)."""
    if not path.is_file():
        raise t.fail("checkpoint", f"file not found: {path} (train the copilot first)")
    check_size(t, "checkpoint", path, MAX_CHECKPOINT_BYTES)
    import torch  # here: only loads that check checkpoints pay for importing torch

    from study_server.copilot.checkpoint import load_qnet

    try:
        net, digest = load_qnet(path, shape=(COPILOT_OBS_DIM, N_ACTIONS))
    except ValueError as e:  # ours: format tag, shape, manifest hash
        why = str(e).removeprefix(f"{path}: ")
        raise t.fail("checkpoint", f"{path}: not a usable copilot checkpoint: {why}") from None
    except Exception as e:  # torch / pickle / zip: their text is long and says nothing useful
        raise t.fail(
            "checkpoint", f"{path}: not a saved Q-network ({type(e).__name__} reading it)"
        ) from None
    if not all(bool(torch.isfinite(p).all()) for p in net.parameters()):
        raise t.fail("checkpoint", f"{path}: the network has non-finite weights")
    if sha256 is not None and digest != sha256:
        raise t.fail("checkpoint", f"{path}: sha256 is {digest}, the protocol requires {sha256}")
