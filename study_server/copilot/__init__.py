"""The AvE copilot: a dueling DQN that shares control with a (human or simulated) pilot.

- ``network``: the dueling MLP Q-network.
- ``replay``: uniform replay with preallocated storage.
- ``dqn``: the double-DQN learner (one fast update per call).
- ``observation``: the 129-dim copilot observation (masked pad + last 20 pilot actions).
- ``sharing``: the control-sharing rule of Reddy et al. 2018.
- ``checkpoint``: atomic save/load with sha256 and a JSON manifest.
- ``agent``: ``Copilot``, the object the study server and the simulations call.
- ``train`` / ``simulate``: the ``train-pilot``, ``pretrain`` and ``simulate`` commands.
"""
