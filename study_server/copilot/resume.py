"""A copilot pretraining's whole state between two episodes, saved so that a killed training goes
on exactly where it stopped (``pretrain --resume-file``; the sweep's workers save one beside each
training).

Between episodes a pretraining is: its learner (online and target weights, Adam's moments, the
update count, the replay buffer and its sampler's RNG), the copilot's action history (carried
over when ``original.history_reset`` is off), the pilot's RNG and memory, the bonus's RNG and
counters, and the loop's own records (episodes so far, selection evaluations, the best weights).
Each episode's env and pilot are reseeded from the training seed, so nothing else carries over.
Resumed, the run is bit for bit the run never stopped (``tests/test_training.py``): the same
checkpoint bytes and the same episode records.

A resume file is refused (a one-line ``ResumeMismatch``) unless it was written by a training of
the same settings with the same code: its ``fingerprint`` is the sha256 of both. The code is the
package's source digest (``provenance.source_sha256``), not git's view of the checkout, which an
uncommitted results file or a ``git status`` timed out on a loaded machine changes while the code
stays the same.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path

import torch

from study_server.provenance import atomic_write_bytes, source_sha256

FORMAT = 1
_PLAIN = (int, float, bool, str, type(None))


class ResumeMismatch(SystemExit):
    """The resume file belongs to another training (settings or code), or is unreadable: a
    one-line exit, never a silent fresh start over a file someone may want."""


def fingerprint(config: dict) -> str:
    """sha256 of a training's settings (JSON-able, without where it writes) and the code."""
    text = json.dumps({"config": config, "code": source_sha256()}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def _plain_attributes(obj) -> dict:
    """The attributes of ``obj`` that are plain values (counters, the last action)."""
    return {k: v for k, v in vars(obj).items() if isinstance(v, _PLAIN)}


def _rng_state(obj) -> str | None:
    rng = getattr(obj, "rng", None)
    return None if rng is None else json.dumps(rng.bit_generator.state)


def _set_rng(obj, state: str | None) -> None:
    if state is not None:
        obj.rng.bit_generator.state = json.loads(state)


def save(path: str | os.PathLike, key: str, loop: dict, copilot, pilot, bonus) -> None:
    """Write the state after a finished episode; ``loop`` holds the loop's own records."""
    learner, buf = copilot.learner, copilot.learner.buffer
    state = {
        "format": FORMAT,
        "fingerprint": key,
        "loop": loop,
        "q": {k: v.clone() for k, v in learner.q.state_dict().items()},
        "learner": learner.training_state(),
        "buffer": {
            "data": buf.data[: buf.size].clone(),
            "actions": buf.actions[: buf.size].clone(),
            "pos": buf.pos,
            "size": buf.size,
        },
        "history": torch.from_numpy(copilot.history._history.copy()),
        "pilot": {"rng": _rng_state(pilot), "attrs": _plain_attributes(pilot)},
        "bonus": None
        if bonus is None
        else {"rng": _rng_state(bonus), "attrs": _plain_attributes(bonus)},
    }
    out = io.BytesIO()
    torch.save(state, out)
    atomic_write_bytes(Path(path), out.getvalue())


def load(path: str | os.PathLike, key: str, copilot, pilot, bonus) -> dict | None:
    """Restore ``copilot``, ``pilot`` and ``bonus`` from ``path`` and return the loop's records;
    None when there is no such file."""
    try:
        state = torch.load(Path(path), map_location="cpu", weights_only=False)
    except FileNotFoundError:
        return None
    except Exception as e:
        raise ResumeMismatch(
            f"{path}: not a readable resume file ({type(e).__name__}: {e})"
        ) from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ResumeMismatch(f"{path}: not a resume file of this version")
    if state["fingerprint"] != key:
        raise ResumeMismatch(
            f"{path}: written by a training with other settings or code; delete it to start over"
        )
    learner, buf = copilot.learner, copilot.learner.buffer
    learner.q.load_state_dict(state["q"])
    learner.load_training_state(state["learner"])
    b = state["buffer"]
    n = int(b["size"])
    buf.data[:n].copy_(b["data"])
    buf.actions[:n].copy_(b["actions"])
    buf.pos, buf.size = int(b["pos"]), n
    copilot.history._history[:] = state["history"].numpy()
    for obj, saved in ((pilot, state["pilot"]), (bonus, state["bonus"])):
        if obj is None or saved is None:
            continue
        _set_rng(obj, saved["rng"])
        for k, v in saved["attrs"].items():
            setattr(obj, k, v)
    copilot._sha256 = None
    return state["loop"]
