"""The pendulum of the paper's Figure 2: the variance proxy beside true empowerment.

``dynamics`` is the pendulum, ``blahut_arimoto`` the channel-capacity solver, ``landscape`` the
``study-server pendulum`` command (both heat maps and a text check).
"""
