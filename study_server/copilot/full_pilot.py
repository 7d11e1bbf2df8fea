"""The full pilot from its checkpoint, and the simulated pilots built on it.

``lander.pilots`` defines the pilots without torch; this module gives ``FullPilot`` its trained
Q-network (``train-pilot``'s checkpoint) and is where commands get a simulated pilot by name.
"""

from __future__ import annotations

import os

from study_server.copilot.checkpoint import load_qnet
from study_server.copilot.network import QEvaluator
from study_server.lander.pilots import FullPilot, Pilot, simulated_pilot

NEEDS_FULL_PILOT = ("full", "laggy", "noisy")


def load_full_pilot(
    checkpoint: str | os.PathLike, seed: int = 0, epsilon: float = 0.0
) -> FullPilot:
    """The full pilot of ``checkpoint`` (its sha256 is the pilot's ``sha256``), greedy unless
    ``epsilon``."""
    net, digest = load_qnet(checkpoint)
    return FullPilot(QEvaluator(net).greedy, digest, seed, epsilon)


def make_pilot(
    name: str, full_pilot_checkpoint: str | os.PathLike | None, seed: int, epsilon: float = 0.0
) -> Pilot:
    """A simulated pilot by name; full, laggy and noisy load ``full_pilot_checkpoint`` (acting
    epsilon-greedy with ``epsilon``, ``OriginalModes.full_pilot_epsilon``)."""
    if name in NEEDS_FULL_PILOT and full_pilot_checkpoint is None:
        raise ValueError(f"the {name} pilot needs the full pilot's checkpoint")
    full = (
        load_full_pilot(full_pilot_checkpoint, seed, epsilon) if name in NEEDS_FULL_PILOT else None
    )
    return simulated_pilot(name, full, seed)
