"""The Lunar Lander task of the AvE study: the env, its empowerment bonus, the scripted pilots."""

import gymnasium as gym

from study_server.lander.env import ENV_ID, AveLunarLander

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="study_server.lander.env:AveLunarLander")

__all__ = ["ENV_ID", "AveLunarLander"]
