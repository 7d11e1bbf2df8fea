"""Control sharing (Reddy et al. 2018, used unchanged by AvE).

With pilot tolerance ``alpha`` in [0, 1]: shift the copilot's Q-values so the worst action is 0,
``Q' = Q - min_a Q``; execute the pilot's action if ``Q'(s, a_pilot) >= (1 - alpha) * max_a Q'``,
otherwise the copilot's best action ``argmax_a Q'``. ``alpha = 1`` always keeps the pilot's action,
``alpha = 0`` keeps it only when it is (tied for) the best one. No epsilon exploration.
"""

from __future__ import annotations

import numpy as np
import torch


def share_control(q: np.ndarray | torch.Tensor, pilot_action: int, alpha: float) -> int:
    """The executed action given the copilot's Q-values ``q`` (one per action)."""
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    if isinstance(q, torch.Tensor):
        q = q.detach().cpu().numpy()
    q = np.asarray(q, dtype=np.float64)
    shifted = q - q.min()
    best = int(shifted.argmax())
    if shifted[pilot_action] >= (1.0 - alpha) * shifted[best]:
        return int(pilot_action)
    return best
